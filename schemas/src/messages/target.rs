//! `JointTarget`: the planner's hip angle targets for the next sample.

use super::in_range;
use super::known_flags;
use super::unit_phase;
use super::JsonMessage;
use super::PhaseFlags;
use super::Terrain;
use crate::keys;
use crate::SchemaError;
use serde::{Deserialize, Serialize};

/// The planned joint angles for the next sample, θ(φ_{n+1}) of the active templates: what the
/// edge hands to its actuator interface (the default interface publishes it).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct JointTarget {
    /// Fleet id.
    pub fleet: String,
    /// Device id.
    pub device: String,
    /// Session id.
    pub session: String,
    /// Time of the sample the plan is for (one period after the estimate), s since the session start.
    pub t_s: f64,
    /// Predicted reference-leg phase φ_{n+1} = φ_n + φ'_n, in [0, 1).
    pub phase_next: f32,
    /// Joint names, reference leg first (`hip_l`, `hip_r` or `thigh_l`, `thigh_r`).
    pub joints: [String; 2],
    /// Target angles, degrees; `None` where no template is installed or the estimate is not
    /// usable (warm-up, standing).
    pub target_deg: [Option<f32>; 2],
    /// Terrain of the templates used.
    pub terrain: Option<Terrain>,
    /// Versions of the templates used (0: none, or the step-wise planner's curve).
    pub template_versions: [u64; 2],
    /// Version of the step-wise predictor whose next-stride curve was used (0: the templates).
    #[serde(default)]
    pub stride_predictor_version: u64,
    /// [`PhaseFlags`] bits of the estimate it was planned from.
    pub flags: PhaseFlags,
}

impl JsonMessage for JointTarget {
    const KIND: &'static str = "JointTarget";
    const VERSION: u32 = 1;
    const MAX_BYTES: usize = 4 * 1024;

    fn validate(&self) -> Result<(), SchemaError> {
        keys::validate_origin(&self.fleet, &self.device, &self.session)?;
        in_range("t_s", self.t_s, 0.0, 1e9)?;
        unit_phase("phase_next", self.phase_next)?;
        for j in &self.joints {
            keys::validate_id("joint", j)?;
        }
        for a in self.target_deg.iter().flatten() {
            in_range("target_deg", *a as f64, -180.0, 180.0)?;
        }
        known_flags(self.flags)
    }
}
