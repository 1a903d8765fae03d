//! `ModelManifest`: what a model file is, for which layout, and who signed it.

use super::all_finite;
use super::check_sha256_hex;
use super::in_range;
use super::short_text;
use super::JsonMessage;
use super::Terrain;
use crate::SchemaError;
use crate::{keys, layout};
use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;

/// Name, shape and element type of one model input or output.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct TensorSpec {
    /// Tensor name in the ONNX graph.
    pub name: String,
    /// Fixed shape.
    pub shape: Vec<usize>,
    /// Element type (`float32`).
    pub dtype: String,
}

/// Where the normalisation baked into the graph was fitted.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Normalisation {
    /// `baked` when the graph normalises raw SI samples itself.
    pub mode: String,
    /// Subjects of the training split the statistics come from.
    pub fitted_on: Vec<String>,
    /// Per-channel mean (layout order).
    pub mean: Vec<f64>,
    /// Per-channel standard deviation (layout order).
    pub std: Vec<f64>,
}

/// Describes a trained model; signed by the cloud, checked by the edge before loading.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ModelManifest {
    /// Model id (e.g. `base-paper21` or `user-<device>`).
    pub id: String,
    /// Monotone version number.
    pub version: u64,
    /// Version this one was fine-tuned from (lineage), if any.
    pub parent_version: Option<u64>,
    /// Architecture (`tctst`, `bilstm`, …) and preset.
    pub architecture: String,
    /// Sensor layout id.
    pub layout: String,
    /// Sample rate the model expects, Hz.
    pub sample_rate_hz: f32,
    /// Look-back window L_B in samples.
    pub window: usize,
    /// Input tensors (`imu` [1, C, L_B]).
    pub inputs: Vec<TensorSpec>,
    /// Output tensors (`g` [1, 3], optionally `terrain` [1, 6]).
    pub outputs: Vec<TensorSpec>,
    /// Unit of the third output: `pct_per_sample` (the paper's 100 %/L) or `per_s`.
    pub phase_rate_unit: String,
    /// Class order of the terrain output, if present.
    pub terrain_classes: Vec<Terrain>,
    /// Normalisation provenance.
    pub normalisation: Normalisation,
    /// Lower-case hex sha256 of the ONNX bytes.
    pub onnx_sha256: String,
    /// Training data summary (datasets, subjects, windows, …).
    pub training_data: BTreeMap<String, serde_json::Value>,
    /// Evaluation metrics (e.g. `val_phase_rmse_pct`).
    pub metrics: BTreeMap<String, f64>,
    /// Creation time, RFC 3339.
    pub created_at: String,
    /// Id of the signing key (hex of its first 8 public-key bytes).
    pub key_id: String,
    /// Base64 ed25519 signature over [`crate::signing::manifest_signing_bytes`].
    pub signature: Option<String>,
}

impl JsonMessage for ModelManifest {
    const KIND: &'static str = "ModelManifest";
    const VERSION: u32 = 1;
    const MAX_BYTES: usize = 256 * 1024;

    fn validate(&self) -> Result<(), SchemaError> {
        keys::validate_id("model", &self.id)?;
        let l = layout(&self.layout)?;
        in_range("sample_rate_hz", self.sample_rate_hz as f64, 1.0, 10_000.0)?;
        if self.window == 0 || self.window > 4096 {
            return Err(SchemaError::Invalid {
                field: "window",
                reason: format!("{} outside 1..=4096", self.window),
            });
        }
        let input = self.inputs.first().ok_or(SchemaError::Invalid {
            field: "inputs",
            reason: "no input".into(),
        })?;
        if input.shape != [1, l.n_channels(), self.window] || input.dtype != "float32" {
            return Err(SchemaError::Invalid {
                field: "inputs",
                reason: format!(
                    "first input must be float32 [1, {}, {}], found {} {:?}",
                    l.n_channels(),
                    self.window,
                    input.dtype,
                    input.shape
                ),
            });
        }
        let g = self.outputs.first().ok_or(SchemaError::Invalid {
            field: "outputs",
            reason: "no output".into(),
        })?;
        if g.shape != [1, 3] {
            return Err(SchemaError::Invalid {
                field: "outputs",
                reason: format!("first output must be [1, 3], found {:?}", g.shape),
            });
        }
        if let Some(t) = self.outputs.get(1) {
            if t.shape != [1, self.terrain_classes.len()] || self.terrain_classes.is_empty() {
                return Err(SchemaError::Invalid {
                    field: "outputs",
                    reason: "terrain output shape does not match terrain_classes".into(),
                });
            }
        }
        if !matches!(self.phase_rate_unit.as_str(), "pct_per_sample" | "per_s") {
            return Err(SchemaError::Invalid {
                field: "phase_rate_unit",
                reason: format!("unknown unit `{}`", self.phase_rate_unit),
            });
        }
        let c = l.n_channels();
        if self.normalisation.mean.len() != c || self.normalisation.std.len() != c {
            return Err(SchemaError::ChannelMismatch {
                layout: l.id.into(),
                expected: c,
                found: self.normalisation.mean.len(),
            });
        }
        all_finite("normalisation.mean", &self.normalisation.mean)?;
        all_finite("normalisation.std", &self.normalisation.std)?;
        all_finite("metrics", self.metrics.values())?;
        check_sha256_hex("onnx_sha256", &self.onnx_sha256)?;
        short_text("created_at", &self.created_at, 64)?;
        short_text("key_id", &self.key_id, 64)?;
        Ok(())
    }
}
