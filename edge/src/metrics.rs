//! Accuracy figures (phase RMSE, event matching, percentiles), shared with the cloud: they live
//! in [`exo_sim::metrics`].

pub use exo_sim::metrics::*;
