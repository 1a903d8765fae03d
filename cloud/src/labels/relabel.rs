//! Labelling the store: every stored session without labels read back, labelled and rewritten
//! as one labelled part file, crash-safely.

use super::calibration::Calibration;
use super::Session;
use crate::CloudError;
use exo_schemas::{layout, SensorLayout};
use serde::{Deserialize, Serialize};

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
        crate::store::rename_part(&rec.staged, &rec.target)?;
    }
    for f in &rec.remove {
        crate::store::remove_part(f)?;
    }
    crate::wal::sync_dir(&rec.dir)?;
    std::fs::remove_file(&p).map_err(CloudError::io(&p))?;
    Ok(())
}
