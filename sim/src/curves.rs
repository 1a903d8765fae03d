//! Mean sagittal segment-angle curves over the gait cycle, per terrain, as Fourier series.
//!
//! Key points (phase %, degrees) are read off published normative data and turned into a
//! smooth periodic curve (periodic Catmull–Rom through the points, then its first
//! [`HARMONICS`] Fourier harmonics), so value, first and second phase derivatives are analytic.
//!
//! Sources of the key points:
//! * Level walking: thigh (segment) angle to the vertical, D. A. Winter, *Biomechanics and
//!   Motor Control of Human Movement*, 4th ed., Wiley 2009, App. A (normal cadence): about
//!   +25° at heel strike, −12 to −15° near 55 % (toe-off ≈ 60 %), peak flexion ≈ +30° at 85–90 %.
//!   Pelvic tilt: a double-bump of about ±2° around a 10° anterior mean (Perry & Burnfield,
//!   *Gait Analysis*, 2nd ed., 2010, ch. 10).
//! * Stair ascent/descent: R. Riener, M. Rabuffetti, C. Frigo, "Stair ascent and descent at
//!   different inclinations", *Gait & Posture* 15 (2002) 32–44 (hip ≈ 60° flexion at contact
//!   in ascent, extending to ≈ 0°; descent hip between ≈ −5° and +25°), and
//!   B. J. McFadyen, D. A. Winter, "An integrated biomechanical analysis of normal stair
//!   ascent and descent", *J. Biomech.* 21 (1988) 733–744.
//! * Slopes: A. S. McIntosh et al., "Gait dynamics on an inclined walkway", *J. Biomech.* 39
//!   (2006) 2491–2502, and the ramp conditions of J. Camargo et al., "A comprehensive,
//!   open-source dataset of lower limb biomechanics in multiple conditions of stairs, ramps,
//!   and level-ground ambulation and transitions", *J. Biomech.* 119 (2021) 110320: more hip
//!   flexion at contact and a larger excursion uphill, a smaller one downhill.
//!
//! Trunk/pelvis lean follows the same sources: forward lean uphill and on stairs up, near
//! upright on the way down. The mean lean per terrain is the back-pack IMU's forward tilt in
//! the `gt-hipexo` recordings (mean `pelvis_acc_x` / g: LW ≈ 6°, ramps up ≈ 9°, stairs up
//! ≈ 10°, downhill ≈ 3°).

use exo_schemas::Terrain;
use std::f64::consts::TAU;

/// Harmonics kept in every curve.
pub const HARMONICS: usize = 6;

/// A periodic function of phase φ ∈ [0, 1): a0 + Σ (a_k cos 2πkφ + b_k sin 2πkφ), in degrees.
#[derive(Debug, Clone, PartialEq)]
pub struct Fourier {
    /// Mean.
    pub a0: f64,
    /// Cosine coefficients, harmonic 1..=K.
    pub a: Vec<f64>,
    /// Sine coefficients, harmonic 1..=K.
    pub b: Vec<f64>,
}

impl Fourier {
    /// Value, dθ/dφ and d²θ/dφ² at φ.
    pub fn eval(&self, phi: f64) -> (f64, f64, f64) {
        let (mut v, mut d1, mut d2) = (self.a0, 0.0, 0.0);
        for k in 0..self.a.len() {
            let w = TAU * (k + 1) as f64;
            let (s, c) = (w * phi).sin_cos();
            v += self.a[k] * c + self.b[k] * s;
            d1 += w * (-self.a[k] * s + self.b[k] * c);
            d2 += -w * w * (self.a[k] * c + self.b[k] * s);
        }
        (v, d1, d2)
    }

    /// Periodic curve through key points `(phase %, value)` (phase in [0, 100), sorted).
    pub fn through(points: &[(f64, f64)]) -> Fourier {
        const N: usize = 512;
        let samples: Vec<f64> = (0..N)
            .map(|i| catmull_rom_periodic(points, i as f64 / N as f64 * 100.0))
            .collect();
        Fourier::fit(&samples, HARMONICS)
    }

    /// First `k` harmonics of uniformly sampled periodic data.
    pub fn fit(samples: &[f64], k: usize) -> Fourier {
        let n = samples.len() as f64;
        let a0 = samples.iter().sum::<f64>() / n;
        let mut a = vec![0.0; k];
        let mut b = vec![0.0; k];
        for h in 0..k {
            let w = TAU * (h + 1) as f64;
            for (i, x) in samples.iter().enumerate() {
                let (s, c) = (w * i as f64 / n).sin_cos();
                a[h] += 2.0 / n * x * c;
                b[h] += 2.0 / n * x * s;
            }
        }
        Fourier { a0, a, b }
    }

    /// `self * scale + offset` plus extra harmonics.
    pub fn perturbed(&self, scale: f64, offset: f64, extra: &[(f64, f64)]) -> Fourier {
        let mut f = Fourier {
            a0: self.a0 * scale + offset,
            a: self.a.iter().map(|x| x * scale).collect(),
            b: self.b.iter().map(|x| x * scale).collect(),
        };
        for (h, (da, db)) in extra.iter().enumerate().take(f.a.len()) {
            f.a[h] += da;
            f.b[h] += db;
        }
        f
    }

    /// Peak-to-peak range over a cycle (sampled).
    pub fn range(&self) -> f64 {
        let v: Vec<f64> = (0..400).map(|i| self.eval(i as f64 / 400.0).0).collect();
        v.iter().cloned().fold(f64::MIN, f64::max) - v.iter().cloned().fold(f64::MAX, f64::min)
    }
}

fn catmull_rom_periodic(points: &[(f64, f64)], x: f64) -> f64 {
    let n = points.len();
    // Segment i goes from points[i] to points[i+1] (wrapping, +100 % on the wrap).
    let px = |i: isize| -> f64 {
        let q = i.rem_euclid(n as isize) as usize;
        let wraps = i.div_euclid(n as isize) as f64;
        points[q].0 + 100.0 * wraps
    };
    let py = |i: isize| points[i.rem_euclid(n as isize) as usize].1;
    let mut i = 0isize;
    for j in 0..n as isize {
        if px(j) <= x {
            i = j;
        }
    }
    if x < px(0) {
        i = -1;
    }
    let (x1, x2) = (px(i), px(i + 1));
    let t = (x - x1) / (x2 - x1);
    let (p0, p1, p2, p3) = (py(i - 1), py(i), py(i + 1), py(i + 2));
    // Non-uniform spacing: tangents by finite differences over the neighbouring spans.
    let m1 = (p2 - p0) / (px(i + 1) - px(i - 1)) * (x2 - x1);
    let m2 = (p3 - p1) / (px(i + 2) - px(i)) * (x2 - x1);
    let (t2, t3) = (t * t, t * t * t);
    (2.0 * t3 - 3.0 * t2 + 1.0) * p1
        + (t3 - 2.0 * t2 + t) * m1
        + (-2.0 * t3 + 3.0 * t2) * p2
        + (t3 - t2) * m2
}

/// Normative curves and timing of one terrain.
#[derive(Debug, Clone)]
pub struct TerrainGait {
    /// Terrain.
    pub terrain: Terrain,
    /// Thigh angle to the vertical, flexion positive, degrees.
    pub thigh: Fourier,
    /// Pelvis anterior tilt, degrees (two bumps per stride).
    pub pelvis_tilt: Fourier,
    /// Stride duration relative to the subject's level-walking stride.
    pub stride_factor: f64,
    /// Within-bout stride-to-stride coefficient of variation (white part).
    pub stride_cv: f64,
    /// Probability per stride of an irregular stride (a hesitation or a missed step).
    pub irregular_p: f64,
    /// Heel-strike timing jitter relative to the stride: heel strikes scatter around the smooth
    /// stride clock, so consecutive strides anti-correlate (a late contact lengthens one stride
    /// and shortens the next), as in the gt-hipexo labels where the stride-to-stride change is
    /// 1.7–2.7 × the stride CV.
    pub hs_jitter: f64,
    /// Phase of toe-off.
    pub toe_off: f64,
    /// Vertical pelvis excursion amplitude (m) at step frequency.
    pub bounce_m: f64,
    /// Heel-strike impact amplitude at the pelvis, m/s².
    pub impact: f64,
}

/// Curves and timing for `t`.
pub fn terrain_gait(t: Terrain) -> TerrainGait {
    // Pelvis tilt: mean lean + a double bump (harmonic 2) of ±2°.
    let tilt = |mean: f64, amp: f64| Fourier {
        a0: mean,
        a: vec![0.0, amp, 0.0, 0.0, 0.0, 0.0],
        b: vec![0.0, 0.3 * amp, 0.0, 0.0, 0.0, 0.0],
    };
    match t {
        Terrain::LW => TerrainGait {
            terrain: t,
            thigh: Fourier::through(&[
                (0.0, 25.0),
                (15.0, 20.0),
                (35.0, 3.0),
                (55.0, -17.0),
                (65.0, -8.0),
                (76.0, 14.0),
                (88.0, 31.0),
            ]),
            pelvis_tilt: tilt(6.0, 1.5),
            stride_factor: 1.0,
            stride_cv: 0.006,
            hs_jitter: 0.027,
            irregular_p: 0.0,
            toe_off: 0.61,
            bounce_m: 0.026,
            impact: 4.0,
        },
        Terrain::SA => TerrainGait {
            terrain: t,
            thigh: Fourier::through(&[
                (0.0, 54.0),
                (20.0, 40.0),
                (45.0, 14.0),
                (62.0, 1.0),
                (75.0, 26.0),
                (88.0, 58.0),
                (95.0, 58.0),
            ]),
            pelvis_tilt: tilt(10.0, 2.0),
            stride_factor: 1.02,
            stride_cv: 0.02,
            hs_jitter: 0.035,
            irregular_p: 0.03,
            toe_off: 0.64,
            bounce_m: 0.034,
            impact: 4.5,
        },
        Terrain::SD => TerrainGait {
            terrain: t,
            thigh: Fourier::through(&[
                (0.0, 12.0),
                (22.0, 4.0),
                (45.0, -5.0),
                (60.0, 4.0),
                (75.0, 24.0),
                (88.0, 21.0),
            ]),
            pelvis_tilt: tilt(3.0, 2.0),
            stride_factor: 0.87,
            stride_cv: 0.12,
            hs_jitter: 0.04,
            irregular_p: 0.20,
            toe_off: 0.60,
            bounce_m: 0.030,
            impact: 6.0,
        },
        Terrain::SLA => TerrainGait {
            terrain: t,
            thigh: Fourier::through(&[
                (0.0, 38.0),
                (20.0, 28.0),
                (42.0, 6.0),
                (60.0, -17.0),
                (72.0, 5.0),
                (88.0, 43.0),
            ]),
            pelvis_tilt: tilt(9.0, 2.0),
            stride_factor: 1.04,
            stride_cv: 0.004,
            hs_jitter: 0.024,
            irregular_p: 0.0,
            toe_off: 0.63,
            bounce_m: 0.040,
            impact: 5.0,
        },
        Terrain::SLD => TerrainGait {
            terrain: t,
            thigh: Fourier::through(&[
                (0.0, 16.0),
                (25.0, 7.0),
                (50.0, -7.0),
                (62.0, -11.0),
                (75.0, 4.0),
                (90.0, 19.0),
            ]),
            pelvis_tilt: tilt(3.0, 2.0),
            stride_factor: 0.95,
            stride_cv: 0.004,
            hs_jitter: 0.042,
            irregular_p: 0.0,
            toe_off: 0.60,
            bounce_m: 0.034,
            impact: 6.5,
        },
        Terrain::ST => TerrainGait {
            terrain: t,
            thigh: Fourier {
                a0: 2.0,
                a: vec![0.0; HARMONICS],
                b: vec![0.0; HARMONICS],
            },
            pelvis_tilt: tilt(5.0, 0.0),
            stride_factor: 1.0,
            stride_cv: 0.0,
            hs_jitter: 0.0,
            irregular_p: 0.0,
            toe_off: 0.6,
            bounce_m: 0.0,
            impact: 0.0,
        },
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn curves_pass_near_their_key_points_and_have_published_ranges() {
        let lw = terrain_gait(Terrain::LW);
        let (v0, _, _) = lw.thigh.eval(0.0);
        assert!((v0 - 24.0).abs() < 2.5, "LW thigh at HS {v0}");
        assert!((lw.thigh.range() - 44.0).abs() < 5.0);
        let sa = terrain_gait(Terrain::SA);
        assert!(sa.thigh.range() > 50.0);
        let sd = terrain_gait(Terrain::SD);
        assert!(sd.thigh.range() < 32.0);
    }

    #[test]
    fn derivatives_match_finite_differences() {
        let f = terrain_gait(Terrain::SA).thigh;
        let h = 1e-5;
        for phi in [0.1, 0.37, 0.8] {
            let (_, d1, d2) = f.eval(phi);
            let fd1 = (f.eval(phi + h).0 - f.eval(phi - h).0) / (2.0 * h);
            let fd2 = (f.eval(phi + h).1 - f.eval(phi - h).1) / (2.0 * h);
            assert!((d1 - fd1).abs() < 1e-3 * d1.abs().max(1.0));
            assert!((d2 - fd2).abs() < 1e-3 * d2.abs().max(1.0));
        }
    }
}
