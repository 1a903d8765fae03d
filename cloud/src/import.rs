//! `exo-cloud import`: recorded datasets (the simulator/importer format, `docs/datasets.md`)
//! into the store as sessions, labels included, so that analytics, labelling and fine-tuning
//! work on lab recordings as on live streams.
//!
//! A dataset subject becomes a device of the chosen fleet; its sessions keep their ids. The
//! `date` partition is the `--date` given (default: today, UTC). A session already in the
//! store is skipped (reported), so an import can be repeated.

use crate::store::{now_ms, samples_from_columns, utc_date, LabelColumns, SessionMeta, Store};
use crate::CloudError;
use exo_gait::dataset::{list_sessions, read_recording, DatasetInfo};
use exo_schemas::keys;
use std::path::Path;

/// What an import did.
#[derive(Debug, Default, Clone, serde::Serialize)]
pub struct ImportReport {
    /// Sessions written.
    pub sessions: u64,
    /// Samples written.
    pub samples: u64,
    /// Sessions already in the store (not written again).
    pub skipped: Vec<String>,
}

/// Imports every session of the dataset at `data` into `store` under `fleet`.
#[tracing::instrument(skip(store, progress))]
pub fn import_dataset(
    store: &Store,
    data: &Path,
    fleet: &str,
    date: Option<&str>,
    mut progress: impl FnMut(usize, usize, &str),
) -> Result<ImportReport, CloudError> {
    keys::validate_fleet(fleet)?;
    let date = match date {
        Some(d) => {
            let ok = d.len() == 10
                && d.bytes().enumerate().all(|(i, b)| {
                    if i == 4 || i == 7 {
                        b == b'-'
                    } else {
                        b.is_ascii_digit()
                    }
                });
            if !ok {
                return Err(CloudError::Config {
                    field: "date".into(),
                    reason: format!("`{d}` is not YYYY-MM-DD"),
                });
            }
            d.to_string()
        }
        None => utc_date(now_ms()),
    };
    let info = DatasetInfo::read(data)?;
    let l = exo_schemas::layout(&info.layout)?;
    let _lock = store.lock()?;
    let mut state = store.load_state()?;
    let mut marked = crate::labels::relabel::LabelledSet::load(store)?;
    let files = list_sessions(data)?;
    let mut report = ImportReport::default();
    let source = format!("import:{}", info.source);
    for (i, (subject, session, path)) in files.iter().enumerate() {
        progress(i, files.len(), &format!("{subject}/{session}"));
        keys::validate_id("device", subject)?;
        keys::validate_id("session", session)?;
        if state
            .sessions
            .iter()
            .any(|s| s.fleet == fleet && s.device == *subject && s.session == *session)
        {
            report.skipped.push(format!("{subject}/{session}"));
            continue;
        }
        let rec = read_recording(path, l.id, info.rate_hz, subject, session)?;
        let n = rec.len();
        let lab = &rec.labels;
        let f = |v: &Vec<f32>| -> Vec<Option<f32>> {
            v.iter().map(|x| x.is_finite().then_some(*x)).collect()
        };
        let b = |v: &Vec<bool>| -> Vec<Option<bool>> { v.iter().map(|x| Some(*x)).collect() };
        let labelled: Vec<bool> = lab.phase.iter().map(|p| p.is_finite()).collect();
        let labels = LabelColumns {
            phase: f(&lab.phase),
            phase_rate: f(&lab.phase_rate),
            phase_other: f(&lab.phase_other),
            terrain: lab
                .terrain
                .iter()
                .zip(&labelled)
                .map(|(t, ok)| ok.then(|| t.code().to_string()))
                .collect(),
            transition: b(&lab.transition),
            heel_strike: b(&lab.heel_strike),
            toe_off: b(&lab.toe_off),
            heel_strike_other: b(&lab.heel_strike_other),
            toe_off_other: b(&lab.toe_off_other),
        };
        let batch = samples_from_columns(
            l.id,
            vec![None; n],
            rec.t_s.clone(),
            rec.channels.clone(),
            labels,
        )?;
        let key = (fleet.to_string(), subject.clone(), session.clone());
        let mut meta = SessionMeta::new(&key, now_ms(), &source);
        meta.date = date.clone();
        meta.layout = Some(l.id.to_string());
        meta.rate_hz = info.rate_hz;
        meta.samples = n as u64;
        meta.t_first_s = rec.t_s.first().copied();
        meta.t_last_s = rec.t_s.last().copied();
        let dir = store.partition_dir(&format!("samples_{}", l.id), &meta);
        crate::store::write_parquet(&dir.join("part-import.parquet"), &batch)?;
        marked.insert(&meta)?;
        state.sessions.push(meta);
        // Recorded after each session, so an interrupted import resumes where it stopped.
        store.save_state(&state)?;
        report.sessions += 1;
        report.samples += n as u64;
    }
    progress(files.len(), files.len(), "done");
    Ok(report)
}
