//! How retrospective labels compare with reference ones, and the dataset side of the labeller:
//! reading a dataset folder, relabelling a recording.

use super::calibration::Calibration;
use super::dsp::{index_of, nearest};
use super::{Session, MATCH_TOL_S};
use crate::CloudError;
use exo_gait::metrics::{circ_err, match_events, EventMatch};
use exo_gait::recording::Recording;
use exo_schemas::{layout, Terrain};
use serde::Serialize;

/// The reference heel strikes of a recording's leg (0 left, 1 right) during walking.
pub(super) fn truth_strikes(r: &Recording, leg: usize) -> Vec<(f64, Terrain)> {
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
pub(super) type Strikes = Vec<(f64, Terrain)>;
pub(super) fn strike_axis(recs: &[Recording], det: &[[Vec<f64>; 2]]) -> (Strikes, Strikes) {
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
pub(super) fn missed_plus_extra(recs: &[Recording], det: &[[Vec<f64>; 2]]) -> f64 {
    let (truth, found) = strike_axis(recs, det);
    let tt: Vec<f64> = truth.iter().map(|x| x.0).collect();
    let dt: Vec<f64> = found.iter().map(|x| x.0).collect();
    let m = match_events(&tt, &dt, MATCH_TOL_S);
    100.0 * ((m.truth - m.hits) + m.extra) as f64 / m.truth.max(1) as f64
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
