//! `GaitEvent`: a detected heel strike or toe-off.

use super::JsonMessage;
use super::Terrain;
use super::{in_range, Leg};
use crate::keys;
use crate::SchemaError;
use serde::{Deserialize, Serialize};

/// Kind of gait event.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum GaitEventKind {
    /// Initial contact: the phase wrapped from > 97 % to < 3 %.
    HeelStrike,
    /// End of stance.
    ToeOff,
}

/// A detected gait event.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct GaitEvent {
    /// Fleet id.
    pub fleet: String,
    /// Device id.
    pub device: String,
    /// Session id.
    pub session: String,
    /// Time of the event in seconds since the session start.
    pub t_s: f64,
    /// Which leg.
    pub leg: Leg,
    /// Event kind.
    pub event: GaitEventKind,
    /// Duration of the stride this event closes, in seconds (0 for the first).
    pub stride_s: f32,
    /// Terrain of the template activated at this event.
    pub terrain: Option<Terrain>,
    /// Version of the model whose estimate triggered it.
    pub model_version: u64,
}

impl JsonMessage for GaitEvent {
    const KIND: &'static str = "GaitEvent";
    const VERSION: u32 = 1;
    const MAX_BYTES: usize = 4 * 1024;

    fn validate(&self) -> Result<(), SchemaError> {
        keys::validate_origin(&self.fleet, &self.device, &self.session)?;
        in_range("t_s", self.t_s, 0.0, 1e9)?;
        in_range("stride_s", self.stride_s as f64, 0.0, 60.0)
    }
}
