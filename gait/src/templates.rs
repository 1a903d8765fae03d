//! Trajectory templates θ(φ): the phase-binned mean joint angle of labelled strides, smoothed
//! by a truncated Fourier series (the basis the cloud's QP refit uses too). Shared by the edge
//! (fleet prior) and the cloud (the prior of each wearer's refit).

use crate::recording::Recording;
use exo_schemas::messages::template::TemplateBounds;
use exo_schemas::{Terrain, TrajectoryTemplate};
use std::collections::BTreeMap;
use std::f64::consts::TAU;

/// Grid points of the templates the edge builds.
pub const GRID: usize = 100;
/// Harmonics kept.
pub const HARMONICS: usize = 6;

/// Fourier coefficients `[a0, a1, b1, a2, b2, …]` of a periodic series on a uniform grid.
pub fn fourier_coefficients(y: &[f64], harmonics: usize) -> Vec<f64> {
    let n = y.len() as f64;
    let mut c = vec![y.iter().sum::<f64>() / n];
    for k in 1..=harmonics {
        let (mut a, mut b) = (0.0, 0.0);
        for (i, v) in y.iter().enumerate() {
            let w = TAU * k as f64 * i as f64 / n;
            a += v * w.cos();
            b += v * w.sin();
        }
        c.push(2.0 * a / n);
        c.push(2.0 * b / n);
    }
    c
}

/// The basis `[1, cos 2πφ, sin 2πφ, cos 4πφ, sin 4πφ, …]` at phase `phi` into `r` (as many
/// harmonics as `r` holds pairs after the constant; by the angle-addition recurrence): the
/// order of [`fourier_coefficients`], and the design matrix of the cloud's QP refit.
pub fn fourier_basis(phi: f64, r: &mut [f64]) {
    let Some(first) = r.first_mut() else {
        return;
    };
    *first = 1.0;
    let (s1, c1) = (TAU * phi).sin_cos();
    let (mut c, mut s) = (1.0, 0.0);
    for h in 0..(r.len() - 1) / 2 {
        (c, s) = (c * c1 - s * s1, s * c1 + c * s1);
        r[2 * h + 1] = c;
        r[2 * h + 2] = s;
    }
}

/// Evaluates `[a0, a1, b1, …]` at phase `phi`.
pub fn fourier_eval(c: &[f64], phi: f64) -> f64 {
    let mut v = c.first().copied().unwrap_or(0.0);
    for k in 1..=(c.len().saturating_sub(1) / 2) {
        let w = TAU * k as f64 * phi;
        v += c[2 * k - 1] * w.cos() + c[2 * k] * w.sin();
    }
    v
}

/// Accumulates phase-binned sums of one channel over stable strides of one terrain.
#[derive(Debug, Clone)]
pub struct PhaseBins {
    sum: Vec<f64>,
    n: Vec<u64>,
}

impl Default for PhaseBins {
    fn default() -> Self {
        PhaseBins {
            sum: vec![0.0; GRID],
            n: vec![0; GRID],
        }
    }
}

impl PhaseBins {
    /// Adds a sample (angle in degrees at phase `phi`).
    pub fn add(&mut self, phi: f64, deg: f64) {
        if !(phi.is_finite() && deg.is_finite()) {
            return;
        }
        let k = ((phi.rem_euclid(1.0) * GRID as f64) as usize).min(GRID - 1);
        self.sum[k] += deg;
        self.n[k] += 1;
    }

    /// Samples added.
    pub fn count(&self) -> u64 {
        self.n.iter().sum()
    }

    /// The bin means, `None` when a bin is empty.
    pub fn means(&self) -> Option<Vec<f64>> {
        self.sum
            .iter()
            .zip(&self.n)
            .map(|(s, n)| (*n > 0).then(|| s / *n as f64))
            .collect()
    }
}

/// Templates of `channel` (a joint angle in rad) per terrain from labelled recordings, over
/// stable (non-transition) walking samples, against the reference leg's phase or, with
/// `other_leg`, the other leg's. Terrains with too few samples are left out.
pub fn templates_from_recordings(
    recs: &[Recording],
    channel: usize,
    other_leg: bool,
    joint: &str,
    user: &str,
) -> BTreeMap<Terrain, TrajectoryTemplate> {
    let mut bins: BTreeMap<Terrain, PhaseBins> = BTreeMap::new();
    for r in recs {
        let l = &r.labels;
        for i in 0..r.len() {
            let walking = l.phase_rate[i] > 0.0;
            if l.terrain[i] == Terrain::ST || l.transition[i] || !walking {
                continue;
            }
            let phi = if other_leg {
                l.phase_other[i]
            } else {
                l.phase[i]
            };
            bins.entry(l.terrain[i])
                .or_default()
                .add(phi as f64, (r.channels[channel][i] as f64).to_degrees());
        }
    }
    let mut out = BTreeMap::new();
    for (t, b) in bins {
        if b.count() < 20 * GRID as u64 {
            continue;
        }
        let Some(means) = b.means() else { continue };
        out.insert(t, template_from_grid(&means, t, joint, user, b.count()));
    }
    out
}

/// A template from angles on the phase grid (smoothed to [`HARMONICS`] harmonics), unsigned
/// and of version 0: a built-in or fleet-average template that any signed template (version ≥ 1)
/// for the same terrain and joint replaces.
pub fn template_from_grid(
    means: &[f64],
    terrain: Terrain,
    joint: &str,
    user: &str,
    samples: u64,
) -> TrajectoryTemplate {
    let c = fourier_coefficients(means, HARMONICS);
    let angles: Vec<f64> = (0..GRID)
        .map(|k| fourier_eval(&c, k as f64 / GRID as f64))
        .collect();
    let (lo, hi) = angles
        .iter()
        .fold((f64::MAX, f64::MIN), |(a, b), v| (a.min(*v), b.max(*v)));
    let mut provenance = BTreeMap::new();
    provenance.insert(
        "method".into(),
        serde_json::json!("phase-binned mean, Fourier smoothed"),
    );
    provenance.insert("samples".into(), serde_json::json!(samples));
    TrajectoryTemplate {
        id: format!("{user}-{}-{joint}", terrain.code().to_lowercase()),
        version: 0,
        user: user.into(),
        terrain,
        joint: joint.into(),
        angles_deg: angles,
        basis: "fourier".into(),
        coefficients: c,
        bounds: TemplateBounds {
            min_deg: lo - 10.0,
            max_deg: hi + 10.0,
            max_vel_deg_s: 400.0,
            nominal_stride_s: 1.15,
        },
        provenance,
        key_id: String::new(),
        signature: None,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn fourier_round_trip() {
        let y: Vec<f64> = (0..GRID)
            .map(|i| {
                let p = i as f64 / GRID as f64;
                3.0 + 20.0 * (TAU * p).cos() - 5.0 * (2.0 * TAU * p).sin()
            })
            .collect();
        let c = fourier_coefficients(&y, 4);
        assert!((c[0] - 3.0).abs() < 1e-9);
        assert!((c[1] - 20.0).abs() < 1e-9);
        assert!((c[4] + 5.0).abs() < 1e-9);
        for (i, v) in y.iter().enumerate() {
            assert!((fourier_eval(&c, i as f64 / GRID as f64) - v).abs() < 1e-9);
        }
    }
}
