//! The detector: anchors on the joint angles, heel strikes at a calibrated fraction of the
//! anchor's stride (optionally snapped to an IMU impact), the bout rules, and the phase, rate,
//! terrain and events of a session derived from both legs' heel strikes.

use super::calibration::{Calibration, Snap};
use super::dsp::{at, bandpass, clean, index_of, lowpass, median, peaks};
use super::terrain::stride_features;
use super::{joint_channels, Session, CONSISTENCY_NEIGHBOURS, STRIDE_S};
use crate::CloudError;
use exo_schemas::Terrain;
use serde::{Deserialize, Serialize};

const MIN_PROMINENCE_RAD: f64 = 0.1;
/// Anchors must be at least this fraction as prominent as the session's median anchor.
const RELATIVE_PROMINENCE: f64 = 0.15;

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
    pub(super) const ALL: [BoutRules; 2] = [
        BoutRules {
            drop_edge_phantoms: false,
        },
        BoutRules {
            drop_edge_phantoms: true,
        },
    ];

    /// Applies the rules to both legs' heel strikes (sorted times, s).
    pub(super) fn apply(&self, hs: &mut [Vec<f64>; 2]) {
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

/// Heel-strike times of one leg (`leg` 0 = left, 1 = right) with the anchor only.
pub(super) fn anchors(s: &Session, leg: usize, sign: f64) -> Result<Vec<f64>, CloudError> {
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
pub(super) fn intervals(a: &[f64]) -> Vec<f64> {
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
pub(super) fn shifted(a: &[f64], frac: f64) -> Vec<f64> {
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
pub(super) fn impacts(s: &Session, channel: &str, sign: f64) -> Option<Vec<(f64, f64)>> {
    let xb = bandpass(&s.channel(channel)?, s.rate_hz);
    Some(
        peaks(&xb, sign, 2, 0.0)
            .iter()
            .map(|(i, _)| (at(s.t_s, *i), sign * xb[i.round() as usize]))
            .collect(),
    )
}

/// [`snapped`] on the impacts of [`impacts`].
pub(super) fn snap_to(times: &[(f64, f64)], candidates: &[&[f64]], snap: &Snap) -> Vec<f64> {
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
    pub(super) fn estimates(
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

    /// Labels one session.
    #[tracing::instrument(skip_all, fields(n = s.t_s.len()))]
    pub fn label(&self, s: &Session) -> Result<SessionLabels, CloudError> {
        let n = s.t_s.len();
        let mut hs = self.strikes(s)?;
        self.bouts.apply(&mut hs);
        self.labels_from(s, n, hs)
    }

    /// Both legs' heel strikes before the bout rules.
    pub(super) fn strikes(&self, s: &Session) -> Result<[Vec<f64>; 2], CloudError> {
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

/// φ and φ' (1/L per sample) from heel-strike sample indices; `None` outside any stride.
pub(super) fn phase_from_strikes(t: &[f64], hs: &[usize]) -> (Vec<Option<f32>>, Vec<Option<f32>>) {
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
pub(super) fn unlabel_inconsistent(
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

#[cfg(test)]
mod tests {
    use super::*;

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
