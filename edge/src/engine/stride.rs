//! The step-wise planner's predictor ([`crate::stepwise`]): the exported ONNX graph of
//! `training/exo_train/stride.py`, checked against its manifest, loaded and optimised by tract,
//! run on the planner thread (tract allocates, so never on the loop thread).

use crate::stepwise::{StepPlan, StepRequest, StepwiseError, StrideHistory, StrideManifest};
use exo_gait::templates::GRID;
use std::path::Path;
use tract_onnx::prelude::*;

fn tract_err(e: impl std::fmt::Display) -> StepwiseError {
    StepwiseError::Tract(format!("{e:#}"))
}

/// The exported step-wise predictor, run by tract (off the loop thread).
pub struct StridePredictor {
    plan: std::sync::Arc<TypedRunnableModel>,
    manifest: StrideManifest,
}

impl std::fmt::Debug for StridePredictor {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("StridePredictor")
            .field("id", &self.manifest.id)
            .field("version", &self.manifest.version)
            .field("history", &self.manifest.history)
            .finish()
    }
}

impl StridePredictor {
    /// Loads `DIR/stride.json` and `DIR/stride.onnx` (the output of `exo-train stride`).
    pub fn load_dir(dir: &Path) -> Result<StridePredictor, StepwiseError> {
        let read = |name: &str| {
            let p = dir.join(name);
            std::fs::read(&p).map_err(|source| StepwiseError::Io {
                path: p.display().to_string(),
                source,
            })
        };
        let man = read("stride.json")?;
        let onnx = read("stride.onnx")?;
        let manifest: StrideManifest =
            serde_json::from_slice(&man).map_err(|e| StepwiseError::Manifest {
                path: dir.join("stride.json").display().to_string(),
                reason: e.to_string(),
            })?;
        StridePredictor::load(manifest, &onnx)
    }

    /// Checks `manifest` and the digest of `onnx`, loads and optimises the graph and runs it
    /// once on a flat history (whose prediction must be finite).
    pub fn load(manifest: StrideManifest, onnx: &[u8]) -> Result<StridePredictor, StepwiseError> {
        let _span = tracing::info_span!("stride_predictor_load", id = %manifest.id,
            version = manifest.version)
        .entered();
        manifest.check().map_err(StepwiseError::Contract)?;
        let found = exo_schemas::signing::sha256_hex(onnx);
        if found != manifest.sha256 {
            return Err(StepwiseError::Contract(format!(
                "stride.onnx has SHA-256 {found}, the manifest says {}",
                manifest.sha256
            )));
        }
        let k = manifest.history;
        let mut reader = onnx;
        let model = tract_onnx::onnx()
            .model_for_read(&mut reader)
            .map_err(tract_err)?
            .with_input_fact(0, f32::fact([1, k, 2, GRID]).into())
            .map_err(tract_err)?
            .with_input_fact(1, f32::fact([1, k]).into())
            .map_err(tract_err)?
            .with_input_fact(2, f32::fact([1, 1]).into())
            .map_err(tract_err)?
            .into_optimized()
            .map_err(tract_err)?;
        let plan = model.into_runnable().map_err(tract_err)?;
        let p = StridePredictor { plan, manifest };
        let mut probe = StrideHistory::new(k, p.manifest.event_rule).request;
        probe.k = k;
        for i in 0..k {
            probe.history[i] = [[10.0; GRID]; 2];
            probe.durations[i] = 1.1;
        }
        let out = p.predict(&probe)?;
        if out.curve.iter().flatten().any(|v| !v.is_finite()) {
            return Err(StepwiseError::Contract(
                "the graph predicts non-finite angles on a flat history".into(),
            ));
        }
        tracing::info!("stride predictor loaded");
        Ok(p)
    }

    /// Its manifest.
    pub fn manifest(&self) -> &StrideManifest {
        &self.manifest
    }

    /// Predicts the stride that starts at the request's event.
    pub fn predict(&self, r: &StepRequest) -> Result<StepPlan, StepwiseError> {
        let k = self.manifest.history;
        if r.k != k {
            return Err(StepwiseError::Contract(format!(
                "request holds {} strides, the predictor reads {k}",
                r.k
            )));
        }
        let h: Vec<f32> = r.history[..k]
            .iter()
            .flat_map(|s| s.iter().flatten().copied())
            .collect();
        let inputs = tvec![
            Tensor::from_shape(&[1, k, 2, GRID], &h)
                .map_err(tract_err)?
                .into(),
            Tensor::from_shape(&[1, k], &r.durations[..k])
                .map_err(tract_err)?
                .into(),
            Tensor::from_shape(&[1, 1], &[r.offset])
                .map_err(tract_err)?
                .into(),
        ];
        let out = self.plan.run(inputs).map_err(tract_err)?;
        let view = out[0].try_as_plain_ram().map_err(tract_err)?;
        let v = view.as_slice::<f32>().map_err(tract_err)?;
        if v.len() != 2 * GRID {
            return Err(StepwiseError::Contract(format!(
                "output has {} values, expected {}",
                v.len(),
                2 * GRID
            )));
        }
        let mut curve = [[0f32; GRID]; 2];
        curve[0].copy_from_slice(&v[..GRID]);
        curve[1].copy_from_slice(&v[GRID..]);
        Ok(StepPlan {
            t_s: r.t_s,
            curve,
            version: self.manifest.version,
        })
    }
}
