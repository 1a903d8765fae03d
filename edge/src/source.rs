//! Sample sources behind one trait: the simulator, replay of a dataset folder or of a CSV /
//! Parquet file through a channel mapping, and room for a hardware driver.
//!
//! A source hands the loop one sample at a time into a caller-owned buffer. The loop paces
//! itself ([`SampleSource::paced`] tells it whether the source blocks on its own clock, as a
//! hardware driver would); the simulator and replay sources hold their samples in memory, so
//! reading the next one never allocates or waits.

use exo_gait::dataset;
use exo_gait::recording::Recording;
use exo_schemas::SensorLayout;
use exo_sim::generic;
use std::path::{Path, PathBuf};

/// Errors of the sources.
#[derive(Debug, thiserror::Error)]
pub enum SourceError {
    /// Generating or importing the data failed.
    #[error(transparent)]
    Data(#[from] exo_sim::SimError),
    /// Reading a dataset folder failed.
    #[error(transparent)]
    Dataset(#[from] exo_gait::GaitError),
    /// The source's layout or rate does not match what the agent runs.
    #[error("source {what}: {reason}")]
    Mismatch {
        /// Which property.
        what: &'static str,
        /// Details.
        reason: String,
    },
    /// The source has no samples.
    #[error("source {0} has no samples")]
    Empty(String),
    /// The device stopped delivering samples (hardware drivers).
    #[error("device: {0}")]
    Device(String),
}

/// A stream of samples in a layout's channel order and SI units.
pub trait SampleSource: Send {
    /// The layout of the samples.
    fn layout(&self) -> &'static SensorLayout;
    /// Nominal sample rate, Hz.
    fn rate_hz(&self) -> f64;
    /// Writes the next sample into `out` (length = the layout's channels) and returns its time
    /// in seconds since the source started; `Ok(None)` at the end of the data.
    fn next_sample(&mut self, out: &mut [f32]) -> Result<Option<f64>, SourceError>;
    /// Whether `next_sample` blocks until the sample is due (a hardware driver); when false the
    /// loop paces the source on its own clock.
    fn paced(&self) -> bool {
        false
    }
    /// A short description for logs and status.
    fn describe(&self) -> String;
}

/// Plays recordings one after the other (sessions are joined with a 1 s gap in time), once or
/// looping forever.
pub struct RecordingSource {
    recs: Vec<Recording>,
    layout: &'static SensorLayout,
    rate_hz: f64,
    rec: usize,
    i: usize,
    offset_s: f64,
    looping: bool,
    what: String,
}

impl RecordingSource {
    /// A source over `recs` (all of one layout and rate).
    pub fn new(recs: Vec<Recording>, looping: bool, what: String) -> Result<Self, SourceError> {
        let first = recs
            .iter()
            .find(|r| !r.is_empty())
            .ok_or_else(|| SourceError::Empty(what.clone()))?;
        let layout = exo_schemas::layout(first.layout).map_err(exo_sim::SimError::from)?;
        let rate_hz = first.rate_hz;
        for r in &recs {
            if r.layout != layout.id {
                return Err(SourceError::Mismatch {
                    what: "layout",
                    reason: format!("{} is {}, the first is {}", r.session, r.layout, layout.id),
                });
            }
            if (r.rate_hz - rate_hz).abs() > 1e-9 {
                return Err(SourceError::Mismatch {
                    what: "rate",
                    reason: format!(
                        "{} is at {} Hz, the first at {rate_hz} Hz",
                        r.session, r.rate_hz
                    ),
                });
            }
        }
        Ok(RecordingSource {
            recs: recs.into_iter().filter(|r| !r.is_empty()).collect(),
            layout,
            rate_hz,
            rec: 0,
            i: 0,
            offset_s: 0.0,
            looping,
            what,
        })
    }

    /// Simulated walking of subject `subject` (0-based) of `seed`, `minutes` long.
    pub fn simulated(
        layout: &str,
        rate_hz: f64,
        seed: u64,
        subject: usize,
        minutes: f64,
        looping: bool,
        walk: usize,
    ) -> Result<Self, SourceError> {
        let recs = vec![exo_sim::simulate_walk(
            layout, rate_hz, seed, subject, minutes, walk,
        )?];
        let what = format!(
            "simulator ({layout}, {rate_hz} Hz, seed {seed}, {} walk {walk}, {minutes} min)",
            exo_sim::subject_id(subject)
        );
        RecordingSource::new(recs, looping, what)
    }

    /// Every session of `subject` in a dataset folder (the project's Parquet format).
    pub fn dataset(dir: &Path, subject: Option<&str>, looping: bool) -> Result<Self, SourceError> {
        let info = dataset::DatasetInfo::read(dir)?;
        let layout = exo_schemas::layout(&info.layout).map_err(exo_sim::SimError::from)?;
        let sessions = dataset::list_sessions(dir)?;
        let subject = match subject {
            Some(s) => s.to_string(),
            None => sessions
                .first()
                .map(|s| s.0.clone())
                .ok_or_else(|| SourceError::Empty(dir.display().to_string()))?,
        };
        let mut recs = Vec::new();
        for (subj, sess, path) in sessions.iter().filter(|s| s.0 == subject) {
            recs.push(dataset::read_recording(
                path,
                layout.id,
                info.rate_hz,
                subj,
                sess,
            )?);
        }
        let what = format!("replay of {} subject {subject}", dir.display());
        RecordingSource::new(recs, looping, what)
    }

    /// A CSV or Parquet recording read through a channel-mapping file.
    pub fn mapped(file: &Path, mapping: &Path, looping: bool) -> Result<Self, SourceError> {
        let m = generic::ChannelMapping::read(mapping)?;
        let rec = generic::read_mapped(file, &m, "replay", "replay")?;
        let what = format!(
            "replay of {} (mapping {})",
            file.display(),
            mapping.display()
        );
        RecordingSource::new(vec![rec], looping, what)
    }

    /// The recordings (labels included), for figures against the truth.
    pub fn recordings(&self) -> &[Recording] {
        &self.recs
    }
}

impl SampleSource for RecordingSource {
    fn layout(&self) -> &'static SensorLayout {
        self.layout
    }

    fn rate_hz(&self) -> f64 {
        self.rate_hz
    }

    fn next_sample(&mut self, out: &mut [f32]) -> Result<Option<f64>, SourceError> {
        loop {
            let Some(r) = self.recs.get(self.rec) else {
                if self.looping && !self.recs.is_empty() {
                    self.rec = 0;
                    continue;
                }
                return Ok(None);
            };
            if self.i >= r.len() {
                self.offset_s += r.t_s.last().copied().unwrap_or(0.0) - r.t_s[0] + 1.0;
                self.rec += 1;
                self.i = 0;
                continue;
            }
            for (o, ch) in out.iter_mut().zip(&r.channels) {
                *o = ch[self.i];
            }
            let t = r.t_s[self.i] - r.t_s[0] + self.offset_s;
            self.i += 1;
            return Ok(Some(t));
        }
    }

    fn describe(&self) -> String {
        self.what.clone()
    }
}

/// Where the agent's samples come from (the `source` section of the config).
#[derive(Debug, Clone, serde::Serialize, serde::Deserialize, PartialEq)]
#[serde(tag = "kind", rename_all = "snake_case", deny_unknown_fields)]
pub enum SourceConfig {
    /// The simulator.
    Sim {
        /// Layout id.
        #[serde(default = "default_layout")]
        layout: String,
        /// Sample rate, Hz.
        #[serde(default = "default_rate")]
        rate_hz: f64,
        /// Seed.
        #[serde(default)]
        seed: u64,
        /// Simulated subject (0-based).
        #[serde(default)]
        subject: usize,
        /// Minutes of walking generated (looped when `looping`).
        #[serde(default = "default_minutes")]
        minutes: f64,
        /// Start again at the end.
        #[serde(default = "yes")]
        looping: bool,
        /// Which walk of this subject (0-based): the same person on another terrain course
        /// and noise, e.g. a second walking bout that a model fine-tuned on the first has not
        /// seen.
        #[serde(default)]
        walk: usize,
    },
    /// Replay of a dataset folder.
    Dataset {
        /// The folder (with `dataset.json`).
        path: PathBuf,
        /// Subject to replay (default: the first).
        #[serde(default)]
        subject: Option<String>,
        /// Start again at the end.
        #[serde(default)]
        looping: bool,
    },
    /// Replay of a CSV or Parquet file through a channel mapping.
    Mapped {
        /// The recording.
        path: PathBuf,
        /// The JSON5 channel-mapping file (see docs/datasets.md).
        mapping: PathBuf,
        /// Start again at the end.
        #[serde(default)]
        looping: bool,
    },
}

fn default_layout() -> String {
    "hipexo10".into()
}
fn default_rate() -> f64 {
    100.0
}
fn default_minutes() -> f64 {
    10.0
}
fn yes() -> bool {
    true
}

impl Default for SourceConfig {
    fn default() -> Self {
        SourceConfig::Sim {
            layout: default_layout(),
            rate_hz: default_rate(),
            seed: 0,
            subject: 0,
            minutes: default_minutes(),
            looping: true,
            walk: 0,
        }
    }
}

impl SourceConfig {
    /// Opens the source.
    pub fn open(&self) -> Result<RecordingSource, SourceError> {
        match self {
            SourceConfig::Sim {
                layout,
                rate_hz,
                seed,
                subject,
                minutes,
                looping,
                walk,
            } => RecordingSource::simulated(
                layout, *rate_hz, *seed, *subject, *minutes, *looping, *walk,
            ),
            SourceConfig::Dataset {
                path,
                subject,
                looping,
            } => RecordingSource::dataset(path, subject.as_deref(), *looping),
            SourceConfig::Mapped {
                path,
                mapping,
                looping,
            } => RecordingSource::mapped(path, mapping, *looping),
        }
    }
}
