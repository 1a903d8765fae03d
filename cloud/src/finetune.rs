//! The continuous fine-tuning policy: when a wearer has enough new labelled strides,
//! fine-tune from their current model (or the fleet base), evaluate on their most recent
//! held-out walking against the retrospective labels, and deploy only if the phase RMSE
//! improves by at least `min_improvement_pct` with no terrain worse by more than
//! `max_terrain_worse_pct`. Every attempt goes into the registry with its reason.

#[cfg(feature = "trainer")]
use crate::rollout::{push_model, ModelRecord, Registry};
#[cfg(feature = "trainer")]
use crate::store::{now_ms, Store};
#[cfg(feature = "trainer")]
use crate::trainer::{FineTuneRequest, Trainer};
#[cfg(feature = "trainer")]
use crate::CloudError;
#[cfg(feature = "trainer")]
use ed25519_dalek::SigningKey;
#[cfg(feature = "trainer")]
use exo_schemas::signing;
use exo_schemas::Terrain;
use serde::{Deserialize, Serialize};

/// The policy's thresholds (the `finetune` section of the cloud config).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct Policy {
    /// Fine-tune once a wearer has at least this many labelled strides not used before.
    pub min_new_strides: u64,
    /// Deploy only if the held-out phase RMSE falls by at least this much, %.
    pub min_improvement_pct: f64,
    /// ... and no terrain's RMSE rises by more than this, % (relative) ...
    pub max_terrain_worse_pct: f64,
    /// ... among the terrains with at least this many held-out samples (fewer say too little).
    pub min_terrain_samples: u64,
    /// Fine-tune one wearer at most once per this many seconds (an attempt, deployed or not,
    /// starts the interval).
    pub min_interval_s: f64,
    /// Training budget, s.
    pub seconds: f64,
    /// Most recent fraction of each session held out for the decision.
    pub holdout: f64,
    /// Torch threads.
    pub threads: usize,
    /// What the wearer's data may change: `all` (every weight, L2-SP), `head`, `norm-bias`,
    /// `input` (a per-channel input calibration folded into the model's normalisation) or
    /// `input+head` (`exo_train.api.fine_tune`).
    pub adapt: String,
    /// Drop the training windows whose retrospective label the starting model contradicts by
    /// more than this many gait cycles (0: keep every window; `exo_train.api.fine_tune`'s
    /// `label_gate`). 0 by default: with `wise` 0.5 the gate lost on the validation wearers.
    pub label_gate: f64,
    /// Keep this fraction of the fine-tune's change to the weights, θ_base + wise · (θ − θ_base)
    /// (WiSE-FT; 1: the fine-tuned weights as they are; `exo_train.api.fine_tune`'s `wise`). 0.5
    /// by default: the candidate best on the four validation wearers after 5 minutes of their
    /// walking (docs/benchmark-hipexo10/learning-curve/wise/).
    #[serde(default = "default_wise")]
    pub wise: f64,
}

fn default_wise() -> f64 {
    0.5
}

/// The fine-tune kinds `Policy::adapt` accepts (`exo_train.api.ADAPT`).
pub const ADAPT: [&str; 5] = ["all", "head", "norm-bias", "input", "input+head"];

impl Default for Policy {
    fn default() -> Self {
        Policy {
            min_new_strides: 200,
            min_improvement_pct: 5.0,
            max_terrain_worse_pct: 10.0,
            min_terrain_samples: 500,
            min_interval_s: 3600.0,
            seconds: 60.0,
            holdout: 0.25,
            threads: 2,
            adapt: "all".into(),
            label_gate: 0.0,
            wise: default_wise(),
        }
    }
}

/// The fine-tuning worker of `exo-cloud serve` (the `finetune` section of the cloud config).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct WorkerConfig {
    /// Run the policy in the service.
    pub enabled: bool,
    /// Seconds between two rounds over the wearers.
    pub period_s: f64,
    /// The fleet base model's torch checkpoint (for wearers with no personal model yet).
    pub base_checkpoint: Option<std::path::PathBuf>,
    /// Its version (what the devices run).
    pub base_version: u64,
    /// Labelled recordings of other wearers (dataset folders, docs/datasets.md): the terrains a
    /// wearer's held-out walking covers thinly are checked on them against the fleet base.
    pub anchor: Vec<std::path::PathBuf>,
    /// The venv with the training package (default: `$EXO_VENV`).
    pub venv: Option<std::path::PathBuf>,
    /// The decision thresholds and budget.
    pub policy: Policy,
}

impl Default for WorkerConfig {
    fn default() -> Self {
        WorkerConfig {
            enabled: false,
            period_s: 600.0,
            base_checkpoint: None,
            base_version: 1,
            anchor: Vec::new(),
            venv: None,
            policy: Policy::default(),
        }
    }
}

/// When each wearer's last fine-tuning attempt was, on the process's monotonic clock: the
/// policy's `min_interval_s` is measured on it, so a step of the wall clock neither starts a
/// round early nor holds one back. The registry's wall-clock stamps only serve after a restart.
#[derive(Debug, Default)]
pub struct Attempts(std::collections::HashMap<(String, String), std::time::Instant>);

impl Attempts {
    /// Time since the wearer's last attempt in this process.
    pub fn since(&self, fleet: &str, device: &str) -> Option<std::time::Duration> {
        self.0
            .get(&(fleet.to_string(), device.to_string()))
            .map(|t| t.elapsed())
    }

    /// Marks an attempt now.
    pub fn mark(&mut self, fleet: &str, device: &str) {
        self.0.insert(
            (fleet.to_string(), device.to_string()),
            std::time::Instant::now(),
        );
    }
}

/// Whether `min_interval_s` has passed since a wearer's last attempt: on the monotonic clock
/// when this process made it (`since`), else from the registry's stamp of it (`last_ms`, wall
/// clock) against `now_ms`. A stamp in the future says the wall clock stepped back since: the
/// interval is then taken as passed (a round early, not a round held back by the step).
pub fn interval_passed(
    policy: &Policy,
    since: Option<std::time::Duration>,
    last_ms: Option<u64>,
    now_ms: u64,
) -> bool {
    match (since, last_ms) {
        (Some(d), _) => d.as_secs_f64() >= policy.min_interval_s,
        (None, Some(last)) if last > now_ms => {
            tracing::warn!(
                ahead_s = (last - now_ms) as f64 / 1000.0,
                "the last fine-tune's stamp is in the future: the wall clock stepped back"
            );
            true
        }
        (None, Some(last)) => (now_ms - last) as f64 / 1000.0 >= policy.min_interval_s,
        (None, None) => true,
    }
}

/// The model a wearer's fine-tune starts from.
pub struct BaseModel {
    /// Torch checkpoint.
    pub checkpoint: Vec<u8>,
    /// Its version (the device's running model).
    pub version: u64,
}

/// The decision rule on the metrics before and after (`exo_train` metric names) on the
/// wearer's held-out walking, and, when given, on other wearers' walking (`anchor`: before,
/// after): a terrain the held-out walking covers with fewer than `min_terrain_samples` samples
/// is judged on the anchor instead, against the fleet base.
pub fn decide(
    policy: &Policy,
    before: &serde_json::Value,
    after: &serde_json::Value,
    anchor: Option<(&serde_json::Value, &serde_json::Value)>,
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
    let min_n = policy.min_terrain_samples as f64;
    let worse = |tb: f64, ta: f64| ta > tb * (1.0 + policy.max_terrain_worse_pct / 100.0);
    for t in Terrain::ALL {
        let k = format!("{}_phase_rmse_pct", t.code());
        let n = format!("{}_samples", t.code());
        // Without a sample count the figures are taken as well sampled (the older metrics).
        let held = get(before, &n).unwrap_or(if get(before, &k).is_some() {
            f64::INFINITY
        } else {
            0.0
        });
        if held >= min_n {
            if let (Some(tb), Some(ta)) = (get(before, &k), get(after, &k)) {
                if worse(tb, ta) {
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
        } else if let Some((ab, aa)) = anchor {
            if get(ab, &n).unwrap_or(0.0) < min_n {
                continue;
            }
            if let (Some(tb), Some(ta)) = (get(ab, &k), get(aa, &k)) {
                if worse(tb, ta) {
                    return (
                        false,
                        format!(
                            "{} worse on other wearers' walking: {tb:.2} → {ta:.2} % (more than \
                             {:.1} %; the wearer's held-out walking has {held:.0} samples of it)",
                            t.code(),
                            policy.max_terrain_worse_pct
                        ),
                    );
                }
            }
        }
    }
    (true, format!("phase RMSE {b:.2} → {a:.2} % ({gain:+.1} %)"))
}

/// One round of the policy for one wearer (`data`: their labelled samples, from
/// [`wearer_data`](crate::wearer::wearer_data)): decides whether to fine-tune, fine-tunes,
/// records the attempt, and pushes the model when it is deployed (`session`: the Zenoh session
/// to push on; none: record only). `base` is the wearer's deployed model (or the fleet base
/// when they have none); `fleet_base`, when `base` is the wearer's own, is the fleet base the
/// round starts from instead when it scores better on the inner validation walking; `anchor`
/// are other wearers' labelled recordings the thinly covered terrains are checked on;
/// `attempts` when this process last tried each wearer. Returns the record, or `None` when
/// there were too few new strides or the last attempt is too recent.
#[cfg(feature = "trainer")]
#[allow(clippy::too_many_arguments)]
pub fn run_policy(
    store: &Store,
    trainer: &Trainer,
    key: &SigningKey,
    session: Option<&zenoh::Session>,
    fleet: &str,
    device: &str,
    data: &crate::wearer::WearerData,
    base: &BaseModel,
    fleet_base: Option<&BaseModel>,
    anchor: &[std::path::PathBuf],
    policy: &Policy,
    attempts: &mut Attempts,
) -> Result<Option<ModelRecord>, CloudError> {
    let reg = Registry::of(store);
    let mine: Vec<ModelRecord> = reg
        .models()?
        .into_iter()
        .filter(|r| r.fleet == fleet && r.device == device)
        .collect();
    let since = attempts.since(fleet, device);
    let last_ms = mine.iter().map(|r| r.t_ms).max();
    if !interval_passed(policy, since, last_ms, now_ms()) {
        tracing::debug!(device, ?since, "fine-tuned recently");
        return Ok(None);
    }
    let used: u64 = mine
        .iter()
        .filter_map(|r| r.details.get("strides").and_then(|v| v.as_u64()))
        .max()
        .unwrap_or(0);
    let new = data.strides.saturating_sub(used);
    if new < policy.min_new_strides {
        tracing::info!(device, new, "too few new labelled strides to fine-tune");
        return Ok(None);
    }
    attempts.mark(fleet, device);
    let version = reg.last_version(fleet, device)?.max(base.version) + 1;
    let req = FineTuneRequest {
        base_checkpoint: base.checkpoint.clone(),
        samples: data.batch.clone(),
        layout: data.layout.clone(),
        rate_hz: data.rate_hz,
        seconds: policy.seconds,
        holdout: policy.holdout,
        model_id: format!("{device}-personal"),
        version,
        parent_version: Some(base.version),
        threads: policy.threads,
        adapt: policy.adapt.clone(),
        label_gate: policy.label_gate,
        wise: policy.wise,
        reference_checkpoint: fleet_base.map(|b| b.checkpoint.clone()),
        reference_version: fleet_base.map(|b| b.version),
        anchor: anchor.to_vec(),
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
        details: serde_json::json!({"strides": data.strides, "new_strides": new, "adapt": policy.adapt,
                                    "label_gate": policy.label_gate, "wise": policy.wise}),
    };
    match trainer.fine_tune(req) {
        Err(e) => {
            record.reason = e.to_string();
        }
        Ok(r) => {
            record.sha256 = signing::sha256_hex(&r.onnx);
            let anchor = (!r.anchor_before.is_null() && !r.anchor_after.is_null())
                .then_some((&r.anchor_before, &r.anchor_after));
            let (ok, reason) = decide(policy, &r.before, &r.after, anchor);
            record.details["before"] = r.before.clone();
            record.details["after"] = r.after.clone();
            record.details["start"] = r.start.clone().into();
            for (k, v) in [
                ("reference", &r.reference),
                ("anchor_before", &r.anchor_before),
                ("anchor_after", &r.anchor_after),
            ] {
                if !v.is_null() {
                    record.details[k] = v.clone();
                }
            }
            if r.parent_version.is_some() {
                record.parent_version = r.parent_version;
            }
            record.details["train_seconds"] = r.seconds.into();
            let mut manifest = r.manifest.clone();
            reg.keep_files(fleet, device, &manifest, &r.onnx, Some(&r.checkpoint))?;
            record.reason = reason;
            record.decision = if ok { "deployed" } else { "rejected" }.into();
            if ok {
                if let Some(s) = session {
                    push_model(s, key, fleet, device, &mut manifest, r.onnx)?;
                    // The key that signed what the device received.
                    record.details["key_id"] = manifest.key_id.clone().into();
                }
            }
        }
    }
    // The record's time is when it was decided (and pushed), not when training began.
    record.t_ms = now_ms();
    reg.record(&record)?;
    Ok(Some(record))
}

#[cfg(test)]
mod tests {
    use super::*;
    use serde_json::json;

    #[test]
    fn the_rule_needs_the_gain_and_no_well_sampled_terrain_worse() {
        let p = Policy::default();
        let before = json!({"phase_rmse_pct": 4.0, "LW_phase_rmse_pct": 3.0, "LW_samples": 5000,
                            "SD_phase_rmse_pct": 10.0, "SD_samples": 200});
        // 10 % better overall; SD 30 % worse but on 2 s of held-out walking: deployed.
        let after =
            json!({"phase_rmse_pct": 3.6, "LW_phase_rmse_pct": 2.9, "SD_phase_rmse_pct": 13.0});
        assert!(
            decide(&p, &before, &after, None).0,
            "{:?}",
            decide(&p, &before, &after, None)
        );
        // Level walking (well sampled) 20 % worse: rejected, and the reason names it.
        let after = json!({"phase_rmse_pct": 3.6, "LW_phase_rmse_pct": 3.6});
        let (ok, why) = decide(&p, &before, &after, None);
        assert!(!ok && why.starts_with("LW worse"), "{why}");
        // Too little gain.
        let after = json!({"phase_rmse_pct": 3.9});
        let (ok, why) = decide(&p, &before, &after, None);
        assert!(!ok && why.contains("less than the required"), "{why}");
        // No metrics.
        assert!(!decide(&p, &json!({}), &json!({}), None).0);
    }

    #[test]
    fn the_interval_runs_on_the_monotonic_clock_and_a_backward_step_does_not_hold_a_round() {
        let p = Policy {
            min_interval_s: 3600.0,
            ..Default::default()
        };
        let h = |s: u64| std::time::Duration::from_secs(s);
        let now = 1_800_000_000_000u64;
        // This process tried 10 min ago: held, whatever the wall clock says.
        assert!(!interval_passed(
            &p,
            Some(h(600)),
            Some(now - 7_200_000),
            now
        ));
        assert!(!interval_passed(
            &p,
            Some(h(600)),
            Some(now + 3_600_000),
            now
        ));
        assert!(interval_passed(&p, Some(h(3600)), Some(now), now));
        // After a restart: the registry's stamp, 10 min and 2 h ago.
        assert!(!interval_passed(&p, None, Some(now - 600_000), now));
        assert!(interval_passed(&p, None, Some(now - 7_200_000), now));
        // The wall clock stepped back 1 h since the stamp: not held for the hour of the step.
        assert!(interval_passed(&p, None, Some(now + 3_600_000), now));
        // Never tried.
        assert!(interval_passed(&p, None, None, now));
        // `Attempts` remembers per wearer.
        let mut a = Attempts::default();
        assert!(a.since("f", "d").is_none());
        a.mark("f", "d");
        assert!(a.since("f", "d").is_some_and(|d| d < h(5)));
        assert!(a.since("f", "other").is_none());
    }

    #[test]
    fn a_thinly_held_out_terrain_is_judged_on_other_wearers_walking() {
        let p = Policy::default();
        let before = json!({"phase_rmse_pct": 4.0, "LW_phase_rmse_pct": 3.0, "LW_samples": 5000,
                            "SD_phase_rmse_pct": 10.0, "SD_samples": 200});
        let after =
            json!({"phase_rmse_pct": 3.6, "LW_phase_rmse_pct": 2.9, "SD_phase_rmse_pct": 9.0});
        // On the anchor the fine-tune lost the stairs: SD 12 → 15 % over 3,000 samples.
        let ab = json!({"phase_rmse_pct": 5.0, "SD_phase_rmse_pct": 12.0, "SD_samples": 3000,
                        "LW_phase_rmse_pct": 3.0, "LW_samples": 9000});
        let aa = json!({"phase_rmse_pct": 5.5, "SD_phase_rmse_pct": 15.0, "SD_samples": 3000,
                        "LW_phase_rmse_pct": 4.0, "LW_samples": 9000});
        let (ok, why) = decide(&p, &before, &after, Some((&ab, &aa)));
        assert!(
            !ok && why.starts_with("SD worse on other wearers' walking"),
            "{why}"
        );
        // LW is well held out, so its anchor figure (worse too) does not decide: with SD kept,
        // the round is deployed.
        let aa = json!({"SD_phase_rmse_pct": 12.5, "SD_samples": 3000, "LW_phase_rmse_pct": 4.0});
        assert!(decide(&p, &before, &after, Some((&ab, &aa))).0);
        // An anchor with too few samples of the terrain says nothing.
        let ab = json!({"SD_phase_rmse_pct": 12.0, "SD_samples": 100});
        let aa = json!({"SD_phase_rmse_pct": 30.0, "SD_samples": 100});
        assert!(decide(&p, &before, &after, Some((&ab, &aa))).0);
    }
}
