//! The contracts between the edge agent, the cloud service and the training package.
//!
//! * [`layout`]: [`SensorLayout`]s, the ordered channel lists a device streams
//!   (`paper21`, `hipexo10`), looked up with [`layout()`].
//! * [`messages`]: the wire messages, each with an explicit schema version. [`ImuBatch`] is
//!   an Arrow IPC stream (any Arrow reader decodes it); the control messages
//!   ([`PhaseEstimate`], [`GaitEvent`], [`Ack`], [`DeviceStatus`], [`ModelManifest`],
//!   [`TrajectoryTemplate`]) are versioned JSON; [`ModelUpdate`] frames a manifest with the
//!   ONNX bytes it describes.
//! * [`keys`]: the key-expression table (`exo/{fleet}/{device}/imu`, …) and id validation.
//! * [`signing`]: ed25519 signatures over canonical bytes of manifests and templates.
//!
//! Every decoder takes untrusted bytes and returns a typed [`SchemaError`]; none panics, and
//! allocations are capped before they happen. This crate knows nothing of Zenoh, tokio or
//! Python.

#![warn(missing_docs)]

mod error;
pub mod keys;
pub mod layout;
pub mod messages;
pub mod signing;

pub use error::SchemaError;
pub use layout::{layout, Channel, Joint, SensorLayout};
pub use messages::ack::Ack;
pub use messages::event::{GaitEvent, GaitEventKind};
pub use messages::imu::ImuBatch;
pub use messages::manifest::ModelManifest;
pub use messages::phase::PhaseEstimate;
pub use messages::status::DeviceStatus;
pub use messages::target::JointTarget;
pub use messages::template::TrajectoryTemplate;
pub use messages::update::ModelUpdate;
pub use messages::{Leg, PhaseFlags, Terrain};
