//! The demo's figures, all read back from what the fleet stored: the Parquet tables (samples,
//! estimates, labels, heartbeats), the model and template registry, and each agent's final
//! report.

use crate::plan::{DemoOpts, Wearer, FLEET};
use anyhow::{Context, Result};
use exo_cloud::analytics::{to_markdown, QueryParams, Tables};
use exo_cloud::rollout::Decision;
use exo_edge::agent::AgentReport;
use polars::prelude::*;
use serde::Serialize;
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

/// One wearer's figures.
#[derive(Debug, Clone, Serialize)]
pub struct WearerSummary {
    /// Device id.
    pub device: String,
    /// Simulated subject id.
    pub subject: String,
    /// The subject's preferred level-walking stride, s (their gait profile).
    pub stride_lw_s: f64,
    /// Right/left amplitude ratio of the subject's hip curves.
    pub right_gain: f64,
    /// Samples the agent produced (ticks), over both walks.
    pub samples_sent: u64,
    /// Samples stored (distinct sample times), over both walks.
    pub samples_stored: u64,
    /// Phase RMSE, % of the cycle, of the base model (v1) on the wearer's whole walk 2 (which
    /// no model was trained on) against its retrospective labels: the stored samples replayed
    /// through the exported model (onnxruntime), the same windows as the after figure.
    pub phase_rmse_before_pct: Option<f64>,
    /// The same for the personal model fine-tuned on walk 1 (whether the policy deployed it or
    /// not; see `decision`).
    pub phase_rmse_after_pct: Option<f64>,
    /// Windows behind both.
    pub phase_windows: u64,
    /// Stair descent (the hardest terrain) part of the before figure, %.
    pub sd_phase_rmse_before_pct: Option<f64>,
    /// ... and of the after figure, %.
    pub sd_phase_rmse_after_pct: Option<f64>,
    /// Live, on the device: its own estimates (base model v1) over walk 1 against the labels.
    pub live_phase_rmse_walk1_pct: Option<f64>,
    /// Live, on the device: its estimates over walk 2 once the round's outcome was installed
    /// (the personal model if deployed, else the base it kept).
    pub live_phase_rmse_after_update_pct: Option<f64>,
    /// Model versions behind the live after figure.
    pub model_versions_after: Vec<u64>,
    /// Live, on the device, per model version it ran: its estimates against the labels over
    /// the walking that version ran on (which it was never trained on), % (`exo-cloud query
    /// wearer-curve`).
    pub live_phase_rmse_by_version_pct: BTreeMap<u64, f64>,
    /// The policy's held-out figures (the same held-out walking, base vs candidate).
    pub holdout_rmse_base_pct: Option<f64>,
    /// Candidate on the held-out walking.
    pub holdout_rmse_personal_pct: Option<f64>,
    /// The policy's decision and reason.
    pub decision: String,
    /// Why.
    pub reason: String,
    /// The model version the device ran at the end.
    pub model_version: u64,
    /// Mean over the refit templates of the fleet template's RMS error on the wearer's held-out
    /// strides, degrees.
    pub trajectory_rmse_fleet_deg: Option<f64>,
    /// The same for the refit templates.
    pub trajectory_rmse_refit_deg: Option<f64>,
    /// Templates refit and installed.
    pub templates: Vec<String>,
    /// On the device over walk 2, planned against measured hip angle per planner that planned
    /// (`templates`, `stepwise`), degrees (the heartbeat's `planned_vs_measured`).
    pub planned_vs_measured_deg: BTreeMap<String, f64>,
    /// Edge tick p50, µs (last heartbeat of walk 2).
    pub tick_p50_us: f64,
    /// Edge tick p99, µs.
    pub tick_p99_us: f64,
    /// Ticks over the 10 ms deadline, both walks.
    pub deadline_misses: u64,
    /// Time into walk 2 at which everything was installed, s.
    pub updated_at_s: Option<f64>,
}

/// The demo's figures (`summary.json`).
#[derive(Debug, Clone, Serialize)]
pub struct DemoSummary {
    /// Fleet id.
    pub fleet: String,
    /// Samples the agents produced.
    pub samples_sent: u64,
    /// Samples stored, each once.
    pub samples_stored: u64,
    /// Stored rows beyond the distinct samples (duplicates; 0 when stored exactly once).
    pub duplicates: u64,
    /// Wall time of the run, s (set at the end).
    pub wall_s: f64,
    /// Clock acceleration.
    pub speed: f64,
    /// Per wearer.
    pub wearers: Vec<WearerSummary>,
}

fn col_u64(df: &DataFrame, c: &str) -> Result<Vec<u64>> {
    let s = df.column(c)?.cast(&DataType::UInt64)?;
    let a = s.u64()?;
    Ok((0..a.len()).map(|i| a.get(i).unwrap_or(0)).collect())
}

fn col_f64(df: &DataFrame, c: &str) -> Result<Vec<f64>> {
    let s = df.column(c)?.cast(&DataType::Float64)?;
    let a = s.f64()?;
    Ok((0..a.len()).map(|i| a.get(i).unwrap_or(f64::NAN)).collect())
}

fn col_str(df: &DataFrame, c: &str) -> Result<Vec<String>> {
    let a = df.column(c)?.str()?;
    Ok((0..a.len())
        .map(|i| a.get(i).unwrap_or_default().to_string())
        .collect())
}

/// Live phase RMSE, % of the cycle (circular), of one device's stored estimates in one session
/// from `from_t_s` on, against the session's retrospective labels (standing excluded, as in
/// `estimator-quality`); with the samples and the model versions behind it.
fn live_rmse(
    t: &Tables,
    device: &str,
    session: &str,
    from_t_s: f64,
) -> Result<Option<(f64, u64, Vec<u64>)>> {
    // Version 0 is the time-based estimate of the first second, before the model's window is
    // full: not a model's output.
    let e = t.sql(&format!(
        "SELECT t_s, phase, model_version FROM estimates WHERE fleet = '{FLEET}' AND \
         device = '{device}' AND session = '{session}' AND t_s >= {from_t_s} AND model_version > 0"
    ))?;
    let l = t.sql(&format!(
        "SELECT t_s, phase, terrain FROM samples WHERE fleet = '{FLEET}' AND device = '{device}' \
         AND session = '{session}' AND phase IS NOT NULL AND terrain <> 'ST'"
    ))?;
    let key = |t: f64| (t * 1000.0).round() as i64;
    let labels: BTreeMap<i64, f64> = col_f64(&l, "t_s")?
        .into_iter()
        .zip(col_f64(&l, "phase")?)
        .map(|(t, p)| (key(t), p))
        .collect();
    let (ts, ps, vs) = (
        col_f64(&e, "t_s")?,
        col_f64(&e, "phase")?,
        col_u64(&e, "model_version")?,
    );
    let (mut se, mut n) = (0.0, 0u64);
    let mut versions = std::collections::BTreeSet::new();
    for i in 0..ts.len() {
        let Some(lab) = labels.get(&key(ts[i])) else {
            continue;
        };
        let d = ps[i] - lab;
        let d = d - d.round();
        se += d * d;
        n += 1;
        versions.insert(vs[i]);
    }
    Ok((n > 0).then(|| {
        (
            100.0 * (se / n as f64).sqrt(),
            n,
            versions.into_iter().collect(),
        )
    }))
}

fn agent_report(dir: &Path, device: &str, walk: usize) -> Result<AgentReport> {
    let p = dir.join(format!("{device}-walk{walk}.json"));
    let text = std::fs::read_to_string(&p).with_context(|| format!("reading {}", p.display()))?;
    serde_json::from_str(&text).with_context(|| format!("parsing {}", p.display()))
}

/// `replay_eval.py` (the venv's onnxruntime) on one stored session for several model folders.
fn replay_eval(
    o: &DemoOpts,
    store: &Path,
    device: &str,
    session: &str,
    dirs: &[PathBuf],
) -> Result<serde_json::Value> {
    let script = Path::new(env!("CARGO_MANIFEST_DIR")).join("replay_eval.py");
    let out = std::process::Command::new(o.venv.join("bin/python"))
        .arg(&script)
        .arg(store)
        .args([FLEET, device, session])
        .args(dirs)
        .output()
        .with_context(|| format!("running {}", script.display()))?;
    if !out.status.success() {
        anyhow::bail!(
            "{} failed for {device}: {}",
            script.display(),
            String::from_utf8_lossy(&out.stderr)
        );
    }
    serde_json::from_slice(&out.stdout).context("replay_eval output")
}

/// Collects every figure of the run.
pub fn build(
    o: &DemoOpts,
    wearers: &[Wearer],
    store: &Path,
    reports: &Path,
    updated_at: &BTreeMap<String, f64>,
) -> Result<DemoSummary> {
    let t = Tables::open(store)?;
    let counts = t.sql(&format!(
        "SELECT device, session, COUNT(*) AS n, COUNT(DISTINCT t_s) AS d FROM samples \
         WHERE fleet = '{FLEET}' GROUP BY device, session"
    ))?;
    let (dev, n, d) = (
        col_str(&counts, "device")?,
        col_u64(&counts, "n")?,
        col_u64(&counts, "d")?,
    );
    let mut stored: BTreeMap<String, (u64, u64)> = BTreeMap::new();
    for i in 0..counts.height() {
        let e = stored.entry(dev[i].clone()).or_default();
        e.0 += n[i];
        e.1 += d[i];
    }
    let st = exo_cloud::store::Store::open_existing(store)?;
    let reg = exo_cloud::rollout::Registry::of(&st);
    let models = reg.models()?;
    let templates = reg.templates()?;
    let mut out = Vec::new();
    for w in wearers {
        let subj = exo_sim::subject_for(o.seed, w.subject);
        let reps = [
            agent_report(reports, &w.device, 0)?,
            agent_report(reports, &w.device, 1)?,
        ];
        let sent: u64 = reps.iter().map(|r| r.rt.ticks).sum();
        let misses: u64 = reps.iter().map(|r| r.rt.deadline_misses).sum();
        let last = reps[1].status.as_ref();
        let session = |k: usize| reps[k].session.clone();
        // Before: the base model over walk 1. After: whatever the device ran on walk 2 once
        // the cloud's decisions were installed (the personal model, or the base it kept).
        let before = live_rmse(&t, &w.device, &session(0), 0.0)?;
        let after = match updated_at.get(&w.device) {
            Some(at) => live_rmse(&t, &w.device, &session(1), *at)?,
            None => None,
        };
        let by_version = {
            let q = QueryParams {
                fleet: Some(FLEET.into()),
                device: Some(w.device.clone()),
                ..Default::default()
            };
            match t.builtin("wearer-curve", &q) {
                Ok(df) => col_u64(&df, "model_version")?
                    .into_iter()
                    .zip(col_f64(&df, "phase_rmse_pct")?)
                    .filter(|(v, _)| *v > 0)
                    .collect(),
                Err(_) => BTreeMap::new(),
            }
        };
        // The attempt that decided what the device runs: the deployed one, else the latest.
        let mine = || {
            models
                .iter()
                .rev()
                .filter(|m| m.fleet == FLEET && m.device == w.device)
        };
        let rec = mine()
            .find(|m| m.decision == Decision::Deployed)
            .or_else(|| mine().next());
        let hold = |k: &str| {
            rec.and_then(|r| r.details.get(k))
                .and_then(|m| m.get("phase_rmse_pct"))
                .and_then(|v| v.as_f64())
        };
        // The newest version of each of the wearer's templates.
        let mut newest: BTreeMap<&str, &exo_cloud::rollout::TemplateRecord> = BTreeMap::new();
        for r in templates
            .iter()
            .filter(|r| r.fleet == FLEET && r.device == w.device)
        {
            if newest
                .get(r.id.as_str())
                .is_none_or(|x| x.version <= r.version)
            {
                newest.insert(&r.id, r);
            }
        }
        let mean_of = |k: &str| {
            let v: Vec<f64> = newest
                .values()
                .filter_map(|r| r.provenance.get(k).and_then(|v| v.as_f64()))
                .collect();
            (!v.is_empty()).then(|| v.iter().sum::<f64>() / v.len() as f64)
        };
        let (_, n_distinct) = stored.get(&w.device).copied().unwrap_or_default();
        // Same-data comparison: walk 2 replayed through the base and the candidate.
        let candidate = rec
            .filter(|r| r.decision != Decision::Failed)
            .map(|r| reg.model_dir(FLEET, &w.device, r.version))
            .filter(|d| d.join("model.onnx").exists());
        let mut dirs = vec![o.out.join("models/base-v1")];
        dirs.extend(candidate.clone());
        let replay = replay_eval(o, store, &w.device, &session(1), &dirs)?;
        let score = |d: &Path, k: &str| replay["models"][d.display().to_string()][k].as_f64();
        out.push(WearerSummary {
            device: w.device.clone(),
            subject: subj.id.clone(),
            stride_lw_s: subj.stride_lw_s,
            right_gain: subj.right_gain,
            samples_sent: sent,
            samples_stored: n_distinct,
            phase_rmse_before_pct: score(&dirs[0], "phase_rmse_pct"),
            phase_rmse_after_pct: candidate
                .as_deref()
                .and_then(|d| score(d, "phase_rmse_pct")),
            phase_windows: replay["samples"].as_u64().unwrap_or(0),
            sd_phase_rmse_before_pct: score(&dirs[0], "SD_phase_rmse_pct"),
            sd_phase_rmse_after_pct: candidate
                .as_deref()
                .and_then(|d| score(d, "SD_phase_rmse_pct")),
            live_phase_rmse_walk1_pct: before.as_ref().map(|x| x.0),
            live_phase_rmse_after_update_pct: after.as_ref().map(|x| x.0),
            model_versions_after: after.map(|x| x.2).unwrap_or_default(),
            live_phase_rmse_by_version_pct: by_version,
            holdout_rmse_base_pct: hold("before"),
            holdout_rmse_personal_pct: hold("after"),
            decision: rec
                .map(|r| r.decision.to_string())
                .unwrap_or_else(|| "none".into()),
            reason: rec
                .map(|r| r.reason.clone())
                .unwrap_or_else(|| "no fine-tuning attempt was recorded".into()),
            model_version: last.map_or(0, |s| s.model_version),
            trajectory_rmse_fleet_deg: mean_of("holdout_fleet_rms_deg"),
            trajectory_rmse_refit_deg: mean_of("holdout_refit_rms_deg"),
            templates: newest.keys().map(|s| s.to_string()).collect(),
            planned_vs_measured_deg: last
                .map(|s| {
                    s.planned_vs_measured
                        .iter()
                        .map(|(k, v)| (k.clone(), v.rmse_deg as f64))
                        .collect()
                })
                .unwrap_or_default(),
            tick_p50_us: last.map_or(f64::NAN, |s| s.tick_p50_us as f64),
            tick_p99_us: last.map_or(f64::NAN, |s| s.tick_p99_us as f64),
            deadline_misses: misses,
            updated_at_s: updated_at.get(&w.device).copied(),
        });
    }
    let rows: u64 = stored.values().map(|x| x.0).sum();
    let distinct: u64 = stored.values().map(|x| x.1).sum();
    Ok(DemoSummary {
        fleet: FLEET.into(),
        samples_sent: out.iter().map(|w| w.samples_sent).sum(),
        samples_stored: distinct,
        duplicates: rows - distinct,
        wall_s: 0.0,
        speed: o.speed,
        wearers: out,
    })
}

/// A few seconds of one wearer's estimates next to the labels, before and after the swap.
fn traces(t: &Tables, device: &str, at: f64, after_s: f64) -> Result<serde_json::Value> {
    let q = |a: f64, b: f64| -> Result<serde_json::Value> {
        let e = t.sql(&format!(
            "SELECT session, t_s, phase, model_version FROM estimates WHERE fleet = '{FLEET}' \
             AND device = '{device}' AND t_s >= {a} AND t_s < {b} ORDER BY session, t_s"
        ))?;
        let l = t.sql(&format!(
            "SELECT session, t_s, phase FROM samples WHERE fleet = '{FLEET}' AND \
             device = '{device}' AND t_s >= {a} AND t_s < {b} AND phase IS NOT NULL"
        ))?;
        let key = |s: &str, t: f64| (s.to_string(), (t * 1000.0).round() as i64);
        let labels: BTreeMap<(String, i64), f64> = col_str(&l, "session")?
            .into_iter()
            .zip(col_f64(&l, "t_s")?)
            .zip(col_f64(&l, "phase")?)
            .map(|((s, t), p)| (key(&s, t), p))
            .collect();
        let (ss, ts, ps, vs) = (
            col_str(&e, "session")?,
            col_f64(&e, "t_s")?,
            col_f64(&e, "phase")?,
            col_u64(&e, "model_version")?,
        );
        // Only the second walk's session (the newest one with samples in the range).
        let last = ss.iter().max().cloned().unwrap_or_default();
        let mut rows = (vec![], vec![], vec![], vec![]);
        for i in 0..e.height() {
            if ss[i] != last {
                continue;
            }
            if let Some(lab) = labels.get(&key(&ss[i], ts[i])) {
                rows.0.push(ts[i]);
                rows.1.push(ps[i]);
                rows.2.push(*lab);
                rows.3.push(vs[i]);
            }
        }
        Ok(
            serde_json::json!({"t_s": rows.0, "estimate": rows.1, "label": rows.2, "model_version": rows.3}),
        )
    };
    Ok(serde_json::json!({
        "before": q((at - 8.0).max(0.0), at - 2.0)?,
        "after": q(at + after_s - 8.0, at + after_s - 2.0)?,
    }))
}

/// Writes `plots/data.json` and draws the PNGs with the venv's matplotlib.
pub fn plots(
    o: &DemoOpts,
    store: &Path,
    s: &DemoSummary,
    root: &Path,
    wearers: &[Wearer],
) -> Result<Vec<PathBuf>> {
    let t = Tables::open(store)?;
    let dir = root.join("plots");
    std::fs::create_dir_all(&dir)?;
    let mut tr = serde_json::Map::new();
    for (w, ws) in wearers.iter().zip(&s.wearers) {
        if let Some(at) = ws.updated_at_s {
            tr.insert(w.device.clone(), traces(&t, &w.device, at, o.after_s)?);
        }
    }
    let data = serde_json::json!({"summary": s, "traces": tr});
    std::fs::write(dir.join("data.json"), serde_json::to_string(&data)?)?;
    let script = Path::new(env!("CARGO_MANIFEST_DIR")).join("plots.py");
    let out = std::process::Command::new(o.venv.join("bin/python"))
        .arg(&script)
        .arg(dir.join("data.json"))
        .arg(&dir)
        .output()
        .with_context(|| format!("running {}", script.display()))?;
    if !out.status.success() {
        anyhow::bail!(
            "{} failed: {}",
            script.display(),
            String::from_utf8_lossy(&out.stderr)
        );
    }
    let mut files: Vec<PathBuf> = std::fs::read_dir(&dir)?
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| p.extension().is_some_and(|x| x == "png"))
        .collect();
    files.sort();
    Ok(files)
}

fn f(v: Option<f64>, digits: usize) -> String {
    v.filter(|x| x.is_finite())
        .map(|x| format!("{x:.digits$}"))
        .unwrap_or_else(|| "—".into())
}

/// `stepwise 6.1 · templates 9.8` (the planner that planned most first), or a dash.
fn planned(m: &BTreeMap<String, f64>) -> String {
    if m.is_empty() {
        return "—".into();
    }
    let mut v: Vec<_> = m.iter().collect();
    v.sort_by_key(|(k, _)| if k.as_str() == "stepwise" { 0 } else { 1 });
    v.iter()
        .map(|(k, x)| format!("{k} {x:.1}"))
        .collect::<Vec<_>>()
        .join(" · ")
}

/// The Markdown report.
pub fn markdown(
    o: &DemoOpts,
    s: &DemoSummary,
    store: &Path,
    plots: &[PathBuf],
    wall_s: f64,
) -> Result<String> {
    let t = Tables::open(store)?;
    let mut md = String::new();
    md += "# exo fleet demo\n\n";
    md += &format!(
        "{} simulated wearers (`hipexo10`, 100 Hz, clock ×{}) on a local Zenoh router, the \
         cloud service and its fine-tuning worker; {:.0} s of wall time. Walk 1 ({:.0} s of \
         walking) is what the cloud learns each wearer from; walk 2 is another course of the \
         same wearer, during which the personal model and refit templates arrive and are \
         hot-swapped; it goes on {:.0} s after that.\n\n",
        s.wearers.len(),
        o.speed,
        wall_s,
        o.first_walk_s,
        o.after_s
    );
    md += &format!(
        "**Samples sent {} · stored {} · stored twice {}** ({}).\n\n",
        s.samples_sent,
        s.samples_stored,
        s.duplicates,
        if s.samples_sent == s.samples_stored && s.duplicates == 0 {
            "every sample stored exactly once"
        } else {
            "NOT every sample stored exactly once"
        }
    );
    md += "## Per wearer\n\n";
    md += "| wearer | subject (LW stride s) | walk 2 phase RMSE, base → personal, % (SD) | policy on walk 1's held-out, base → personal, % | decision (runs) | live on device: walk 1 → after update, % | trajectory RMSE fleet → refit, ° | planned vs measured on the device, walk 2, ° | tick p50 / p99, µs | deadline misses | updated at, s |\n";
    md += "|---|---|---|---|---|---|---|---|---|---|---|\n";
    for w in &s.wearers {
        md += &format!(
            "| {} | {} ({:.2}) | {} → {} ({} → {}) | {} → {} | {} (v{}) | {} → {} | {} → {} | {} | {:.0} / {:.0} | {} | {} |\n",
            w.device,
            w.subject,
            w.stride_lw_s,
            f(w.phase_rmse_before_pct, 2),
            f(w.phase_rmse_after_pct, 2),
            f(w.sd_phase_rmse_before_pct, 1),
            f(w.sd_phase_rmse_after_pct, 1),
            f(w.holdout_rmse_base_pct, 2),
            f(w.holdout_rmse_personal_pct, 2),
            w.decision,
            w.model_version,
            f(w.live_phase_rmse_walk1_pct, 2),
            f(w.live_phase_rmse_after_update_pct, 2),
            f(w.trajectory_rmse_fleet_deg, 2),
            f(w.trajectory_rmse_refit_deg, 2),
            planned(&w.planned_vs_measured_deg),
            w.tick_p50_us,
            w.tick_p99_us,
            w.deadline_misses,
            f(w.updated_at_s, 0),
        );
    }
    md += "\nWalk 2 phase RMSE: the stored samples of the wearer's second walk (no model was \
           trained on it) replayed through the exported base model and through the personal \
           model fine-tuned on walk 1, against the walk's retrospective labels, on the same \
           windows (`deploy/fleet/replay_eval.py`, onnxruntime); in brackets stair descent, the \
           hardest terrain. Policy: the cloud's own comparison on the most recent 25 % of walk 1, \
           on which it deployed or rejected the personal model. Live: the device's own estimates \
           against the labels, over walk 1 (base model) and over walk 2 once the round's outcome \
           was installed (different stretches of walking, so not a paired comparison). \
           Trajectory: the planned hip angle θ(φ) against the measured one on the last 25 % of \
           the wearer's level-walking strides, for the fleet template and for a refit on the \
           first 75 %. Planned vs measured on the device: every walking sample of walk 2, the \
           target the agent planned one sample ahead against the hip angle it then measured, \
           both hips, per planner (wearers of odd index plan with the step-wise predictor \
           `models/stride-hipexo10`, falling back to the templates until it has 3 strides; \
           the others from the templates). The predictor was trained on real walking \
           (gt-hipexo) and is not adapted to these simulated wearers, whose templates come \
           from the simulator's own population and then from each wearer's refit.\n\n";
    for w in &s.wearers {
        md += &format!("- {}: {}\n", w.device, w.reason);
    }
    if !plots.is_empty() {
        md += "\n## Plots\n\n";
        for p in plots {
            let name = p.file_name().unwrap_or_default().to_string_lossy();
            md += &format!("![{name}](plots/{name})\n\n");
        }
    }
    md += "\n## Analytics on the stored sessions\n\n";
    let fleet = QueryParams {
        fleet: Some(FLEET.into()),
        ..Default::default()
    };
    for (name, what) in [
        ("fleet-overview", "per device"),
        ("session-summary", "per session"),
        ("estimator-quality", "per model version and terrain"),
        ("wearer-curve", "per wearer and model version"),
    ] {
        match t.builtin(name, &fleet) {
            Ok(df) => {
                md += &format!("### `exo-cloud query {name}` ({what})\n\n");
                md += &to_markdown(&df);
                md += "\n";
            }
            Err(e) => md += &format!("### `{name}`: failed: {e}\n\n"),
        }
    }
    md += &format!(
        "\nEverything above is read back from `{}`; run more queries with \
         `target/debug/exo-cloud query --store {} NAME` or `--sql`.\n",
        store.display(),
        store.display()
    );
    Ok(md)
}
