//! Per-terrain gait statistics of `hipexo10` recordings, real or simulated, computed the
//! same way for both (the simulator-realism report).
//!
//! Over strides (reference-leg heel strike to heel strike) that lie wholly on one terrain:
//! stride duration mean; its coefficient of variation within a recording (median over
//! recordings with ≥ 3 such strides); left hip angle range within a stride (median);
//! RMSE of time-based estimation with oracle heel strikes (phase = time since the last true
//! heel strike ÷ previous stride duration, clipped at 100 %, circular error); pelvis vertical
//! acceleration (`pelvis_acc_y`, each stride's mean removed) RMS and its dominant frequency.

use crate::import::wraps;
use exo_gait::recording::Recording;
use exo_schemas::{layout, Terrain};
use std::collections::BTreeMap;

/// Statistics of one terrain.
#[derive(Debug, Clone, Default, serde::Serialize)]
pub struct TerrainStats {
    /// Strides wholly on the terrain.
    pub strides: usize,
    /// Mean stride duration, s.
    pub stride_s: f64,
    /// Median within-recording stride CV.
    pub stride_cv: f64,
    /// Median hip range within a stride, degrees.
    pub hip_range_deg: f64,
    /// Oracle time-based RMSE, % of the gait cycle.
    pub oracle_tbe_rmse_pct: f64,
    /// Pelvis vertical acceleration RMS (per-stride mean removed), m/s².
    pub pelvis_vacc_rms: f64,
    /// Its dominant frequency, Hz.
    pub pelvis_vacc_peak_hz: f64,
}

/// Circular phase difference in cycles, in [-0.5, 0.5).
pub fn circ_diff(a: f64, b: f64) -> f64 {
    (a - b + 0.5).rem_euclid(1.0) - 0.5
}

fn median(v: &mut [f64]) -> f64 {
    if v.is_empty() {
        return f64::NAN;
    }
    v.sort_by(|a, b| a.partial_cmp(b).expect("finite"));
    let m = v.len() / 2;
    if v.len() % 2 == 1 {
        v[m]
    } else {
        0.5 * (v[m - 1] + v[m])
    }
}

#[derive(Default)]
struct Acc {
    durs: Vec<f64>,
    cvs: Vec<f64>,
    ranges: Vec<f64>,
    se: f64,
    se_n: usize,
    vacc2: f64,
    vacc_n: usize,
    spectrum: Vec<f64>,
    spec_rate: f64,
}

const NFFT: usize = 4096;

fn add_spectrum(acc: &mut Acc, x: &[f64], rate: f64) {
    if x.len() < 64 {
        return;
    }
    let n = x.len().min(NFFT);
    let x = &x[..n];
    if acc.spectrum.is_empty() {
        acc.spectrum = vec![0.0; NFFT / 2];
        acc.spec_rate = rate;
    }
    if acc.spec_rate != rate {
        return;
    }
    let mean = x.iter().sum::<f64>() / n as f64;
    // Hann-windowed periodogram on the bins 0.3–6 Hz (direct DFT: only these bins are needed).
    let k_lo = (0.3 * NFFT as f64 / rate).floor() as usize;
    let k_hi = ((6.0 * NFFT as f64 / rate).ceil() as usize).min(NFFT / 2 - 1);
    for k in k_lo..=k_hi {
        let w = std::f64::consts::TAU * k as f64 / NFFT as f64;
        let (mut re, mut im) = (0.0, 0.0);
        for (i, v) in x.iter().enumerate() {
            let hann = 0.5 - 0.5 * (std::f64::consts::TAU * i as f64 / (n - 1) as f64).cos();
            let (s, c) = (w * i as f64).sin_cos();
            re += (v - mean) * hann * c;
            im -= (v - mean) * hann * s;
        }
        acc.spectrum[k] += re * re + im * im;
    }
}

/// Statistics per terrain over `recs` (layout hipexo10).
pub fn terrain_stats(recs: &[Recording]) -> BTreeMap<Terrain, TerrainStats> {
    let l = layout("hipexo10").expect("known");
    let hip = l.index_of("hip_l_pos_rad").expect("channel");
    let vacc = l.index_of("pelvis_acc_y").expect("channel");
    let mut accs: BTreeMap<Terrain, Acc> = BTreeMap::new();
    for rec in recs {
        let ph = &rec.labels.phase;
        let hs = wraps(ph);
        let rate = rec.rate_hz;
        let mut per_rec: BTreeMap<Terrain, Vec<f64>> = BTreeMap::new();
        // Runs of consecutive qualifying strides on one terrain, for the spectrum.
        let mut run: Vec<f64> = Vec::new();
        let mut run_terrain: Option<Terrain> = None;
        for k in 0..hs.len().saturating_sub(1) {
            let (a, b) = (hs[k], hs[k + 1]);
            let dur = (b - a) as f64 / rate;
            let t0 = rec.labels.terrain[a];
            let whole = t0 != Terrain::ST
                && rec.labels.terrain[a..b].iter().all(|t| *t == t0)
                && (0.4..3.0).contains(&dur);
            if !whole {
                if let Some(t) = run_terrain.take() {
                    let acc = accs.entry(t).or_default();
                    add_spectrum(acc, &run, rate);
                }
                run.clear();
                continue;
            }
            let acc = accs.entry(t0).or_default();
            acc.durs.push(dur);
            per_rec.entry(t0).or_default().push(dur);
            let h = &rec.channels[hip][a..b];
            let (mx, mn) = h
                .iter()
                .fold((f32::MIN, f32::MAX), |(mx, mn), v| (mx.max(*v), mn.min(*v)));
            acc.ranges.push(((mx - mn) as f64).to_degrees());
            if k > 0 {
                let prev = (hs[k] - hs[k - 1]) as f64;
                for (i, p) in ph.iter().enumerate().take(b).skip(a) {
                    let est = ((i - a) as f64 / prev).min(1.0);
                    let e = circ_diff(est, *p as f64);
                    acc.se += e * e;
                    acc.se_n += 1;
                }
            }
            let v = &rec.channels[vacc][a..b];
            let mean = v.iter().map(|x| *x as f64).sum::<f64>() / v.len() as f64;
            for x in v {
                let d = *x as f64 - mean;
                acc.vacc2 += d * d;
                acc.vacc_n += 1;
            }
            if run_terrain != Some(t0) {
                if let Some(t) = run_terrain {
                    let acc = accs.entry(t).or_default();
                    add_spectrum(acc, &run, rate);
                }
                run.clear();
                run_terrain = Some(t0);
            }
            run.extend(v.iter().map(|x| *x as f64 - mean));
        }
        if let Some(t) = run_terrain {
            let acc = accs.entry(t).or_default();
            add_spectrum(acc, &run, rate);
        }
        for (t, durs) in per_rec {
            if durs.len() >= 3 {
                let m = durs.iter().sum::<f64>() / durs.len() as f64;
                let sd = (durs.iter().map(|d| (d - m).powi(2)).sum::<f64>()
                    / (durs.len() - 1) as f64)
                    .sqrt();
                accs.entry(t).or_default().cvs.push(sd / m);
            }
        }
    }
    accs.into_iter()
        .map(|(t, mut a)| {
            let peak = if a.spectrum.is_empty() {
                f64::NAN
            } else {
                let k_lo = (0.5 * NFFT as f64 / a.spec_rate).floor() as usize;
                let k_hi = (5.0 * NFFT as f64 / a.spec_rate).ceil() as usize;
                let mut best = k_lo;
                for k in k_lo..=k_hi.min(a.spectrum.len() - 1) {
                    if a.spectrum[k] > a.spectrum[best] {
                        best = k;
                    }
                }
                best as f64 * a.spec_rate / NFFT as f64
            };
            let s = TerrainStats {
                strides: a.durs.len(),
                stride_s: a.durs.iter().sum::<f64>() / a.durs.len().max(1) as f64,
                stride_cv: median(&mut a.cvs),
                hip_range_deg: median(&mut a.ranges),
                oracle_tbe_rmse_pct: 100.0 * (a.se / a.se_n.max(1) as f64).sqrt(),
                pelvis_vacc_rms: (a.vacc2 / a.vacc_n.max(1) as f64).sqrt(),
                pelvis_vacc_peak_hz: peak,
            };
            (t, s)
        })
        .collect()
}

/// Terrains of the report, in the order of the dataset README.
pub const REPORT_TERRAINS: [Terrain; 5] = [
    Terrain::LW,
    Terrain::SLA,
    Terrain::SLD,
    Terrain::SA,
    Terrain::SD,
];

/// Relative tolerance of the acceptance (±35 %).
pub const TOLERANCE: f64 = 0.35;

/// One compared figure.
#[derive(Debug, Clone, serde::Serialize)]
pub struct Figure {
    /// Terrain code.
    pub terrain: &'static str,
    /// Figure name.
    pub name: &'static str,
    /// Real value.
    pub real: f64,
    /// Simulated value.
    pub sim: f64,
    /// sim / real.
    pub ratio: f64,
    /// Part of the acceptance (the first five figures).
    pub gated: bool,
    /// Within ±35 %.
    pub ok: bool,
}

/// Compares simulated with real statistics; returns the figures and whether the acceptance
/// holds (gated figures within ±35 % and stair descent the worst oracle time-based error).
pub fn compare(
    real: &BTreeMap<Terrain, TerrainStats>,
    sim: &BTreeMap<Terrain, TerrainStats>,
) -> (Vec<Figure>, bool) {
    let mut out = Vec::new();
    let empty = TerrainStats::default();
    for t in REPORT_TERRAINS {
        let (r, s) = (
            real.get(&t).unwrap_or(&empty),
            sim.get(&t).unwrap_or(&empty),
        );
        let rows: [(&'static str, f64, f64, bool); 7] = [
            ("strides", r.strides as f64, s.strides as f64, true),
            ("stride_s", r.stride_s, s.stride_s, true),
            ("stride_cv", r.stride_cv, s.stride_cv, true),
            ("hip_range_deg", r.hip_range_deg, s.hip_range_deg, true),
            (
                "oracle_tbe_rmse_pct",
                r.oracle_tbe_rmse_pct,
                s.oracle_tbe_rmse_pct,
                true,
            ),
            (
                "pelvis_vacc_rms",
                r.pelvis_vacc_rms,
                s.pelvis_vacc_rms,
                false,
            ),
            (
                "pelvis_vacc_peak_hz",
                r.pelvis_vacc_peak_hz,
                s.pelvis_vacc_peak_hz,
                false,
            ),
        ];
        for (name, rv, sv, gated) in rows {
            let ratio = sv / rv;
            out.push(Figure {
                terrain: t.code(),
                name,
                real: rv,
                sim: sv,
                ratio,
                gated,
                ok: ratio.is_finite() && (ratio - 1.0).abs() <= TOLERANCE,
            });
        }
    }
    let tbe = |m: &BTreeMap<Terrain, TerrainStats>, t| {
        m.get(&t).map(|s| s.oracle_tbe_rmse_pct).unwrap_or(f64::NAN)
    };
    let sd_worst = REPORT_TERRAINS
        .iter()
        .filter(|t| **t != Terrain::SD)
        .all(|t| tbe(sim, Terrain::SD) > 1.5 * tbe(sim, *t));
    let pass = out.iter().filter(|f| f.gated).all(|f| f.ok) && sd_worst;
    (out, pass)
}

/// The comparison as a Markdown table.
pub fn markdown_table(figs: &[Figure]) -> String {
    let mut s = String::from(
        "| terrain | figure | real | simulated | sim/real | within ±35 % |\n|---|---|---|---|---|---|\n",
    );
    for f in figs {
        let fmtv = |v: f64| {
            if f.name == "strides" {
                format!("{v:.0}")
            } else {
                format!("{v:.3}")
            }
        };
        s += &format!(
            "| {} | {}{} | {} | {} | {:.2} | {} |\n",
            f.terrain,
            f.name,
            if f.gated { "" } else { " (reported)" },
            fmtv(f.real),
            fmtv(f.sim),
            f.ratio,
            if f.ok { "yes" } else { "**no**" }
        );
    }
    s
}
