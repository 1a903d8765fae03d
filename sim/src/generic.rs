//! Generic import of a user's own recordings (CSV or Parquet) into the dataset format,
//! driven by a channel-mapping file.
//!
//! The mapping file (JSON5) names, for every channel of the target layout, the source column
//! and a scale factor to SI units, plus optional label columns:
//!
//! ```json5
//! {
//!   layout: "hipexo10",          // target layout id
//!   rate_hz: 200,                // nominal rate; used when there is no time column
//!   time: { column: "time_ms", scale: 0.001 },          // optional, to seconds
//!   channels: {
//!     hip_l_pos_rad: { column: "hip_left_deg", scale: 0.017453292519943295 },
//!     // … one entry per layout channel …
//!   },
//!   labels: {                    // all optional
//!     phase: { column: "gait_phase_pct", scale: 0.01 },  // → [0, 1)
//!     terrain: { column: "mode", map: { "0": "ST", "1": "LW" } },
//!     default_terrain: "LW",
//!   },
//! }
//! ```
//!
//! Every layout channel must be mapped. Each mapped column is checked against its unit after
//! scaling (accelerometers as a 3-axis magnitude per sensor), so that a column left in degrees,
//! deg/s or g is caught with a message that says
//! which scale would fix it. Without a phase column the phase labels are written as NaN
//! (unlabelled walking, for the cloud's retrospective labeller).

use crate::import::{rate_from_wraps, wraps};
use crate::SimError;
use arrow_array::RecordBatch;
use arrow_schema::DataType;
use exo_gait::dataset::{write_recording, DatasetInfo};
use exo_gait::recording::{transition_flags, Labels, Recording};
use exo_gait::GaitError;
use exo_schemas::{layout, Terrain};
use parquet::arrow::arrow_reader::ParquetRecordBatchReaderBuilder;
use std::collections::BTreeMap;
use std::path::Path;

/// One source column and its scale to the SI unit.
#[derive(Debug, Clone, serde::Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ColumnMap {
    /// Column name in the source file.
    pub column: String,
    /// Multiplier to SI (e.g. π/180 for degrees).
    #[serde(default = "one")]
    pub scale: f64,
    /// Added after scaling.
    #[serde(default)]
    pub offset: f64,
}

fn one() -> f64 {
    1.0
}

/// Terrain label column.
#[derive(Debug, Clone, serde::Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TerrainMap {
    /// Column name.
    pub column: String,
    /// Source value (as text) → terrain code; without a map the values must be codes.
    #[serde(default)]
    pub map: BTreeMap<String, String>,
}

/// Optional label columns.
#[derive(Debug, Clone, Default, serde::Deserialize)]
#[serde(deny_unknown_fields)]
pub struct LabelMap {
    /// Reference-leg phase (scaled to [0, 1)).
    pub phase: Option<ColumnMap>,
    /// Terrain.
    pub terrain: Option<TerrainMap>,
    /// Terrain when there is no terrain column (default LW).
    pub default_terrain: Option<String>,
}

/// The channel-mapping file.
#[derive(Debug, Clone, serde::Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ChannelMapping {
    /// Target layout id.
    pub layout: String,
    /// Nominal sample rate, Hz.
    pub rate_hz: f64,
    /// Time column (to seconds); without it t = i / rate.
    pub time: Option<ColumnMap>,
    /// Layout channel → source column.
    pub channels: BTreeMap<String, ColumnMap>,
    /// Label columns.
    #[serde(default)]
    pub labels: LabelMap,
}

impl ChannelMapping {
    /// Reads and validates a mapping file.
    pub fn read(path: &Path) -> Result<ChannelMapping, SimError> {
        let text = std::fs::read_to_string(path).map_err(|e| SimError::io(path, e))?;
        let m: ChannelMapping = json5::from_str(&text).map_err(|e| {
            SimError::Gait(GaitError::Format {
                path: path.to_path_buf(),
                reason: format!("channel mapping: {e}"),
            })
        })?;
        let l = layout(&m.layout)?;
        let fmt = |reason: String| {
            SimError::Gait(GaitError::Format {
                path: path.to_path_buf(),
                reason,
            })
        };
        for name in m.channels.keys() {
            if l.index_of(name).is_none() {
                return Err(fmt(format!(
                    "channel `{name}` is not in layout {} (its channels: {})",
                    l.id,
                    l.names().collect::<Vec<_>>().join(", ")
                )));
            }
        }
        let missing: Vec<&str> = l.names().filter(|n| !m.channels.contains_key(*n)).collect();
        if !missing.is_empty() {
            return Err(fmt(format!(
                "layout {} channels not mapped: {}",
                l.id,
                missing.join(", ")
            )));
        }
        if !(m.rate_hz.is_finite() && (10.0..=2000.0).contains(&m.rate_hz)) {
            return Err(fmt(format!("rate_hz {} outside 10..=2000", m.rate_hz)));
        }
        if let Some(t) = &m.labels.default_terrain {
            Terrain::from_code(t).map_err(|_| fmt(format!("default_terrain `{t}` unknown")))?;
        }
        if let Some(tm) = &m.labels.terrain {
            for (k, v) in &tm.map {
                Terrain::from_code(v)
                    .map_err(|_| fmt(format!("terrain map `{k}` → `{v}`: unknown terrain code")))?;
            }
        }
        Ok(m)
    }
}

/// A table read from CSV or Parquet: column name → values (numbers as f64, text kept).
struct Table {
    names: Vec<String>,
    num: Vec<Vec<f64>>,
    text: Vec<Vec<String>>,
}

impl Table {
    fn index(&self, name: &str, path: &Path) -> Result<usize, SimError> {
        self.names.iter().position(|n| n == name).ok_or_else(|| {
            SimError::Gait(GaitError::Format {
                path: path.to_path_buf(),
                reason: format!(
                    "column `{name}` not found (columns: {})",
                    self.names.join(", ")
                ),
            })
        })
    }
}

fn read_csv(path: &Path) -> Result<Table, SimError> {
    let text = std::fs::read_to_string(path).map_err(|e| SimError::io(path, e))?;
    let mut lines = text.lines().filter(|l| !l.trim().is_empty());
    let header = lines.next().ok_or_else(|| {
        SimError::Gait(GaitError::Format {
            path: path.to_path_buf(),
            reason: "empty file".into(),
        })
    })?;
    let delim = if header.contains(';') && !header.contains(',') {
        ';'
    } else {
        ','
    };
    let names: Vec<String> = header
        .split(delim)
        .map(|s| s.trim().trim_matches('"').to_string())
        .collect();
    let mut num = vec![Vec::new(); names.len()];
    let mut txt = vec![Vec::new(); names.len()];
    for (row, line) in lines.enumerate() {
        let cells: Vec<&str> = line.split(delim).collect();
        if cells.len() != names.len() {
            return Err(SimError::Gait(GaitError::Format {
                path: path.to_path_buf(),
                reason: format!(
                    "line {}: {} fields, header has {}",
                    row + 2,
                    cells.len(),
                    names.len()
                ),
            }));
        }
        for (j, c) in cells.iter().enumerate() {
            let c = c.trim().trim_matches('"');
            num[j].push(c.parse::<f64>().unwrap_or(f64::NAN));
            txt[j].push(c.to_string());
        }
    }
    Ok(Table {
        names,
        num,
        text: txt,
    })
}

fn read_parquet(path: &Path) -> Result<Table, SimError> {
    let f = std::fs::File::open(path).map_err(|e| SimError::io(path, e))?;
    let fmt = |reason: String| {
        SimError::Gait(GaitError::Format {
            path: path.to_path_buf(),
            reason,
        })
    };
    let reader = ParquetRecordBatchReaderBuilder::try_new(f)
        .and_then(|b| b.build())
        .map_err(|e| fmt(e.to_string()))?;
    let mut names = Vec::new();
    let mut num: Vec<Vec<f64>> = Vec::new();
    let mut text: Vec<Vec<String>> = Vec::new();
    for batch in reader {
        let batch: RecordBatch = batch.map_err(|e| fmt(e.to_string()))?;
        if names.is_empty() {
            names = batch
                .schema()
                .fields()
                .iter()
                .map(|f| f.name().clone())
                .collect();
            num = vec![Vec::new(); names.len()];
            text = vec![Vec::new(); names.len()];
        }
        for (j, col) in batch.columns().iter().enumerate() {
            let n = col.len();
            macro_rules! prim {
                ($t:ty) => {{
                    let a = col
                        .as_any()
                        .downcast_ref::<$t>()
                        .expect("type checked by match");
                    for i in 0..n {
                        let v = if a.is_null(i) {
                            f64::NAN
                        } else {
                            a.value(i) as f64
                        };
                        num[j].push(v);
                        text[j].push(if v.is_nan() {
                            String::new()
                        } else {
                            format!("{v}")
                        });
                    }
                }};
            }
            use arrow_array::*;
            match col.data_type() {
                DataType::Float64 => prim!(Float64Array),
                DataType::Float32 => prim!(Float32Array),
                DataType::Int64 => prim!(Int64Array),
                DataType::Int32 => prim!(Int32Array),
                DataType::Int16 => prim!(Int16Array),
                DataType::Int8 => prim!(Int8Array),
                DataType::UInt8 => prim!(UInt8Array),
                DataType::UInt16 => prim!(UInt16Array),
                DataType::UInt32 => prim!(UInt32Array),
                DataType::Utf8 => {
                    let a = col.as_any().downcast_ref::<StringArray>().expect("utf8");
                    for i in 0..n {
                        let s = if a.is_null(i) { "" } else { a.value(i) };
                        num[j].push(s.parse().unwrap_or(f64::NAN));
                        text[j].push(s.to_string());
                    }
                }
                _ => {
                    for _ in 0..n {
                        num[j].push(f64::NAN);
                        text[j].push(String::new());
                    }
                }
            }
        }
    }
    Ok(Table { names, num, text })
}

fn percentile_abs(v: &[f64], p: f64) -> f64 {
    let mut a: Vec<f64> = v
        .iter()
        .filter(|x| x.is_finite())
        .map(|x| x.abs())
        .collect();
    if a.is_empty() {
        return f64::NAN;
    }
    a.sort_by(|x, y| x.partial_cmp(y).expect("finite"));
    a[((a.len() - 1) as f64 * p).round() as usize]
}

/// Checks a scaled channel against its unit; returns a message naming the likely fix.
pub fn check_units(channel: &str, unit: &str, v: &[f64]) -> Result<(), String> {
    let finite = v.iter().filter(|x| x.is_finite()).count();
    if finite < v.len() / 2 {
        return Err(format!(
            "channel `{channel}`: {} of {} values are not numbers",
            v.len() - finite,
            v.len()
        ));
    }
    let p99 = percentile_abs(v, 0.99);
    match unit {
        // Hip and segment angles stay within ±π/2 in walking.
        "rad" if p99 > 3.5 => Err(format!(
            "channel `{channel}` (rad): 99th percentile |x| = {p99:.1}, looks like degrees (scale 0.017453292519943295)"
        )),
        // Walking angular rates stay below ~15 rad/s even at the shank; IMU gyros in deg/s read
        // tens to hundreds.
        "rad/s" if p99 > 40.0 => Err(format!(
            "channel `{channel}` (rad/s): 99th percentile |x| = {p99:.1}, looks like deg/s (scale 0.017453292519943295)"
        )),
        _ => Ok(()),
    }
}

/// Checks the accelerometer axes of one sensor together: in walking the magnitude of the
/// specific force stays near 1 g (median 9.81 m/s²), whatever the mounting; a median near 1
/// means the columns are in g, near 1000 in mg.
pub fn check_acc_group(sensor: &str, axes: &[&[f64]]) -> Result<(), String> {
    let n = axes.iter().map(|a| a.len()).min().unwrap_or(0);
    let mut mag: Vec<f64> = (0..n)
        .map(|i| axes.iter().map(|a| a[i] * a[i]).sum::<f64>().sqrt())
        .filter(|m| m.is_finite())
        .collect();
    if mag.is_empty() {
        return Ok(());
    }
    mag.sort_by(|x, y| x.partial_cmp(y).expect("finite"));
    let med = mag[mag.len() / 2];
    if (0.4..2.5).contains(&med) {
        Err(format!(
            "accelerometer `{sensor}` (m/s^2): median |a| = {med:.2}, looks like g (scale 9.80665)"
        ))
    } else if (400.0..2500.0).contains(&med) {
        Err(format!(
            "accelerometer `{sensor}` (m/s^2): median |a| = {med:.0}, looks like mg (scale 0.00980665)"
        ))
    } else if !(4.0..25.0).contains(&med) {
        Err(format!(
            "accelerometer `{sensor}` (m/s^2): median |a| = {med:.2}, expected about 9.81"
        ))
    } else {
        Ok(())
    }
}

/// Reads one CSV or Parquet recording with a mapping into a [`Recording`].
pub fn read_mapped(
    path: &Path,
    m: &ChannelMapping,
    subject: &str,
    session: &str,
) -> Result<Recording, SimError> {
    let l = layout(&m.layout)?;
    let table = match path.extension().and_then(|e| e.to_str()) {
        Some("parquet") => read_parquet(path)?,
        Some("csv") | Some("txt") => read_csv(path)?,
        _ => {
            return Err(SimError::Gait(GaitError::Format {
                path: path.to_path_buf(),
                reason: "expected a .csv or .parquet file".into(),
            }))
        }
    };
    let fmt = |reason: String| {
        SimError::Gait(GaitError::Format {
            path: path.to_path_buf(),
            reason,
        })
    };
    let n = table.num.first().map(|c| c.len()).unwrap_or(0);
    if n < 2 {
        return Err(fmt("fewer than 2 rows".into()));
    }
    let scaled = |c: &ColumnMap| -> Result<Vec<f64>, SimError> {
        let j = table.index(&c.column, path)?;
        Ok(table.num[j]
            .iter()
            .map(|v| v * c.scale + c.offset)
            .collect())
    };
    let t_s: Vec<f64> = match &m.time {
        Some(tc) => {
            let t = scaled(tc)?;
            let t0 = t[0];
            let t: Vec<f64> = t.iter().map(|x| x - t0).collect();
            if let Some(i) =
                (1..n).find(|&i| t[i].partial_cmp(&t[i - 1]) != Some(std::cmp::Ordering::Greater))
            {
                return Err(fmt(format!(
                    "time column `{}` not strictly increasing at row {}",
                    tc.column,
                    i + 1
                )));
            }
            t
        }
        None => (0..n).map(|i| i as f64 / m.rate_hz).collect(),
    };
    let mut channels = Vec::with_capacity(l.n_channels());
    for ch in &l.channels {
        let c = &m.channels[&ch.name];
        let v = scaled(c)?;
        check_units(&ch.name, ch.unit, &v)
            .map_err(|e| fmt(format!("{e} (column `{}`)", c.column)))?;
        channels.push(v);
    }
    let mut sensors: BTreeMap<&str, Vec<usize>> = BTreeMap::new();
    for (j, ch) in l.channels.iter().enumerate() {
        if let (Some((sensor, _)), "m/s^2") = (ch.name.split_once("_acc_"), ch.unit) {
            sensors.entry(sensor).or_default().push(j);
        }
    }
    for (sensor, idx) in sensors {
        let axes: Vec<&[f64]> = idx.iter().map(|&j| channels[j].as_slice()).collect();
        check_acc_group(sensor, &axes).map_err(fmt)?;
    }
    let channels: Vec<Vec<f32>> = channels
        .into_iter()
        .map(|v| v.into_iter().map(|x| x as f32).collect())
        .collect();
    let default_t = m
        .labels
        .default_terrain
        .as_deref()
        .map(Terrain::from_code)
        .transpose()?
        .unwrap_or(Terrain::LW);
    let terrain: Vec<Terrain> = match &m.labels.terrain {
        Some(tm) => {
            let j = table.index(&tm.column, path)?;
            table.text[j]
                .iter()
                .enumerate()
                .map(|(i, s)| {
                    let code = tm.map.get(s).map(String::as_str).unwrap_or(s.as_str());
                    Terrain::from_code(code).map_err(|_| {
                        fmt(format!(
                            "row {}: terrain value `{s}` of column `{}` is neither mapped nor a terrain code",
                            i + 2,
                            tm.column
                        ))
                    })
                })
                .collect::<Result<_, _>>()?
        }
        None => vec![default_t; n],
    };
    let (phase, phase_rate, heel_strike) = match &m.labels.phase {
        Some(pc) => {
            let p: Vec<f32> = scaled(pc)?
                .iter()
                .map(|x| x.rem_euclid(1.0) as f32)
                .collect();
            let hs = wraps(&p);
            let rate = rate_from_wraps(n, &hs);
            let mut flags = vec![false; n];
            for i in hs {
                flags[i] = true;
            }
            (p, rate, flags)
        }
        None => (vec![f32::NAN; n], vec![f32::NAN; n], vec![false; n]),
    };
    let rate_hz = if m.time.is_some() {
        (n - 1) as f64 / (t_s[n - 1] - t_s[0])
    } else {
        m.rate_hz
    };
    let transition = if m.labels.phase.is_some() {
        transition_flags(&t_s, &terrain, &phase_rate, rate_hz)
    } else {
        transition_flags(&t_s, &terrain, &vec![0.0; n], rate_hz)
    };
    Ok(Recording {
        subject: subject.to_string(),
        session: session.to_string(),
        layout: l.id,
        rate_hz: m.rate_hz,
        t_s,
        channels,
        labels: Labels {
            phase_other: vec![f32::NAN; n],
            phase,
            phase_rate,
            terrain,
            transition,
            heel_strike,
            toe_off: vec![false; n],
            heel_strike_other: vec![false; n],
            toe_off_other: vec![false; n],
        },
        strides: Vec::new(),
    })
}

/// Imports files (one session each) into the dataset at `out`.
pub fn import_mapped(
    files: &[std::path::PathBuf],
    mapping_path: &Path,
    subject: &str,
    out: &Path,
    mut progress: impl FnMut(&str),
) -> Result<DatasetInfo, SimError> {
    exo_schemas::keys::validate_id("subject", subject)?;
    let m = ChannelMapping::read(mapping_path)?;
    for (k, f) in files.iter().enumerate() {
        let session = format!("S{:02}", k + 1);
        let rec = read_mapped(f, &m, subject, &session)?;
        write_recording(out, &rec, false)?;
        progress(&f.display().to_string());
    }
    let mut subjects = match DatasetInfo::read(out) {
        Ok(info) if info.layout == m.layout => info.subjects,
        _ => Vec::new(),
    };
    if !subjects.iter().any(|s| s == subject) {
        subjects.push(subject.to_string());
    }
    let info = DatasetInfo {
        format: "exo-dataset".into(),
        version: 1,
        layout: m.layout.clone(),
        rate_hz: m.rate_hz,
        source: "mapped".into(),
        seed: None,
        generator: format!("exo-sim {} import mapped", env!("CARGO_PKG_VERSION")),
        subjects,
        notes: serde_json::json!({
            "mapping": mapping_path.display().to_string(),
            "files": files.iter().map(|f| f.display().to_string()).collect::<Vec<_>>(),
            "phase": if m.labels.phase.is_some() { "from the mapped phase column" } else { "unlabelled (NaN)" },
        }),
    };
    info.write(out)?;
    Ok(info)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn unit_checks_catch_degrees_and_g() {
        let deg: Vec<f64> = (0..100).map(|i| (i as f64 * 0.1).sin() * 40.0).collect();
        assert!(check_units("hip", "rad", &deg)
            .unwrap_err()
            .contains("degrees"));
        let g: Vec<f64> = (0..100).map(|i| 1.0 + 0.1 * (i as f64).sin()).collect();
        let z = vec![0.05; 100];
        assert!(check_acc_group("pelvis", &[&z, &g, &z])
            .unwrap_err()
            .contains("looks like g"));
        let ms2: Vec<f64> = g.iter().map(|x| x * 9.81).collect();
        assert!(check_acc_group("pelvis", &[&z, &ms2, &z]).is_ok());
        let dps: Vec<f64> = (0..100).map(|i| (i as f64 * 0.1).sin() * 200.0).collect();
        assert!(check_units("gyro", "rad/s", &dps)
            .unwrap_err()
            .contains("deg/s"));
        let ok: Vec<f64> = (0..100).map(|i| (i as f64 * 0.1).sin() * 0.7).collect();
        assert!(check_units("hip", "rad", &ok).is_ok());
    }
}
