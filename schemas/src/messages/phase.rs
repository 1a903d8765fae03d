//! `PhaseEstimate`: the estimator's output for one sample.

use super::JsonMessage;
use super::{in_range, known_flags, unit_phase, PhaseFlags, Terrain};
use crate::keys;
use crate::SchemaError;
use serde::{Deserialize, Serialize};

/// One phase estimate of the reference (left) leg, produced every sample.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct PhaseEstimate {
    /// Fleet id.
    pub fleet: String,
    /// Device id.
    pub device: String,
    /// Session id.
    pub session: String,
    /// Sample time in seconds since the session start.
    pub t_s: f64,
    /// Gait phase φ in [0, 1): 0 at heel strike of the reference leg.
    pub phase: f32,
    /// Phase rate φ' in 1/s (strides per second).
    pub phase_rate_hz: f32,
    /// Phase rate in % of the gait cycle per sample (the paper's φ' = 100 %/L).
    pub phase_rate_pct_per_sample: f32,
    /// The raw model output G = (cos 2πφ, sin 2πφ, φ'), φ' as the model emits it.
    pub g: [f32; 3],
    /// Phase of the other leg in [0, 1).
    pub phase_other: f32,
    /// Terrain estimate, when the model has a terrain head.
    pub terrain: Option<Terrain>,
    /// Probability of that terrain.
    pub terrain_confidence: f32,
    /// Version of the model that produced it (0 for the time-based fallback before any model).
    pub model_version: u64,
    /// [`PhaseFlags`] bits.
    pub flags: PhaseFlags,
}

impl JsonMessage for PhaseEstimate {
    const KIND: &'static str = "PhaseEstimate";
    const VERSION: u32 = 1;
    const MAX_BYTES: usize = 4 * 1024;

    fn validate(&self) -> Result<(), SchemaError> {
        keys::validate_origin(&self.fleet, &self.device, &self.session)?;
        in_range("t_s", self.t_s, 0.0, 1e9)?;
        unit_phase("phase", self.phase)?;
        unit_phase("phase_other", self.phase_other)?;
        in_range("phase_rate_hz", self.phase_rate_hz as f64, 0.0, 10.0)?;
        in_range(
            "phase_rate_pct_per_sample",
            self.phase_rate_pct_per_sample as f64,
            0.0,
            100.0,
        )?;
        for (index, g) in self.g.iter().enumerate() {
            if !g.is_finite() {
                return Err(SchemaError::NonFinite { field: "g", index });
            }
        }
        in_range(
            "terrain_confidence",
            self.terrain_confidence as f64,
            0.0,
            1.0,
        )?;
        known_flags(self.flags)
    }
}
