//! The fleet service: durable ingest of the devices' streams, the Parquet store, analytics,
//! retrospective labels, per-wearer fine-tuning and template refits.
//!
//! This version carries the service's environment checks ([`doctor`]): each heavy part the
//! service stands on (Zenoh, Polars, Clarabel, the embedded Python with the training package)
//! is exercised for real, so that a deployment finds a broken installation before it serves.

#![warn(missing_docs)]

pub mod doctor;
