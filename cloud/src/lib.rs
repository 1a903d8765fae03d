//! The fleet service: durable ingest of the devices' streams, the Parquet store, analytics,
//! retrospective labels, per-wearer fine-tuning and template refits.
//!
//! * [`wal`]: the write-ahead log (CRC-framed records, group `fdatasync`).
//! * [`store`]: the Parquet tables, the session state that deduplicates batches, compaction.
//! * [`ingest`]: the single writer: validate, deduplicate, append, sync, acknowledge.
//! * [`service`]: Zenoh subscribers, `Ack` publisher and the query queryable around it.
//! * [`fsck`]: integrity of the stored Parquet files (checksums, footers, data, columns), quarantine.
//! * [`import`]: recorded datasets into the store.
//! * [`labels`]: retrospective labels (offline heel strikes, φ, φ', terrain) and their quality.
//! * [`refit`]: per-wearer trajectory templates as a QP solved with Clarabel.
//! * `trainer` (feature `trainer`): per-wearer fine-tuning through the embedded CPython.
//! * [`finetune`]: the continuous per-wearer fine-tuning policy: its rules and typed verdict.
//! * [`improve`]: the improvement loop, one round per wearer (refit, fine-tune, decision, push)
//!   as functions over data; the service's worker thread only schedules it.
//! * [`rollout`]: fleet-key signing, model and template pushes, the model registry.
//! * [`analytics`]: built-in Polars queries and SQL over the tables.
//! * [`console`]: the HTTP console (pages, JSON API, Prometheus metrics); [`live`]: the live
//!   series of each device its live view reads.
//! * [`bench`]: the ingest benchmark against plain Zenoh.
//! * [`wearer`]: a wearer's labelled samples from the store.
//! * [`doctor`]: environment checks (Zenoh, Polars, Clarabel, embedded Python).

#![warn(missing_docs)]

pub mod analytics;
pub mod bench;
pub mod console;
pub mod doctor;
mod error;
pub mod finetune;
pub mod fsck;
pub mod import;
pub mod improve;
pub mod ingest;
pub mod labels;
pub mod live;
pub mod refit;
pub mod rollout;
pub mod service;
pub mod store;
#[cfg(feature = "trainer")]
pub mod trainer;
pub mod wal;
pub mod wearer;

pub use error::CloudError;
