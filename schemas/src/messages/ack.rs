//! `Ack`: the cloud's acknowledgement of a device session's stored batches.

use super::JsonMessage;
use crate::keys;
use crate::SchemaError;
use serde::{Deserialize, Serialize};

/// The cloud's acknowledgement: every batch of (device, session) up to `seq` is durable.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct Ack {
    /// Fleet id.
    pub fleet: String,
    /// Device id.
    pub device: String,
    /// Session id.
    pub session: String,
    /// Highest sequence number durably stored (all lower ones are stored too).
    pub seq: u64,
}

impl JsonMessage for Ack {
    const KIND: &'static str = "Ack";
    const VERSION: u32 = 1;
    const MAX_BYTES: usize = 1024;

    fn validate(&self) -> Result<(), SchemaError> {
        keys::validate_origin(&self.fleet, &self.device, &self.session)
    }
}
