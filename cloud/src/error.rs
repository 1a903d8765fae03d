//! The service's typed errors.

use std::path::{Path, PathBuf};

/// Errors of the store, ingest, import and analytics.
#[derive(Debug, thiserror::Error)]
pub enum CloudError {
    /// A file could not be read or written.
    #[error("{path}: {source}")]
    Io {
        /// The file or folder.
        path: PathBuf,
        /// The error.
        source: std::io::Error,
    },
    /// A file exists but its content is not what the store expects.
    #[error("{path}: {reason}")]
    Format {
        /// The file.
        path: PathBuf,
        /// What is wrong, and where.
        reason: String,
    },
    /// Another process holds the store's writer lock.
    #[error("store {0} is locked by another writer (an ingest or import is running)")]
    Locked(PathBuf),
    /// A configuration value is invalid.
    #[error("config {field}: {reason}")]
    Config {
        /// The field.
        field: String,
        /// Why.
        reason: String,
    },
    /// Zenoh could not be opened or used.
    #[error("zenoh: {0}")]
    Zenoh(String),
    /// The Zenoh configuration is invalid or its session could not be opened.
    #[error(transparent)]
    Net(#[from] exo_net::NetError),
    /// A query failed.
    #[error("query {name}: {reason}")]
    Query {
        /// The query (built-in name or `sql`).
        name: String,
        /// Why.
        reason: String,
    },
    /// A wire message or dataset file was refused.
    #[error(transparent)]
    Schema(#[from] exo_schemas::SchemaError),
    /// A dataset could not be read or written.
    #[error(transparent)]
    Dataset(#[from] exo_gait::GaitError),
    /// The training package raised an exception.
    #[error("python {kind}: {message}\n{traceback}")]
    Python {
        /// Exception type.
        kind: String,
        /// Its message.
        message: String,
        /// The formatted traceback.
        traceback: String,
    },
    /// A thread could not be started or ended abnormally.
    #[error("thread {0}")]
    Thread(String),
}

impl CloudError {
    /// `Io` for `path`.
    pub fn io(path: &Path) -> impl FnOnce(std::io::Error) -> CloudError + '_ {
        move |source| CloudError::Io {
            path: path.to_path_buf(),
            source,
        }
    }

    /// `Format` for `path`.
    pub fn format(path: &Path, reason: impl std::fmt::Display) -> CloudError {
        CloudError::Format {
            path: path.to_path_buf(),
            reason: reason.to_string(),
        }
    }

    /// `Query` for `name`.
    pub fn query(name: &str, reason: impl std::fmt::Display) -> CloudError {
        CloudError::Query {
            name: name.to_string(),
            reason: reason.to_string(),
        }
    }
}
