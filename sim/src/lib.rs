//! Labelled walking data made or brought in: a deterministic gait and IMU simulator, the
//! importer of the `gt-hipexo` recordings and of a user's own recordings, and the realism
//! report that compares simulated and real walking. What they produce are `exo-gait`
//! [`Recording`](exo_gait::recording::Recording)s, written in its dataset format.
//!
//! * [`curves`]: normative thigh and pelvis curves per [`Terrain`](exo_schemas::Terrain)
//!   as Fourier series.
//! * [`subject`]: [`Subject`](subject::Subject)s with their own cadence, asymmetry, curve
//!   shape and sensor mounting.
//! * [`sim`]: sessions mixing standing, level walking, stairs and ramps with transitions; IMU
//!   physics; labels; injected [`Faults`](sim::Faults).
//! * [`import`]: `gt-hipexo` → dataset, with anti-aliased resampling.
//! * [`generic`]: a user's own CSV or Parquet recordings → dataset, through a channel-mapping file.
//! * [`realism`]: per-terrain gait statistics of a dataset, for the simulator-realism report.
//!
//! Everything is deterministic by seed: the same seed gives the same bytes.

#![warn(missing_docs)]

pub mod curves;
pub mod generic;
pub mod import;
pub mod realism;
pub mod sim;
pub mod subject;

use exo_gait::recording::Recording;

use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use std::path::Path;

/// Errors of the simulator, the dataset reader/writer and the importers.
#[derive(Debug, thiserror::Error)]
pub enum SimError {
    /// A file could not be read or written or does not have the expected format (the
    /// dataset's own errors: one type for every file the project reads).
    #[error(transparent)]
    Gait(#[from] exo_gait::GaitError),
    /// A layout or label is unknown.
    #[error(transparent)]
    Schema(#[from] exo_schemas::SchemaError),
    /// An argument is out of range.
    #[error("{0}")]
    Invalid(String),
}

impl SimError {
    pub(crate) fn io(path: &Path, source: std::io::Error) -> SimError {
        SimError::Gait(exo_gait::GaitError::Io {
            path: path.to_path_buf(),
            source,
        })
    }
}

/// Simulation request.
#[derive(Debug, Clone)]
pub struct SimConfig {
    /// Layout id.
    pub layout: String,
    /// Number of subjects.
    pub subjects: usize,
    /// Minutes per subject.
    pub minutes: f64,
    /// Seed.
    pub seed: u64,
    /// Sample rate (defaults to the layout's).
    pub rate_hz: Option<f64>,
    /// Longest session, minutes (a subject's minutes are split into sessions).
    pub session_minutes: f64,
    /// Injected faults.
    pub faults: sim::Faults,
}

impl Default for SimConfig {
    fn default() -> Self {
        SimConfig {
            layout: "paper21".into(),
            subjects: 1,
            minutes: 1.0,
            seed: 0,
            rate_hz: None,
            session_minutes: 5.0,
            faults: sim::Faults::default(),
        }
    }
}

/// Id of simulated subject `k` (0-based).
pub fn subject_id(k: usize) -> String {
    format!("SIM{:03}", k + 1)
}

/// The subject `k` of a seed (independent of how many minutes are generated).
pub fn subject_for(seed: u64, k: usize) -> subject::Subject {
    let mut rng = ChaCha8Rng::seed_from_u64(seed ^ (0x5eed_0000_0000 + k as u64));
    subject::sample_subject(&mut rng, subject_id(k))
}

/// Generates every session of subject `k`, calling `each` with each recording.
pub fn simulate_subject(
    cfg: &SimConfig,
    k: usize,
    mut each: impl FnMut(Recording) -> Result<(), SimError>,
) -> Result<(), SimError> {
    let layout = exo_schemas::layout(&cfg.layout)?;
    let rate = cfg.rate_hz.unwrap_or(layout.sample_rate_hz as f64);
    if !(10.0..=2000.0).contains(&rate) {
        return Err(SimError::Invalid(format!(
            "rate {rate} Hz outside 10..=2000"
        )));
    }
    if !(cfg.minutes > 0.0 && cfg.minutes <= 24.0 * 60.0) {
        return Err(SimError::Invalid(format!(
            "minutes {} outside (0, 1440]",
            cfg.minutes
        )));
    }
    let subj = subject_for(cfg.seed, k);
    let mut left = cfg.minutes * 60.0;
    let mut s = 0;
    while left > 1e-9 {
        let dur = left.min(cfg.session_minutes * 60.0);
        each(walk(&subj, cfg, k, s, layout, rate, dur))?;
        left -= dur;
        s += 1;
    }
    Ok(())
}

/// Walk `s` (0-based: the session index) of subject `k`: its own terrain course and noise.
fn walk(
    subj: &subject::Subject,
    cfg: &SimConfig,
    k: usize,
    s: usize,
    layout: &'static exo_schemas::SensorLayout,
    rate: f64,
    dur: f64,
) -> Recording {
    let mut rng = ChaCha8Rng::seed_from_u64(cfg.seed ^ ((k as u64) << 32) ^ (s as u64 + 1));
    sim::generate(
        subj,
        &format!("S{:02}", s + 1),
        layout,
        rate,
        dur,
        &cfg.faults,
        &mut rng,
    )
}

/// Walk number `walk` (0-based) of subject `k`, one `minutes`-long session in memory, no
/// faults: the same person as every other walk of `(seed, k)`, on another terrain course.
/// Walk 0 is the first session [`simulate_sessions`] returns.
pub fn simulate_walk(
    layout: &str,
    rate_hz: f64,
    seed: u64,
    k: usize,
    minutes: f64,
    walk_index: usize,
) -> Result<Recording, SimError> {
    let cfg = SimConfig {
        layout: layout.into(),
        subjects: k + 1,
        minutes,
        seed,
        rate_hz: Some(rate_hz),
        session_minutes: minutes,
        ..Default::default()
    };
    let lay = exo_schemas::layout(layout)?;
    if !((10.0..=2000.0).contains(&rate_hz) && minutes > 0.0 && minutes <= 24.0 * 60.0) {
        return Err(SimError::Invalid(format!(
            "rate {rate_hz} Hz or minutes {minutes} out of range"
        )));
    }
    Ok(walk(
        &subject_for(seed, k),
        &cfg,
        k,
        walk_index,
        lay,
        rate_hz,
        minutes * 60.0,
    ))
}

/// Every session of subjects `subjects` (0-based) of one `minutes`-long session each, in
/// memory: `layout` at `rate_hz`, seed `seed`, no faults.
pub fn simulate_sessions(
    layout: &str,
    rate_hz: f64,
    seed: u64,
    subjects: std::ops::Range<usize>,
    minutes: f64,
) -> Result<Vec<Recording>, SimError> {
    let cfg = SimConfig {
        layout: layout.into(),
        subjects: subjects.end,
        minutes,
        seed,
        rate_hz: Some(rate_hz),
        session_minutes: minutes,
        ..Default::default()
    };
    let mut out = Vec::new();
    for k in subjects {
        simulate_subject(&cfg, k, |r| {
            out.push(r);
            Ok(())
        })?;
    }
    Ok(out)
}
