//! The store: Parquet tables partitioned by fleet, device, date and session, the session
//! state that deduplicates batches, and the compaction of WAL segments into Parquet.
//!
//! # On disk
//! ```text
//! STORE/store.json                                  format marker
//! STORE/.lock                                       writer lock (ingest or import)
//! STORE/wal/seg-*.wal                               the write-ahead log (crate::wal)
//! STORE/state/sessions.json                         sessions, their stored seqs, compacted-through segment
//! STORE/quarantine/fleet=F/device=D/session=S/seg-<N>-seq-<seq>.arrows   batches set aside
//! STORE/tables/samples_<layout>/fleet=F/device=D/date=YYYY-MM-DD/session=S/part-*.parquet
//! STORE/tables/estimates/fleet=F/device=D/date=…/session=S/part-*.parquet
//! STORE/tables/events/fleet=F/device=D/date=…/session=S/part-*.parquet
//! STORE/tables/status/fleet=F/device=D/date=…/session=S/part-*.parquet
//! STORE/tables/sessions/sessions.parquet
//! STORE/tables/**/.<part>.crc32                     each Parquet file's CRC-32 and length
//! STORE/quarantine/tables/<table>/…                damaged Parquet files set aside by fsck
//! ```
//! The columns of each table are in `docs/storage.md`. A part file compacted from WAL
//! segment N is named `part-{N:010}.parquet`, so compacting a segment again (after a crash
//! between writing the files and recording it) rewrites the same files: nothing is stored
//! twice. Files are written beside their final name and renamed into place.
//!
//! `date` is the UTC day on which the store first received anything of the session.

use crate::wal::{self, Record, RecordKind};
use crate::CloudError;
use arrow::array::{
    ArrayRef, BooleanArray, Float32Array, Float64Array, RecordBatch, StringArray, UInt64Array,
};
use arrow::datatypes::{DataType, Field, Schema};
use exo_schemas::messages::JsonMessage;
use exo_schemas::{layout, DeviceStatus, GaitEvent, ImuBatch, PhaseEstimate};
use parquet::arrow::ArrowWriter;
use parquet::basic::Compression;
use parquet::file::properties::WriterProperties;
use serde::{Deserialize, Serialize};
use std::collections::{BTreeMap, HashMap};
use std::fs::File;
use std::path::{Path, PathBuf};
use std::sync::Arc;

// The label columns of a samples table, after the channels.
use exo_gait::dataset::LABEL_COLUMNS;

/// (fleet, device, session).
pub type SessionKey = (String, String, String);

/// A set of sequence numbers as sorted, disjoint, non-adjacent inclusive ranges.
#[derive(Debug, Clone, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct SeqSet(pub Vec<(u64, u64)>);

impl SeqSet {
    /// Whether `seq` is in the set.
    pub fn contains(&self, seq: u64) -> bool {
        let i = self.0.partition_point(|r| r.1 < seq);
        i < self.0.len() && self.0[i].0 <= seq
    }

    /// Adds `seq`; false if it was already there.
    pub fn insert(&mut self, seq: u64) -> bool {
        if self.contains(seq) {
            return false;
        }
        self.insert_range(seq, seq);
        true
    }

    /// Adds every seq of `lo..=hi` (one merge of ranges, whatever the width of the range).
    pub fn insert_range(&mut self, lo: u64, hi: u64) {
        if lo > hi {
            return;
        }
        // The ranges that overlap or touch lo..=hi are i..j; they merge into one.
        let i = self.0.partition_point(|r| r.1.saturating_add(1) < lo);
        let j = self.0.partition_point(|r| r.0 <= hi.saturating_add(1));
        if i >= j {
            self.0.insert(i, (lo, hi));
            return;
        }
        let merged = (lo.min(self.0[i].0), hi.max(self.0[j - 1].1));
        self.0.splice(i..j, [merged]);
    }

    /// The union of two sets (a merge of their ranges).
    pub fn union(&self, other: &SeqSet) -> SeqSet {
        let mut out = self.clone();
        for &(lo, hi) in &other.0 {
            out.insert_range(lo, hi);
        }
        out
    }

    /// The highest seq in the set.
    pub fn max(&self) -> Option<u64> {
        self.0.last().map(|r| r.1)
    }

    /// The highest seq h such that 0..=h are all in the set.
    pub fn watermark(&self) -> Option<u64> {
        self.0.first().filter(|r| r.0 == 0).map(|r| r.1)
    }

    /// Number of seqs in the set.
    pub fn len(&self) -> u64 {
        self.0
            .iter()
            .map(|r| (r.1 - r.0).saturating_add(1))
            .fold(0, u64::saturating_add)
    }

    /// Whether the set is empty.
    pub fn is_empty(&self) -> bool {
        self.0.is_empty()
    }

    /// The first missing seq and the end of that gap, if the set has one (from 0).
    pub fn first_gap(&self) -> Option<(u64, u64)> {
        match self.0.first() {
            None => None,
            Some(r) if r.0 > 0 => Some((0, r.0 - 1)),
            Some(r) => self.0.get(1).map(|n| (r.1 + 1, n.0 - 1)),
        }
    }
}

/// What the store knows of one device session.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SessionMeta {
    /// Fleet id.
    pub fleet: String,
    /// Device id.
    pub device: String,
    /// Session id.
    pub session: String,
    /// Layout of its samples (none until a batch arrived).
    pub layout: Option<String>,
    /// Nominal sample rate, Hz.
    pub rate_hz: f64,
    /// UTC day of the first reception, `YYYY-MM-DD` (the `date` partition).
    pub date: String,
    /// `live` (ingested) or `import:<dataset source>`.
    pub source: String,
    /// First and last reception, Unix ms.
    pub first_received_ms: u64,
    /// Last reception, Unix ms.
    pub last_received_ms: u64,
    /// Batch seqs stored.
    pub seqs: SeqSet,
    /// Seqs given up on (a gap older than the gap timeout) and acknowledged as if stored.
    pub skipped: SeqSet,
    /// Samples stored.
    pub samples: u64,
    /// Time of the first and last stored sample, s since the session start.
    pub t_first_s: Option<f64>,
    /// Time of the last stored sample.
    pub t_last_s: Option<f64>,
    /// Since when the lowest gap has been open unchanged, in ms of the ingestor's monotonic
    /// clock (a wall-clock step neither fires nor holds the gap timeout). Not kept across
    /// restarts: a gap's timeout starts again with the service.
    #[serde(skip)]
    pub gap_since_ms: Option<u64>,
    /// That gap (first and last missing seq) when it was last looked at: a gap that shrinks is
    /// still being filled, and its timeout starts again.
    #[serde(skip)]
    pub gap_seen: Option<(u64, u64)>,
}

impl SessionMeta {
    /// A new session first seen at `received_ms`.
    pub fn new(key: &SessionKey, received_ms: u64, source: &str) -> SessionMeta {
        SessionMeta {
            fleet: key.0.clone(),
            device: key.1.clone(),
            session: key.2.clone(),
            layout: None,
            rate_hz: 0.0,
            date: utc_date(received_ms),
            source: source.to_string(),
            first_received_ms: received_ms,
            last_received_ms: received_ms,
            seqs: SeqSet::default(),
            skipped: SeqSet::default(),
            samples: 0,
            t_first_s: None,
            t_last_s: None,
            gap_since_ms: None,
            gap_seen: None,
        }
    }

    /// The seqs stored or given up on (a copy only when some were given up on).
    pub fn covered(&self) -> std::borrow::Cow<'_, SeqSet> {
        if self.skipped.is_empty() {
            return std::borrow::Cow::Borrowed(&self.seqs);
        }
        std::borrow::Cow::Owned(self.seqs.union(&self.skipped))
    }

    /// Why `b` cannot belong to this session (another layout or sample rate than the batches
    /// stored so far), if it cannot.
    pub fn batch_mismatch(&self, b: &ImuBatch) -> Option<String> {
        let l = self.layout.as_deref()?;
        if l != b.layout {
            return Some(format!(
                "a {} batch in a {l} session (seq {})",
                b.layout, b.seq
            ));
        }
        if self.rate_hz != b.sample_rate_hz as f64 {
            return Some(format!(
                "a {} Hz batch in a {} Hz session (seq {})",
                b.sample_rate_hz, self.rate_hz, b.seq
            ));
        }
        None
    }

    /// The highest seq that may be acknowledged (stored or given up on, with all below).
    pub fn ack_watermark(&self) -> Option<u64> {
        self.covered().watermark()
    }

    /// Records a stored batch.
    pub fn add_batch(&mut self, b: &ImuBatch, received_ms: u64) {
        self.seqs.insert(b.seq);
        self.layout.get_or_insert_with(|| b.layout.clone());
        self.rate_hz = b.sample_rate_hz as f64;
        self.samples += b.n_samples() as u64;
        let (t0, t1) = (b.t0_s(), *b.t_s.last().unwrap_or(&0.0));
        self.t_first_s = Some(self.t_first_s.map_or(t0, |t| t.min(t0)));
        self.t_last_s = Some(self.t_last_s.map_or(t1, |t| t.max(t1)));
        self.last_received_ms = self.last_received_ms.max(received_ms);
    }

    fn key(&self) -> SessionKey {
        (
            self.fleet.clone(),
            self.device.clone(),
            self.session.clone(),
        )
    }
}

/// `STORE/state/sessions.json`.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct StoreState {
    /// Every WAL segment up to and including this one is in the Parquet tables.
    pub compacted_through: Option<u64>,
    /// The sessions.
    pub sessions: Vec<SessionMeta>,
}

impl StoreState {
    /// As a map by key.
    pub fn into_map(self) -> HashMap<SessionKey, SessionMeta> {
        self.sessions.into_iter().map(|s| (s.key(), s)).collect()
    }
}

/// The Unix-ms time now.
pub fn now_ms() -> u64 {
    std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map(|d| d.as_millis() as u64)
        .unwrap_or(0)
}

/// `YYYY-MM-DD` (UTC) of a Unix-ms time (the civil-from-days algorithm of H. Hinnant,
/// <https://howardhinnant.github.io/date_algorithms.html>).
pub fn utc_date(ms: u64) -> String {
    let z = (ms / 86_400_000) as i64 + 719_468;
    let era = z.div_euclid(146_097);
    let doe = z - era * 146_097;
    let yoe = (doe - doe / 1460 + doe / 36_524 - doe / 146_096) / 365;
    let doy = doe - (365 * yoe + yoe / 4 - yoe / 100);
    let mp = (5 * doy + 2) / 153;
    let d = doy - (153 * mp + 2) / 5 + 1;
    let m = if mp < 10 { mp + 3 } else { mp - 9 };
    let y = yoe + era * 400 + i64::from(m <= 2);
    format!("{y:04}-{m:02}-{d:02}")
}

/// A store folder.
#[derive(Debug, Clone)]
pub struct Store {
    root: PathBuf,
}

/// The exclusive writer lock of a store, released on drop.
#[derive(Debug)]
pub struct StoreLock {
    _file: File,
}

impl Store {
    /// Opens (creating if needed) the store at `root`.
    pub fn open(root: &Path) -> Result<Store, CloudError> {
        for d in ["wal", "state", "tables"] {
            let p = root.join(d);
            std::fs::create_dir_all(&p).map_err(CloudError::io(&p))?;
        }
        let marker = root.join("store.json");
        if marker.exists() {
            let text = std::fs::read_to_string(&marker).map_err(CloudError::io(&marker))?;
            let v: serde_json::Value =
                serde_json::from_str(&text).map_err(|e| CloudError::format(&marker, e))?;
            if v.get("format").and_then(|f| f.as_str()) != Some("exo-store") {
                return Err(CloudError::format(&marker, "not an exo store"));
            }
        } else {
            let text = serde_json::json!({"format": "exo-store", "version": 1}).to_string();
            std::fs::write(&marker, text + "\n").map_err(CloudError::io(&marker))?;
        }
        Ok(Store {
            root: root.to_path_buf(),
        })
    }

    /// Opens an existing store for reading (no folder is created).
    pub fn open_existing(root: &Path) -> Result<Store, CloudError> {
        if !root.join("store.json").exists() {
            return Err(CloudError::format(
                root,
                "no store here (store.json missing); ingest or import data first",
            ));
        }
        Ok(Store {
            root: root.to_path_buf(),
        })
    }

    /// The root folder.
    pub fn root(&self) -> &Path {
        &self.root
    }

    /// `STORE/wal`.
    pub fn wal_dir(&self) -> PathBuf {
        self.root.join("wal")
    }

    /// `STORE/tables`.
    pub fn tables_dir(&self) -> PathBuf {
        self.root.join("tables")
    }

    /// Takes the writer lock without waiting (an ingest and an import never write together).
    pub fn lock(&self) -> Result<StoreLock, CloudError> {
        let p = self.root.join(".lock");
        let f = File::options()
            .create(true)
            .truncate(false)
            .write(true)
            .open(&p)
            .map_err(CloudError::io(&p))?;
        use std::os::fd::AsRawFd;
        // SAFETY: flock on a file descriptor we own; no memory is shared.
        let r = unsafe { libc::flock(f.as_raw_fd(), libc::LOCK_EX | libc::LOCK_NB) };
        if r != 0 {
            return Err(CloudError::Locked(self.root.clone()));
        }
        Ok(StoreLock { _file: f })
    }

    fn state_path(&self) -> PathBuf {
        self.root.join("state").join("sessions.json")
    }

    /// Reads the session state (empty for a new store).
    pub fn load_state(&self) -> Result<StoreState, CloudError> {
        let p = self.state_path();
        match std::fs::read_to_string(&p) {
            Ok(t) => serde_json::from_str(&t).map_err(|e| CloudError::format(&p, e)),
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => Ok(StoreState::default()),
            Err(e) => Err(CloudError::io(&p)(e)),
        }
    }

    /// Writes the session state atomically, and the `sessions` table from it.
    pub fn save_state(&self, state: &StoreState) -> Result<(), CloudError> {
        let p = self.state_path();
        let text = serde_json::to_vec(state).map_err(|e| CloudError::format(&p, e))?;
        write_atomic(&p, &text)?;
        self.write_sessions_table(&state.sessions)
    }

    /// Folder of a session's part files in `table`.
    pub fn partition_dir(&self, table: &str, s: &SessionMeta) -> PathBuf {
        self.tables_dir()
            .join(table)
            .join(format!("fleet={}", s.fleet))
            .join(format!("device={}", s.device))
            .join(format!("date={}", s.date))
            .join(format!("session={}", s.session))
    }

    /// Writes the `sessions` table from `sessions` (also how `exo-cloud fsck` rebuilds it).
    pub fn write_sessions_table(&self, sessions: &[SessionMeta]) -> Result<(), CloudError> {
        let schema = Arc::new(Schema::new(vec![
            Field::new("fleet", DataType::Utf8, false),
            Field::new("device", DataType::Utf8, false),
            Field::new("session", DataType::Utf8, false),
            Field::new("layout", DataType::Utf8, true),
            Field::new("rate_hz", DataType::Float64, false),
            Field::new("date", DataType::Utf8, false),
            Field::new("source", DataType::Utf8, false),
            Field::new("first_received_ms", DataType::UInt64, false),
            Field::new("last_received_ms", DataType::UInt64, false),
            Field::new("batches", DataType::UInt64, false),
            Field::new("samples", DataType::UInt64, false),
            Field::new("t_first_s", DataType::Float64, true),
            Field::new("t_last_s", DataType::Float64, true),
            Field::new("skipped_batches", DataType::UInt64, false),
        ]));
        let s = |f: fn(&SessionMeta) -> String| -> ArrayRef {
            Arc::new(StringArray::from_iter_values(sessions.iter().map(f)))
        };
        let u = |f: fn(&SessionMeta) -> u64| -> ArrayRef {
            Arc::new(UInt64Array::from_iter_values(sessions.iter().map(f)))
        };
        let cols: Vec<ArrayRef> = vec![
            s(|m| m.fleet.clone()),
            s(|m| m.device.clone()),
            s(|m| m.session.clone()),
            Arc::new(StringArray::from_iter(
                sessions.iter().map(|m| m.layout.clone()),
            )),
            Arc::new(Float64Array::from_iter_values(
                sessions.iter().map(|m| m.rate_hz),
            )),
            s(|m| m.date.clone()),
            s(|m| m.source.clone()),
            u(|m| m.first_received_ms),
            u(|m| m.last_received_ms),
            u(|m| m.seqs.len()),
            u(|m| m.samples),
            Arc::new(Float64Array::from_iter(
                sessions.iter().map(|m| m.t_first_s),
            )),
            Arc::new(Float64Array::from_iter(sessions.iter().map(|m| m.t_last_s))),
            u(|m| m.skipped.len()),
        ];
        let batch = RecordBatch::try_new(schema, cols)
            .map_err(|e| CloudError::format(Path::new("sessions"), e))?;
        let p = self.tables_dir().join("sessions").join("sessions.parquet");
        write_parquet(&p, &batch)
    }

    /// Compacts WAL segment `id` into the Parquet tables using the session metadata of
    /// `state` (which must cover every record of the segment), then records it in the state
    /// and deletes the segment. Running it twice for the same segment writes the same files.
    pub fn compact_segment(
        &self,
        id: u64,
        state: &StoreState,
    ) -> Result<CompactReport, CloudError> {
        let path = wal::segment_path(&self.wal_dir(), id);
        let read = wal::read_segment(&path)?;
        let metas: HashMap<SessionKey, &SessionMeta> =
            state.sessions.iter().map(|s| (s.key(), s)).collect();
        let mut report = CompactReport {
            segment: id,
            torn_bytes: read.torn_bytes,
            ..Default::default()
        };
        // Each record decoded once, grouped by session and kind (with its index, so that a
        // quarantined batch keeps the bytes it arrived with).
        let mut groups: BTreeMap<(SessionKey, RecordKind), Group> = BTreeMap::new();
        for (i, r) in read.records.iter().enumerate() {
            match Decoded::of(r) {
                Ok(d) => {
                    let e = groups
                        .entry((d.session(), r.kind))
                        .or_insert_with(|| (r.received_ms, Vec::new()));
                    e.1.push((d, i));
                }
                Err(_) => report.undecodable += 1,
            }
        }
        let part = format!("part-{id:010}.parquet");
        for ((key, kind), (first_ms, records)) in groups {
            let fallback;
            let meta = match metas.get(&key) {
                Some(m) => *m,
                None => {
                    fallback = SessionMeta::new(&key, first_ms, "live");
                    &fallback
                }
            };
            macro_rules! pick {
                ($variant:path) => {
                    records
                        .into_iter()
                        .filter_map(|(d, _)| match d {
                            $variant(m) => Some(m),
                            _ => None,
                        })
                        .collect::<Vec<_>>()
                };
            }
            let (table, batch) = match kind {
                RecordKind::Imu => {
                    let mut batches = Vec::with_capacity(records.len());
                    // The session's layout and rate are those of its first stored batch (the
                    // state's, else this segment's first); a batch of another shape is set
                    // aside, never squeezed into the session's columns.
                    let mut shape = meta.clone();
                    for (d, i) in records {
                        let Decoded::Imu(b) = d else { continue };
                        if shape.layout.is_none() {
                            shape.layout = Some(b.layout.clone());
                            shape.rate_hz = b.sample_rate_hz as f64;
                        }
                        match shape.batch_mismatch(&b) {
                            Some(why) => {
                                self.quarantine(id, &key, &b, &read.records[i].payload, &why)?;
                                report.quarantined += 1;
                            }
                            None => batches.push(b),
                        }
                    }
                    let Some(first) = batches.first() else {
                        continue;
                    };
                    let layout = first.layout.clone();
                    report.samples += batches.iter().map(|b| b.n_samples() as u64).sum::<u64>();
                    (
                        format!("samples_{layout}"),
                        samples_batch(&layout, &batches)?,
                    )
                }
                RecordKind::Phase => {
                    let v = pick!(Decoded::Phase);
                    report.estimates += v.len() as u64;
                    ("estimates".to_string(), estimates_batch(&v)?)
                }
                RecordKind::Event => {
                    let v = pick!(Decoded::Event);
                    report.events += v.len() as u64;
                    ("events".to_string(), events_batch(&v)?)
                }
                RecordKind::Status => {
                    let v: Vec<(u64, DeviceStatus)> = records
                        .into_iter()
                        .filter_map(|(d, _)| match d {
                            Decoded::Status(t, m) => Some((t, m)),
                            _ => None,
                        })
                        .collect();
                    report.statuses += v.len() as u64;
                    ("status".to_string(), status_batch(&v)?)
                }
            };
            if batch.num_rows() == 0 {
                continue;
            }
            let dir = self.partition_dir(&table, meta);
            write_parquet(&dir.join(&part), &batch)?;
            report.files += 1;
        }
        let mut st = state.clone();
        st.compacted_through = Some(id);
        self.save_state(&st)?;
        std::fs::remove_file(&path).map_err(CloudError::io(&path))?;
        wal::sync_dir(&self.wal_dir())?;
        Ok(report)
    }

    /// `STORE/quarantine`: batches a segment held that do not fit their session.
    pub fn quarantine_dir(&self) -> PathBuf {
        self.root.join("quarantine")
    }

    /// Sets a batch aside: its bytes as received (an Arrow IPC stream any reader opens) and a
    /// line saying why, under `quarantine/fleet=F/device=D/session=S/`. Named by segment and
    /// seq, so that compacting the segment again writes the same files.
    fn quarantine(
        &self,
        segment: u64,
        key: &SessionKey,
        b: &ImuBatch,
        payload: &[u8],
        why: &str,
    ) -> Result<(), CloudError> {
        let dir = self
            .quarantine_dir()
            .join(format!("fleet={}", key.0))
            .join(format!("device={}", key.1))
            .join(format!("session={}", key.2));
        let stem = format!("seg-{segment:010}-seq-{}", b.seq);
        tracing::warn!(
            fleet = %key.0, device = %key.1, session = %key.2, seq = b.seq, reason = why,
            "batch quarantined at compaction"
        );
        write_atomic(&dir.join(format!("{stem}.arrows")), payload)?;
        write_atomic(
            &dir.join(format!("{stem}.txt")),
            format!("{why}\n").as_bytes(),
        )
    }
}

/// A segment's records of one session and kind: the first reception time, and each record
/// decoded with its index in the segment.
type Group = (u64, Vec<(Decoded, usize)>);

/// What compacting one segment wrote.
#[derive(Debug, Default, Clone, PartialEq, Serialize)]
pub struct CompactReport {
    /// The segment.
    pub segment: u64,
    /// Parquet files written.
    pub files: u64,
    /// Samples written.
    pub samples: u64,
    /// Estimates written.
    pub estimates: u64,
    /// Events written.
    pub events: u64,
    /// Status messages written.
    pub statuses: u64,
    /// Records that no longer decode (never expected: they were validated on ingest).
    pub undecodable: u64,
    /// Batches set aside in `quarantine/` (another layout or rate than their session's).
    pub quarantined: u64,
    /// Bytes of a torn tail.
    pub torn_bytes: u64,
}

/// A WAL record decoded (every record was validated when it was accepted).
#[derive(Debug, Clone)]
pub enum Decoded {
    /// A sample batch.
    Imu(ImuBatch),
    /// A phase estimate.
    Phase(PhaseEstimate),
    /// A gait event.
    Event(GaitEvent),
    /// A heartbeat, with its reception time (Unix ms).
    Status(u64, DeviceStatus),
}

impl Decoded {
    /// Decodes a record's payload by its kind.
    pub fn of(r: &Record) -> Result<Decoded, CloudError> {
        Ok(match r.kind {
            RecordKind::Imu => Decoded::Imu(ImuBatch::decode(&r.payload)?),
            RecordKind::Phase => Decoded::Phase(PhaseEstimate::decode(&r.payload)?),
            RecordKind::Event => Decoded::Event(GaitEvent::decode(&r.payload)?),
            RecordKind::Status => Decoded::Status(r.received_ms, DeviceStatus::decode(&r.payload)?),
        })
    }

    /// The (fleet, device, session) it belongs to.
    pub fn session(&self) -> SessionKey {
        let (f, d, s) = match self {
            Decoded::Imu(m) => (&m.fleet, &m.device, &m.session),
            Decoded::Phase(m) => (&m.fleet, &m.device, &m.session),
            Decoded::Event(m) => (&m.fleet, &m.device, &m.session),
            Decoded::Status(_, m) => (&m.fleet, &m.device, &m.session),
        };
        (f.clone(), d.clone(), s.clone())
    }
}

/// The Arrow schema of `samples_<layout>`: `seq` (null for imported data), `t_s`, the
/// layout's channels, then the label columns (null until known).
pub fn samples_schema(layout_id: &str) -> Result<Arc<Schema>, CloudError> {
    let l = layout(layout_id)?;
    let mut f = vec![
        Field::new("seq", DataType::UInt64, true),
        Field::new("t_s", DataType::Float64, false),
    ];
    for ch in &l.channels {
        f.push(Field::new(&ch.name, DataType::Float32, false));
    }
    for name in &LABEL_COLUMNS[..3] {
        f.push(Field::new(*name, DataType::Float32, true));
    }
    f.push(Field::new("terrain", DataType::Utf8, true));
    for name in &LABEL_COLUMNS[4..] {
        f.push(Field::new(*name, DataType::Boolean, true));
    }
    Ok(Arc::new(Schema::new(f)))
}

/// Labels of samples, one entry per sample (all optional).
#[derive(Debug, Clone, Default)]
pub struct LabelColumns {
    /// φ.
    pub phase: Vec<Option<f32>>,
    /// φ' (1/L per sample).
    pub phase_rate: Vec<Option<f32>>,
    /// The other leg's φ.
    pub phase_other: Vec<Option<f32>>,
    /// Terrain code.
    pub terrain: Vec<Option<String>>,
    /// Transition flag.
    pub transition: Vec<Option<bool>>,
    /// Reference-leg heel strike.
    pub heel_strike: Vec<Option<bool>>,
    /// Reference-leg toe-off.
    pub toe_off: Vec<Option<bool>>,
    /// Other-leg heel strike.
    pub heel_strike_other: Vec<Option<bool>>,
    /// Other-leg toe-off.
    pub toe_off_other: Vec<Option<bool>>,
}

impl LabelColumns {
    /// All-null labels for `n` samples.
    pub fn unknown(n: usize) -> LabelColumns {
        LabelColumns {
            phase: vec![None; n],
            phase_rate: vec![None; n],
            phase_other: vec![None; n],
            terrain: vec![None; n],
            transition: vec![None; n],
            heel_strike: vec![None; n],
            toe_off: vec![None; n],
            heel_strike_other: vec![None; n],
            toe_off_other: vec![None; n],
        }
    }
}

/// A samples record batch from columns.
pub fn samples_from_columns(
    layout_id: &str,
    seq: Vec<Option<u64>>,
    t_s: Vec<f64>,
    channels: Vec<Vec<f32>>,
    labels: LabelColumns,
) -> Result<RecordBatch, CloudError> {
    let schema = samples_schema(layout_id)?;
    let mut cols: Vec<ArrayRef> = vec![
        Arc::new(UInt64Array::from(seq)),
        Arc::new(Float64Array::from(t_s)),
    ];
    for ch in channels {
        cols.push(Arc::new(Float32Array::from(ch)));
    }
    cols.push(Arc::new(Float32Array::from(labels.phase)));
    cols.push(Arc::new(Float32Array::from(labels.phase_rate)));
    cols.push(Arc::new(Float32Array::from(labels.phase_other)));
    cols.push(Arc::new(StringArray::from(labels.terrain)));
    for b in [
        labels.transition,
        labels.heel_strike,
        labels.toe_off,
        labels.heel_strike_other,
        labels.toe_off_other,
    ] {
        cols.push(Arc::new(BooleanArray::from(b)));
    }
    RecordBatch::try_new(schema, cols)
        .map_err(|e| CloudError::format(Path::new(&format!("samples_{layout_id}")), e))
}

/// The samples of some batches of one session (in seq order).
pub fn samples_batch(layout_id: &str, batches: &[ImuBatch]) -> Result<RecordBatch, CloudError> {
    let l = layout(layout_id)?;
    let c = l.n_channels();
    if let Some(b) = batches
        .iter()
        .find(|b| b.layout != layout_id || b.samples.len() != b.n_samples() * c)
    {
        return Err(CloudError::format(
            Path::new(&format!("samples_{layout_id}")),
            format!(
                "batch seq {} is {} with {} values for {} samples, not {layout_id}",
                b.seq,
                b.layout,
                b.samples.len(),
                b.n_samples()
            ),
        ));
    }
    let mut sorted: Vec<&ImuBatch> = batches.iter().collect();
    sorted.sort_by_key(|b| b.seq);
    let n: usize = sorted.iter().map(|b| b.n_samples()).sum();
    let mut seq = Vec::with_capacity(n);
    let mut t = Vec::with_capacity(n);
    let mut ch = vec![Vec::with_capacity(n); c];
    for b in sorted {
        for i in 0..b.n_samples() {
            seq.push(Some(b.seq));
            t.push(b.t_s[i]);
            for (j, col) in ch.iter_mut().enumerate() {
                col.push(b.samples[i * c + j]);
            }
        }
    }
    samples_from_columns(layout_id, seq, t, ch, LabelColumns::unknown(n))
}

fn estimates_batch(v: &[PhaseEstimate]) -> Result<RecordBatch, CloudError> {
    let schema = Arc::new(Schema::new(vec![
        Field::new("t_s", DataType::Float64, false),
        Field::new("phase", DataType::Float32, false),
        Field::new("phase_rate_hz", DataType::Float32, false),
        Field::new("phase_rate_pct", DataType::Float32, false),
        Field::new("phase_other", DataType::Float32, false),
        Field::new("terrain", DataType::Utf8, true),
        Field::new("terrain_confidence", DataType::Float32, false),
        Field::new("model_version", DataType::UInt64, false),
        Field::new("flags", DataType::UInt64, false),
        Field::new("fallback", DataType::Boolean, false),
    ]));
    let f = |g: fn(&PhaseEstimate) -> f32| -> ArrayRef {
        Arc::new(Float32Array::from_iter_values(v.iter().map(g)))
    };
    let cols: Vec<ArrayRef> = vec![
        Arc::new(Float64Array::from_iter_values(v.iter().map(|e| e.t_s))),
        f(|e| e.phase),
        f(|e| e.phase_rate_hz),
        f(|e| e.phase_rate_pct_per_sample),
        f(|e| e.phase_other),
        Arc::new(StringArray::from_iter(
            v.iter().map(|e| e.terrain.map(|t| t.code())),
        )),
        f(|e| e.terrain_confidence),
        Arc::new(UInt64Array::from_iter_values(
            v.iter().map(|e| e.model_version),
        )),
        Arc::new(UInt64Array::from_iter_values(
            v.iter().map(|e| e.flags.0 as u64),
        )),
        Arc::new(BooleanArray::from_iter(
            v.iter()
                .map(|e| Some(e.flags.has(exo_schemas::PhaseFlags::FALLBACK))),
        )),
    ];
    RecordBatch::try_new(schema, cols).map_err(|e| CloudError::format(Path::new("estimates"), e))
}

fn events_batch(v: &[GaitEvent]) -> Result<RecordBatch, CloudError> {
    let schema = Arc::new(Schema::new(vec![
        Field::new("t_s", DataType::Float64, false),
        Field::new("leg", DataType::Utf8, false),
        Field::new("event", DataType::Utf8, false),
        Field::new("stride_s", DataType::Float32, false),
        Field::new("terrain", DataType::Utf8, true),
        Field::new("model_version", DataType::UInt64, false),
    ]));
    let cols: Vec<ArrayRef> = vec![
        Arc::new(Float64Array::from_iter_values(v.iter().map(|e| e.t_s))),
        Arc::new(StringArray::from_iter_values(v.iter().map(
            |e| match e.leg {
                exo_schemas::Leg::Left => "left",
                exo_schemas::Leg::Right => "right",
            },
        ))),
        Arc::new(StringArray::from_iter_values(v.iter().map(
            |e| match e.event {
                exo_schemas::GaitEventKind::HeelStrike => "heel_strike",
                exo_schemas::GaitEventKind::ToeOff => "toe_off",
            },
        ))),
        Arc::new(Float32Array::from_iter_values(v.iter().map(|e| e.stride_s))),
        Arc::new(StringArray::from_iter(
            v.iter().map(|e| e.terrain.map(|t| t.code())),
        )),
        Arc::new(UInt64Array::from_iter_values(
            v.iter().map(|e| e.model_version),
        )),
    ];
    RecordBatch::try_new(schema, cols).map_err(|e| CloudError::format(Path::new("events"), e))
}

fn status_batch(v: &[(u64, DeviceStatus)]) -> Result<RecordBatch, CloudError> {
    let schema = Arc::new(Schema::new(vec![
        Field::new("received_ms", DataType::UInt64, false),
        Field::new("t_s", DataType::Float64, false),
        Field::new("model_version", DataType::UInt64, false),
        Field::new("tick_p50_us", DataType::Float32, false),
        Field::new("tick_p99_us", DataType::Float32, false),
        Field::new("tick_max_us", DataType::Float32, false),
        Field::new("deadline_misses", DataType::UInt64, false),
        Field::new("ticks", DataType::UInt64, false),
        Field::new("spool_depth", DataType::UInt64, false),
        Field::new("fallback", DataType::Boolean, false),
        Field::new("fallback_s", DataType::Float64, false),
        Field::new("counters", DataType::Utf8, false),
    ]));
    let u = |g: fn(&DeviceStatus) -> u64| -> ArrayRef {
        Arc::new(UInt64Array::from_iter_values(v.iter().map(|(_, s)| g(s))))
    };
    let f = |g: fn(&DeviceStatus) -> f32| -> ArrayRef {
        Arc::new(Float32Array::from_iter_values(v.iter().map(|(_, s)| g(s))))
    };
    let cols: Vec<ArrayRef> = vec![
        Arc::new(UInt64Array::from_iter_values(v.iter().map(|(r, _)| *r))),
        Arc::new(Float64Array::from_iter_values(v.iter().map(|(_, s)| s.t_s))),
        u(|s| s.model_version),
        f(|s| s.tick_p50_us),
        f(|s| s.tick_p99_us),
        f(|s| s.tick_max_us),
        u(|s| s.deadline_misses),
        u(|s| s.ticks),
        u(|s| s.spool_depth),
        Arc::new(BooleanArray::from_iter(
            v.iter().map(|(_, s)| Some(s.fallback)),
        )),
        Arc::new(Float64Array::from_iter_values(
            v.iter().map(|(_, s)| s.fallback_s),
        )),
        Arc::new(StringArray::from_iter_values(v.iter().map(|(_, s)| {
            serde_json::to_string(&s.counters).unwrap_or_default()
        }))),
    ];
    RecordBatch::try_new(schema, cols).map_err(|e| CloudError::format(Path::new("status"), e))
}

/// Writes `bytes` to `path` through a temporary file, fsync and rename.
pub fn write_atomic(path: &Path, bytes: &[u8]) -> Result<(), CloudError> {
    let dir = path.parent().expect("a file path");
    std::fs::create_dir_all(dir).map_err(CloudError::io(dir))?;
    let tmp = path.with_extension("tmp");
    {
        use std::io::Write;
        let mut f = File::create(&tmp).map_err(CloudError::io(&tmp))?;
        f.write_all(bytes).map_err(CloudError::io(&tmp))?;
        f.sync_all().map_err(CloudError::io(&tmp))?;
    }
    std::fs::rename(&tmp, path).map_err(CloudError::io(path))?;
    wal::sync_dir(dir)
}

/// The checksum file of the Parquet file `path`: `.<stem>.crc32` beside it (hidden, so scans of
/// `*.parquet` and the partition index never see it). Each line is `<crc32 hex> <length>`, the
/// CRC-32 and length of an accepted content of the file; `exo-cloud fsck` checks the file
/// against it ([`crate::fsck`]).
pub fn checksum_path(path: &Path) -> PathBuf {
    let stem = path
        .file_stem()
        .map(|n| n.to_string_lossy().to_string())
        .unwrap_or_default();
    path.with_file_name(format!(".{stem}.crc32"))
}

/// The accepted (CRC-32, length) pairs of `path`'s checksum file; empty when there is none or
/// it cannot be read (a file then counts as unverified, not damaged).
pub fn read_checksums(path: &Path) -> Vec<(u32, u64)> {
    let Ok(text) = std::fs::read_to_string(checksum_path(path)) else {
        return Vec::new();
    };
    text.lines()
        .filter_map(|l| {
            let (c, n) = l.trim().split_once(' ')?;
            Some((u32::from_str_radix(c, 16).ok()?, n.parse().ok()?))
        })
        .collect()
}

fn write_checksums(path: &Path, sums: &[(u32, u64)]) -> Result<(), CloudError> {
    let text: String = sums.iter().map(|(c, n)| format!("{c:08x} {n}\n")).collect();
    let p = checksum_path(path);
    let tmp = p.with_extension("crc32.tmp");
    {
        use std::io::Write;
        let mut f = File::create(&tmp).map_err(CloudError::io(&tmp))?;
        f.write_all(text.as_bytes()).map_err(CloudError::io(&tmp))?;
        f.sync_all().map_err(CloudError::io(&tmp))?;
    }
    std::fs::rename(&tmp, &p).map_err(CloudError::io(&p))
}

/// A file writer that keeps the CRC-32 and length of what went through it.
struct Summed {
    file: File,
    crc: crc32fast::Hasher,
    len: u64,
}

impl std::io::Write for Summed {
    fn write(&mut self, buf: &[u8]) -> std::io::Result<usize> {
        let n = self.file.write(buf)?;
        self.crc.update(&buf[..n]);
        self.len += n as u64;
        Ok(n)
    }
    fn flush(&mut self) -> std::io::Result<()> {
        self.file.flush()
    }
}

/// Writes one record batch as a zstd Parquet file, atomically (temporary file, fsync, rename),
/// with its checksum file ([`checksum_path`]). A file that replaces another is accepted by its
/// checksum file before and after the rename (the new content's line is added first, the old
/// one dropped after), so a crash at any point leaves a file its checksum file accepts.
pub fn write_parquet(path: &Path, batch: &RecordBatch) -> Result<(), CloudError> {
    let dir = path.parent().expect("a file path");
    std::fs::create_dir_all(dir).map_err(CloudError::io(dir))?;
    let tmp = dir.join(format!(
        ".{}.tmp",
        path.file_name()
            .map(|n| n.to_string_lossy())
            .unwrap_or_default()
    ));
    let props = WriterProperties::builder()
        .set_compression(Compression::ZSTD(Default::default()))
        .set_created_by(format!("exo-cloud {}", env!("CARGO_PKG_VERSION")))
        .build();
    let file = Summed {
        file: File::create(&tmp).map_err(CloudError::io(&tmp))?,
        crc: crc32fast::Hasher::new(),
        len: 0,
    };
    let mut w = ArrowWriter::try_new(file, batch.schema(), Some(props))
        .map_err(|e| CloudError::format(path, e))?;
    w.write(batch).map_err(|e| CloudError::format(path, e))?;
    let summed = w.into_inner().map_err(|e| CloudError::format(path, e))?;
    summed.file.sync_all().map_err(CloudError::io(&tmp))?;
    let sum = (summed.crc.finalize(), summed.len);
    drop(summed.file);
    let old: Vec<(u32, u64)> = if path.exists() {
        read_checksums(path)
    } else {
        Vec::new()
    };
    let mut accepted = old.clone();
    if !accepted.contains(&sum) {
        accepted.push(sum);
    }
    write_checksums(path, &accepted)?;
    std::fs::rename(&tmp, path).map_err(CloudError::io(path))?;
    if accepted.len() > 1 {
        write_checksums(path, &[sum])?;
    }
    wal::sync_dir(dir)
}

/// Renames the Parquet file `from` (written by [`write_parquet`]) to `to`, replacing it, with
/// the same checksum-file protocol: `to`'s checksum file accepts both contents until the
/// rename is done.
pub fn rename_part(from: &Path, to: &Path) -> Result<(), CloudError> {
    let new = read_checksums(from);
    let mut accepted = if to.exists() {
        read_checksums(to)
    } else {
        Vec::new()
    };
    for s in &new {
        if !accepted.contains(s) {
            accepted.push(*s);
        }
    }
    if !new.is_empty() {
        write_checksums(to, &accepted)?;
    }
    std::fs::rename(from, to).map_err(CloudError::io(to))?;
    if !new.is_empty() && accepted.len() > new.len() {
        write_checksums(to, &new)?;
    }
    remove_if_present(&checksum_path(from))
}

/// Removes a Parquet file and its checksum file (either may already be gone).
pub fn remove_part(path: &Path) -> Result<(), CloudError> {
    remove_if_present(path)?;
    remove_if_present(&checksum_path(path))
}

fn remove_if_present(path: &Path) -> Result<(), CloudError> {
    match std::fs::remove_file(path) {
        Ok(()) => Ok(()),
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => Ok(()),
        Err(e) => Err(CloudError::io(path)(e)),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn seq_sets_merge_and_report_gaps() {
        let mut s = SeqSet::default();
        assert!(s.insert(2));
        assert!(s.insert(0));
        assert_eq!(s.watermark(), Some(0));
        assert_eq!(s.first_gap(), Some((1, 1)));
        assert!(!s.insert(2));
        assert!(s.insert(1));
        assert_eq!(s.0, vec![(0, 2)]);
        assert_eq!(s.watermark(), Some(2));
        s.insert(5);
        s.insert(4);
        assert_eq!(s.0, vec![(0, 2), (4, 5)]);
        assert!(s.contains(4) && !s.contains(3) && !s.contains(6));
        assert_eq!(s.len(), 5);
        let mut late = SeqSet::default();
        late.insert(3);
        assert_eq!(late.watermark(), None);
        assert_eq!(late.first_gap(), Some((0, 2)));
    }

    /// Ranges against a plain set of seqs, over random inserts of seqs and ranges.
    #[test]
    fn seq_sets_match_a_plain_set() {
        let mut rng = 0x9E37_79B9_7F4A_7C15u64;
        let mut next = |m: u64| {
            rng ^= rng << 13;
            rng ^= rng >> 7;
            rng ^= rng << 17;
            rng % m
        };
        for _ in 0..200 {
            let mut s = SeqSet::default();
            let mut plain = std::collections::BTreeSet::new();
            for _ in 0..30 {
                let lo = next(60);
                let hi = lo + next(5);
                if next(2) == 0 {
                    assert_eq!(s.insert(lo), plain.insert(lo));
                } else {
                    s.insert_range(lo, hi);
                    plain.extend(lo..=hi);
                }
                assert_eq!(s.len(), plain.len() as u64);
                for w in s.0.windows(2) {
                    assert!(
                        w[0].1 + 1 < w[1].0,
                        "disjoint, non-adjacent, sorted: {:?}",
                        s.0
                    );
                }
                for q in 0..70 {
                    assert_eq!(s.contains(q), plain.contains(&q));
                }
            }
            let mut other = SeqSet::default();
            other.insert_range(next(60), 70);
            let u = s.union(&other);
            for q in 0..80 {
                assert_eq!(u.contains(q), s.contains(q) || other.contains(q));
            }
        }
    }

    /// The widest ranges cost one merge: seq sets never loop over seqs.
    #[test]
    fn huge_ranges_are_one_merge() {
        let mut s = SeqSet::default();
        s.insert(u64::MAX - 1);
        s.insert_range(0, u64::MAX - 2);
        assert_eq!(s.0, vec![(0, u64::MAX - 1)]);
        assert_eq!(s.watermark(), Some(u64::MAX - 1));
        s.insert(u64::MAX);
        assert_eq!(s.len(), u64::MAX, "saturates instead of overflowing");
        let k = ("f".into(), "d".into(), "s".into());
        let mut m = SessionMeta::new(&k, 0, "live");
        m.seqs.insert(0);
        m.seqs.insert(1 << 52);
        m.skipped.insert_range(1, (1 << 52) - 1);
        assert_eq!(m.ack_watermark(), Some(1 << 52));
    }

    #[test]
    fn skipped_seqs_count_for_the_ack_only() {
        let k = ("f".into(), "d".into(), "s".into());
        let mut m = SessionMeta::new(&k, 0, "live");
        m.seqs.insert(0);
        m.seqs.insert(3);
        assert_eq!(m.ack_watermark(), Some(0));
        m.skipped.insert_range(1, 2);
        assert_eq!(m.ack_watermark(), Some(3));
        assert!(
            !m.seqs.contains(1),
            "a skipped seq is still accepted if it arrives"
        );
    }

    #[test]
    fn utc_dates() {
        assert_eq!(utc_date(0), "1970-01-01");
        // 2026-12-14T23:30:00Z
        assert_eq!(utc_date(1_797_291_000_000), "2026-12-14");
        // 2024-02-29T12:00:00Z (leap day)
        assert_eq!(utc_date(1_709_208_000_000), "2024-02-29");
    }
}
