//! The cloud's improvement loop, one round per wearer, as functions over data.
//!
//! ```text
//! labelled walking ─ wearer_data ─┬─ fleet_priors ─ refit_round ─────────────── Push::template
//!   (crate::wearer)               └─ plan_round ─ fine_tune_request ─ trainer ─ settle ─ Push::model
//!                                     (Skip)                          (PyO3)    (Verdict → Decision)
//! ```
//!
//! [`plan_round`], [`starting_point`], [`fine_tune_request`], [`new_record`] and [`settle`]
//! are pure: what to train, from which model, and what became of it, decided from the
//! registry's records, the wearer's data and the trainer's metrics ([`crate::finetune`]'s rules).
//! The I/O is at the edges: the registry (files, [`crate::rollout::Registry`]), the trainer
//! (Python, in-process) and the push to the device behind [`Push`] (the service's
//! [`crate::rollout::ZenohPush`]). `service.rs` only runs these on its threads.

use crate::finetune::{interval_passed, Attempts, BaseModel, Policy, Verdict, WorkerConfig};
use crate::rollout::{Decision, ModelRecord, Push, Registry};
use crate::wearer::WearerData;
use crate::CloudError;
use exo_schemas::{Terrain, TrajectoryTemplate};
use std::collections::BTreeMap;

/// The fleet's templates per joint and terrain: the prior each wearer's refit starts from.
pub type Priors = BTreeMap<String, BTreeMap<Terrain, TrajectoryTemplate>>;

/// The fleet templates of every joint of the wearers' layout, from all their labelled walking
/// (a joint whose fit fails is left out; its wearers are not refitted).
pub fn fleet_priors(all: &[&WearerData]) -> Priors {
    let mut priors = Priors::new();
    if let Some(first) = all.first() {
        for (channel, joint, other) in crate::refit::joints_of(&first.layout) {
            match crate::refit::fleet_templates(all, channel, other, joint) {
                Ok(t) => {
                    priors.insert(joint.to_string(), t);
                }
                Err(e) => tracing::warn!(joint, error = %e, "no fleet template"),
            }
        }
    }
    priors
}

/// Refits a wearer's templates against the fleet's (`priors`), pushes each one the guard lets
/// through, and records it in the registry. Returns the templates pushed.
#[tracing::instrument(skip_all, fields(fleet, device))]
pub fn refit_round(
    reg: &Registry,
    push: &dyn Push,
    fleet: &str,
    device: &str,
    data: &WearerData,
    priors: &Priors,
) -> Result<Vec<TrajectoryTemplate>, CloudError> {
    let done = reg.templates()?;
    let mine: Vec<_> = done
        .iter()
        .filter(|r| r.fleet == fleet && r.device == device)
        .collect();
    let last_version = |id: &str| {
        mine.iter()
            .filter(|r| r.id == id)
            .map(|r| r.version)
            .max()
            .unwrap_or(0)
    };
    let last_strides = |id: &str| {
        mine.iter()
            .rev()
            .find(|r| r.id == id)
            .and_then(|r| r.provenance.get("strides").and_then(|v| v.as_u64()))
    };
    let cfg = crate::refit::RefitConfig::default();
    let mut pushed = Vec::new();
    for mut t in crate::refit::refit_wearer(data, device, priors, &cfg, last_version, last_strides)?
    {
        match push.template(fleet, device, &mut t) {
            Ok(()) => {
                if let Err(e) = reg.keep_template(fleet, device, &t) {
                    tracing::warn!(device, error = %e, "template not recorded");
                }
                tracing::info!(device, id = %t.id, version = t.version, "template refit pushed");
                pushed.push(t);
            }
            Err(e) => tracing::warn!(device, error = %e, "template push failed"),
        }
    }
    Ok(pushed)
}

/// Why a wearer gets no fine-tuning round now.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Skip {
    /// The last attempt is younger than the policy's `min_interval_s`.
    TooRecent,
    /// Fewer new labelled strides than the policy's `min_new_strides`.
    TooFewStrides {
        /// Labelled strides no earlier round used.
        new: u64,
        /// The policy's `min_new_strides`.
        required: u64,
    },
}

/// What a round trains.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct RoundPlan {
    /// The new model's version (above every version the wearer had, deployed or not).
    pub version: u64,
    /// The wearer's labelled strides.
    pub strides: u64,
    /// Of them, not used by an earlier round.
    pub new_strides: u64,
}

/// Whether a wearer is due for a round, from their registry records (`mine`), this process's
/// last attempt (`since`, monotonic), the wall clock (`now_ms`), their labelled strides and
/// the version of the model the round starts from.
pub fn plan_round(
    policy: &Policy,
    mine: &[ModelRecord],
    since: Option<std::time::Duration>,
    now_ms: u64,
    strides: u64,
    base_version: u64,
) -> Result<RoundPlan, Skip> {
    let last_ms = mine.iter().map(|r| r.t_ms).max();
    if !interval_passed(policy, since, last_ms, now_ms) {
        return Err(Skip::TooRecent);
    }
    let used = mine
        .iter()
        .filter_map(|r| r.details.get("strides").and_then(|v| v.as_u64()))
        .max()
        .unwrap_or(0);
    let new_strides = strides.saturating_sub(used);
    if new_strides < policy.min_new_strides {
        return Err(Skip::TooFewStrides {
            new: new_strides,
            required: policy.min_new_strides,
        });
    }
    let last_version = mine.iter().map(|r| r.version).max().unwrap_or(0);
    Ok(RoundPlan {
        version: last_version.max(base_version) + 1,
        strides,
        new_strides,
    })
}

/// Where a round starts: a wearer with a deployed model of their own (`personal`) starts from
/// it, with the fleet base as the reference it may start from instead (when that scores better
/// on their inner validation walking); a wearer without one starts from the fleet base. `None`:
/// nothing to start from.
pub fn starting_point(
    personal: Option<BaseModel>,
    fleet_base: Option<BaseModel>,
) -> Option<(BaseModel, Option<BaseModel>)> {
    match personal {
        Some(p) => Some((p, fleet_base)),
        None => fleet_base.map(|b| (b, None)),
    }
}

/// The fleet base of the worker's config (its checkpoint read from disk): what a wearer
/// without a model of their own starts from. Read once per round, for every wearer.
pub fn fleet_base(worker: &WorkerConfig) -> Option<BaseModel> {
    worker
        .base_checkpoint
        .as_ref()
        .and_then(|p| std::fs::read(p).ok())
        .map(|c| BaseModel {
            checkpoint: c,
            version: worker.base_version,
        })
}

/// A wearer's deployed personal model (its checkpoint kept under the registry's model folder).
pub fn personal_model(reg: &Registry, fleet: &str, device: &str) -> Option<BaseModel> {
    let r = reg.deployed(fleet, device).ok()??;
    std::fs::read(
        reg.model_dir(fleet, device, r.version)
            .join("checkpoint.pt"),
    )
    .ok()
    .map(|c| BaseModel {
        checkpoint: c,
        version: r.version,
    })
}

/// The registry record of a planned round before training: `failed` until [`settle`] says
/// otherwise.
pub fn new_record(
    plan: &RoundPlan,
    policy: &Policy,
    fleet: &str,
    device: &str,
    base_version: u64,
    now_ms: u64,
) -> ModelRecord {
    ModelRecord {
        t_ms: now_ms,
        fleet: fleet.into(),
        device: device.into(),
        model_id: model_id(device),
        version: plan.version,
        parent_version: Some(base_version),
        sha256: String::new(),
        decision: Decision::Failed,
        reason: String::new(),
        details: serde_json::json!({"strides": plan.strides, "new_strides": plan.new_strides,
                                    "adapt": policy.adapt, "label_gate": policy.label_gate,
                                    "wise": policy.wise}),
    }
}

/// The model id of a wearer's personal models.
pub fn model_id(device: &str) -> String {
    format!("{device}-personal")
}

/// The trainer's request for a planned round.
#[cfg(feature = "trainer")]
pub fn fine_tune_request(
    plan: &RoundPlan,
    policy: &Policy,
    device: &str,
    data: &WearerData,
    base: &BaseModel,
    reference: Option<&BaseModel>,
    anchor: &[std::path::PathBuf],
) -> crate::trainer::FineTuneRequest {
    crate::trainer::FineTuneRequest {
        base_checkpoint: base.checkpoint.clone(),
        samples: data.batch.clone(),
        layout: data.layout.clone(),
        rate_hz: data.rate_hz,
        seconds: policy.seconds,
        holdout: policy.holdout,
        model_id: model_id(device),
        version: plan.version,
        parent_version: Some(base.version),
        threads: policy.threads,
        adapt: policy.adapt.clone(),
        label_gate: policy.label_gate,
        wise: policy.wise,
        reference_checkpoint: reference.map(|b| b.checkpoint.clone()),
        reference_version: reference.map(|b| b.version),
        anchor: anchor.to_vec(),
    }
}

/// What the trainer returned, into the round's record: the metrics and training figures in
/// its details, the model's hash, the parent it actually started from, and the policy's
/// verdict as the decision and reason. Returns the verdict.
#[cfg(feature = "trainer")]
pub fn settle(
    policy: &Policy,
    record: &mut ModelRecord,
    r: &crate::trainer::FineTuneResult,
) -> Verdict {
    record.sha256 = exo_schemas::signing::sha256_hex(&r.onnx);
    let anchor = (!r.anchor_before.is_null() && !r.anchor_after.is_null())
        .then_some((&r.anchor_before, &r.anchor_after));
    let verdict = crate::finetune::decide(policy, &r.before, &r.after, anchor);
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
    record.reason = verdict.to_string();
    record.decision = if verdict.deploys() {
        Decision::Deployed
    } else {
        Decision::Rejected
    };
    verdict
}

/// One fine-tuning round for one wearer (`data`: their labelled samples, from
/// [`wearer_data`](crate::wearer::wearer_data)): plans it, trains, keeps the model's files,
/// pushes the model when the verdict is to deploy, and records the round. `base` is the model
/// it starts from and `reference` the fleet base it may start from instead
/// ([`starting_point`]); `anchor` are other wearers' labelled recordings the thinly covered
/// terrains are checked on; `attempts` when this process last tried each wearer. Returns the
/// record, or why there was no round.
#[cfg(feature = "trainer")]
#[allow(clippy::too_many_arguments)]
#[tracing::instrument(skip_all, fields(fleet, device))]
pub fn finetune_round(
    reg: &Registry,
    trainer: &crate::trainer::Trainer,
    push: &dyn Push,
    fleet: &str,
    device: &str,
    data: &WearerData,
    base: &BaseModel,
    reference: Option<&BaseModel>,
    anchor: &[std::path::PathBuf],
    policy: &Policy,
    attempts: &mut Attempts,
) -> Result<Result<ModelRecord, Skip>, CloudError> {
    use crate::store::now_ms;
    let mine: Vec<ModelRecord> = reg
        .models()?
        .into_iter()
        .filter(|r| r.fleet == fleet && r.device == device)
        .collect();
    let plan = match plan_round(
        policy,
        &mine,
        attempts.since(fleet, device),
        now_ms(),
        data.strides,
        base.version,
    ) {
        Ok(p) => p,
        Err(skip) => {
            tracing::debug!(device, ?skip, "no round");
            return Ok(Err(skip));
        }
    };
    attempts.mark(fleet, device);
    let mut record = new_record(&plan, policy, fleet, device, base.version, now_ms());
    let req = fine_tune_request(&plan, policy, device, data, base, reference, anchor);
    match trainer.fine_tune(req) {
        Err(e) => record.reason = e.to_string(),
        Ok(r) => {
            let verdict = settle(policy, &mut record, &r);
            let mut manifest = r.manifest.clone();
            reg.keep_files(fleet, device, &manifest, &r.onnx, Some(&r.checkpoint))?;
            if verdict.deploys() {
                push.model(fleet, device, &mut manifest, r.onnx)?;
                // The key that signed what the device received.
                record.details["key_id"] = manifest.key_id.clone().into();
            }
        }
    }
    // The record's time is when it was decided (and pushed), not when training began.
    record.t_ms = now_ms();
    reg.record(&record)?;
    Ok(Ok(record))
}

#[cfg(test)]
mod tests {
    use super::*;
    use serde_json::json;

    fn rec(version: u64, t_ms: u64, strides: u64) -> ModelRecord {
        ModelRecord {
            t_ms,
            fleet: "f".into(),
            device: "d".into(),
            model_id: model_id("d"),
            version,
            parent_version: Some(1),
            sha256: String::new(),
            decision: Decision::Rejected,
            reason: String::new(),
            details: json!({ "strides": strides }),
        }
    }

    #[test]
    fn a_round_needs_new_strides_and_an_old_enough_last_attempt_and_gets_the_next_version() {
        let p = Policy::default();
        let now = 1_800_000_000_000u64;
        let hour = 3_600_000;
        // A first round: version above the base's.
        assert_eq!(
            plan_round(&p, &[], None, now, 250, 1),
            Ok(RoundPlan {
                version: 2,
                strides: 250,
                new_strides: 250
            })
        );
        assert_eq!(
            plan_round(&p, &[], None, now, 150, 1),
            Err(Skip::TooFewStrides {
                new: 150,
                required: 200
            })
        );
        // Two earlier rounds (v2, v3 rejected), the last 2 h ago on 300 strides.
        let mine = [rec(2, now - 3 * hour, 250), rec(3, now - 2 * hour, 300)];
        assert_eq!(
            plan_round(&p, &mine, None, now, 450, 2),
            Err(Skip::TooFewStrides {
                new: 150,
                required: 200
            })
        );
        let plan = plan_round(&p, &mine, None, now, 600, 2).unwrap();
        assert_eq!((plan.version, plan.new_strides), (4, 300));
        // Tried 10 min ago in this process: held whatever the strides.
        assert_eq!(
            plan_round(
                &p,
                &mine,
                Some(std::time::Duration::from_secs(600)),
                now,
                5000,
                2
            ),
            Err(Skip::TooRecent)
        );
        // The registry's last round 10 min ago (after a restart).
        let recent = [rec(2, now - 600_000, 0)];
        assert_eq!(
            plan_round(&p, &recent, None, now, 5000, 1),
            Err(Skip::TooRecent)
        );
    }

    #[test]
    fn a_wearer_with_their_own_model_starts_from_it_with_the_fleet_base_as_reference() {
        let m = |v| BaseModel {
            checkpoint: vec![v as u8],
            version: v,
        };
        let (b, r) = starting_point(Some(m(5)), Some(m(1))).unwrap();
        assert_eq!((b.version, r.map(|r| r.version)), (5, Some(1)));
        let (b, r) = starting_point(None, Some(m(1))).unwrap();
        assert_eq!((b.version, r.is_none()), (1, true));
        let (b, r) = starting_point(Some(m(5)), None).unwrap();
        assert_eq!((b.version, r.is_none()), (5, true));
        assert!(starting_point(None, None).is_none());
    }

    #[test]
    fn a_new_record_is_failed_until_settled_and_carries_the_training_data() {
        let p = Policy::default();
        let plan = RoundPlan {
            version: 4,
            strides: 600,
            new_strides: 300,
        };
        let r = new_record(&plan, &p, "f", "d", 3, 7);
        assert_eq!(r.decision, Decision::Failed);
        assert_eq!((r.version, r.parent_version, r.t_ms), (4, Some(3), 7));
        assert_eq!(r.model_id, "d-personal");
        assert_eq!(r.details["strides"], 600);
        assert_eq!(r.details["new_strides"], 300);
        assert_eq!(r.details["wise"], p.wise);
        // The record's decision is written as it always was.
        let line = serde_json::to_string(&r).unwrap();
        assert!(line.contains(r#""decision":"failed""#), "{line}");
        let back: ModelRecord = serde_json::from_str(&line).unwrap();
        assert_eq!(back, r);
    }
}
