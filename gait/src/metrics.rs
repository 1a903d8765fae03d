//! Accuracy figures shared by the demo, the tests, the benchmarks and the cloud's labeller.

/// Circular phase error in cycles, in [-0.5, 0.5).
pub fn circ_err(est: f64, truth: f64) -> f64 {
    (est - truth + 0.5).rem_euclid(1.0) - 0.5
}

/// Root mean square of circular errors, in % of the gait cycle.
pub fn phase_rmse_pct(pairs: impl IntoIterator<Item = (f64, f64)>) -> f64 {
    let (mut s, mut n) = (0.0, 0usize);
    for (e, t) in pairs {
        let d = circ_err(e, t);
        s += d * d;
        n += 1;
    }
    if n == 0 {
        f64::NAN
    } else {
        100.0 * (s / n as f64).sqrt()
    }
}

/// Matching of detected events against true ones.
#[derive(Debug, Clone, Copy, serde::Serialize)]
pub struct EventMatch {
    /// True events.
    pub truth: usize,
    /// Detected events.
    pub detected: usize,
    /// True events with a detection within the tolerance.
    pub hits: usize,
    /// Detections matching no true event.
    pub extra: usize,
    /// Median |timing error| of the hits, ms.
    pub median_abs_ms: f64,
    /// Mean signed timing error of the hits (detected − true), ms.
    pub mean_signed_ms: f64,
}

/// Greedy nearest matching within `tol_s` (both lists sorted).
pub fn match_events(truth: &[f64], detected: &[f64], tol_s: f64) -> EventMatch {
    let mut used = vec![false; detected.len()];
    let mut errs = Vec::new();
    for &t in truth {
        let k = detected.partition_point(|d| *d < t - tol_s);
        let mut best: Option<usize> = None;
        for (j, d) in detected.iter().enumerate().skip(k) {
            if *d > t + tol_s {
                break;
            }
            if !used[j]
                && best
                    .map(|b| (d - t).abs() < (detected[b] - t).abs())
                    .unwrap_or(true)
            {
                best = Some(j);
            }
        }
        if let Some(j) = best {
            used[j] = true;
            errs.push(detected[j] - t);
        }
    }
    let hits = errs.len();
    let mut abs: Vec<f64> = errs.iter().map(|e| e.abs() * 1e3).collect();
    abs.sort_by(|a, b| a.partial_cmp(b).expect("finite"));
    EventMatch {
        truth: truth.len(),
        detected: detected.len(),
        hits,
        extra: used.iter().filter(|u| !**u).count(),
        median_abs_ms: abs.get(abs.len() / 2).copied().unwrap_or(f64::NAN),
        mean_signed_ms: if hits == 0 {
            f64::NAN
        } else {
            errs.iter().sum::<f64>() / hits as f64 * 1e3
        },
    }
}

/// Percentile (0–100) of a sample, by nearest rank.
pub fn percentile(v: &mut [f64], p: f64) -> f64 {
    if v.is_empty() {
        return f64::NAN;
    }
    v.sort_by(|a, b| a.partial_cmp(b).expect("finite"));
    let k = ((p / 100.0) * (v.len() - 1) as f64).round() as usize;
    v[k.min(v.len() - 1)]
}

/// Pearson correlation.
pub fn pearson(a: &[f64], b: &[f64]) -> f64 {
    let n = a.len().min(b.len()) as f64;
    let (ma, mb) = (a.iter().sum::<f64>() / n, b.iter().sum::<f64>() / n);
    let (mut sab, mut saa, mut sbb) = (0.0, 0.0, 0.0);
    for (x, y) in a.iter().zip(b) {
        sab += (x - ma) * (y - mb);
        saa += (x - ma).powi(2);
        sbb += (y - mb).powi(2);
    }
    sab / (saa * sbb).sqrt()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn circular_error_wraps() {
        assert!((circ_err(0.99, 0.01) + 0.02).abs() < 1e-12);
        assert!((phase_rmse_pct([(0.99, 0.01)]) - 2.0).abs() < 1e-9);
    }

    #[test]
    fn events_match_within_tolerance() {
        let m = match_events(&[1.0, 2.0, 3.0], &[1.01, 2.2, 2.98, 4.0], 0.1);
        assert_eq!((m.hits, m.extra), (2, 2));
        assert!((m.median_abs_ms - 20.0).abs() < 1e-6);
    }
}
