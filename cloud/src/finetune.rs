//! The continuous fine-tuning policy, as rules over data: when a wearer has enough new labelled
//! strides and the last attempt is old enough ([`interval_passed`]), fine-tune from their
//! current model (or the fleet base), evaluate on their most recent held-out walking against
//! the retrospective labels, and deploy only if the phase RMSE improves by at least
//! `min_improvement_pct` with no terrain worse by more than `max_terrain_worse_pct`
//! ([`decide`], a typed [`Verdict`]). [`crate::improve`] runs a round with these rules.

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
#[derive(Clone)]
pub struct BaseModel {
    /// Torch checkpoint.
    pub checkpoint: Vec<u8>,
    /// Its version (the device's running model).
    pub version: u64,
}

/// What the decision rule says of a fine-tuned model ([`decide`]).
#[derive(Debug, Clone, PartialEq)]
pub enum Verdict {
    /// Deploy it: held-out phase RMSE `before` → `after` %, a `gain_pct` % improvement.
    Deploy {
        /// Held-out phase RMSE of the starting model, %.
        before: f64,
        /// Held-out phase RMSE of the fine-tuned model, %.
        after: f64,
        /// Relative improvement, %.
        gain_pct: f64,
    },
    /// Keep the running model.
    Reject(Rejection),
}

/// Why the rule rejected a fine-tuned model.
#[derive(Debug, Clone, PartialEq)]
pub enum Rejection {
    /// The trainer's metrics have no phase RMSE.
    NoMetrics,
    /// Better by less than the policy's `min_improvement_pct`.
    TooLittleGain {
        /// Held-out phase RMSE before, %.
        before: f64,
        /// After, %.
        after: f64,
        /// Relative improvement, %.
        gain_pct: f64,
        /// The policy's `min_improvement_pct`.
        required_pct: f64,
    },
    /// A terrain the held-out walking covers well got worse by more than
    /// `max_terrain_worse_pct`.
    TerrainWorse {
        /// The terrain.
        terrain: Terrain,
        /// Its phase RMSE before, %.
        before: f64,
        /// After, %.
        after: f64,
        /// The policy's `max_terrain_worse_pct`.
        max_pct: f64,
    },
    /// A terrain the held-out walking covers thinly got worse on other wearers' walking (the
    /// anchor) than the fleet base by more than `max_terrain_worse_pct`.
    TerrainWorseElsewhere {
        /// The terrain.
        terrain: Terrain,
        /// Its phase RMSE on the anchor with the fleet base, %.
        before: f64,
        /// With the fine-tuned model, %.
        after: f64,
        /// The policy's `max_terrain_worse_pct`.
        max_pct: f64,
        /// The wearer's held-out samples of the terrain.
        held_samples: f64,
    },
}

impl Verdict {
    /// Whether the model is to be deployed.
    pub fn deploys(&self) -> bool {
        matches!(self, Verdict::Deploy { .. })
    }
}

impl std::fmt::Display for Verdict {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            Verdict::Deploy {
                before,
                after,
                gain_pct,
            } => write!(
                f,
                "phase RMSE {before:.2} → {after:.2} % ({gain_pct:+.1} %)"
            ),
            Verdict::Reject(r) => r.fmt(f),
        }
    }
}

impl std::fmt::Display for Rejection {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            Rejection::NoMetrics => f.write_str("no phase RMSE in the metrics"),
            Rejection::TooLittleGain {
                before,
                after,
                gain_pct,
                required_pct,
            } => write!(
                f,
                "phase RMSE {before:.2} → {after:.2} % ({gain_pct:+.1} %): less than the required \
                 {required_pct:.1} % improvement"
            ),
            Rejection::TerrainWorse {
                terrain,
                before,
                after,
                max_pct,
            } => write!(
                f,
                "{} worse: {before:.2} → {after:.2} % (more than {max_pct:.1} %)",
                terrain.code()
            ),
            Rejection::TerrainWorseElsewhere {
                terrain,
                before,
                after,
                max_pct,
                held_samples,
            } => write!(
                f,
                "{} worse on other wearers' walking: {before:.2} → {after:.2} % (more than \
                 {max_pct:.1} %; the wearer's held-out walking has {held_samples:.0} samples of it)",
                terrain.code()
            ),
        }
    }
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
) -> Verdict {
    let get = |m: &serde_json::Value, k: &str| m.get(k).and_then(|v| v.as_f64());
    let (Some(b), Some(a)) = (get(before, "phase_rmse_pct"), get(after, "phase_rmse_pct")) else {
        return Verdict::Reject(Rejection::NoMetrics);
    };
    let gain = 100.0 * (b - a) / b;
    if gain < policy.min_improvement_pct {
        return Verdict::Reject(Rejection::TooLittleGain {
            before: b,
            after: a,
            gain_pct: gain,
            required_pct: policy.min_improvement_pct,
        });
    }
    let min_n = policy.min_terrain_samples as f64;
    let max_pct = policy.max_terrain_worse_pct;
    let worse = |tb: f64, ta: f64| ta > tb * (1.0 + max_pct / 100.0);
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
                    return Verdict::Reject(Rejection::TerrainWorse {
                        terrain: t,
                        before: tb,
                        after: ta,
                        max_pct,
                    });
                }
            }
        } else if let Some((ab, aa)) = anchor {
            if get(ab, &n).unwrap_or(0.0) < min_n {
                continue;
            }
            if let (Some(tb), Some(ta)) = (get(ab, &k), get(aa, &k)) {
                if worse(tb, ta) {
                    return Verdict::Reject(Rejection::TerrainWorseElsewhere {
                        terrain: t,
                        before: tb,
                        after: ta,
                        max_pct,
                        held_samples: held,
                    });
                }
            }
        }
    }
    Verdict::Deploy {
        before: b,
        after: a,
        gain_pct: gain,
    }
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
            decide(&p, &before, &after, None).deploys(),
            "{:?}",
            decide(&p, &before, &after, None)
        );
        // Level walking (well sampled) 20 % worse: rejected, and the reason names it.
        let after = json!({"phase_rmse_pct": 3.6, "LW_phase_rmse_pct": 3.6});
        let v = decide(&p, &before, &after, None);
        let why = v.to_string();
        assert!(!v.deploys() && why.starts_with("LW worse"), "{why}");
        assert!(
            matches!(
                v,
                Verdict::Reject(Rejection::TerrainWorse {
                    terrain: Terrain::LW,
                    ..
                })
            ),
            "{v:?}"
        );
        // Too little gain.
        let after = json!({"phase_rmse_pct": 3.9});
        let v = decide(&p, &before, &after, None);
        let why = v.to_string();
        assert!(
            !v.deploys() && why.contains("less than the required"),
            "{why}"
        );
        assert!(
            matches!(v, Verdict::Reject(Rejection::TooLittleGain { .. })),
            "{v:?}"
        );
        // No metrics.
        assert_eq!(
            decide(&p, &json!({}), &json!({}), None),
            Verdict::Reject(Rejection::NoMetrics)
        );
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
        let v = decide(&p, &before, &after, Some((&ab, &aa)));
        let why = v.to_string();
        assert!(
            !v.deploys() && why.starts_with("SD worse on other wearers' walking"),
            "{why}"
        );
        // LW is well held out, so its anchor figure (worse too) does not decide: with SD kept,
        // the round is deployed.
        let aa = json!({"SD_phase_rmse_pct": 12.5, "SD_samples": 3000, "LW_phase_rmse_pct": 4.0});
        assert!(decide(&p, &before, &after, Some((&ab, &aa))).deploys());
        // An anchor with too few samples of the terrain says nothing.
        let ab = json!({"SD_phase_rmse_pct": 12.0, "SD_samples": 100});
        let aa = json!({"SD_phase_rmse_pct": 30.0, "SD_samples": 100});
        assert!(decide(&p, &before, &after, Some((&ab, &aa))).deploys());
    }
}
