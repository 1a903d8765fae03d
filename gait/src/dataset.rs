//! The project's dataset format: hive-partitioned Parquet.
//!
//! ```text
//! DIR/dataset.json                                   layout, rate, seed, generator, subjects
//! DIR/subject=<id>/session=<id>/part-0000.parquet    one row per sample
//! ```
//!
//! Columns: `t_s` (f64, s), one f32 column per layout channel named as the layout names it,
//! then the labels `phase` (f32, [0, 1)), `phase_rate` (f32, 1/L per sample), `phase_other`
//! (f32), `terrain` (utf8: LW, SA, SD, SLA, SLD, ST), `transition`, `heel_strike`, `toe_off`,
//! `heel_strike_other`, `toe_off_other` (bool; null where a recording has no such label).

use crate::recording::{Labels, Recording};
use crate::GaitError;
use arrow_array::{
    Array, ArrayRef, BooleanArray, Float32Array, Float64Array, RecordBatch, StringArray,
};
use arrow_schema::{DataType, Field, Schema};
use exo_schemas::{layout, Terrain};
use parquet::arrow::arrow_reader::ParquetRecordBatchReaderBuilder;
use parquet::arrow::ArrowWriter;
use parquet::basic::Compression;
use parquet::file::properties::WriterProperties;
use std::path::{Path, PathBuf};
use std::sync::Arc;

/// Label columns, in file order after the channels.
pub const LABEL_COLUMNS: [&str; 9] = [
    "phase",
    "phase_rate",
    "phase_other",
    "terrain",
    "transition",
    "heel_strike",
    "toe_off",
    "heel_strike_other",
    "toe_off_other",
];

/// `dataset.json`.
#[derive(Debug, Clone, serde::Serialize, serde::Deserialize, PartialEq)]
pub struct DatasetInfo {
    /// Always `exo-dataset`.
    pub format: String,
    /// Format version (1).
    pub version: u32,
    /// Layout id.
    pub layout: String,
    /// Sample rate, Hz.
    pub rate_hz: f64,
    /// Where the data come from (`simulator`, `gt-hipexo`, `csv`, …).
    pub source: String,
    /// Seed of the simulator, if simulated.
    pub seed: Option<u64>,
    /// Program and version that wrote it.
    pub generator: String,
    /// Subject ids.
    pub subjects: Vec<String>,
    /// Free-form details (faults, resampling filter, …).
    pub notes: serde_json::Value,
}

impl DatasetInfo {
    /// Reads `DIR/dataset.json`.
    pub fn read(dir: &Path) -> Result<DatasetInfo, GaitError> {
        let p = dir.join("dataset.json");
        let text = std::fs::read_to_string(&p).map_err(|e| GaitError::io(&p, e))?;
        serde_json::from_str(&text).map_err(|e| GaitError::Format {
            path: p,
            reason: e.to_string(),
        })
    }

    /// Writes `DIR/dataset.json`.
    pub fn write(&self, dir: &Path) -> Result<(), GaitError> {
        std::fs::create_dir_all(dir).map_err(|e| GaitError::io(dir, e))?;
        let p = dir.join("dataset.json");
        let text = serde_json::to_string_pretty(self).expect("serialisable");
        std::fs::write(&p, text + "\n").map_err(|e| GaitError::io(&p, e))
    }
}

/// The Arrow schema of a session file for `layout_id`.
pub fn session_schema(layout_id: &str) -> Result<Arc<Schema>, GaitError> {
    let l = layout(layout_id)?;
    let mut f = vec![Field::new("t_s", DataType::Float64, false)];
    for ch in &l.channels {
        f.push(Field::new(&ch.name, DataType::Float32, false));
    }
    f.push(Field::new("phase", DataType::Float32, false));
    f.push(Field::new("phase_rate", DataType::Float32, false));
    f.push(Field::new("phase_other", DataType::Float32, false));
    f.push(Field::new("terrain", DataType::Utf8, false));
    for b in &LABEL_COLUMNS[4..] {
        f.push(Field::new(*b, DataType::Boolean, true));
    }
    Ok(Arc::new(Schema::new(f)))
}

/// Path of a session file.
pub fn session_path(dir: &Path, subject: &str, session: &str) -> PathBuf {
    dir.join(format!("subject={subject}"))
        .join(format!("session={session}"))
        .join("part-0000.parquet")
}

/// Writes one recording as `DIR/subject=…/session=…/part-0000.parquet`.
/// `toe_off_known = false` writes the toe-off columns as nulls.
pub fn write_recording(
    dir: &Path,
    rec: &Recording,
    toe_off_known: bool,
) -> Result<PathBuf, GaitError> {
    let schema = session_schema(rec.layout)?;
    let path = session_path(dir, &rec.subject, &rec.session);
    let parent = path.parent().expect("has parent");
    std::fs::create_dir_all(parent).map_err(|e| GaitError::io(parent, e))?;
    let l = &rec.labels;
    let mut cols: Vec<ArrayRef> = vec![Arc::new(Float64Array::from(rec.t_s.clone()))];
    for ch in &rec.channels {
        cols.push(Arc::new(Float32Array::from(ch.clone())));
    }
    cols.push(Arc::new(Float32Array::from(l.phase.clone())));
    cols.push(Arc::new(Float32Array::from(l.phase_rate.clone())));
    cols.push(Arc::new(Float32Array::from(l.phase_other.clone())));
    cols.push(Arc::new(StringArray::from_iter_values(
        l.terrain.iter().map(|t| t.code()),
    )));
    let b = |v: &Vec<bool>, known: bool| -> ArrayRef {
        if known {
            Arc::new(BooleanArray::from(v.clone()))
        } else {
            Arc::new(BooleanArray::from(vec![None::<bool>; v.len()]))
        }
    };
    cols.push(b(&l.transition, true));
    cols.push(b(&l.heel_strike, true));
    cols.push(b(&l.toe_off, toe_off_known));
    cols.push(b(&l.heel_strike_other, true));
    cols.push(b(&l.toe_off_other, toe_off_known));
    let batch = RecordBatch::try_new(schema.clone(), cols).map_err(|e| GaitError::Format {
        path: path.clone(),
        reason: e.to_string(),
    })?;
    let props = WriterProperties::builder()
        .set_compression(Compression::SNAPPY)
        .set_created_by(format!("exo-sim {}", env!("CARGO_PKG_VERSION")))
        .build();
    let file = std::fs::File::create(&path).map_err(|e| GaitError::io(&path, e))?;
    let mut w = ArrowWriter::try_new(file, schema, Some(props)).map_err(|e| GaitError::Format {
        path: path.clone(),
        reason: e.to_string(),
    })?;
    w.write(&batch).map_err(|e| GaitError::Format {
        path: path.clone(),
        reason: e.to_string(),
    })?;
    w.close().map_err(|e| GaitError::Format {
        path: path.clone(),
        reason: e.to_string(),
    })?;
    Ok(path)
}

/// Every session file of a dataset folder: (subject, session, path), sorted.
pub fn list_sessions(dir: &Path) -> Result<Vec<(String, String, PathBuf)>, GaitError> {
    let mut out = Vec::new();
    let rd = std::fs::read_dir(dir).map_err(|e| GaitError::io(dir, e))?;
    for e in rd.flatten() {
        let name = e.file_name().to_string_lossy().to_string();
        let Some(subject) = name.strip_prefix("subject=") else {
            continue;
        };
        let rd2 = std::fs::read_dir(e.path()).map_err(|err| GaitError::io(&e.path(), err))?;
        for s in rd2.flatten() {
            let sname = s.file_name().to_string_lossy().to_string();
            let Some(session) = sname.strip_prefix("session=") else {
                continue;
            };
            let mut parts: Vec<PathBuf> = std::fs::read_dir(s.path())
                .map_err(|err| GaitError::io(&s.path(), err))?
                .flatten()
                .map(|p| p.path())
                .filter(|p| p.extension().map(|x| x == "parquet").unwrap_or(false))
                .collect();
            parts.sort();
            for p in parts {
                out.push((subject.to_string(), session.to_string(), p));
            }
        }
    }
    out.sort();
    Ok(out)
}

/// Reads a session file back into a [`Recording`] (labels included).
pub fn read_recording(
    path: &Path,
    layout_id: &'static str,
    rate_hz: f64,
    subject: &str,
    session: &str,
) -> Result<Recording, GaitError> {
    let l = layout(layout_id)?;
    let fmt = |reason: String| GaitError::Format {
        path: path.to_path_buf(),
        reason,
    };
    let file = std::fs::File::open(path).map_err(|e| GaitError::io(path, e))?;
    let reader = ParquetRecordBatchReaderBuilder::try_new(file)
        .map_err(|e| fmt(e.to_string()))?
        .build()
        .map_err(|e| fmt(e.to_string()))?;
    let mut rec = Recording {
        subject: subject.into(),
        session: session.into(),
        layout: l.id,
        rate_hz,
        t_s: vec![],
        channels: vec![vec![]; l.n_channels()],
        labels: Labels::default(),
        strides: vec![],
    };
    for batch in reader {
        let batch = batch.map_err(|e| fmt(e.to_string()))?;
        let f64col = |name: &str| -> Result<Vec<f64>, GaitError> {
            let c = batch
                .column_by_name(name)
                .ok_or_else(|| fmt(format!("missing column `{name}`")))?;
            let a = c.as_any().downcast_ref::<Float64Array>().ok_or_else(|| {
                fmt(format!(
                    "column `{name}` is {}, expected f64",
                    c.data_type()
                ))
            })?;
            Ok(a.values().to_vec())
        };
        let f32col = |name: &str| -> Result<Vec<f32>, GaitError> {
            let c = batch
                .column_by_name(name)
                .ok_or_else(|| fmt(format!("missing column `{name}`")))?;
            let a = c.as_any().downcast_ref::<Float32Array>().ok_or_else(|| {
                fmt(format!(
                    "column `{name}` is {}, expected f32",
                    c.data_type()
                ))
            })?;
            Ok(a.values().to_vec())
        };
        let boolcol = |name: &str| -> Result<Vec<bool>, GaitError> {
            let c = batch
                .column_by_name(name)
                .ok_or_else(|| fmt(format!("missing column `{name}`")))?;
            let a = c
                .as_any()
                .downcast_ref::<BooleanArray>()
                .ok_or_else(|| fmt(format!("column `{name}` is not bool")))?;
            Ok((0..a.len()).map(|i| a.is_valid(i) && a.value(i)).collect())
        };
        rec.t_s.extend(f64col("t_s")?);
        for (j, ch) in l.channels.iter().enumerate() {
            rec.channels[j].extend(f32col(&ch.name)?);
        }
        let lab = &mut rec.labels;
        lab.phase.extend(f32col("phase")?);
        lab.phase_rate.extend(f32col("phase_rate")?);
        lab.phase_other.extend(f32col("phase_other")?);
        let tc = batch
            .column_by_name("terrain")
            .ok_or_else(|| fmt("missing column `terrain`".into()))?;
        let ta = tc
            .as_any()
            .downcast_ref::<StringArray>()
            .ok_or_else(|| fmt("column `terrain` is not utf8".into()))?;
        for i in 0..ta.len() {
            lab.terrain
                .push(Terrain::from_code(ta.value(i)).map_err(|e| fmt(e.to_string()))?);
        }
        lab.transition.extend(boolcol("transition")?);
        lab.heel_strike.extend(boolcol("heel_strike")?);
        lab.toe_off.extend(boolcol("toe_off")?);
        lab.heel_strike_other.extend(boolcol("heel_strike_other")?);
        lab.toe_off_other.extend(boolcol("toe_off_other")?);
    }
    Ok(rec)
}
