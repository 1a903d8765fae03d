//! The labeller's signal processing: zero-phase Butterworth filters, peak picking with
//! prominence and sub-sample refinement, and the small helpers on sorted time axes.

/// The anchors' low-pass corner, Hz.
const LOWPASS_HZ: f64 = 6.0;
/// The impact band, Hz.
const BAND_HZ: (f64, f64) = (3.0, 20.0);

/// f32 → f64 with NaNs replaced by the last finite value (the filter needs a finite signal).
pub(super) fn clean(x: &[f32]) -> Vec<f64> {
    let first = x.iter().find(|v| v.is_finite()).copied().unwrap_or(0.0) as f64;
    let mut last = first;
    x.iter()
        .map(|v| {
            if v.is_finite() {
                last = *v as f64;
            }
            last
        })
        .collect()
}

/// A 2nd-order Butterworth section (RBJ cookbook coefficients, Q = 1/√2).
#[derive(Clone, Copy)]
struct Biquad {
    b: [f64; 3],
    a: [f64; 2],
}

impl Biquad {
    fn new(fc: f64, fs: f64, high: bool) -> Biquad {
        let w0 = 2.0 * std::f64::consts::PI * (fc / fs).min(0.49);
        let (c, s) = (w0.cos(), w0.sin());
        let alpha = s / (2.0 * std::f64::consts::FRAC_1_SQRT_2);
        let a0 = 1.0 + alpha;
        let b = if high {
            [(1.0 + c) / 2.0, -(1.0 + c), (1.0 + c) / 2.0]
        } else {
            [(1.0 - c) / 2.0, 1.0 - c, (1.0 - c) / 2.0]
        };
        Biquad {
            b: b.map(|v| v / a0),
            a: [-2.0 * c / a0, (1.0 - alpha) / a0],
        }
    }

    fn run(&self, x: &[f64]) -> Vec<f64> {
        // Start from the steady state of a constant input x[0].
        let dc = (self.b[0] + self.b[1] + self.b[2]) / (1.0 + self.a[0] + self.a[1]);
        let y0 = if dc.is_finite() { dc * x[0] } else { 0.0 };
        let (mut x1, mut x2, mut y1, mut y2) = (x[0], x[0], y0, y0);
        x.iter()
            .map(|&v| {
                let y = self.b[0] * v + self.b[1] * x1 + self.b[2] * x2
                    - self.a[0] * y1
                    - self.a[1] * y2;
                x2 = x1;
                x1 = v;
                y2 = y1;
                y1 = y;
                y
            })
            .collect()
    }
}

/// Zero-phase filtering (forward, then backward) with odd reflection padding at both ends.
fn filtfilt(sections: &[Biquad], x: &[f64]) -> Vec<f64> {
    let n = x.len();
    if n < 4 {
        return x.to_vec();
    }
    let pad = (n - 1).min(60);
    let mut ext = Vec::with_capacity(n + 2 * pad);
    for i in (1..=pad).rev() {
        ext.push(2.0 * x[0] - x[i]);
    }
    ext.extend_from_slice(x);
    for i in 1..=pad {
        ext.push(2.0 * x[n - 1] - x[n - 1 - i]);
    }
    let mut y = ext;
    for s in sections {
        y = s.run(&y);
    }
    y.reverse();
    for s in sections {
        y = s.run(&y);
    }
    y.reverse();
    y[pad..pad + n].to_vec()
}

pub(super) fn lowpass(x: &[f64], fs: f64) -> Vec<f64> {
    filtfilt(&[Biquad::new(LOWPASS_HZ, fs, false)], x)
}

pub(super) fn bandpass(x: &[f64], fs: f64) -> Vec<f64> {
    filtfilt(
        &[
            Biquad::new(BAND_HZ.0, fs, true),
            Biquad::new(BAND_HZ.1, fs, false),
        ],
        x,
    )
}

/// Extrema of `sign · x` at least `min_dist` samples apart with at least `min_prom`
/// prominence, as fractional sample indices (parabolic refinement), ascending.
pub(super) fn peaks(x: &[f64], sign: f64, min_dist: usize, min_prom: f64) -> Vec<(f64, f64)> {
    let y: Vec<f64> = x.iter().map(|v| v * sign).collect();
    let n = y.len();
    let mut cand: Vec<usize> = (1..n.saturating_sub(1))
        .filter(|&i| y[i] > y[i - 1] && y[i] >= y[i + 1])
        .collect();
    // Prominence: the peak over the higher of the two minima down to a higher sample.
    let mut prom = vec![0.0; n];
    cand.retain(|&i| {
        let mut lmin = y[i];
        let mut j = i;
        while j > 0 {
            j -= 1;
            if y[j] > y[i] {
                break;
            }
            lmin = lmin.min(y[j]);
        }
        let mut rmin = y[i];
        let mut k = i;
        while k + 1 < n {
            k += 1;
            if y[k] > y[i] {
                break;
            }
            rmin = rmin.min(y[k]);
        }
        prom[i] = y[i] - lmin.max(rmin);
        prom[i] >= min_prom
    });
    // Distance: keep the highest first (as scipy's find_peaks does).
    let mut by_height = cand.clone();
    by_height.sort_by(|a, b| y[*b].total_cmp(&y[*a]));
    let mut keep: Vec<usize> = Vec::new();
    for i in by_height {
        if keep.iter().all(|k| k.abs_diff(i) >= min_dist) {
            keep.push(i);
        }
    }
    keep.sort_unstable();
    keep.into_iter()
        .map(|i| {
            let (a, b, c) = (y[i - 1], y[i], y[i + 1]);
            let den = a - 2.0 * b + c;
            let d = if den.abs() > 1e-12 {
                0.5 * (a - c) / den
            } else {
                0.0
            };
            (i as f64 + d.clamp(-0.5, 0.5), prom[i])
        })
        .collect()
}

pub(super) fn at(t: &[f64], idx: f64) -> f64 {
    let i = idx.floor().max(0.0) as usize;
    let j = (i + 1).min(t.len() - 1);
    let f = idx - i as f64;
    t[i.min(t.len() - 1)] * (1.0 - f) + t[j] * f
}

pub(super) fn median(v: &mut [f64]) -> f64 {
    if v.is_empty() {
        return f64::NAN;
    }
    v.sort_by(|a, b| a.total_cmp(b));
    v[v.len() / 2]
}

pub(super) fn nearest(sorted: &[f64], t: f64) -> Option<f64> {
    let k = sorted.partition_point(|x| *x < t);
    [k.checked_sub(1), Some(k)]
        .into_iter()
        .flatten()
        .filter_map(|i| sorted.get(i).copied())
        .min_by(|a, b| (a - t).abs().total_cmp(&(b - t).abs()))
}

pub(super) fn index_of(t: &[f64], x: f64) -> usize {
    let k = t.partition_point(|v| *v < x);
    if k == 0 {
        0
    } else if k >= t.len() {
        t.len() - 1
    } else if (t[k] - x).abs() < (x - t[k - 1]).abs() {
        k
    } else {
        k - 1
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_filter_is_zero_phase_and_peaks_are_sub_sample() {
        let fs = 100.0;
        let t: Vec<f64> = (0..1000).map(|i| i as f64 / fs).collect();
        let x: Vec<f64> = t
            .iter()
            .map(|t| (2.0 * std::f64::consts::PI * t + 0.3).sin())
            .collect();
        let y = lowpass(&x, fs);
        let p = peaks(&y, 1.0, 40, 0.1);
        assert_eq!(p.len(), 10);
        // sin(2πt + 0.3) peaks at t = (π/2 − 0.3) / 2π + k.
        let want = (std::f64::consts::FRAC_PI_2 - 0.3) / (2.0 * std::f64::consts::PI);
        for (k, (i, _)) in p.iter().enumerate().skip(1).take(8) {
            let got = i / fs;
            assert!((got - (want + k as f64)).abs() < 2e-3, "peak {k} at {got}");
        }
    }
}
