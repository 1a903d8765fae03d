//! The labeller's calibration: fitted on labelled recordings of a device type, or shipped per
//! layout and rate.

use super::detect::{anchors, impacts, intervals, snap_to, BoutRules};
use super::dsp::{index_of, median, nearest};
use super::evaluate::{missed_plus_extra, truth_strikes};
use super::terrain::{stride_features, TerrainClass};
use super::{default_max_stride_change, Session, MATCH_TOL_S, STRIDE_S};
use crate::CloudError;
use exo_gait::recording::Recording;
use exo_schemas::{layout, Terrain};
use serde::{Deserialize, Serialize};

/// The simulated walking the shipped calibrations are fitted on: `exo_sim::simulate_sessions`
/// with this seed, subjects and minutes per subject, then [`Calibration::fit`].
pub const SHIPPED_CALIBRATION_SOURCE: (u64, usize, f64) = (424_242, 6, 10.0);

/// The calibrations that ship: (layout, rate in Hz, JSON).
pub const SHIPPED_CALIBRATIONS: [(&str, f64, &str); 2] = [
    (
        "hipexo10",
        100.0,
        include_str!("../../calibrations/hipexo10-100hz.json"),
    ),
    (
        "paper21",
        100.0,
        include_str!("../../calibrations/paper21-100hz.json"),
    ),
];

/// Snapping the heel strike to an IMU impact.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Snap {
    /// The channel name.
    pub channel: String,
    /// +1: a maximum, −1: a minimum of the band-passed channel.
    pub sign: f64,
    /// Search window around the anchor estimate, s.
    pub window_s: f64,
    /// Heel strike − impact extremum, s.
    pub offset_s: f64,
}

/// A fitted labeller.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Calibration {
    /// Layout id.
    pub layout: String,
    /// +1: anchors are maxima of the joint angle, −1: minima.
    pub anchor_sign: f64,
    /// Heel strike − anchor, as a fraction of the interval from the anchor to the next one.
    pub anchor_offset_frac: f64,
    /// The same per terrain (where the fitting data had enough strides of it).
    pub anchor_offset_frac_by_terrain: Vec<(Terrain, f64)>,
    /// Optional snap to an IMU impact.
    pub snap: Option<Snap>,
    /// How walking bouts open and close in the data it was fitted on.
    #[serde(default)]
    pub bouts: BoutRules,
    /// A stride whose duration differs from the median of its neighbours (up to
    /// [`CONSISTENCY_NEIGHBOURS`] walking strides on each side) by more than this fraction is
    /// left unlabelled: a missed or extra heel strike makes a stride about twice or half as long
    /// as those around it, and its whole phase would be wrong. `null` keeps every stride.
    #[serde(default = "default_max_stride_change")]
    pub max_stride_change: Option<f64>,
    /// Feature standardisation: means.
    pub feature_mean: Vec<f64>,
    /// Feature standardisation: SDs.
    pub feature_sd: Vec<f64>,
    /// Terrain classes.
    pub classes: Vec<TerrainClass>,
    /// What it was fitted on.
    pub fitted_on: Vec<String>,
    /// Median |timing error| on the fitting data, ms.
    pub fit_median_abs_ms: f64,
}

impl Calibration {
    /// Fits the labeller on labelled recordings (reference heel strikes and terrain).
    #[tracing::instrument(skip(recs))]
    pub fn fit(recs: &[Recording], what: &str) -> Result<Calibration, CloudError> {
        // Each anchor sign fitted in full; the sign and bout rule that miss and add fewest heel
        // strikes on the fitting data win (one labelling pass per sign, each rule applied to
        // its output; ties keep maxima and no rule).
        let mut best: Option<(f64, Calibration)> = None;
        for sign in [1.0, -1.0] {
            let Some(cal) = Calibration::fit_signed(recs, what, sign)? else {
                continue;
            };
            let raw = recs
                .iter()
                .map(|r| cal.strikes(&Session::of(r)?))
                .collect::<Result<Vec<_>, CloudError>>()?;
            for rules in BoutRules::ALL {
                let det: Vec<[Vec<f64>; 2]> = raw
                    .iter()
                    .map(|hs| {
                        let mut hs = hs.clone();
                        rules.apply(&mut hs);
                        hs
                    })
                    .collect();
                let q = missed_plus_extra(recs, &det);
                if best.as_ref().is_none_or(|b| q < b.0 - 1e-9) {
                    best = Some((
                        q,
                        Calibration {
                            bouts: rules,
                            ..cal.clone()
                        },
                    ));
                }
            }
        }
        best.map(|b| b.1).ok_or_else(|| CloudError::Config {
            field: "calibration data".into(),
            reason: "no heel strike near any joint-angle extremum".into(),
        })
    }

    /// The labeller with anchors of one sign (+1 maxima, −1 minima of the joint angle), or
    /// `None` when no heel strike lies near an extremum of that sign.
    fn fit_signed(
        recs: &[Recording],
        what: &str,
        anchor_sign: f64,
    ) -> Result<Option<Calibration>, CloudError> {
        let first = recs.first().ok_or_else(|| CloudError::Config {
            field: "calibration data".into(),
            reason: "no labelled recordings".into(),
        })?;
        let l = layout(first.layout)?;
        let truth = |r: &Recording, leg: usize| -> Vec<f64> {
            truth_strikes(r, leg).into_iter().map(|x| x.0).collect()
        };
        // Offsets to the nearest anchor as fractions of its interval.
        let offsets = |sign: f64| -> Result<Vec<(f64, f64, Terrain)>, CloudError> {
            let mut d = Vec::new();
            for r in recs {
                let s = Session::of(r)?;
                for leg in 0..2 {
                    let a = anchors(&s, leg, sign)?;
                    let iv = intervals(&a);
                    for t in truth(r, leg) {
                        let k = a.partition_point(|x| *x < t);
                        let near = [k.checked_sub(1), Some(k)]
                            .into_iter()
                            .flatten()
                            .filter(|i| *i < a.len())
                            .min_by(|x, y| (a[*x] - t).abs().total_cmp(&(a[*y] - t).abs()));
                        if let Some(i) = near.filter(|i| (a[*i] - t).abs() < 0.6 * iv[*i]) {
                            let iv = iv[i].clamp(STRIDE_S.0, STRIDE_S.1);
                            d.push(((t - a[i]) / iv, iv, r.labels.terrain[index_of(&r.t_s, t)]));
                        }
                    }
                }
            }
            Ok(d)
        };
        let d = offsets(anchor_sign)?;
        if d.is_empty() {
            return Ok(None);
        }
        let anchor_offset_frac = median(&mut d.iter().map(|x| x.0).collect::<Vec<_>>());
        let mut by_terrain = Vec::new();
        for t in Terrain::ALL {
            let mut v: Vec<f64> = d.iter().filter(|x| x.2 == t).map(|x| x.0).collect();
            if v.len() >= 20 {
                by_terrain.push((t, median(&mut v)));
            }
        }
        let frac_of = |t: Terrain| {
            by_terrain
                .iter()
                .find(|x| x.0 == t)
                .map_or(anchor_offset_frac, |x| x.1)
        };
        let base: Vec<f64> = d.iter().map(|(f, iv, t)| (f - frac_of(*t)) * iv).collect();
        let spread = median(&mut base.iter().map(|x| x.abs()).collect::<Vec<_>>());
        let mut cal = Calibration {
            layout: l.id.into(),
            anchor_sign,
            anchor_offset_frac,
            anchor_offset_frac_by_terrain: by_terrain.clone(),
            snap: None,
            bouts: BoutRules::default(),
            max_stride_change: default_max_stride_change(),
            feature_mean: vec![],
            feature_sd: vec![],
            classes: vec![],
            fitted_on: vec![what.to_string()],
            fit_median_abs_ms: spread * 1e3,
        };
        // Snap candidates: each accelerometer and gyroscope channel, both signs, a few window
        // widths; scored by the mean of |error| capped at the matching tolerance, so that a
        // snap that times most strikes well but moves some far away loses.
        let capped = |d: &[f64], off: f64| -> f64 {
            d.iter()
                .map(|x| (x - off).abs().min(MATCH_TOL_S))
                .sum::<f64>()
                / d.len().max(1) as f64
        };
        let mut best_loss = capped(&base, 0.0);
        let imu = l
            .channels
            .iter()
            .filter(|c| c.name.contains("acc") || c.name.contains("gyro"));
        // The anchor estimates with the reference terrain, once per recording and leg.
        let mut est = Vec::with_capacity(recs.len());
        for r in recs {
            let s = Session::of(r)?;
            let ter: Vec<Option<Terrain>> = r.labels.terrain.iter().map(|t| Some(*t)).collect();
            est.push([
                cal.estimates(&s, 0, Some(&ter))?,
                cal.estimates(&s, 1, Some(&ter))?,
            ]);
        }
        for ch in imu {
            for sign in [1.0, -1.0] {
                let mut hits = Vec::with_capacity(recs.len());
                for r in recs {
                    hits.push(impacts(&Session::of(r)?, &ch.name, sign).unwrap_or_default());
                }
                for window_s in [0.08, 0.12, 0.16, 0.2] {
                    let mut d = Vec::new();
                    let probe = Snap {
                        channel: ch.name.to_string(),
                        sign,
                        window_s,
                        offset_s: 0.0,
                    };
                    for ((r, e), h) in recs.iter().zip(&est).zip(&hits) {
                        for (leg, e) in e.iter().enumerate() {
                            let sn = snap_to(h, &[e], &probe);
                            for t in truth(r, leg) {
                                if let Some(n) = nearest(&sn, t).filter(|n| (n - t).abs() < 0.4) {
                                    d.push(t - n);
                                }
                            }
                        }
                    }
                    let off = median(&mut d);
                    let mut dev: Vec<f64> = d.iter().map(|x| (x - off).abs()).collect();
                    let sp = median(&mut dev);
                    let loss = capped(&d, off);
                    // Adopt a snap only if it clearly beats the current choice.
                    if loss.is_finite() && loss < best_loss * 0.8 {
                        best_loss = loss;
                        cal.fit_median_abs_ms = sp * 1e3;
                        cal.snap = Some(Snap {
                            offset_s: off,
                            ..probe
                        });
                    }
                }
            }
        }
        // The terrain classifier on the reference strides.
        let mut feats: Vec<(Terrain, Vec<f64>)> = Vec::new();
        for r in recs {
            let s = Session::of(r)?;
            let hs = truth(r, 0);
            for w in hs.windows(2) {
                if !(STRIDE_S.0..=STRIDE_S.1).contains(&(w[1] - w[0])) {
                    continue;
                }
                let (a, b) = (index_of(&r.t_s, w[0]), index_of(&r.t_s, w[1]));
                let mut counts = [0usize; 6];
                for t in &r.labels.terrain[a..b] {
                    counts[t.index()] += 1;
                }
                let k = (0..6).max_by_key(|k| counts[*k]).expect("six");
                let terr = Terrain::ALL[k];
                if terr != Terrain::ST {
                    feats.push((terr, stride_features(&s, a, b)?));
                }
            }
        }
        cal.fit_classifier(&feats);
        Ok(Some(cal))
    }

    /// The calibration shipped for a layout at a rate: fitted on simulated walking of that
    /// layout ([`SHIPPED_CALIBRATION_SOURCE`]), the default for devices that have no labelled lab
    /// recordings yet. The cloud never simulates: these are files in `cloud/calibrations/`,
    /// regenerated and checked by `tests/tests/calibrations.rs`. Another layout or rate is a
    /// configuration error that says how to fit one.
    pub fn shipped(layout_id: &str, rate_hz: f64) -> Result<Calibration, CloudError> {
        let Some((_, _, text)) = SHIPPED_CALIBRATIONS
            .iter()
            .find(|(l, r, _)| *l == layout_id && (*r - rate_hz).abs() < 1e-9)
        else {
            return Err(CloudError::Config {
                field: "label_calibration".into(),
                reason: format!(
                    "no calibration ships for layout {layout_id} at {rate_hz} Hz (shipped: {}): fit \
                     one on labelled recordings of the device, `exo-cloud labels calibrate --data \
                     DIR --subjects … --out cal.json`, and configure it",
                    SHIPPED_CALIBRATIONS
                        .iter()
                        .map(|(l, r, _)| format!("{l} at {r} Hz"))
                        .collect::<Vec<_>>()
                        .join(", ")
                ),
            });
        };
        serde_json::from_str(text).map_err(|e| CloudError::Config {
            field: "label_calibration".into(),
            reason: format!("the shipped calibration of {layout_id} at {rate_hz} Hz: {e}"),
        })
    }

    /// Reads a calibration file.
    pub fn read(path: &std::path::Path) -> Result<Calibration, CloudError> {
        let t = std::fs::read_to_string(path).map_err(CloudError::io(path))?;
        serde_json::from_str(&t).map_err(|e| CloudError::format(path, e))
    }
}
