//! Gait as data: what every part of the product means by a labelled recording, and the math
//! over it that the edge, the cloud and the simulator share.
//!
//! * [`recording`]: [`Recording`](recording::Recording)s with their per-sample
//!   [`Labels`](recording::Labels) and [`Stride`](recording::Stride)s, and the one
//!   transition rule ([`transition_flags`](recording::transition_flags)).
//! * [`metrics`]: circular phase error, event matching, percentiles, correlation.
//! * [`templates`]: phase-bin trajectory templates θ(φ) and the Fourier basis the cloud's
//!   refit shares.
//! * [`dataset`]: the project's hive-partitioned Parquet dataset format and `dataset.json`.
//!
//! No randomness and no simulation here: the simulator (`exo-sim`) produces recordings of this
//! crate's kinds, the importers read real ones into them.

#![warn(missing_docs)]

pub mod dataset;
pub mod metrics;
pub mod recording;
pub mod templates;

use std::path::{Path, PathBuf};

/// Errors of the dataset reader and writer.
#[derive(Debug, thiserror::Error)]
pub enum GaitError {
    /// A file or folder could not be read or written.
    #[error("{path}: {source}")]
    Io {
        /// The path.
        path: PathBuf,
        /// The I/O error.
        source: std::io::Error,
    },
    /// A file does not have the expected format or columns.
    #[error("{path}: {reason}")]
    Format {
        /// The path.
        path: PathBuf,
        /// What is wrong.
        reason: String,
    },
    /// A layout or label is unknown.
    #[error(transparent)]
    Schema(#[from] exo_schemas::SchemaError),
}

impl GaitError {
    pub(crate) fn io(path: &Path, source: std::io::Error) -> GaitError {
        GaitError::Io {
            path: path.to_path_buf(),
            source,
        }
    }
}
