//! A labelled recording: timestamps, channels (column-major), per-sample labels, and the
//! strides behind them; the transition rule every source of recordings shares.

use exo_schemas::Terrain;

/// One stride of a leg (or a standing period).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Stride {
    /// Start time (heel strike, or start of standing), s.
    pub t0: f64,
    /// Duration, s.
    pub dur: f64,
    /// Terrain the stride starts on.
    pub from: Terrain,
    /// Terrain the stride ends on (its label).
    pub to: Terrain,
    /// Amplitude scale of the joint excursion.
    pub amp: f64,
    /// Standing, not a gait cycle.
    pub standing: bool,
    /// First stride of a walking bout (starts from standing, no heel strike at t0).
    pub first: bool,
    /// Last stride of a walking bout (settles into standing).
    pub last: bool,
}

/// Per-sample labels.
#[derive(Debug, Clone, Default)]
pub struct Labels {
    /// Reference-leg (left) phase in [0, 1); 0 while standing.
    pub phase: Vec<f32>,
    /// Phase rate 1/L per sample (L = samples in the stride); 0 while standing.
    pub phase_rate: Vec<f32>,
    /// Other-leg phase in [0, 1).
    pub phase_other: Vec<f32>,
    /// Terrain code.
    pub terrain: Vec<Terrain>,
    /// Within one stride of a terrain change.
    pub transition: Vec<bool>,
    /// Reference-leg heel strike at this sample.
    pub heel_strike: Vec<bool>,
    /// Reference-leg toe-off at this sample.
    pub toe_off: Vec<bool>,
    /// Other-leg heel strike.
    pub heel_strike_other: Vec<bool>,
    /// Other-leg toe-off.
    pub toe_off_other: Vec<bool>,
}

/// A generated session: timestamps, channels (column-major) and labels.
#[derive(Debug, Clone)]
pub struct Recording {
    /// Subject id.
    pub subject: String,
    /// Session id.
    pub session: String,
    /// Layout id.
    pub layout: &'static str,
    /// Sample rate, Hz.
    pub rate_hz: f64,
    /// Time of each sample, s.
    pub t_s: Vec<f64>,
    /// One vector per layout channel.
    pub channels: Vec<Vec<f32>>,
    /// Labels per sample.
    pub labels: Labels,
    /// The reference-leg strides the session was generated from.
    pub strides: Vec<Stride>,
}

impl Recording {
    /// Number of samples.
    pub fn len(&self) -> usize {
        self.t_s.len()
    }

    /// Whether there are no samples.
    pub fn is_empty(&self) -> bool {
        self.t_s.is_empty()
    }
}

/// The transition rule shared with the importer: a sample is a transition when the terrain a
/// stride earlier or a stride later differs from its own (one stride = 1/phase rate; standing
/// counts as one second).
pub fn transition_flags(t_s: &[f64], terrain: &[Terrain], rate: &[f32], rate_hz: f64) -> Vec<bool> {
    let n = t_s.len();
    let mut out = vec![false; n];
    for i in 0..n {
        let stride_samples = if rate[i] > 0.0 {
            (1.0 / rate[i] as f64).round() as usize
        } else {
            rate_hz.round() as usize
        };
        let back = i.saturating_sub(stride_samples);
        let fwd = (i + stride_samples).min(n - 1);
        out[i] = terrain[back] != terrain[i] || terrain[fwd] != terrain[i];
    }
    out
}
