//! The demo on the embedded default: simulated wearers walking on an accelerated clock, each
//! feeding its own real-time loop thread, with figures measured against the simulator's labels.
//!
//! Per wearer: the loop pushes every sample into the model window, estimates the phase
//! (time-based estimation from a causal hip-angle peak detector, the estimator the edge falls
//! back to), applies the paper's gait-event rule, predicts the next-sample phase and plans the
//! hip angle θ(φ_{n+1}) from the fleet template. The fleet templates and the detector's event
//! phase come from a separate simulated population, never from the wearer.

use exo_edge::core::{CoreConfig, LoopCore};
use exo_edge::engine::model::PhaseModel;
use exo_edge::template::FleetPrior;
use exo_gait::metrics::{match_events, percentile, phase_rmse_pct, EventMatch};
use exo_gait::recording::Recording;
use exo_schemas::messages::JsonMessage;
use exo_schemas::{ModelManifest, PhaseFlags, Terrain};
use std::path::PathBuf;
use std::time::{Duration, Instant};

/// Demo settings.
#[derive(Debug, Clone)]
pub struct DemoConfig {
    /// Simulated wearers.
    pub wearers: usize,
    /// Minutes each wearer walks.
    pub minutes: f64,
    /// Seed.
    pub seed: u64,
    /// Clock acceleration (1 = real time).
    pub speed: f64,
    /// Output folder.
    pub out: PathBuf,
    /// Model folder (`manifest.json` + `model.onnx`); none: time-based estimation only.
    pub model: Option<PathBuf>,
}

/// Figures of one wearer.
#[derive(Debug, Clone, serde::Serialize)]
pub struct WearerResult {
    /// Wearer (subject) id.
    pub wearer: String,
    /// Samples processed by the loop.
    pub samples: usize,
    /// Phase RMSE over walking samples with a valid estimate, % of the cycle.
    pub phase_rmse_pct: f64,
    /// The same on stable terrain only.
    pub phase_rmse_stable_pct: f64,
    /// The same on transition strides only.
    pub phase_rmse_transition_pct: f64,
    /// Fraction of walking samples with an estimate.
    pub coverage: f64,
    /// Fraction of ticks estimated by the model (the rest by the time-based fallback).
    pub model_fraction: f64,
    /// Phase RMSE of the time-based estimator alone on the same walk, %.
    pub fallback_phase_rmse_pct: f64,
    /// Heel strikes from the gait-event rule against the true ones (±100 ms).
    pub events: EventMatch,
    /// Planned hip angle θ(φ̂_{n+1}) from the fleet template vs the measured angle, level
    /// walking, degrees.
    pub trajectory_rmse_fleet_deg: f64,
    /// The same with the true phase (the template's own error), degrees.
    pub trajectory_rmse_oracle_phase_deg: f64,
    /// Loop tick duration percentiles, µs.
    pub tick_p50_us: f64,
    /// 99th percentile, µs.
    pub tick_p99_us: f64,
    /// Ticks longer than the 10 ms deadline.
    pub deadline_misses: usize,
    /// Ticks that started late on the accelerated clock by more than one period.
    pub late_starts: usize,
}

/// The demo's summary.
#[derive(Debug, Clone, serde::Serialize)]
pub struct DemoSummary {
    /// Estimator used by the loop.
    pub estimator: String,
    /// Seed.
    pub seed: u64,
    /// Sample rate, Hz.
    pub rate_hz: f64,
    /// Clock acceleration.
    pub speed: f64,
    /// Samples processed over all wearers.
    pub samples_processed: usize,
    /// Per wearer.
    pub wearers: Vec<WearerResult>,
    /// Wall time, s.
    pub wall_s: f64,
}

const RATE_HZ: f64 = 100.0;
const LAYOUT: &str = "hipexo10";
/// Model window length the loop keeps (1 s at 100 Hz, the paper's best look-back).
const WINDOW: usize = 100;

fn simulate(
    seed: u64,
    subjects: std::ops::Range<usize>,
    minutes: f64,
) -> anyhow::Result<Vec<Recording>> {
    Ok(exo_sim::simulate_sessions(
        LAYOUT, RATE_HZ, seed, subjects, minutes,
    )?)
}

/// Loads a model folder (`manifest.json` + `model.onnx`).
pub fn load_model_dir(dir: &std::path::Path) -> anyhow::Result<PhaseModel> {
    use anyhow::Context;
    let man = std::fs::read(dir.join("manifest.json"))
        .with_context(|| format!("reading {}/manifest.json", dir.display()))?;
    let man =
        ModelManifest::decode(&man).with_context(|| format!("{}/manifest.json", dir.display()))?;
    let onnx = std::fs::read(dir.join("model.onnx"))
        .with_context(|| format!("reading {}/model.onnx", dir.display()))?;
    PhaseModel::load(&man, &onnx).with_context(|| format!("loading {}", dir.display()))
}

/// Runs one wearer's recording through a [`LoopCore`] on the calling thread, paced at
/// `speed` × real time (`None`: as fast as possible).
pub fn run_wearer(
    rec: &Recording,
    prior: &FleetPrior,
    model: Option<PhaseModel>,
    speed: Option<f64>,
) -> WearerResult {
    let n = rec.len();
    let dt = 1.0 / rec.rate_hz;
    let layout = exo_schemas::layout(rec.layout).expect("simulated layout");
    let templates = prior.template_set();
    let cfg = CoreConfig {
        fallback_event_phase: prior.event_phase,
        ..Default::default()
    };
    // Everything the loop writes is allocated here, before the first tick.
    let mut core = LoopCore::new(layout, rec.rate_hz, WINDOW, cfg, model, templates);
    let mut sample = vec![0f32; rec.channels.len()];
    let mut est_phase = vec![f64::NAN; n];
    let mut planned = vec![f64::NAN; n];
    let mut events = Vec::with_capacity(n / 50 + 1);
    let mut ticks = Vec::with_capacity(n);
    let (mut misses, mut late) = (0usize, 0usize);
    let start = Instant::now();
    let period = speed.map(|s| Duration::from_secs_f64(dt / s.max(1e-3)));
    for i in 0..n {
        if let Some(period) = period {
            let due = start + period * i as u32;
            let now = Instant::now();
            if due > now {
                std::thread::sleep(due - now);
            } else if now - due > period {
                late += 1;
            }
        }
        let t0 = Instant::now();
        for (j, ch) in rec.channels.iter().enumerate() {
            sample[j] = ch[i];
        }
        let tick = core.tick(rec.t_s[i], &sample);
        let took = t0.elapsed();
        if !tick.flags.has(PhaseFlags::WARMUP) && !tick.standing {
            est_phase[i] = tick.phase;
        }
        planned[i] = tick.target_deg[0];
        if tick.heel_strike {
            events.push(tick.t_s);
        }
        if took > Duration::from_millis(10) {
            misses += 1;
        }
        ticks.push(took.as_secs_f64() * 1e6);
    }
    let counters = core.counters();
    let l = &rec.labels;
    let walking = |i: usize| l.terrain[i] != Terrain::ST && l.phase_rate[i] > 0.0;
    let pairs = |f: &dyn Fn(usize) -> bool| {
        phase_rmse_pct(
            (0..n)
                .filter(|&i| walking(i) && est_phase[i].is_finite() && f(i))
                .map(|i| (est_phase[i], l.phase[i] as f64)),
        )
    };
    let n_walk = (0..n).filter(|&i| walking(i)).count().max(1);
    let n_valid = (0..n)
        .filter(|&i| walking(i) && est_phase[i].is_finite())
        .count();
    let truth: Vec<f64> = (0..n)
        .filter(|&i| l.heel_strike[i])
        .map(|i| rec.t_s[i])
        .collect();
    let lw_stable = |i: usize| l.terrain[i] == Terrain::LW && !l.transition[i] && walking(i);
    let rms = |v: Vec<f64>| {
        if v.is_empty() {
            f64::NAN
        } else {
            (v.iter().map(|x| x * x).sum::<f64>() / v.len() as f64).sqrt()
        }
    };
    let traj = rms((0..n - 1)
        .filter(|&i| lw_stable(i + 1) && planned[i].is_finite())
        .map(|i| planned[i] - (rec.channels[0][i + 1] as f64).to_degrees())
        .collect());
    let traj_oracle = match prior.templates[0].get(&Terrain::LW) {
        Some(tpl) => rms((0..n)
            .filter(|&i| lw_stable(i))
            .map(|i| tpl.angle_at(l.phase[i] as f64) - (rec.channels[0][i] as f64).to_degrees())
            .collect()),
        None => f64::NAN,
    };
    WearerResult {
        wearer: rec.subject.clone(),
        samples: n,
        phase_rmse_pct: pairs(&|_| true),
        phase_rmse_stable_pct: pairs(&|i| !l.transition[i]),
        phase_rmse_transition_pct: pairs(&|i| l.transition[i]),
        coverage: n_valid as f64 / n_walk as f64,
        model_fraction: counters.model_ticks as f64 / counters.ticks.max(1) as f64,
        events: match_events(&truth, &events, 0.1),
        trajectory_rmse_fleet_deg: traj,
        trajectory_rmse_oracle_phase_deg: traj_oracle,
        tick_p50_us: percentile(&mut ticks.clone(), 50.0),
        tick_p99_us: percentile(&mut ticks, 99.0),
        deadline_misses: misses,
        late_starts: late,
        fallback_phase_rmse_pct: f64::NAN,
    }
}

/// Runs the demo: prior, wearers in parallel loop threads, report files.
pub fn run_demo(cfg: &DemoConfig, mut progress: impl FnMut(&str)) -> anyhow::Result<DemoSummary> {
    let wall = Instant::now();
    progress("simulating the fleet population (templates, detector calibration)");
    let prior = FleetPrior::simulate(LAYOUT, RATE_HZ, cfg.seed, 6, 3.0)?;
    progress(&format!(
        "simulating {} wearers × {} min",
        cfg.wearers, cfg.minutes
    ));
    let recs = simulate(cfg.seed, 0..cfg.wearers, cfg.minutes)?;
    progress(&format!(
        "running {} loop threads at {}× real time",
        recs.len(),
        cfg.speed
    ));
    if let Some(m) = &cfg.model {
        progress(&format!("model {}", m.display()));
        load_model_dir(m)?; // fail early, before the threads start
    }
    let results: Vec<anyhow::Result<WearerResult>> = std::thread::scope(|s| {
        let hs: Vec<_> = recs
            .iter()
            .map(|r| {
                let prior = &prior;
                std::thread::Builder::new()
                    .name(format!("loop-{}", r.subject))
                    .spawn_scoped(s, move || -> anyhow::Result<WearerResult> {
                        let model = cfg.model.as_deref().map(load_model_dir).transpose()?;
                        let mut res = run_wearer(r, prior, model, Some(cfg.speed));
                        // The same walk through the time-based fallback alone, unpaced.
                        res.fallback_phase_rmse_pct =
                            run_wearer(r, prior, None, None).phase_rmse_pct;
                        Ok(res)
                    })
                    .expect("spawn loop thread")
            })
            .collect();
        hs.into_iter()
            .map(|h| {
                h.join()
                    .unwrap_or_else(|_| Err(anyhow::anyhow!("loop thread panicked")))
            })
            .collect()
    });
    let results = results.into_iter().collect::<anyhow::Result<Vec<_>>>()?;
    let summary = DemoSummary {
        estimator: match &cfg.model {
            Some(m) => format!("model {} (time-based fallback)", m.display()),
            None => "time-based (hip-angle peak detector, fleet-calibrated)".into(),
        },
        seed: cfg.seed,
        rate_hz: RATE_HZ,
        speed: cfg.speed,
        samples_processed: results.iter().map(|r| r.samples).sum(),
        wearers: results,
        wall_s: wall.elapsed().as_secs_f64(),
    };
    std::fs::create_dir_all(&cfg.out)?;
    std::fs::write(
        cfg.out.join("summary.json"),
        serde_json::to_string_pretty(&summary)? + "\n",
    )?;
    std::fs::write(cfg.out.join("report.md"), report_markdown(&summary))?;
    Ok(summary)
}

/// The demo report as Markdown.
pub fn report_markdown(s: &DemoSummary) -> String {
    let mut m = format!(
        "# exo demo\n\nEstimator: {}. {} wearers, {} samples at {} Hz, clock ×{}, seed {}, wall {:.1} s.\n\n",
        s.estimator,
        s.wearers.len(),
        s.samples_processed,
        s.rate_hz,
        s.speed,
        s.seed,
        s.wall_s
    );
    m += "| wearer | phase RMSE % (stable / transition) | time-based alone % | model ticks | heel strikes hit / true (extra) | event error median ms | trajectory RMSE fleet ° (oracle phase) | tick p50 / p99 µs | deadline misses |\n|---|---|---|---|---|---|---|---|---|\n";
    for w in &s.wearers {
        m += &format!(
            "| {} | {:.2} ({:.2} / {:.2}) | {:.2} | {:.1} % | {} / {} ({}) | {:.0} | {:.2} ({:.2}) | {:.1} / {:.1} | {} |\n",
            w.wearer,
            w.phase_rmse_pct,
            w.phase_rmse_stable_pct,
            w.phase_rmse_transition_pct,
            w.fallback_phase_rmse_pct,
            100.0 * w.model_fraction,
            w.events.hits,
            w.events.truth,
            w.events.extra,
            w.events.median_abs_ms,
            w.trajectory_rmse_fleet_deg,
            w.trajectory_rmse_oracle_phase_deg,
            w.tick_p50_us,
            w.tick_p99_us,
            w.deadline_misses
        );
    }
    m
}
