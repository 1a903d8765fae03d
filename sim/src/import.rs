//! Importers: the `gt-hipexo` recordings into the dataset format, and resampling.

use crate::SimError;
use arrow_array::{Array, Float32Array, Float64Array, Int8Array, RecordBatch, StringArray};
use exo_gait::dataset::{write_recording, DatasetInfo};
use exo_gait::recording::{transition_flags, Labels, Recording};
use exo_gait::GaitError;
use exo_schemas::{layout, Terrain};
use parquet::arrow::arrow_reader::ParquetRecordBatchReaderBuilder;
use std::path::{Path, PathBuf};

/// `walk_mode` codes of gt-hipexo → terrain (the dataset README's reading of the codes).
pub fn walk_mode_terrain(mode: i8) -> Option<Terrain> {
    match mode {
        0 => Some(Terrain::ST),
        1 => Some(Terrain::LW),
        2 => Some(Terrain::SLA),
        3 => Some(Terrain::SLD),
        4 => Some(Terrain::SA),
        5 => Some(Terrain::SD),
        _ => None,
    }
}

/// Heel strikes as the samples where a phase series wraps from ≈1 to ≈0.
pub fn wraps(phase: &[f32]) -> Vec<usize> {
    (1..phase.len())
        .filter(|&i| phase[i] + 0.5 < phase[i - 1])
        .collect()
}

/// Phase rate 1/L per sample from the heel strikes (L = samples of the stride containing the
/// sample; outside the first and last strides the adjacent stride's L).
pub fn rate_from_wraps(n: usize, hs: &[usize]) -> Vec<f32> {
    let mut out = vec![0f32; n];
    if hs.len() < 2 {
        return out;
    }
    for k in 0..hs.len() - 1 {
        let l = (hs[k + 1] - hs[k]) as f32;
        for v in &mut out[hs[k]..hs[k + 1]] {
            *v = 1.0 / l;
        }
    }
    let first = out[hs[0]];
    for v in &mut out[..hs[0]] {
        *v = first;
    }
    let last = 1.0 / (hs[hs.len() - 1] - hs[hs.len() - 2]) as f32;
    for v in &mut out[hs[hs.len() - 1]..] {
        *v = last;
    }
    out
}

fn col<'a, T: 'static>(b: &'a RecordBatch, name: &str, path: &Path) -> Result<&'a T, SimError> {
    b.column_by_name(name)
        .ok_or_else(|| {
            SimError::Gait(GaitError::Format {
                path: path.to_path_buf(),
                reason: format!("missing column `{name}`"),
            })
        })?
        .as_any()
        .downcast_ref::<T>()
        .ok_or_else(|| {
            SimError::Gait(GaitError::Format {
                path: path.to_path_buf(),
                reason: format!("column `{name}` has an unexpected type"),
            })
        })
}

/// Reads one gt-hipexo subject file into one [`Recording`] per trial (native 200 Hz).
pub fn read_gt_hipexo_subject(path: &Path) -> Result<Vec<Recording>, SimError> {
    let l = layout("hipexo10")?;
    let file = std::fs::File::open(path).map_err(|e| SimError::io(path, e))?;
    let fmt = |e: String| {
        SimError::Gait(GaitError::Format {
            path: path.to_path_buf(),
            reason: e,
        })
    };
    let reader = ParquetRecordBatchReaderBuilder::try_new(file)
        .map_err(|e| fmt(e.to_string()))?
        .build()
        .map_err(|e| fmt(e.to_string()))?;
    struct Acc {
        subject: String,
        trial: String,
        t: Vec<f64>,
        ch: Vec<Vec<f32>>,
        mode: Vec<i8>,
        pl: Vec<f32>,
        pr: Vec<f32>,
    }
    let mut out: Vec<Acc> = Vec::new();
    for batch in reader {
        let b = batch.map_err(|e| fmt(e.to_string()))?;
        let subj = col::<StringArray>(&b, "subject", path)?;
        let trial = col::<StringArray>(&b, "trial", path)?;
        let t = col::<Float64Array>(&b, "t_s", path)?;
        let mode = col::<Int8Array>(&b, "walk_mode", path)?;
        let names = ["phase_l_cos", "phase_l_sin", "phase_r_cos", "phase_r_sin"];
        let ph: Vec<&Float32Array> = names
            .iter()
            .map(|n| col::<Float32Array>(&b, n, path))
            .collect::<Result<_, _>>()?;
        let chans: Vec<&Float32Array> = l
            .channels
            .iter()
            .map(|c| col::<Float32Array>(&b, &c.name, path))
            .collect::<Result<_, _>>()?;
        for i in 0..b.num_rows() {
            let tr = trial.value(i);
            if out.last().map(|a| a.trial != tr).unwrap_or(true) {
                out.push(Acc {
                    subject: subj.value(i).to_string(),
                    trial: tr.to_string(),
                    t: vec![],
                    ch: vec![vec![]; l.n_channels()],
                    mode: vec![],
                    pl: vec![],
                    pr: vec![],
                });
            }
            let a = out.last_mut().expect("pushed");
            a.t.push(t.value(i));
            for (j, c) in chans.iter().enumerate() {
                a.ch[j].push(c.value(i));
            }
            a.mode.push(mode.value(i));
            let phase = |c: f32, s: f32| (s.atan2(c) / std::f32::consts::TAU).rem_euclid(1.0) % 1.0;
            a.pl.push(phase(ph[0].value(i), ph[1].value(i)));
            a.pr.push(phase(ph[2].value(i), ph[3].value(i)));
        }
    }
    let mut recs = Vec::new();
    for a in out {
        let terrain: Vec<Terrain> = a
            .mode
            .iter()
            .map(|m| walk_mode_terrain(*m).ok_or_else(|| fmt(format!("unknown walk_mode {m}"))))
            .collect::<Result<_, _>>()?;
        recs.push(labelled(
            a.subject, a.trial, 200.0, a.t, a.ch, a.pl, a.pr, terrain,
        ));
    }
    Ok(recs)
}

#[allow(clippy::too_many_arguments)]
fn labelled(
    subject: String,
    session: String,
    rate_hz: f64,
    t_s: Vec<f64>,
    channels: Vec<Vec<f32>>,
    phase: Vec<f32>,
    phase_other: Vec<f32>,
    terrain: Vec<Terrain>,
) -> Recording {
    let n = t_s.len();
    let hs = wraps(&phase);
    let hs_o = wraps(&phase_other);
    let phase_rate = rate_from_wraps(n, &hs);
    let mut heel_strike = vec![false; n];
    for i in &hs {
        heel_strike[*i] = true;
    }
    let mut heel_strike_other = vec![false; n];
    for i in &hs_o {
        heel_strike_other[*i] = true;
    }
    let transition = transition_flags(&t_s, &terrain, &phase_rate, rate_hz);
    Recording {
        subject,
        session,
        layout: "hipexo10",
        rate_hz,
        t_s,
        channels,
        labels: Labels {
            phase,
            phase_rate,
            phase_other,
            terrain,
            transition,
            heel_strike,
            toe_off: vec![false; n],
            heel_strike_other,
            toe_off_other: vec![false; n],
        },
        strides: vec![],
    }
}

/// Linear-phase low-pass FIR (Hamming-windowed sinc), cut-off `fc` as a fraction of the
/// input sample rate, `taps` odd.
pub fn lowpass_fir(fc: f64, taps: usize) -> Vec<f64> {
    let m = (taps - 1) as f64 / 2.0;
    let mut h: Vec<f64> = (0..taps)
        .map(|i| {
            let x = i as f64 - m;
            let sinc = if x == 0.0 {
                2.0 * fc
            } else {
                (2.0 * std::f64::consts::PI * fc * x).sin() / (std::f64::consts::PI * x)
            };
            let w = 0.54 - 0.46 * (2.0 * std::f64::consts::PI * i as f64 / (taps - 1) as f64).cos();
            sinc * w
        })
        .collect();
    let s: f64 = h.iter().sum();
    for v in &mut h {
        *v /= s;
    }
    h
}

/// How a recording is low-passed before it is decimated.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Decimation {
    /// Zero-phase anti-aliasing FIR (Hamming-windowed sinc, 63 taps, cut-off at 80 % of the new
    /// Nyquist frequency): each kept sample also sees the samples after it, which no device can.
    #[default]
    ZeroPhase,
    /// Causal: each kept sample is the mean of the input samples since the last kept one (a
    /// boxcar of `factor` taps ending at it, as a sensor averaging over its output period does),
    /// so it depends on the past only; (factor − 1)/2 input samples of delay (2.5 ms at 200 →
    /// 100 Hz).
    Causal,
}

impl Decimation {
    /// As written in a dataset's notes.
    pub fn describe(self) -> &'static str {
        match self {
            Decimation::ZeroPhase => {
                "zero-phase Hamming FIR, 63 taps, cut-off 0.8 x new Nyquist, then decimation"
            }
            Decimation::Causal => {
                "causal: mean of the input samples since the last kept one (boxcar of the factor's taps ending at the kept sample)"
            }
        }
    }
}

/// Resamples a recording by an integer factor: zero-phase anti-aliasing FIR (cut-off at 80 %
/// of the new Nyquist frequency, 63 taps), then decimation; labels are taken at the kept
/// samples and heel strikes, rates and transitions recomputed at the new rate.
pub fn decimate(rec: &Recording, new_rate: f64) -> Result<Recording, SimError> {
    decimate_with(rec, new_rate, Decimation::ZeroPhase)
}

/// [`decimate`] with the low-pass of `how`.
pub fn decimate_with(
    rec: &Recording,
    new_rate: f64,
    how: Decimation,
) -> Result<Recording, SimError> {
    let factor = rec.rate_hz / new_rate;
    if (factor - factor.round()).abs() > 1e-9 || factor < 1.0 {
        return Err(SimError::Invalid(format!(
            "can only resample by an integer factor: {} Hz → {new_rate} Hz",
            rec.rate_hz
        )));
    }
    let f = factor.round() as usize;
    if f == 1 {
        return Ok(rec.clone());
    }
    let (h, half) = match how {
        Decimation::ZeroPhase => {
            let h = lowpass_fir(0.8 * 0.5 / f as f64, 63);
            let half = h.len() / 2;
            (h, half)
        }
        // Taps at offsets −(f − 1) … 0: the kept sample and the f − 1 before it.
        Decimation::Causal => (vec![1.0 / f as f64; f], f - 1),
    };
    let n = rec.len();
    let keep: Vec<usize> = (0..n).step_by(f).collect();
    let filt = |x: &[f32]| -> Vec<f32> {
        keep.iter()
            .map(|&i| {
                let mut acc = 0.0;
                for (k, hk) in h.iter().enumerate() {
                    // Mirror at the edges.
                    let j = i as isize + k as isize - half as isize;
                    let j = if j < 0 {
                        -j
                    } else if j >= n as isize {
                        2 * (n as isize - 1) - j
                    } else {
                        j
                    };
                    acc += hk * x[j.clamp(0, n as isize - 1) as usize] as f64;
                }
                acc as f32
            })
            .collect()
    };
    let channels = rec.channels.iter().map(|c| filt(c)).collect();
    let pick = |v: &[f32]| keep.iter().map(|&i| v[i]).collect::<Vec<f32>>();
    Ok(labelled(
        rec.subject.clone(),
        rec.session.clone(),
        new_rate,
        keep.iter().map(|&i| rec.t_s[i]).collect(),
        channels,
        pick(&rec.labels.phase),
        pick(&rec.labels.phase_other),
        keep.iter().map(|&i| rec.labels.terrain[i]).collect(),
    ))
}

/// The subject files (`AB*.parquet`) of a gt-hipexo folder, sorted.
pub fn gt_hipexo_files(src: &Path) -> Result<Vec<PathBuf>, SimError> {
    let mut files: Vec<PathBuf> = std::fs::read_dir(src)
        .map_err(|e| SimError::io(src, e))?
        .flatten()
        .map(|e| e.path())
        .filter(|p| p.extension().map(|x| x == "parquet").unwrap_or(false))
        .collect();
    files.sort();
    if files.is_empty() {
        return Err(SimError::Invalid(format!(
            "{}: no *.parquet subject files (is this the gt-hipexo folder?)",
            src.display()
        )));
    }
    Ok(files)
}

/// Converts the gt-hipexo folder `src` into a dataset at `out` (rate 200 or 100 Hz).
pub fn import_gt_hipexo(
    src: &Path,
    out: &Path,
    rate_hz: f64,
    how: Decimation,
    mut progress: impl FnMut(&str),
) -> Result<DatasetInfo, SimError> {
    let mut subjects = Vec::new();
    for f in gt_hipexo_files(src)? {
        let recs = read_gt_hipexo_subject(&f)?;
        for rec in recs {
            let rec = decimate_with(&rec, rate_hz, how)?;
            if !subjects.contains(&rec.subject) {
                subjects.push(rec.subject.clone());
            }
            write_recording(out, &rec, false)?;
        }
        progress(&f.file_name().unwrap_or_default().to_string_lossy());
    }
    let info = DatasetInfo {
        format: "exo-dataset".into(),
        version: 1,
        layout: "hipexo10".into(),
        rate_hz,
        source: "gt-hipexo".into(),
        seed: None,
        generator: format!("exo-sim {} import gt-hipexo", env!("CARGO_PKG_VERSION")),
        subjects,
        notes: serde_json::json!({
            "walk_mode": {"0": "ST", "1": "LW", "2": "SLA", "3": "SLD", "4": "SA", "5": "SD"},
            "phase": "atan2(phase_l_sin, phase_l_cos) / 2pi mod 1",
            "toe_off": "not labelled in the source (null)",
            "resampling": if rate_hz < 200.0 { how.describe() } else { "none (native 200 Hz)" },
        }),
    };
    info.write(out)?;
    Ok(info)
}
