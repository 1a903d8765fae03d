//! `TrajectoryTemplate`: joint angle against gait phase, per terrain, and the one grid
//! interpolation every planner uses.

use super::all_finite;
use super::in_range;
use super::short_text;
use super::JsonMessage;
use super::Terrain;
use crate::keys;
use crate::SchemaError;
use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;

/// Bounds a template must respect on its whole phase grid.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct TemplateBounds {
    /// Lowest joint angle, degrees.
    pub min_deg: f64,
    /// Highest joint angle, degrees.
    pub max_deg: f64,
    /// Largest |dθ/dt| at the nominal stride duration, degrees per second.
    pub max_vel_deg_s: f64,
    /// Stride duration the velocity bound assumes, seconds.
    pub nominal_stride_s: f64,
}

/// A periodic joint trajectory θ(φ) for one user, terrain and joint.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TrajectoryTemplate {
    /// Template id.
    pub id: String,
    /// Monotone version number.
    pub version: u64,
    /// User (device) id, or `fleet` for the fleet-average template.
    pub user: String,
    /// Terrain it applies to.
    pub terrain: Terrain,
    /// Joint (`thigh_l`, `thigh_r`, `hip_l`, `hip_r`).
    pub joint: String,
    /// Angles in degrees on the uniform phase grid φ_k = k / n, k = 0..n.
    pub angles_deg: Vec<f64>,
    /// Basis of `coefficients` (`fourier`: a0, a1, b1, a2, b2, …).
    pub basis: String,
    /// Fitted basis coefficients.
    pub coefficients: Vec<f64>,
    /// Bounds the fit was constrained to.
    pub bounds: TemplateBounds,
    /// How it was made (strides used, solver, prior weight, …).
    pub provenance: BTreeMap<String, serde_json::Value>,
    /// Id of the signing key.
    pub key_id: String,
    /// Base64 ed25519 signature over [`crate::signing::template_signing_bytes`].
    pub signature: Option<String>,
}

impl TrajectoryTemplate {
    /// θ at phase `phase` (any real; wrapped into [0, 1)), linear between grid points.
    pub fn angle_at(&self, phase: f64) -> f64 {
        angle_on_grid(&self.angles_deg, phase)
    }
}

/// θ at phase `phase` (any real; wrapped into [0, 1)) of angles on the uniform grid
/// φ_k = k / n, linear between grid points and around the cycle; 0 for an empty grid. The one
/// interpolation every planner uses (templates and the step-wise predictor's curves).
pub fn angle_on_grid<T: Copy + Into<f64>>(grid: &[T], phase: f64) -> f64 {
    let n = grid.len();
    if n == 0 {
        return 0.0;
    }
    let x = phase.rem_euclid(1.0) * n as f64;
    let i = (x.floor() as usize).min(n - 1);
    let f = x - i as f64;
    let a: f64 = grid[i].into();
    let b: f64 = grid[(i + 1) % n].into();
    a + (b - a) * f
}

impl JsonMessage for TrajectoryTemplate {
    const KIND: &'static str = "TrajectoryTemplate";
    const VERSION: u32 = 1;
    const MAX_BYTES: usize = 256 * 1024;

    fn validate(&self) -> Result<(), SchemaError> {
        keys::validate_id("template", &self.id)?;
        keys::validate_id("user", &self.user)?;
        keys::validate_id("joint", &self.joint)?;
        if self.angles_deg.len() < 8 || self.angles_deg.len() > 4096 {
            return Err(SchemaError::Invalid {
                field: "angles_deg",
                reason: format!("{} grid points, expected 8..=4096", self.angles_deg.len()),
            });
        }
        if self.coefficients.len() > 1024 {
            return Err(SchemaError::Oversized {
                what: "coefficients",
                len: self.coefficients.len(),
                max: 1024,
            });
        }
        all_finite("angles_deg", &self.angles_deg)?;
        all_finite("coefficients", &self.coefficients)?;
        let b = self.bounds;
        in_range("bounds.min_deg", b.min_deg, -180.0, 180.0)?;
        in_range("bounds.max_deg", b.max_deg, b.min_deg, 180.0)?;
        in_range("bounds.max_vel_deg_s", b.max_vel_deg_s, 0.0, 5000.0)?;
        in_range("bounds.nominal_stride_s", b.nominal_stride_s, 0.1, 10.0)?;
        // Tolerance for the solver's feasibility accuracy.
        let tol = 1e-3;
        let n = self.angles_deg.len();
        for (i, a) in self.angles_deg.iter().enumerate() {
            if *a < b.min_deg - tol || *a > b.max_deg + tol {
                return Err(SchemaError::Invalid {
                    field: "angles_deg",
                    reason: format!("grid point {i} = {a}° outside the angle bounds"),
                });
            }
            let next = self.angles_deg[(i + 1) % n];
            let vel = (next - a) * n as f64 / b.nominal_stride_s;
            if vel.abs() > b.max_vel_deg_s * (1.0 + 1e-3) + tol {
                return Err(SchemaError::Invalid {
                    field: "angles_deg",
                    reason: format!("velocity {vel:.1}°/s at grid point {i} exceeds the bound"),
                });
            }
        }
        if !matches!(self.basis.as_str(), "fourier" | "grid") {
            return Err(SchemaError::Invalid {
                field: "basis",
                reason: format!("unknown basis `{}`", self.basis),
            });
        }
        short_text("key_id", &self.key_id, 64)?;
        Ok(())
    }
}
