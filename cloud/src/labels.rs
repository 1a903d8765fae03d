//! Retrospective labels: heel strikes detected offline (non-causal, both legs) from stored raw
//! samples, the gait phase φ and its rate φ' derived from them exactly as the paper defines
//! them (φ = L_n / L, the samples since the last heel strike over the samples of the stride;
//! φ' = 1 / L per sample), and the terrain of each stride.
//!
//! # The detector
//! 1. **Anchors**: the sagittal joint angle of each leg (hip encoder for `hipexo10`, thigh
//!    pitch for `paper21`) is low-passed with a zero-phase 2nd-order Butterworth filter
//!    (6 Hz), and its extrema of the calibrated sign are found (at least 0.4 s apart, a
//!    prominence of at least 0.1 rad), refined to sub-sample time by a parabola.
//! 2. **Heel strike** = anchor + a calibrated fraction of the interval to the next anchor
//!    (non-causal: the stride's own duration); optionally snapped to the nearest
//!    extremum of a band-passed (3–20 Hz) IMU channel within ±`snap_window_s`, plus its own
//!    offset, when calibration found an impact signature that times heel strikes better.
//! 3. A stride is the interval between two heel strikes of a leg lasting 0.4–3.0 s; samples in
//!    longer gaps are labelled standing (φ = 0, φ' = 0, terrain ST), samples before the first
//!    and after the last heel strike are unlabelled (NaN / null).
//! 4. **Terrain** per left stride by a Gaussian naive Bayes classifier over stride features
//!    (duration, range, mean, extremes of both joint angles, mean and SD of each accelerometer
//!    axis, SD of each gyroscope axis), then a majority over the stride and its two neighbours.
//!    `transition` follows the dataset rule (`exo_gait::recording::transition_flags`).
//!
//! # Calibration
//! Which extremum, the offsets, whether and on which channel to snap, and the classifier are
//! fitted on labelled recordings of the same device type ([`Calibration::fit`]): a lab
//! session with reference heel strikes, or simulated walking (what ships per layout:
//! [`Calibration::shipped`]), and stored as JSON beside the store.

use crate::CloudError;
use exo_gait::metrics::{circ_err, match_events, EventMatch};
use exo_gait::recording::Recording;
use exo_schemas::{layout, SensorLayout, Terrain};
use serde::{Deserialize, Serialize};

/// Shortest and longest stride, s.
pub const STRIDE_S: (f64, f64) = (0.4, 3.0);
/// Walking strides on each side whose median duration a stride is checked against
/// ([`Calibration::max_stride_change`]).
pub const CONSISTENCY_NEIGHBOURS: usize = 3;
/// The default of [`Calibration::max_stride_change`]: on the 8 real subjects (each fold's
/// labeller calibrated on its training subjects), ±20 % leaves 86–97 % of the labelled strides
/// and halves the labels' phase RMSE against the reference (e.g. 10.7 → 4.4 % for the worst
/// subject); cadence changes at terrain transitions stay well inside it.
pub const MAX_STRIDE_CHANGE: f64 = 0.2;

fn default_max_stride_change() -> Option<f64> {
    Some(MAX_STRIDE_CHANGE)
}
const LOWPASS_HZ: f64 = 6.0;
const BAND_HZ: (f64, f64) = (3.0, 20.0);
const MIN_PROMINENCE_RAD: f64 = 0.1;
const MATCH_TOL_S: f64 = 0.15;
/// Anchors must be at least this fraction as prominent as the session's median anchor.
const RELATIVE_PROMINENCE: f64 = 0.15;

/// The simulated walking the shipped calibrations are fitted on: `exo_sim::simulate_sessions`
/// with this seed, subjects and minutes per subject, then [`Calibration::fit`].
pub const SHIPPED_CALIBRATION_SOURCE: (u64, usize, f64) = (424_242, 6, 10.0);

/// The calibrations that ship: (layout, rate in Hz, JSON).
pub const SHIPPED_CALIBRATIONS: [(&str, f64, &str); 2] = [
    (
        "hipexo10",
        100.0,
        include_str!("../calibrations/hipexo10-100hz.json"),
    ),
    (
        "paper21",
        100.0,
        include_str!("../calibrations/paper21-100hz.json"),
    ),
];

/// The two sagittal joint-angle channels of a layout: (left, right).
pub fn joint_channels(l: &SensorLayout) -> Result<(usize, usize), CloudError> {
    l.joint_channels()
        .map(|[a, b]| (a, b))
        .ok_or_else(|| CloudError::Config {
            field: "layout".into(),
            reason: format!(
                "layout {} lacks its joint angle channels {} and {}",
                l.id, l.joints[0].channel, l.joints[1].channel
            ),
        })
}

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

/// One class of the terrain classifier.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TerrainClass {
    /// The terrain.
    pub terrain: Terrain,
    /// Log prior.
    pub log_prior: f64,
    /// Mean of each standardised feature.
    pub mean: Vec<f64>,
    /// SD of each standardised feature.
    pub sd: Vec<f64>,
}

/// How the labelled data open and close a walking bout, chosen at calibration by whether it
/// misses and adds fewer heel strikes on the fitting data.
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize, Deserialize)]
pub struct BoutRules {
    /// The legs alternate by half a stride: a detection that opens or closes a bout within
    /// [`EDGE_GAP`] strides of the other leg's neighbouring heel strike is the swing out of or
    /// into standing, not a heel strike, and is dropped.
    pub drop_edge_phantoms: bool,
}

/// Largest gap, in strides, between a bout's edge detection and the other leg's neighbouring
/// heel strike for the edge detection to count as a phantom (alternating legs are half a
/// stride apart).
pub const EDGE_GAP: f64 = 0.3;

impl BoutRules {
    /// Every choice, the one that changes nothing first.
    const ALL: [BoutRules; 2] = [
        BoutRules {
            drop_edge_phantoms: false,
        },
        BoutRules {
            drop_edge_phantoms: true,
        },
    ];

    /// Applies the rules to both legs' heel strikes (sorted times, s).
    fn apply(&self, hs: &mut [Vec<f64>; 2]) {
        if !self.drop_edge_phantoms {
            return;
        }
        let mut d: Vec<f64> = hs
            .iter()
            .flat_map(|v| v.windows(2).map(|w| w[1] - w[0]))
            .filter(|d| (STRIDE_S.0..=STRIDE_S.1).contains(d))
            .collect();
        if d.is_empty() {
            return;
        }
        let stride = median(&mut d);
        let mut events: Vec<(f64, usize)> = hs
            .iter()
            .enumerate()
            .flat_map(|(leg, v)| v.iter().map(move |t| (*t, leg)))
            .collect();
        events.sort_by(|a, b| a.0.total_cmp(&b.0));
        // Bouts: the legs alternate every half stride; a gap of more than 1.25 strides is a pause.
        let mut drop: Vec<(f64, usize)> = Vec::new();
        let mut start = 0;
        for k in 1..=events.len() {
            if k < events.len() && events[k].0 - events[k - 1].0 <= 1.25 * stride {
                continue;
            }
            let b = &events[start..k];
            start = k;
            if b.len() < 3 {
                continue;
            }
            let phantom = |e: (f64, usize), n: (f64, usize)| {
                e.1 != n.1 && (e.0 - n.0).abs() < EDGE_GAP * stride
            };
            if phantom(b[0], b[1]) {
                drop.push(b[0]);
            }
            if phantom(b[b.len() - 1], b[b.len() - 2]) {
                drop.push(b[b.len() - 1]);
            }
        }
        for (t, leg) in drop {
            hs[leg].retain(|x| *x != t);
        }
    }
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

/// Raw samples of one session, column-major.
pub struct Session<'a> {
    /// Layout.
    pub layout: &'static SensorLayout,
    /// Sample rate, Hz.
    pub rate_hz: f64,
    /// Time of each sample, s.
    pub t_s: &'a [f64],
    /// One slice per layout channel.
    pub channels: Vec<&'a [f32]>,
}

impl<'a> Session<'a> {
    /// A view of a recording.
    pub fn of(r: &'a Recording) -> Result<Session<'a>, CloudError> {
        Ok(Session {
            layout: layout(r.layout)?,
            rate_hz: r.rate_hz,
            t_s: &r.t_s,
            channels: r.channels.iter().map(|c| c.as_slice()).collect(),
        })
    }

    fn channel(&self, name: &str) -> Option<Vec<f64>> {
        let i = self.layout.index_of(name)?;
        Some(clean(self.channels[i]))
    }
}

/// f32 → f64 with NaNs replaced by the last finite value (the filter needs a finite signal).
fn clean(x: &[f32]) -> Vec<f64> {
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

fn lowpass(x: &[f64], fs: f64) -> Vec<f64> {
    filtfilt(&[Biquad::new(LOWPASS_HZ, fs, false)], x)
}

fn bandpass(x: &[f64], fs: f64) -> Vec<f64> {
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
fn peaks(x: &[f64], sign: f64, min_dist: usize, min_prom: f64) -> Vec<(f64, f64)> {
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

fn at(t: &[f64], idx: f64) -> f64 {
    let i = idx.floor().max(0.0) as usize;
    let j = (i + 1).min(t.len() - 1);
    let f = idx - i as f64;
    t[i.min(t.len() - 1)] * (1.0 - f) + t[j] * f
}

fn median(v: &mut [f64]) -> f64 {
    if v.is_empty() {
        return f64::NAN;
    }
    v.sort_by(|a, b| a.total_cmp(b));
    v[v.len() / 2]
}

/// Heel-strike times of one leg (`leg` 0 = left, 1 = right) with the anchor only.
fn anchors(s: &Session, leg: usize, sign: f64) -> Result<Vec<f64>, CloudError> {
    let (l, r) = joint_channels(s.layout)?;
    let x = clean(s.channels[if leg == 0 { l } else { r }]);
    let xf = lowpass(&x, s.rate_hz);
    let min_dist = (STRIDE_S.0 * s.rate_hz).round() as usize;
    let p = peaks(&xf, sign, min_dist.max(1), MIN_PROMINENCE_RAD);
    // Secondary bumps within a stride: much less prominent than the session's typical peak.
    let typical = median(&mut p.iter().map(|x| x.1).collect::<Vec<_>>());
    Ok(p.into_iter()
        .filter(|x| x.1 >= RELATIVE_PROMINENCE * typical)
        .map(|x| at(s.t_s, x.0))
        .collect())
}

/// The stride each anchor belongs to, s: the interval to the next anchor, or (when that is
/// no stride: the last anchor before a pause or the end) the interval from the previous one,
/// or else the session's median stride.
fn intervals(a: &[f64]) -> Vec<f64> {
    let ok = |d: f64| (STRIDE_S.0..=STRIDE_S.1).contains(&d);
    let mut typical: Vec<f64> = a
        .windows(2)
        .map(|w| w[1] - w[0])
        .filter(|d| ok(*d))
        .collect();
    let typical = if typical.is_empty() {
        1.0
    } else {
        median(&mut typical)
    };
    (0..a.len())
        .map(|k| {
            let next = a.get(k + 1).map(|n| n - a[k]).filter(|d| ok(*d));
            let prev = k.checked_sub(1).map(|j| a[k] - a[j]).filter(|d| ok(*d));
            next.or(prev).unwrap_or(typical)
        })
        .collect()
}

/// Drops the half steps that start and end a walking bout: a heel strike neither of whose
/// intervals to its neighbours is within 0.75–1.4 × the session's median stride.
fn drop_partial_steps(hs: &[f64]) -> Vec<f64> {
    let mut d: Vec<f64> = hs
        .windows(2)
        .map(|w| w[1] - w[0])
        .filter(|d| (STRIDE_S.0..=STRIDE_S.1).contains(d))
        .collect();
    if d.is_empty() {
        return hs.to_vec();
    }
    let typical = median(&mut d);
    let ok = |d: f64| (0.75 * typical..=1.4 * typical).contains(&d);
    (0..hs.len())
        .filter(|&k| {
            let next = hs.get(k + 1).is_some_and(|n| ok(n - hs[k]));
            let prev = k.checked_sub(1).is_some_and(|j| ok(hs[k] - hs[j]));
            next || prev
        })
        .map(|k| hs[k])
        .collect()
}

/// Heel-strike estimates: each anchor plus `frac` of its interval.
fn shifted(a: &[f64], frac: f64) -> Vec<f64> {
    a.iter()
        .zip(intervals(a))
        .map(|(t, d)| t + frac * d.clamp(STRIDE_S.0, STRIDE_S.1))
        .collect()
}

/// An alternative estimate's impact replaces the own one only when this many times stronger
/// (2 keeps the classified terrain's timing unless the impact clearly sits elsewhere; measured
/// on three simulated populations, 1.5–3 all do about as well, 1 is worse).
const ALT_IMPACT_FACTOR: f64 = 2.0;

/// Snaps each heel-strike estimate to the strongest impact of the snap channel within the
/// window around it. `candidates[0]` are the estimates; further lists are alternative
/// estimates of the same strikes (other terrains' offsets), whose windows are searched too,
/// so that a stride of the wrong terrain class is still timed by its impact: an alternative
/// wins when its impact is [`ALT_IMPACT_FACTOR`] times the own window's, or the own window
/// has none.
fn snapped(s: &Session, candidates: &[&[f64]], snap: &Snap) -> Vec<f64> {
    match impacts(s, &snap.channel, snap.sign) {
        Some(times) => snap_to(&times, candidates, snap),
        None => candidates.first().map_or(Vec::new(), |e| e.to_vec()),
    }
}

/// (time, strength) of every extremum of the sign of the band-passed channel; `None` when
/// the session has no such channel.
fn impacts(s: &Session, channel: &str, sign: f64) -> Option<Vec<(f64, f64)>> {
    let xb = bandpass(&s.channel(channel)?, s.rate_hz);
    Some(
        peaks(&xb, sign, 2, 0.0)
            .iter()
            .map(|(i, _)| (at(s.t_s, *i), sign * xb[i.round() as usize]))
            .collect(),
    )
}

/// [`snapped`] on the impacts of [`impacts`].
fn snap_to(times: &[(f64, f64)], candidates: &[&[f64]], snap: &Snap) -> Vec<f64> {
    let Some(&estimates) = candidates.first() else {
        return Vec::new();
    };
    let strongest = |e: f64| {
        let k = times.partition_point(|t| t.0 < e - snap.window_s);
        times[k..]
            .iter()
            .take_while(|t| t.0 <= e + snap.window_s)
            .max_by(|a, b| a.1.total_cmp(&b.1))
            .copied()
    };
    (0..estimates.len())
        .map(|k| {
            let own = strongest(estimates[k]);
            let alt = candidates[1..]
                .iter()
                .filter_map(|c| c.get(k).and_then(|e| strongest(*e)))
                .max_by(|a, b| a.1.total_cmp(&b.1));
            let pick = match (own, alt) {
                (Some(o), Some(a)) if a.1 > ALT_IMPACT_FACTOR * o.1.max(0.0) => Some(a),
                (Some(o), _) => Some(o),
                (None, a) => a,
            };
            pick.map_or(estimates[k], |t| t.0 + snap.offset_s)
        })
        .collect()
}

impl Calibration {
    /// Heel-strike times of one leg.
    pub fn heel_strikes(
        &self,
        s: &Session,
        leg: usize,
        terrain: Option<&[Option<Terrain>]>,
    ) -> Result<Vec<f64>, CloudError> {
        let est = self.estimates(s, leg, terrain)?;
        let hs = match &self.snap {
            Some(snap) if terrain.is_some() => {
                // The other terrains' offsets as alternatives: terrain classes are uncertain.
                let a = anchors(s, leg, self.anchor_sign)?;
                let alt: Vec<Vec<f64>> = self
                    .anchor_offset_frac_by_terrain
                    .iter()
                    .map(|(_, f)| shifted(&a, *f))
                    .collect();
                let mut c: Vec<&[f64]> = vec![&est];
                c.extend(alt.iter().map(|v| v.as_slice()));
                snapped(s, &c, snap)
            }
            Some(snap) => snapped(s, &[&est], snap),
            None => est,
        };
        Ok(drop_partial_steps(&hs))
    }

    /// Anchors plus the (terrain's) offset.
    fn estimates(
        &self,
        s: &Session,
        leg: usize,
        terrain: Option<&[Option<Terrain>]>,
    ) -> Result<Vec<f64>, CloudError> {
        let a = anchors(s, leg, self.anchor_sign)?;
        let est = match terrain {
            None => shifted(&a, self.anchor_offset_frac),
            Some(ter) => {
                let iv = intervals(&a);
                a.iter()
                    .zip(iv)
                    .map(|(t, d)| {
                        let k = ter[index_of(s.t_s, *t)];
                        let f = self
                            .anchor_offset_frac_by_terrain
                            .iter()
                            .find(|x| Some(x.0) == k)
                            .map_or(self.anchor_offset_frac, |x| x.1);
                        t + f * d
                    })
                    .collect()
            }
        };
        Ok(est)
    }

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

    fn fit_classifier(&mut self, feats: &[(Terrain, Vec<f64>)]) {
        let Some(dim) = feats.first().map(|f| f.1.len()) else {
            return;
        };
        let n = feats.len() as f64;
        let mean: Vec<f64> = (0..dim)
            .map(|j| feats.iter().map(|f| f.1[j]).sum::<f64>() / n)
            .collect();
        let sd: Vec<f64> = (0..dim)
            .map(|j| {
                let v = feats
                    .iter()
                    .map(|f| (f.1[j] - mean[j]).powi(2))
                    .sum::<f64>()
                    / n;
                v.sqrt().max(1e-9)
            })
            .collect();
        let mut classes = Vec::new();
        for t in Terrain::ALL {
            let z: Vec<Vec<f64>> = feats
                .iter()
                .filter(|f| f.0 == t)
                .map(|f| (0..dim).map(|j| (f.1[j] - mean[j]) / sd[j]).collect())
                .collect();
            if z.is_empty() {
                continue;
            }
            let m = z.len() as f64;
            let cm: Vec<f64> = (0..dim)
                .map(|j| z.iter().map(|v| v[j]).sum::<f64>() / m)
                .collect();
            let cs: Vec<f64> = (0..dim)
                .map(|j| (z.iter().map(|v| (v[j] - cm[j]).powi(2)).sum::<f64>() / m).sqrt() + 0.05)
                .collect();
            classes.push(TerrainClass {
                terrain: t,
                log_prior: (m / n).ln(),
                mean: cm,
                sd: cs,
            });
        }
        self.feature_mean = mean;
        self.feature_sd = sd;
        self.classes = classes;
    }

    fn classify(&self, f: &[f64]) -> Terrain {
        let z: Vec<f64> = f
            .iter()
            .zip(self.feature_mean.iter().zip(&self.feature_sd))
            .map(|(x, (m, s))| (x - m) / s)
            .collect();
        self.classes
            .iter()
            .map(|c| {
                let ll: f64 = z
                    .iter()
                    .zip(c.mean.iter().zip(&c.sd))
                    .map(|(x, (m, s))| -0.5 * ((x - m) / s).powi(2) - s.ln())
                    .sum();
                (c.terrain, ll + c.log_prior)
            })
            .max_by(|a, b| a.1.total_cmp(&b.1))
            .map(|c| c.0)
            .unwrap_or(Terrain::LW)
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

    /// Labels one session.
    #[tracing::instrument(skip_all, fields(n = s.t_s.len()))]
    pub fn label(&self, s: &Session) -> Result<SessionLabels, CloudError> {
        let n = s.t_s.len();
        let mut hs = self.strikes(s)?;
        self.bouts.apply(&mut hs);
        self.labels_from(s, n, hs)
    }

    /// Both legs' heel strikes before the bout rules.
    fn strikes(&self, s: &Session) -> Result<[Vec<f64>; 2], CloudError> {
        let n = s.t_s.len();
        // Pass 1: the global offset, to find the strides and classify their terrain.
        let first = self.heel_strikes(s, 0, None)?;
        let mut ter1: Vec<Option<Terrain>> = vec![None; n];
        let i1: Vec<usize> = first.iter().map(|t| index_of(s.t_s, *t)).collect();
        for w in i1.windows(2) {
            if w[1] > w[0] && (STRIDE_S.0..=STRIDE_S.1).contains(&(s.t_s[w[1]] - s.t_s[w[0]])) {
                let t = self.classify(&stride_features(s, w[0], w[1])?);
                // An anchor lies up to a stride before its heel strike: cover the stride before too.
                let lo = w[0].saturating_sub(w[1] - w[0]);
                for x in ter1.iter_mut().take(w[1]).skip(lo) {
                    *x = Some(t);
                }
            }
        }
        // Pass 2: each anchor with its terrain's offset.
        let hs = [
            self.heel_strikes(s, 0, Some(&ter1))?,
            self.heel_strikes(s, 1, Some(&ter1))?,
        ];
        Ok(hs)
    }

    /// Phase, rate, terrain and events of a session from both legs' heel strikes.
    fn labels_from(
        &self,
        s: &Session,
        n: usize,
        hs: [Vec<f64>; 2],
    ) -> Result<SessionLabels, CloudError> {
        let idx: Vec<Vec<usize>> = hs
            .iter()
            .map(|v| {
                let mut i: Vec<usize> = v.iter().map(|t| index_of(s.t_s, *t)).collect();
                i.dedup();
                i
            })
            .collect();
        let (mut phase, mut rate) = phase_from_strikes(s.t_s, &idx[0]);
        let (mut phase_other, mut rate_other) = phase_from_strikes(s.t_s, &idx[1]);
        if let Some(tol) = self.max_stride_change {
            unlabel_inconsistent(s.t_s, &idx[0], tol, &mut phase, &mut rate);
            unlabel_inconsistent(s.t_s, &idx[1], tol, &mut phase_other, &mut rate_other);
        }
        // Terrain per left stride, majority over the stride and its neighbours.
        let mut stride_terrain: Vec<(usize, usize, Terrain)> = Vec::new();
        for w in idx[0].windows(2) {
            let dur = s.t_s[w[1]] - s.t_s[w[0]];
            if (STRIDE_S.0..=STRIDE_S.1).contains(&dur) {
                let f = stride_features(s, w[0], w[1])?;
                stride_terrain.push((w[0], w[1], self.classify(&f)));
            }
        }
        let raw: Vec<Terrain> = stride_terrain.iter().map(|x| x.2).collect();
        let mut terrain: Vec<Option<Terrain>> = vec![None; n];
        for (i, p) in phase.iter().enumerate() {
            if *p == Some(0.0) && rate[i] == Some(0.0) {
                terrain[i] = Some(Terrain::ST);
            }
        }
        for (k, (a, b, _)) in stride_terrain.iter().enumerate() {
            let lo = k.saturating_sub(1);
            let hi = (k + 2).min(raw.len());
            let mut counts = [0usize; 6];
            for t in &raw[lo..hi] {
                counts[t.index()] += 1;
            }
            let own = raw[k];
            let best = (0..6).max_by_key(|j| counts[*j]).expect("six");
            let t = if counts[best] > counts[own.index()] {
                Terrain::ALL[best]
            } else {
                own
            };
            for x in terrain.iter_mut().take(*b).skip(*a) {
                *x = Some(t);
            }
        }
        let mut heel_strike = vec![false; n];
        for &i in &idx[0] {
            heel_strike[i] = true;
        }
        let mut heel_strike_other = vec![false; n];
        for &i in &idx[1] {
            heel_strike_other[i] = true;
        }
        // The dataset's transition rule, over the labelled part.
        let tr_terrain: Vec<Terrain> = terrain.iter().map(|t| t.unwrap_or(Terrain::ST)).collect();
        let tr_rate: Vec<f32> = rate.iter().map(|r| r.unwrap_or(0.0)).collect();
        let transition =
            exo_gait::recording::transition_flags(s.t_s, &tr_terrain, &tr_rate, s.rate_hz);
        Ok(SessionLabels {
            phase,
            phase_rate: rate,
            phase_other,
            terrain,
            transition,
            heel_strike,
            heel_strike_other,
            heel_strike_times: hs,
        })
    }
}

/// The reference heel strikes of a recording's leg (0 left, 1 right) during walking.
fn truth_strikes(r: &Recording, leg: usize) -> Vec<(f64, Terrain)> {
    let hs = if leg == 0 {
        &r.labels.heel_strike
    } else {
        &r.labels.heel_strike_other
    };
    r.t_s
        .iter()
        .zip(hs)
        .enumerate()
        .filter(|(i, (_, h))| **h && r.labels.terrain[*i] != Terrain::ST)
        .map(|(i, (t, _))| (*t, r.labels.terrain[i]))
        .collect()
}

/// Reference and detected heel strikes during walking of every recording, laid end to end on
/// one time axis (legs 10⁵ s apart) for the matching, each with the reference terrain.
type Strikes = Vec<(f64, Terrain)>;
fn strike_axis(recs: &[Recording], det: &[[Vec<f64>; 2]]) -> (Strikes, Strikes) {
    let (mut truth, mut found) = (Vec::new(), Vec::new());
    let mut offset = 0.0;
    for (r, d) in recs.iter().zip(det) {
        for (leg, dl) in d.iter().enumerate() {
            let shift = offset + 1e5 * leg as f64;
            truth.extend(
                truth_strikes(r, leg)
                    .into_iter()
                    .map(|(t, k)| (t + shift, k)),
            );
            for t in dl {
                let k = r.labels.terrain[index_of(&r.t_s, *t)];
                if k != Terrain::ST {
                    found.push((t + shift, k));
                }
            }
        }
        offset += r.t_s.last().copied().unwrap_or(0.0) + 100.0;
    }
    truth.sort_by(|a, b| a.0.total_cmp(&b.0));
    found.sort_by(|a, b| a.0.total_cmp(&b.0));
    (truth, found)
}

/// Missed + extra heel strikes, % of the reference ones.
fn missed_plus_extra(recs: &[Recording], det: &[[Vec<f64>; 2]]) -> f64 {
    let (truth, found) = strike_axis(recs, det);
    let tt: Vec<f64> = truth.iter().map(|x| x.0).collect();
    let dt: Vec<f64> = found.iter().map(|x| x.0).collect();
    let m = match_events(&tt, &dt, MATCH_TOL_S);
    100.0 * ((m.truth - m.hits) + m.extra) as f64 / m.truth.max(1) as f64
}

fn nearest(sorted: &[f64], t: f64) -> Option<f64> {
    let k = sorted.partition_point(|x| *x < t);
    [k.checked_sub(1), Some(k)]
        .into_iter()
        .flatten()
        .filter_map(|i| sorted.get(i).copied())
        .min_by(|a, b| (a - t).abs().total_cmp(&(b - t).abs()))
}

fn index_of(t: &[f64], x: f64) -> usize {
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

/// φ and φ' (1/L per sample) from heel-strike sample indices; `None` outside any stride.
fn phase_from_strikes(t: &[f64], hs: &[usize]) -> (Vec<Option<f32>>, Vec<Option<f32>>) {
    let n = t.len();
    let mut phase = vec![None; n];
    let mut rate = vec![None; n];
    for w in hs.windows(2) {
        let (a, b) = (w[0], w[1]);
        let dur = t[b] - t[a];
        let len = (b - a) as f32;
        let walking = (STRIDE_S.0..=STRIDE_S.1).contains(&dur);
        for i in a..b {
            if walking {
                phase[i] = Some((i - a) as f32 / len);
                rate[i] = Some(1.0 / len);
            } else {
                phase[i] = Some(0.0);
                rate[i] = Some(0.0);
            }
        }
    }
    (phase, rate)
}

/// Leaves unlabelled (φ and φ' `None`) every walking stride of `hs` whose duration differs from
/// the median of its neighbours (up to [`CONSISTENCY_NEIGHBOURS`] walking strides on each side,
/// itself excluded) by more than `tol` (a fraction).
fn unlabel_inconsistent(
    t: &[f64],
    hs: &[usize],
    tol: f64,
    phase: &mut [Option<f32>],
    rate: &mut [Option<f32>],
) {
    let strides: Vec<(usize, usize, f64)> = hs
        .windows(2)
        .map(|w| (w[0], w[1], t[w[1]] - t[w[0]]))
        .filter(|x| (STRIDE_S.0..=STRIDE_S.1).contains(&x.2))
        .collect();
    let k = CONSISTENCY_NEIGHBOURS;
    for (j, &(a, b, d)) in strides.iter().enumerate() {
        let mut around: Vec<f64> = strides[j.saturating_sub(k)..(j + k + 1).min(strides.len())]
            .iter()
            .enumerate()
            .filter(|(i, _)| *i + j.saturating_sub(k) != j)
            .map(|(_, x)| x.2)
            .collect();
        if around.len() < 2 {
            continue;
        }
        let med = median(&mut around);
        if (d / med - 1.0).abs() > tol {
            for i in a..b {
                phase[i] = None;
                rate[i] = None;
            }
        }
    }
}

/// The classifier's features of the stride from sample `a` to `b`.
fn stride_features(s: &Session, a: usize, b: usize) -> Result<Vec<f64>, CloudError> {
    let (l, r) = joint_channels(s.layout)?;
    let mut f = vec![s.t_s[b] - s.t_s[a]];
    let stats = |x: &[f32]| {
        let v: Vec<f64> = x
            .iter()
            .filter(|v| v.is_finite())
            .map(|v| *v as f64)
            .collect();
        let n = v.len().max(1) as f64;
        let mean = v.iter().sum::<f64>() / n;
        let sd = (v.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / n).sqrt();
        let (lo, hi) = v
            .iter()
            .fold((f64::MAX, f64::MIN), |(lo, hi), x| (lo.min(*x), hi.max(*x)));
        (mean, sd, lo, hi)
    };
    for c in [l, r] {
        let (mean, _, lo, hi) = stats(&s.channels[c][a..b]);
        f.extend([hi - lo, mean, hi, lo]);
    }
    for (i, ch) in s.layout.channels.iter().enumerate() {
        if ch.name.contains("acc") {
            let (mean, sd, _, _) = stats(&s.channels[i][a..b]);
            f.extend([mean, sd]);
        } else if ch.name.contains("gyro") {
            f.push(stats(&s.channels[i][a..b]).1);
        }
    }
    Ok(f)
}

/// Every recording of a dataset folder, optionally only of `subjects`.
pub fn read_dataset(
    dir: &std::path::Path,
    subjects: &[String],
) -> Result<Vec<Recording>, CloudError> {
    let info = exo_gait::dataset::DatasetInfo::read(dir)?;
    let l = layout(&info.layout)?;
    let mut out = Vec::new();
    for (subject, session, path) in exo_gait::dataset::list_sessions(dir)? {
        if subjects.is_empty() || subjects.contains(&subject) {
            out.push(exo_gait::dataset::read_recording(
                &path,
                l.id,
                info.rate_hz,
                &subject,
                &session,
            )?);
        }
    }
    if out.is_empty() {
        return Err(CloudError::format(
            dir,
            "no sessions (of the given subjects)",
        ));
    }
    Ok(out)
}

/// Labels of one session, one entry per sample.
#[derive(Debug, Clone)]
pub struct SessionLabels {
    /// φ (None outside strides).
    pub phase: Vec<Option<f32>>,
    /// φ', 1/L per sample.
    pub phase_rate: Vec<Option<f32>>,
    /// The other leg's φ.
    pub phase_other: Vec<Option<f32>>,
    /// Terrain.
    pub terrain: Vec<Option<Terrain>>,
    /// Within one stride of a terrain change.
    pub transition: Vec<bool>,
    /// Left heel strike at this sample.
    pub heel_strike: Vec<bool>,
    /// Right heel strike at this sample.
    pub heel_strike_other: Vec<bool>,
    /// Heel-strike times of each leg, s.
    pub heel_strike_times: [Vec<f64>; 2],
}

/// How labels compare with reference labels.
#[derive(Debug, Clone, Serialize)]
pub struct LabelQuality {
    /// What was evaluated.
    pub data: String,
    /// Left and right heel strikes matched within 150 ms.
    pub heel_strikes: EventMatch,
    /// (missed + extra) / true heel strikes, %.
    pub missed_plus_extra_pct: f64,
    /// Phase RMSE of the labels against the reference over reference walking, % of the cycle.
    pub phase_rmse_pct: f64,
    /// Share of the reference walking samples the labels give a phase for, %.
    pub labelled_walking_pct: f64,
    /// Agreement of the terrain labels over reference walking, %.
    pub terrain_accuracy_pct: f64,
    /// Per reference terrain: (true heel strikes, missed, extra detections).
    pub by_terrain: std::collections::BTreeMap<String, (usize, usize, usize)>,
}

/// Labels every recording with `cal` and compares with the recordings' own labels.
pub fn evaluate(
    cal: &Calibration,
    recs: &[Recording],
    what: &str,
) -> Result<LabelQuality, CloudError> {
    let (mut se, mut np, mut tok, mut tn, mut nw) = (0.0, 0usize, 0usize, 0usize, 0usize);
    let mut dets = Vec::with_capacity(recs.len());
    for r in recs {
        let s = Session::of(r)?;
        let lab = cal.label(&s)?;
        for i in 0..r.len() {
            let (p, t) = (r.labels.phase[i], r.labels.terrain[i]);
            if !p.is_finite() || t == Terrain::ST || r.labels.phase_rate[i] <= 0.0 {
                continue;
            }
            nw += 1;
            if let Some(e) = lab.phase[i] {
                let d = circ_err(e as f64, p as f64);
                se += d * d;
                np += 1;
            }
            if let Some(lt) = lab.terrain[i] {
                tn += 1;
                tok += usize::from(lt == t);
            }
        }
        dets.push(lab.heel_strike_times);
    }
    let (truth, det) = strike_axis(recs, &dets);
    let (tt, dt): (Vec<f64>, Vec<f64>) = (
        truth.iter().map(|x| x.0).collect(),
        det.iter().map(|x| x.0).collect(),
    );
    let truth_ter: Vec<Terrain> = truth.iter().map(|x| x.1).collect();
    let det_ter: Vec<Terrain> = det.iter().map(|x| x.1).collect();
    let m = match_events(&tt, &dt, MATCH_TOL_S);
    let mut by_terrain: std::collections::BTreeMap<String, (usize, usize, usize)> =
        Default::default();
    for (t, ter) in tt.iter().zip(&truth_ter) {
        let e = by_terrain.entry(ter.code().to_string()).or_default();
        e.0 += 1;
        if nearest(&dt, *t).is_none_or(|d| (d - t).abs() > MATCH_TOL_S) {
            e.1 += 1;
        }
    }
    for (d, ter) in dt.iter().zip(&det_ter) {
        if nearest(&tt, *d).is_none_or(|t| (d - t).abs() > MATCH_TOL_S) {
            by_terrain.entry(ter.code().to_string()).or_default().2 += 1;
        }
    }
    Ok(LabelQuality {
        data: what.to_string(),
        missed_plus_extra_pct: 100.0 * ((m.truth - m.hits) + m.extra) as f64
            / m.truth.max(1) as f64,
        heel_strikes: m,
        phase_rmse_pct: 100.0 * (se / np.max(1) as f64).sqrt(),
        labelled_walking_pct: 100.0 * np as f64 / nw.max(1) as f64,
        terrain_accuracy_pct: 100.0 * tok as f64 / tn.max(1) as f64,
        by_terrain,
    })
}

/// `rec` with its labels replaced by `cal`'s retrospective ones (what the cloud would have
/// labelled it with): φ, φ' and the other leg's φ NaN outside strides, terrain `ST` where the
/// labeller has none, toe-offs unknown (all false; `write_recording(.., false)` writes them as
/// nulls). Channels and timestamps are unchanged.
pub fn relabelled(cal: &Calibration, rec: &Recording) -> Result<Recording, CloudError> {
    let s = Session::of(rec)?;
    let lab = cal.label(&s)?;
    let n = rec.len();
    let nan = |v: &[Option<f32>]| {
        v.iter()
            .map(|x| x.unwrap_or(f32::NAN))
            .collect::<Vec<f32>>()
    };
    let mut out = rec.clone();
    out.labels = exo_gait::recording::Labels {
        phase: nan(&lab.phase),
        phase_rate: nan(&lab.phase_rate),
        phase_other: nan(&lab.phase_other),
        terrain: lab
            .terrain
            .iter()
            .map(|t| t.unwrap_or(Terrain::ST))
            .collect(),
        transition: lab.transition.clone(),
        heel_strike: lab.heel_strike.clone(),
        toe_off: vec![false; n],
        heel_strike_other: lab.heel_strike_other.clone(),
        toe_off_other: vec![false; n],
    };
    out.strides = vec![];
    Ok(out)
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

    #[test]
    fn phantoms_at_the_edges_of_a_bout_are_dropped_and_nothing_else() {
        // Stride 1.0 s; the right leg leads at 10.0 and strikes last at 20.0, the left strikes
        // half a stride later from 10.5 to 19.5. Left phantoms 0.2 s before the bout's first
        // and after its last heel strike; a second bout from 30 s opens and closes properly.
        let mut l = vec![9.8];
        l.extend((0..10).map(|k| 10.5 + k as f64));
        l.push(20.2);
        l.extend((0..5).map(|k| 30.0 + k as f64));
        let mut r: Vec<f64> = (0..=10).map(|k| 10.0 + k as f64).collect();
        r.extend((0..5).map(|k| 30.5 + k as f64));
        let mut hs = [l.clone(), r.clone()];
        BoutRules::default().apply(&mut hs);
        assert_eq!(hs, [l.clone(), r.clone()], "off: unchanged");
        BoutRules {
            drop_edge_phantoms: true,
        }
        .apply(&mut hs);
        let mut want = l.clone();
        want.retain(|t| *t != 9.8 && *t != 20.2);
        assert_eq!(hs, [want, r], "only the two phantoms go");
    }

    #[test]
    fn a_stride_twice_as_long_as_its_neighbours_is_left_unlabelled() {
        // 1 s strides at 100 Hz, one heel strike missed: the 6th "stride" lasts 2 s.
        let t: Vec<f64> = (0..1400).map(|i| i as f64 * 0.01).collect();
        let hs: Vec<usize> = vec![0, 100, 200, 300, 400, 500, 700, 800, 900, 1000, 1100];
        let (mut p, mut r) = phase_from_strikes(&t, &hs);
        let before = p.clone();
        unlabel_inconsistent(&t, &hs, 0.2, &mut p, &mut r);
        assert!(p[500..700].iter().all(|x| x.is_none()) && r[500..700].iter().all(|x| x.is_none()));
        // Every other stride keeps its labels, those next to the long one included.
        for i in (0..500).chain(700..1100) {
            assert_eq!(p[i], before[i], "sample {i}");
        }
        // A slow cadence change (5 % per stride) is not a missed heel strike.
        let mut hs = vec![0usize];
        for k in 0..10 {
            let last = *hs.last().unwrap();
            hs.push(last + (100.0 * 1.05f64.powi(k)).round() as usize);
        }
        let t: Vec<f64> = (0..=*hs.last().unwrap()).map(|i| i as f64 * 0.01).collect();
        let (mut p, mut r) = phase_from_strikes(&t, &hs);
        let before = p.clone();
        unlabel_inconsistent(&t, &hs, 0.2, &mut p, &mut r);
        assert_eq!(p, before);
    }

    #[test]
    fn phase_follows_the_papers_definition() {
        let t: Vec<f64> = (0..400).map(|i| i as f64 * 0.01).collect();
        let (p, r) = phase_from_strikes(&t, &[10, 110, 210, 390]);
        assert_eq!(p[9], None);
        assert_eq!(p[10], Some(0.0));
        assert_eq!(p[60], Some(0.5));
        assert_eq!(r[60], Some(0.01));
        // A 1.8 s stride is walking; a 4 s gap would be standing.
        assert_eq!(r[300], Some(1.0 / 180.0));
        let (p2, r2) = phase_from_strikes(&t, &[0, 399]);
        assert_eq!((p2[5], r2[5]), (Some(0.0), Some(0.0)), "3.99 s: standing");
    }
}

/// What labelling the store did.
#[derive(Debug, Default, Clone, Serialize)]
pub struct StoreLabelReport {
    /// Sessions labelled.
    pub sessions: u64,
    /// Samples labelled (φ known).
    pub labelled_samples: u64,
    /// Heel strikes found (both legs).
    pub heel_strikes: u64,
    /// Sessions skipped because they already had labels.
    pub already_labelled: u64,
}

/// The visible Parquet part files of a partition folder, sorted.
pub(crate) fn parquet_parts(dir: &std::path::Path) -> Vec<std::path::PathBuf> {
    let mut v: Vec<_> = std::fs::read_dir(dir)
        .map(|rd| {
            rd.flatten()
                .map(|e| e.path())
                .filter(|p| {
                    p.extension().is_some_and(|x| x == "parquet")
                        && !p
                            .file_name()
                            .is_some_and(|n| n.to_string_lossy().starts_with('.'))
                })
                .collect()
        })
        .unwrap_or_default();
    v.sort();
    v
}

/// A session's stored samples: (seq, t_s, channels, whether any sample has a phase label).
type StoredSamples = (Vec<Option<u64>>, Vec<f64>, Vec<Vec<f32>>, bool);

fn read_parts(parts: &[std::path::PathBuf], l: &SensorLayout) -> Result<StoredSamples, CloudError> {
    use arrow::array::{Array, Float32Array, Float64Array, UInt64Array};
    let mut rows: Vec<(f64, Option<u64>, Vec<f32>)> = Vec::new();
    let mut labelled = false;
    for p in parts {
        let f = std::fs::File::open(p).map_err(CloudError::io(p))?;
        let reader = parquet::arrow::arrow_reader::ParquetRecordBatchReaderBuilder::try_new(f)
            .and_then(|b| b.build())
            .map_err(|e| CloudError::format(p, e))?;
        for b in reader {
            let b = b.map_err(|e| CloudError::format(p, e))?;
            let col = |name: &str| {
                b.column_by_name(name)
                    .ok_or_else(|| CloudError::format(p, format!("missing column `{name}`")))
            };
            let t = col("t_s")?
                .as_any()
                .downcast_ref::<Float64Array>()
                .ok_or_else(|| CloudError::format(p, "t_s is not f64"))?
                .clone();
            let seq = col("seq")?
                .as_any()
                .downcast_ref::<UInt64Array>()
                .ok_or_else(|| CloudError::format(p, "seq is not u64"))?
                .clone();
            labelled |= col("phase")?.null_count() < b.num_rows();
            let chans: Vec<Float32Array> = l
                .channels
                .iter()
                .map(|c| {
                    col(&c.name)?
                        .as_any()
                        .downcast_ref::<Float32Array>()
                        .cloned()
                        .ok_or_else(|| CloudError::format(p, format!("{} is not f32", c.name)))
                })
                .collect::<Result<_, _>>()?;
            for i in 0..b.num_rows() {
                rows.push((
                    t.value(i),
                    seq.is_valid(i).then(|| seq.value(i)),
                    chans.iter().map(|c| c.value(i)).collect(),
                ));
            }
        }
    }
    rows.sort_by(|a, b| a.0.total_cmp(&b.0));
    rows.dedup_by(|a, b| a.0 == b.0);
    let mut ch = vec![Vec::with_capacity(rows.len()); l.n_channels()];
    let (mut seq, mut t) = (
        Vec::with_capacity(rows.len()),
        Vec::with_capacity(rows.len()),
    );
    for (ti, s, c) in rows {
        t.push(ti);
        seq.push(s);
        for (j, v) in c.into_iter().enumerate() {
            ch[j].push(v);
        }
    }
    Ok((seq, t, ch, labelled))
}

/// Labels the stored samples of every session that has none yet (`relabel`: every session),
/// rewriting each session's part files as one labelled `part-labelled.parquet`. Takes the
/// store's writer lock (not while `exo-cloud serve` runs on it).
///
/// The replacement is crash-safe: the new file is written and fsynced under a temporary name,
/// `state/replace.json` records which files it replaces, then it is renamed into place, the old
/// files are deleted and the record removed; [`finish_replacement`] completes a replacement a
/// crash interrupted (the ingest and this function call it first).
pub fn label_store(
    store: &crate::store::Store,
    calibration: impl FnMut(&str, f64) -> Result<Calibration, CloudError>,
    relabel: bool,
    progress: impl FnMut(usize, usize, &str),
) -> Result<StoreLabelReport, CloudError> {
    let _lock = store.lock()?;
    finish_replacement(store)?;
    if !crate::wal::list_segments(&store.wal_dir())?.is_empty() {
        // Their Parquet files may be rewritten by the compaction at the next ingest start.
        return Err(CloudError::format(
            &store.wal_dir(),
            "the WAL holds segments not yet compacted: start and stop `exo-cloud serve` on this store first",
        ));
    }
    let state = store.load_state()?;
    label_sessions(store, &state.sessions, calibration, relabel, progress)
}

/// `state/labelled.json`: the sessions that carry labels (imported with them, or labelled).
pub struct LabelledSet {
    path: std::path::PathBuf,
    keys: std::collections::BTreeSet<(String, String, String)>,
}

impl LabelledSet {
    /// Reads the set of `store` (empty when none).
    pub fn load(store: &crate::store::Store) -> Result<LabelledSet, CloudError> {
        let path = store.root().join("state").join("labelled.json");
        let keys = match std::fs::read(&path) {
            Ok(b) => serde_json::from_slice(&b).map_err(|e| CloudError::format(&path, e))?,
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => Default::default(),
            Err(e) => return Err(CloudError::io(&path)(e)),
        };
        Ok(LabelledSet { path, keys })
    }

    /// Whether a session has labels.
    pub fn contains(&self, m: &crate::store::SessionMeta) -> bool {
        self.keys
            .contains(&(m.fleet.clone(), m.device.clone(), m.session.clone()))
    }

    /// Marks a session labelled and writes the set.
    pub fn insert(&mut self, m: &crate::store::SessionMeta) -> Result<(), CloudError> {
        self.keys
            .insert((m.fleet.clone(), m.device.clone(), m.session.clone()));
        let b = serde_json::to_vec(&self.keys).map_err(|e| CloudError::format(&self.path, e))?;
        crate::store::write_atomic(&self.path, &b)
    }
}

/// Labels `sessions` (those not labelled yet; `relabel`: all) in place. The caller holds the
/// store's writer lock (`label_store`) or is the store's single Parquet writer (the ingest's
/// compactor thread, for sessions whose data are all compacted).
pub fn label_sessions(
    store: &crate::store::Store,
    sessions: &[crate::store::SessionMeta],
    mut calibration: impl FnMut(&str, f64) -> Result<Calibration, CloudError>,
    relabel: bool,
    mut progress: impl FnMut(usize, usize, &str),
) -> Result<StoreLabelReport, CloudError> {
    let mut done = LabelledSet::load(store)?;
    let mut report = StoreLabelReport::default();
    let sessions: Vec<_> = sessions.iter().filter(|s| s.layout.is_some()).collect();
    for (i, m) in sessions.iter().enumerate() {
        progress(i, sessions.len(), &format!("{}/{}", m.device, m.session));
        if done.contains(m) && !relabel {
            report.already_labelled += 1;
            continue;
        }
        let lid = m.layout.as_deref().expect("filtered");
        let l = layout(lid)?;
        let dir = store.partition_dir(&format!("samples_{lid}"), m);
        let parts = parquet_parts(&dir);
        if parts.is_empty() {
            continue;
        }
        let (seq, t, ch, labelled) = read_parts(&parts, l)?;
        if labelled && !relabel {
            report.already_labelled += 1;
            done.insert(m)?;
            continue;
        }
        let cal = calibration(lid, m.rate_hz)?;
        let s = Session {
            layout: l,
            rate_hz: m.rate_hz,
            t_s: &t,
            channels: ch.iter().map(|c| c.as_slice()).collect(),
        };
        let lab = cal.label(&s)?;
        report.sessions += 1;
        report.labelled_samples += lab.phase.iter().filter(|p| p.is_some()).count() as u64;
        report.heel_strikes +=
            (lab.heel_strike_times[0].len() + lab.heel_strike_times[1].len()) as u64;
        let labels = crate::store::LabelColumns {
            phase: lab.phase.clone(),
            phase_rate: lab.phase_rate.clone(),
            phase_other: lab.phase_other.clone(),
            terrain: lab
                .terrain
                .iter()
                .map(|t| t.map(|t| t.code().to_string()))
                .collect(),
            transition: lab.transition.iter().map(|x| Some(*x)).collect(),
            heel_strike: lab.heel_strike.iter().map(|x| Some(*x)).collect(),
            toe_off: vec![None; t.len()],
            heel_strike_other: lab.heel_strike_other.iter().map(|x| Some(*x)).collect(),
            toe_off_other: vec![None; t.len()],
        };
        let batch = crate::store::samples_from_columns(lid, seq, t.clone(), ch.clone(), labels)?;
        replace_files(store, &dir, &parts, &batch)?;
        done.insert(m)?;
    }
    progress(sessions.len(), sessions.len(), "done");
    Ok(report)
}

#[derive(Serialize, Deserialize)]
struct Replacement {
    dir: std::path::PathBuf,
    staged: std::path::PathBuf,
    target: std::path::PathBuf,
    remove: Vec<std::path::PathBuf>,
}

fn replace_files(
    store: &crate::store::Store,
    dir: &std::path::Path,
    old: &[std::path::PathBuf],
    batch: &arrow::array::RecordBatch,
) -> Result<(), CloudError> {
    let target = dir.join("part-labelled.parquet");
    let staged = dir.join(".part-labelled.staged");
    crate::store::write_parquet(&staged, batch)?;
    let rec = Replacement {
        dir: dir.to_path_buf(),
        staged,
        target: target.clone(),
        remove: old.iter().filter(|p| **p != target).cloned().collect(),
    };
    let p = store.root().join("state").join("replace.json");
    crate::store::write_atomic(
        &p,
        &serde_json::to_vec(&rec).map_err(|e| CloudError::format(&p, e))?,
    )?;
    finish_replacement(store)
}

/// Completes an interrupted [`label_store`] replacement, if `state/replace.json` records one.
pub fn finish_replacement(store: &crate::store::Store) -> Result<(), CloudError> {
    let p = store.root().join("state").join("replace.json");
    let text = match std::fs::read(&p) {
        Ok(t) => t,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(()),
        Err(e) => return Err(CloudError::io(&p)(e)),
    };
    let rec: Replacement = serde_json::from_slice(&text).map_err(|e| CloudError::format(&p, e))?;
    if rec.staged.exists() {
        std::fs::rename(&rec.staged, &rec.target).map_err(CloudError::io(&rec.target))?;
    }
    for f in &rec.remove {
        match std::fs::remove_file(f) {
            Ok(()) => {}
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => {}
            Err(e) => return Err(CloudError::io(f)(e)),
        }
    }
    crate::wal::sync_dir(&rec.dir)?;
    std::fs::remove_file(&p).map_err(CloudError::io(&p))?;
    Ok(())
}
