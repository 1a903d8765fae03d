//! The continuous fine-tuning policy: when a wearer has enough new labelled strides,
//! fine-tune from their current model (or the fleet base), evaluate on their most recent
//! held-out walking against the retrospective labels, and deploy only if the phase RMSE
//! improves by at least `min_improvement_pct` with no terrain worse by more than
//! `max_terrain_worse_pct`. Every attempt goes into the registry with its reason.

use crate::rollout::{push_model, ModelRecord, Registry};
use crate::store::{now_ms, Store};
use crate::trainer::{FineTuneRequest, Trainer};
use crate::CloudError;
use arrow::array::{
    Array, ArrayRef, BooleanArray, Float32Array, Float64Array, RecordBatch, StringArray,
};
use arrow::datatypes::{DataType, Field, Schema};
use ed25519_dalek::SigningKey;
use exo_schemas::{layout, signing, Terrain};
use serde::{Deserialize, Serialize};
use std::sync::Arc;

/// The policy's thresholds (the `finetune` section of the cloud config).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct Policy {
    /// Fine-tune once a wearer has at least this many labelled strides not used before.
    pub min_new_strides: u64,
    /// Deploy only if the held-out phase RMSE falls by at least this much, %.
    pub min_improvement_pct: f64,
    /// ... and no terrain's RMSE rises by more than this, % (relative).
    pub max_terrain_worse_pct: f64,
    /// Training budget, s.
    pub seconds: f64,
    /// Most recent fraction of each session held out for the decision.
    pub holdout: f64,
    /// Torch threads.
    pub threads: usize,
}

impl Default for Policy {
    fn default() -> Self {
        Policy {
            min_new_strides: 200,
            min_improvement_pct: 5.0,
            max_terrain_worse_pct: 10.0,
            seconds: 60.0,
            holdout: 0.25,
            threads: 1,
        }
    }
}

/// A wearer's labelled samples as one batch for the trainer: `session`, `t_s`, the layout's
/// channels, `phase`, `phase_rate`, `terrain`, `transition` (labelled rows only), and the
/// number of left heel strikes in them.
pub struct WearerData {
    /// The batch.
    pub batch: RecordBatch,
    /// Layout id.
    pub layout: String,
    /// Rate, Hz.
    pub rate_hz: f64,
    /// Labelled left strides.
    pub strides: u64,
}

/// Reads every labelled sample of `device` from the store.
pub fn wearer_data(store: &Store, fleet: &str, device: &str) -> Result<WearerData, CloudError> {
    let state = store.load_state()?;
    let sessions: Vec<_> = state
        .sessions
        .iter()
        .filter(|s| s.fleet == fleet && s.device == device && s.layout.is_some())
        .collect();
    let first = sessions.first().ok_or_else(|| {
        CloudError::query(
            "finetune",
            format!("no stored sessions of {fleet}/{device}"),
        )
    })?;
    let lid = first.layout.clone().expect("filtered");
    let l = layout(&lid)?;
    let rate_hz = first.rate_hz;
    let mut sess = Vec::new();
    let mut t = Vec::new();
    let mut ch: Vec<Vec<f32>> = vec![Vec::new(); l.n_channels()];
    let (mut phase, mut rate, mut terr, mut trans) = (vec![], vec![], vec![], vec![]);
    let mut strides = 0u64;
    for m in sessions
        .iter()
        .filter(|m| m.layout.as_deref() == Some(lid.as_str()))
    {
        let dir = store.partition_dir(&format!("samples_{lid}"), m);
        let mut parts: Vec<_> = std::fs::read_dir(&dir)
            .map(|rd| rd.flatten().map(|e| e.path()).collect())
            .unwrap_or_default();
        parts.retain(|p: &std::path::PathBuf| {
            p.extension().is_some_and(|x| x == "parquet")
                && !p
                    .file_name()
                    .is_some_and(|n| n.to_string_lossy().starts_with('.'))
        });
        parts.sort();
        for p in parts {
            let f = std::fs::File::open(&p).map_err(CloudError::io(&p))?;
            let reader = parquet::arrow::arrow_reader::ParquetRecordBatchReaderBuilder::try_new(f)
                .and_then(|b| b.build())
                .map_err(|e| CloudError::format(&p, e))?;
            for b in reader {
                let b = b.map_err(|e| CloudError::format(&p, e))?;
                let get = |n: &str| {
                    b.column_by_name(n)
                        .cloned()
                        .ok_or_else(|| CloudError::format(&p, format!("missing `{n}`")))
                };
                let f32s = |n: &str| -> Result<Float32Array, CloudError> {
                    get(n)?
                        .as_any()
                        .downcast_ref::<Float32Array>()
                        .cloned()
                        .ok_or_else(|| CloudError::format(&p, format!("`{n}` is not f32")))
                };
                let ph = f32s("phase")?;
                let pr = f32s("phase_rate")?;
                let ts = get("t_s")?
                    .as_any()
                    .downcast_ref::<Float64Array>()
                    .cloned()
                    .ok_or_else(|| CloudError::format(&p, "`t_s` is not f64"))?;
                let te = get("terrain")?
                    .as_any()
                    .downcast_ref::<StringArray>()
                    .cloned()
                    .ok_or_else(|| CloudError::format(&p, "`terrain` is not utf8"))?;
                let tr = get("transition")?
                    .as_any()
                    .downcast_ref::<BooleanArray>()
                    .cloned()
                    .ok_or_else(|| CloudError::format(&p, "`transition` is not bool"))?;
                let hs = get("heel_strike")?
                    .as_any()
                    .downcast_ref::<BooleanArray>()
                    .cloned()
                    .ok_or_else(|| CloudError::format(&p, "`heel_strike` is not bool"))?;
                let chans: Vec<Float32Array> = l
                    .channels
                    .iter()
                    .map(|c| f32s(&c.name))
                    .collect::<Result<_, _>>()?;
                for i in 0..b.num_rows() {
                    if ph.is_null(i) || pr.is_null(i) || te.is_null(i) {
                        continue;
                    }
                    sess.push(m.session.clone());
                    t.push(ts.value(i));
                    for (j, c) in chans.iter().enumerate() {
                        ch[j].push(c.value(i));
                    }
                    phase.push(ph.value(i));
                    rate.push(pr.value(i));
                    terr.push(te.value(i).to_string());
                    trans.push(!tr.is_null(i) && tr.value(i));
                    strides += u64::from(!hs.is_null(i) && hs.value(i));
                }
            }
        }
    }
    let mut fields = vec![
        Field::new("session", DataType::Utf8, false),
        Field::new("t_s", DataType::Float64, false),
    ];
    let mut cols: Vec<ArrayRef> = vec![
        Arc::new(StringArray::from(sess)),
        Arc::new(Float64Array::from(t)),
    ];
    for (c, v) in l.channels.iter().zip(ch) {
        fields.push(Field::new(&c.name, DataType::Float32, false));
        cols.push(Arc::new(Float32Array::from(v)));
    }
    fields.push(Field::new("phase", DataType::Float32, false));
    cols.push(Arc::new(Float32Array::from(phase)));
    fields.push(Field::new("phase_rate", DataType::Float32, false));
    cols.push(Arc::new(Float32Array::from(rate)));
    fields.push(Field::new("terrain", DataType::Utf8, false));
    cols.push(Arc::new(StringArray::from(terr)));
    fields.push(Field::new("transition", DataType::Boolean, false));
    cols.push(Arc::new(BooleanArray::from(trans)));
    let batch = RecordBatch::try_new(Arc::new(Schema::new(fields)), cols)
        .map_err(|e| CloudError::query("finetune", e))?;
    Ok(WearerData {
        batch,
        layout: lid,
        rate_hz,
        strides,
    })
}

/// The model a wearer's fine-tune starts from.
pub struct BaseModel {
    /// Torch checkpoint.
    pub checkpoint: Vec<u8>,
    /// Its version (the device's running model).
    pub version: u64,
}

/// The decision rule on the metrics before and after (`exo_train` metric names).
pub fn decide(
    policy: &Policy,
    before: &serde_json::Value,
    after: &serde_json::Value,
) -> (bool, String) {
    let get = |m: &serde_json::Value, k: &str| m.get(k).and_then(|v| v.as_f64());
    let (Some(b), Some(a)) = (get(before, "phase_rmse_pct"), get(after, "phase_rmse_pct")) else {
        return (false, "no phase RMSE in the metrics".into());
    };
    let gain = 100.0 * (b - a) / b;
    if gain < policy.min_improvement_pct {
        return (
            false,
            format!(
                "phase RMSE {b:.2} → {a:.2} % ({gain:+.1} %): less than the required {:.1} % improvement",
                policy.min_improvement_pct
            ),
        );
    }
    for t in Terrain::ALL {
        let k = format!("{}_phase_rmse_pct", t.code());
        if let (Some(tb), Some(ta)) = (get(before, &k), get(after, &k)) {
            if ta > tb * (1.0 + policy.max_terrain_worse_pct / 100.0) {
                return (
                    false,
                    format!(
                        "{} worse: {tb:.2} → {ta:.2} % (more than {:.1} %)",
                        t.code(),
                        policy.max_terrain_worse_pct
                    ),
                );
            }
        }
    }
    (true, format!("phase RMSE {b:.2} → {a:.2} % ({gain:+.1} %)"))
}

/// One round of the policy for one wearer: decides whether to fine-tune, fine-tunes, records
/// the attempt, and pushes the model when it is deployed (`session`: the Zenoh session to push
/// on; none: record only). Returns the record, or `None` when there were too few new strides.
#[allow(clippy::too_many_arguments)]
pub fn run_policy(
    store: &Store,
    trainer: &Trainer,
    key: &SigningKey,
    session: Option<&zenoh::Session>,
    fleet: &str,
    device: &str,
    base: &BaseModel,
    policy: &Policy,
) -> Result<Option<ModelRecord>, CloudError> {
    let reg = Registry::of(store);
    let data = wearer_data(store, fleet, device)?;
    let used: u64 = reg
        .models()?
        .iter()
        .filter(|r| r.fleet == fleet && r.device == device)
        .filter_map(|r| r.details.get("strides").and_then(|v| v.as_u64()))
        .max()
        .unwrap_or(0);
    let new = data.strides.saturating_sub(used);
    if new < policy.min_new_strides {
        tracing::info!(device, new, "too few new labelled strides to fine-tune");
        return Ok(None);
    }
    let version = reg.last_version(fleet, device)?.max(base.version) + 1;
    let req = FineTuneRequest {
        base_checkpoint: base.checkpoint.clone(),
        samples: data.batch,
        layout: data.layout,
        rate_hz: data.rate_hz,
        seconds: policy.seconds,
        holdout: policy.holdout,
        model_id: format!("{device}-personal"),
        version,
        parent_version: Some(base.version),
        threads: policy.threads,
    };
    let mut record = ModelRecord {
        t_ms: now_ms(),
        fleet: fleet.into(),
        device: device.into(),
        model_id: req.model_id.clone(),
        version,
        parent_version: Some(base.version),
        sha256: String::new(),
        decision: "failed".into(),
        reason: String::new(),
        details: serde_json::json!({"strides": data.strides, "new_strides": new}),
    };
    match trainer.fine_tune(req) {
        Err(e) => {
            record.reason = e.to_string();
        }
        Ok(r) => {
            record.sha256 = signing::sha256_hex(&r.onnx);
            let (ok, reason) = decide(policy, &r.before, &r.after);
            record.details["before"] = r.before.clone();
            record.details["after"] = r.after.clone();
            record.details["train_seconds"] = r.seconds.into();
            let mut manifest = r.manifest.clone();
            reg.keep_files(fleet, device, &manifest, &r.onnx, Some(&r.checkpoint))?;
            record.reason = reason;
            record.decision = if ok { "deployed" } else { "rejected" }.into();
            if ok {
                if let Some(s) = session {
                    push_model(s, key, fleet, device, &mut manifest, r.onnx)?;
                }
            }
        }
    }
    reg.record(&record)?;
    Ok(Some(record))
}
