//! Durable ingest: validate, deduplicate by (device, session, seq), append to the WAL,
//! `fdatasync`, and only then acknowledge; segments are compacted into Parquet in the
//! background.
//!
//! [`Ingestor`] is the single writer (no Zenoh in it, so it is tested on its own);
//! [`crate::service`] feeds it from Zenoh subscribers and publishes the `Ack`s it returns.
//!
//! # Acknowledgements
//! An `Ack` carries the highest seq h of a device session such that every batch 0..=h is
//! durable (the device deletes its spooled batches up to h). A batch that arrives ahead of a
//! gap is stored at once and acknowledged when the gap fills. A gap that stays open longer
//! than `gap_timeout_s` (the device dropped those batches under its spool cap, or they were
//! rejected as malformed) is given up on: counted in `gaps_skipped`, recorded in the session's
//! `skipped` set, and acknowledged so that the device's spool does not stall; a batch of the
//! gap that still arrives later is stored. The timeout runs while the gap stays the same: a gap
//! that is being filled (its ends move) is never given up on, so a stray batch far ahead of a
//! streaming device cannot make the cloud acknowledge batches the device has not sent yet. A
//! duplicate is not stored again and is answered with the current watermark (its ack was
//! probably lost).
//!
//! # Refused batches
//! A batch whose layout or sample rate differs from its session's (the session's first stored
//! batch decides), or whose seq is more than `max_seq_ahead` past the session's highest stored
//! seq, is refused and counted (`session_mismatch`, `seq_ahead`); it is not stored and earns
//! no ack. Seq sets are sets of ranges, so no operation costs more for a larger seq.

use crate::store::{SessionKey, SessionMeta, Store, StoreLock, StoreState};
use crate::wal::{self, RecordKind, SegmentWriter};
use crate::CloudError;
use exo_schemas::{Ack, DeviceStatus, GaitEvent, ImuBatch, PhaseEstimate};
use serde::{Deserialize, Serialize};
use std::collections::{BTreeMap, HashMap};
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::mpsc::{Receiver, Sender};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

/// Ingest tuning (the `ingest` section of the cloud config).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct IngestConfig {
    /// Roll the WAL segment (and compact it) once it holds this many bytes.
    pub roll_bytes: u64,
    /// ... or once it is this many seconds old.
    pub roll_s: f64,
    /// Give up on a gap in a session's seqs after this many seconds (see the module docs).
    pub gap_timeout_s: f64,
    /// Most messages appended between two fsyncs.
    pub max_group: usize,
    /// Messages the subscriber → writer queue holds; a full queue drops (counted; unacked
    /// batches are re-sent by the devices).
    pub queue: usize,
    /// Store `PhaseEstimate`s.
    pub phase: bool,
    /// Store `GaitEvent`s.
    pub events: bool,
    /// Store `DeviceStatus` heartbeats.
    pub status: bool,
    /// Label live sessions once they go quiet (retrospective labels, on the compactor thread).
    pub label: bool,
    /// A live session with no data for this long is labelled, s.
    pub label_after_quiet_s: f64,
    /// Labeller calibration file (`exo-cloud labels calibrate`); default: the one shipped for the
    /// session's layout and rate (`Calibration::shipped`, fitted on simulated walking).
    pub label_calibration: Option<std::path::PathBuf>,
    /// Refuse a batch whose seq is more than this past its session's highest stored seq (the
    /// first batch of a session: past 0). The default, 10⁷ batches, is more than 11 days of
    /// walking at 10 batches a second: far beyond what a device's spool drops in an outage.
    pub max_seq_ahead: u64,
    /// Messages a second one device may have admitted, over all its streams; beyond it (and
    /// its burst) its messages are dropped before the writer queue and counted
    /// (`rate_limited`). An honest device sends about 110 a second at 100 Hz (an estimate per
    /// sample, 10 batches, events, a heartbeat) and re-sends its backlog at 50 batches a
    /// second: the default is many times that, and keeps one flooding device from filling
    /// the queue the others share.
    pub device_rate: f64,
    /// Messages one device may send at once above `device_rate` (a reconnect's backlog).
    pub device_burst: f64,
}

impl Default for IngestConfig {
    fn default() -> Self {
        IngestConfig {
            roll_bytes: 64 << 20,
            roll_s: 30.0,
            gap_timeout_s: 600.0,
            max_group: 4096,
            queue: 65_536,
            phase: true,
            events: true,
            status: true,
            label: true,
            label_after_quiet_s: 60.0,
            label_calibration: None,
            max_seq_ahead: 10_000_000,
            device_rate: 2_000.0,
            device_burst: 20_000.0,
        }
    }
}

impl IngestConfig {
    /// Checks the values.
    pub fn validate(&self) -> Result<(), CloudError> {
        let bad = |field: &str, reason: &str| {
            Err(CloudError::Config {
                field: format!("ingest.{field}"),
                reason: reason.into(),
            })
        };
        if self.roll_bytes < 4096 {
            return bad("roll_bytes", "must be at least 4096");
        }
        if !(self.roll_s > 0.0 && self.roll_s.is_finite()) {
            return bad("roll_s", "must be a positive number of seconds");
        }
        if self.gap_timeout_s.is_nan() || self.gap_timeout_s <= 0.0 {
            return bad("gap_timeout_s", "must be positive");
        }
        if self.max_group == 0 || self.queue == 0 {
            return bad("max_group/queue", "must be positive");
        }
        if self.max_seq_ahead == 0 {
            return bad("max_seq_ahead", "must be positive");
        }
        if !(self.device_rate > 0.0 && self.device_rate.is_finite()) {
            return bad(
                "device_rate",
                "must be a positive number of messages a second",
            );
        }
        if !(self.device_burst >= 1.0 && self.device_burst.is_finite()) {
            return bad("device_burst", "must be at least 1 message");
        }
        Ok(())
    }
}

/// Per-device admission: a token bucket per `exo/<fleet>/<device>` key prefix, checked on the
/// subscriber threads before a message is decoded or queued, so one device sending far above
/// its rate takes at most `device_rate` of the writer's work and never the queue's room.
#[derive(Debug)]
pub struct Admission {
    rate: f64,
    burst: f64,
    clock: Instant,
    buckets: Mutex<HashMap<String, (f64, f64)>>,
}

/// Most devices the admission tracks at once; past it the buckets start again (a burst for
/// everyone, never a refusal).
const MAX_TRACKED_DEVICES: usize = 1 << 17;

impl Admission {
    /// Buckets of `cfg.device_rate` messages a second, `cfg.device_burst` deep.
    pub fn new(cfg: &IngestConfig) -> Admission {
        Admission {
            rate: cfg.device_rate,
            burst: cfg.device_burst,
            clock: Instant::now(),
            buckets: Mutex::new(HashMap::new()),
        }
    }

    /// Whether the message on `key` (`exo/<fleet>/<device>/…`) is admitted; a refusal is
    /// counted in `rate_limited`.
    pub fn admit(&self, key: &str, counters: &Counters) -> bool {
        let device = match key.match_indices('/').nth(2) {
            Some((i, _)) => &key[..i],
            None => key,
        };
        let now = self.clock.elapsed().as_secs_f64();
        let Ok(mut buckets) = self.buckets.lock() else {
            return true;
        };
        if !buckets.contains_key(device) {
            if buckets.len() >= MAX_TRACKED_DEVICES {
                buckets.clear();
            }
            buckets.insert(device.to_string(), (self.burst, now));
        }
        let Some((tokens, last)) = buckets.get_mut(device) else {
            return true;
        };
        *tokens = (*tokens + (now - *last) * self.rate).min(self.burst);
        *last = now;
        if *tokens >= 1.0 {
            *tokens -= 1.0;
            true
        } else {
            bump(&counters.rate_limited, 1);
            false
        }
    }
}

/// A decoded message from a device, with the bytes that go into the WAL.
#[derive(Debug, Clone)]
pub enum Incoming {
    /// A sample batch.
    Imu(Box<ImuBatch>, Vec<u8>),
    /// A phase estimate.
    Phase(Box<PhaseEstimate>, Vec<u8>),
    /// A gait event.
    Event(Box<GaitEvent>, Vec<u8>),
    /// A heartbeat.
    Status(Box<DeviceStatus>, Vec<u8>),
}

impl Incoming {
    /// The (fleet, device, session) of the message.
    pub fn session(&self) -> SessionKey {
        let k = |f: &str, d: &str, s: &str| (f.to_string(), d.to_string(), s.to_string());
        match self {
            Incoming::Imu(m, _) => k(&m.fleet, &m.device, &m.session),
            Incoming::Phase(m, _) => k(&m.fleet, &m.device, &m.session),
            Incoming::Event(m, _) => k(&m.fleet, &m.device, &m.session),
            Incoming::Status(m, _) => k(&m.fleet, &m.device, &m.session),
        }
    }
}

/// The ingest's counters (shared with the service and its status query).
#[derive(Debug, Default)]
pub struct Counters {
    /// Messages received per stream, valid or not.
    pub received: AtomicU64,
    /// Batches stored.
    pub stored_batches: AtomicU64,
    /// Samples stored.
    pub stored_samples: AtomicU64,
    /// Estimates, events and statuses stored.
    pub stored_other: AtomicU64,
    /// Batches already stored (not stored again).
    pub duplicates: AtomicU64,
    /// Payloads that failed to decode or validate.
    pub malformed: AtomicU64,
    /// Payloads over the size cap.
    pub oversized: AtomicU64,
    /// Payloads whose ids differ from the key they were published on.
    pub key_mismatch: AtomicU64,
    /// Messages dropped because the writer queue was full.
    pub queue_full: AtomicU64,
    /// Messages dropped because their device sent more than `device_rate` (and its burst).
    pub rate_limited: AtomicU64,
    /// `Ack`s published.
    pub acks: AtomicU64,
    /// WAL group commits (fsyncs).
    pub syncs: AtomicU64,
    /// WAL write or sync failures (nothing of that group was acknowledged).
    pub wal_errors: AtomicU64,
    /// Messages of failed groups forgotten again (the devices re-send them).
    pub wal_rolled_back: AtomicU64,
    /// Segments compacted into Parquet.
    pub compacted_segments: AtomicU64,
    /// Compaction failures (the segment stays in the WAL and is retried).
    pub compaction_errors: AtomicU64,
    /// Batches given up on after the gap timeout.
    pub gaps_skipped: AtomicU64,
    /// Torn WAL bytes found at recovery.
    pub torn_bytes: AtomicU64,
    /// Sessions labelled after they went quiet.
    pub labelled_sessions: AtomicU64,
    /// Labelling failures (logged; the session keeps its unlabelled samples).
    pub label_errors: AtomicU64,
    /// Batches refused because their layout or rate differs from their session's.
    pub session_mismatch: AtomicU64,
    /// Batches refused because their seq is too far ahead of their session's.
    pub seq_ahead: AtomicU64,
    /// Batches set aside at compaction (`quarantine/`): a segment held a batch that does not
    /// fit its session (written before the check above existed).
    pub quarantined: AtomicU64,
    /// Panics caught in the service's worker threads (compactor, queries, rollout,
    /// fine-tuning): the job failed, the thread went on.
    pub worker_panics: AtomicU64,
}

impl Counters {
    /// A snapshot by name.
    pub fn snapshot(&self) -> BTreeMap<&'static str, u64> {
        let g = |a: &AtomicU64| a.load(Ordering::Relaxed);
        BTreeMap::from([
            ("received", g(&self.received)),
            ("stored_batches", g(&self.stored_batches)),
            ("stored_samples", g(&self.stored_samples)),
            ("stored_other", g(&self.stored_other)),
            ("duplicates", g(&self.duplicates)),
            ("malformed", g(&self.malformed)),
            ("oversized", g(&self.oversized)),
            ("key_mismatch", g(&self.key_mismatch)),
            ("queue_full", g(&self.queue_full)),
            ("rate_limited", g(&self.rate_limited)),
            ("acks", g(&self.acks)),
            ("syncs", g(&self.syncs)),
            ("wal_errors", g(&self.wal_errors)),
            ("wal_rolled_back", g(&self.wal_rolled_back)),
            ("compacted_segments", g(&self.compacted_segments)),
            ("compaction_errors", g(&self.compaction_errors)),
            ("gaps_skipped", g(&self.gaps_skipped)),
            ("torn_bytes", g(&self.torn_bytes)),
            ("labelled_sessions", g(&self.labelled_sessions)),
            ("label_errors", g(&self.label_errors)),
            ("session_mismatch", g(&self.session_mismatch)),
            ("seq_ahead", g(&self.seq_ahead)),
            ("quarantined", g(&self.quarantined)),
            ("worker_panics", g(&self.worker_panics)),
        ])
    }
}

fn bump(a: &AtomicU64, n: u64) {
    a.fetch_add(n, Ordering::Relaxed);
}

/// Runs `f`, turning a panic into an error (counted in `worker_panics`): a worker thread's job
/// fails, the thread does not.
pub fn catch_panic<T>(
    what: &str,
    counters: &Counters,
    f: impl FnOnce() -> Result<T, CloudError>,
) -> Result<T, CloudError> {
    match std::panic::catch_unwind(std::panic::AssertUnwindSafe(f)) {
        Ok(r) => r,
        Err(p) => {
            bump(&counters.worker_panics, 1);
            let msg = p
                .downcast_ref::<&str>()
                .map(|s| s.to_string())
                .or_else(|| p.downcast_ref::<String>().cloned())
                .unwrap_or_else(|| "a panic".into());
            tracing::error!(what, panic = %msg, "worker job panicked; the thread goes on");
            Err(CloudError::Thread(format!("{what} panicked: {msg}")))
        }
    }
}

/// What [`Ingestor::accept`] did with a message.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Accepted {
    /// Appended to the WAL (durable at the next commit).
    Stored,
    /// Already stored; not stored again.
    Duplicate,
    /// Refused: does not fit its session, or too far ahead (see the module docs); counted.
    Refused,
}

/// A Parquet write another part of the cloud hands to the compactor thread.
type TableJob = Box<dyn FnOnce() -> Result<(), CloudError> + Send>;

enum Job {
    Compact {
        segment: u64,
        state: StoreState,
    },
    Label {
        sessions: Vec<SessionMeta>,
    },
    /// A table written from records kept outside the WAL (the registry's `models` and
    /// `templates`), with where to say it is done.
    Table {
        what: &'static str,
        write: TableJob,
        done: std::sync::mpsc::SyncSender<Result<(), CloudError>>,
    },
}

/// The compactor's job queue, shared by the [`Ingestor`] and its [`TableWriter`]s: `None`
/// once the ingestor closes, so the compactor ends when its queue is drained.
type Jobs = Arc<Mutex<Option<Sender<Job>>>>;

fn send(jobs: &Jobs, job: Job) -> bool {
    match jobs.lock() {
        Ok(g) => g.as_ref().is_some_and(|tx| tx.send(job).is_ok()),
        Err(_) => false,
    }
}

/// Runs Parquet writes on the store's compactor thread, so that while an [`Ingestor`] holds a
/// store every Parquet file of it has one writer (the registry's tables go through it in the
/// service: [`crate::rollout::Registry::routed`]). Cloned freely; it does not keep the
/// compactor alive after the ingestor closes.
#[derive(Clone)]
pub struct TableWriter {
    jobs: Jobs,
    pending: Arc<Mutex<u64>>,
}

impl TableWriter {
    /// How long [`TableWriter::write`] waits for the compactor (which may be retrying a
    /// segment on a full disk).
    pub const WAIT: Duration = Duration::from_secs(120);

    /// Runs `write` (which writes the table `what`) on the compactor thread after the jobs
    /// queued before it, and returns its result.
    pub fn write(
        &self,
        what: &'static str,
        write: impl FnOnce() -> Result<(), CloudError> + Send + 'static,
    ) -> Result<(), CloudError> {
        let (done, rx) = std::sync::mpsc::sync_channel(1);
        *self.pending.lock().expect("pending") += 1;
        let job = Job::Table {
            what,
            write: Box::new(write),
            done,
        };
        if !send(&self.jobs, job) {
            *self.pending.lock().expect("pending") -= 1;
            return Err(CloudError::Thread(format!(
                "table {what}: the store's compactor has stopped"
            )));
        }
        match rx.recv_timeout(Self::WAIT) {
            Ok(r) => r,
            Err(_) => Err(CloudError::Thread(format!(
                "table {what}: the compactor did not write it within {} s",
                Self::WAIT.as_secs()
            ))),
        }
    }
}

/// The single writer of a store.
pub struct Ingestor {
    store: Store,
    _lock: StoreLock,
    cfg: IngestConfig,
    sessions: HashMap<SessionKey, SessionMeta>,
    segment: Option<SegmentWriter>,
    segment_opened: Instant,
    next_segment: u64,
    touched: HashMap<SessionKey, bool>,
    last_acked: HashMap<SessionKey, u64>,
    counters: Arc<Counters>,
    jobs: Jobs,
    compactor: Option<std::thread::JoinHandle<()>>,
    pending: Arc<Mutex<u64>>,
    sent_for_labels: std::collections::HashSet<SessionKey>,
    last_label_check: Instant,
    /// The origin of the monotonic clock the timers (gap timeout, quiet time before labelling)
    /// run on: a step of the wall clock never fires or holds them.
    clock: Instant,
    /// Monotonic ms of each session's last stored message in this run.
    last_data: HashMap<SessionKey, u64>,
    /// The sessions the current group (what the next commit makes durable) changed, as they
    /// were before it (`None`: the group opened them), and its stored counts: a failed write
    /// or sync puts them back, so the devices' re-sends are taken as new, not as duplicates.
    group: HashMap<SessionKey, Option<SessionMeta>>,
    group_counts: [u64; 3],
    /// Set when the ingestor closes: the compactor stops retrying a failing segment soon.
    closing: Arc<std::sync::atomic::AtomicBool>,
}

impl Ingestor {
    /// Opens the store for writing: takes its lock, loads the session state, replays the WAL
    /// segments not yet compacted (cutting a torn tail) and queues them for compaction.
    #[tracing::instrument(skip_all, fields(store = %store.root().display()))]
    pub fn open(
        store: Store,
        cfg: IngestConfig,
        counters: Arc<Counters>,
    ) -> Result<Ingestor, CloudError> {
        cfg.validate()?;
        let lock = store.lock()?;
        crate::labels::relabel::finish_replacement(&store)?;
        let state = store.load_state()?;
        let through = state.compacted_through;
        let mut sessions = state.into_map();
        let wal_dir = store.wal_dir();
        let mut replay = Vec::new();
        let mut next_segment = through.map_or(0, |t| t + 1);
        for id in wal::list_segments(&wal_dir)? {
            let p = wal::segment_path(&wal_dir, id);
            if through.is_some_and(|t| id <= t) {
                // Compacted before a crash took the deletion.
                std::fs::remove_file(&p).map_err(CloudError::io(&p))?;
                continue;
            }
            let read = wal::read_segment(&p)?;
            if read.torn_bytes > 0 {
                tracing::warn!(segment = id, bytes = read.torn_bytes, "torn WAL tail cut");
                bump(&counters.torn_bytes, read.torn_bytes);
            }
            for r in &read.records {
                let Ok(d) = crate::store::Decoded::of(r) else {
                    continue;
                };
                let key = d.session();
                let m = sessions
                    .entry(key.clone())
                    .or_insert_with(|| SessionMeta::new(&key, r.received_ms, "live"));
                if let crate::store::Decoded::Imu(b) = &d {
                    // A batch that does not fit its session (a WAL written before the check
                    // at acceptance) is quarantined by the compaction, never recorded.
                    if !m.seqs.contains(b.seq) && m.batch_mismatch(b).is_none() {
                        m.add_batch(b, r.received_ms);
                    }
                }
            }
            replay.push(id);
            next_segment = next_segment.max(id + 1);
        }
        let (tx, rx) = std::sync::mpsc::channel::<Job>();
        let pending = Arc::new(Mutex::new(0u64));
        let closing = Arc::new(std::sync::atomic::AtomicBool::new(false));
        let compactor = {
            let store = store.clone();
            let counters = counters.clone();
            let pending = pending.clone();
            let closing = closing.clone();
            std::thread::Builder::new()
                .name("compactor".into())
                .spawn({
                    let cal = cfg.label_calibration.clone();
                    move || compactor_loop(store, rx, counters, pending, cal, closing)
                })
                .map_err(|e| CloudError::Thread(e.to_string()))?
        };
        let mut ing = Ingestor {
            store,
            _lock: lock,
            cfg,
            sessions,
            segment: None,
            segment_opened: Instant::now(),
            next_segment,
            touched: HashMap::new(),
            last_acked: HashMap::new(),
            counters,
            jobs: Arc::new(Mutex::new(Some(tx))),
            compactor: Some(compactor),
            pending,
            sent_for_labels: Default::default(),
            clock: Instant::now(),
            last_data: HashMap::new(),
            last_label_check: Instant::now(),
            group: HashMap::new(),
            group_counts: [0; 3],
            closing,
        };
        for id in replay {
            ing.queue_compaction(id);
        }
        tracing::info!(
            sessions = ing.sessions.len(),
            next_segment = ing.next_segment,
            "store opened"
        );
        Ok(ing)
    }

    /// The counters.
    pub fn counters(&self) -> &Arc<Counters> {
        &self.counters
    }

    /// The sessions known so far.
    pub fn sessions(&self) -> &HashMap<SessionKey, SessionMeta> {
        &self.sessions
    }

    /// An `Ack` for every session with a watermark (published once at start, so devices
    /// waiting on acks from before a restart resume at once).
    pub fn all_acks(&mut self) -> Vec<Ack> {
        let mut out = Vec::new();
        for (k, m) in &self.sessions {
            if let Some(w) = m.ack_watermark() {
                self.last_acked.insert(k.clone(), w);
                out.push(ack_of(k, w));
            }
        }
        out
    }

    fn segment(&mut self) -> Result<&mut SegmentWriter, CloudError> {
        if self.segment.is_none() {
            let w = SegmentWriter::create(&self.store.wal_dir(), self.next_segment)?;
            self.next_segment += 1;
            self.segment_opened = Instant::now();
            self.segment = Some(w);
        }
        Ok(self.segment.as_mut().expect("just set"))
    }

    /// Appends a message to the WAL (durable at the next [`commit`](Self::commit)).
    pub fn accept(&mut self, msg: Incoming, received_ms: u64) -> Result<Accepted, CloudError> {
        let key = msg.session();
        let fresh = !self.sessions.contains_key(&key);
        let source_live = "live";
        let meta = self
            .sessions
            .entry(key.clone())
            .or_insert_with(|| SessionMeta::new(&key, received_ms, source_live));
        let (kind, bytes, batch) = match msg {
            Incoming::Imu(b, bytes) => {
                if let Some(why) = meta.batch_mismatch(&b) {
                    tracing::warn!(
                        fleet = %key.0, device = %key.1, session = %key.2, reason = %why,
                        "batch refused: it does not fit its session"
                    );
                    bump(&self.counters.session_mismatch, 1);
                    return Ok(self.refused(&key, fresh));
                }
                if meta.seqs.contains(b.seq) {
                    bump(&self.counters.duplicates, 1);
                    self.touched.insert(key, true);
                    return Ok(Accepted::Duplicate);
                }
                let limit = meta
                    .seqs
                    .max()
                    .unwrap_or(0)
                    .saturating_add(self.cfg.max_seq_ahead);
                if b.seq > limit {
                    tracing::warn!(
                        fleet = %key.0, device = %key.1, session = %key.2, seq = b.seq, limit,
                        "batch refused: seq too far ahead of its session"
                    );
                    bump(&self.counters.seq_ahead, 1);
                    return Ok(self.refused(&key, fresh));
                }
                (RecordKind::Imu, bytes, Some(b))
            }
            Incoming::Phase(_, bytes) => (RecordKind::Phase, bytes, None),
            Incoming::Event(_, bytes) => (RecordKind::Event, bytes, None),
            Incoming::Status(_, bytes) => (RecordKind::Status, bytes, None),
        };
        if !self.group.contains_key(&key) {
            let before = (!fresh).then(|| self.sessions.get(&key).cloned()).flatten();
            self.group.insert(key.clone(), before);
        }
        if let Err(e) = self
            .segment()
            .and_then(|w| w.append(kind, received_ms, &bytes))
        {
            bump(&self.counters.wal_errors, 1);
            self.fail_group();
            return Err(e);
        }
        let mono = self.mono_ms();
        self.last_data.insert(key.clone(), mono);
        let meta = self.sessions.get_mut(&key).expect("inserted above");
        match batch {
            Some(b) => {
                meta.add_batch(&b, received_ms);
                bump(&self.counters.stored_batches, 1);
                bump(&self.counters.stored_samples, b.n_samples() as u64);
                self.group_counts[0] += 1;
                self.group_counts[1] += b.n_samples() as u64;
                self.touched.entry(key).or_insert(false);
            }
            None => {
                meta.last_received_ms = meta.last_received_ms.max(received_ms);
                bump(&self.counters.stored_other, 1);
                self.group_counts[2] += 1;
            }
        }
        Ok(Accepted::Stored)
    }

    /// A refused batch leaves no trace in the session state (a session it would have opened
    /// is forgotten again).
    fn refused(&mut self, key: &SessionKey, fresh: bool) -> Accepted {
        if fresh {
            self.sessions.remove(key);
        }
        Accepted::Refused
    }

    /// Makes everything accepted so far durable (one `fdatasync`) and returns the `Ack`s it
    /// earned: every touched session whose watermark advanced, or that saw a duplicate.
    pub fn commit(&mut self) -> Result<Vec<Ack>, CloudError> {
        if let Some(w) = self.segment.as_mut() {
            if let Err(e) = w.sync() {
                bump(&self.counters.wal_errors, 1);
                // Nothing of this group is acknowledged; the devices re-send it.
                self.fail_group();
                return Err(e);
            }
            bump(&self.counters.syncs, 1);
        }
        self.group.clear();
        self.group_counts = [0; 3];
        let now = self.mono_ms();
        let timeout_ms = (self.cfg.gap_timeout_s * 1000.0) as u64;
        let mut acks = Vec::new();
        for (key, dup) in std::mem::take(&mut self.touched) {
            let Some(m) = self.sessions.get_mut(&key) else {
                continue;
            };
            skip_stale_gap(m, now, timeout_ms, &self.counters);
            let Some(w) = m.ack_watermark() else {
                continue;
            };
            let prev = self.last_acked.get(&key).copied();
            if dup || prev.is_none_or(|p| w > p) {
                self.last_acked.insert(key.clone(), w);
                acks.push(ack_of(&key, w));
            }
        }
        bump(&self.counters.acks, acks.len() as u64);
        Ok(acks)
    }

    /// After a failed write or sync: the group is forgotten (its sessions as they were before
    /// it, its counts taken back, nothing acknowledged), and the segment is given up, cut back
    /// to what is durable and queued for compaction; the next message opens a new one. So a
    /// full disk costs the devices re-sends, never an acknowledged batch, and the store takes
    /// batches again as soon as space returns.
    fn fail_group(&mut self) {
        let n = self.group.len();
        for (key, before) in self.group.drain() {
            match before {
                Some(m) => {
                    self.sessions.insert(key, m);
                }
                None => {
                    self.sessions.remove(&key);
                }
            }
        }
        self.touched.clear();
        let [b, smp, o] = std::mem::take(&mut self.group_counts);
        use std::sync::atomic::Ordering::Relaxed;
        self.counters.stored_batches.fetch_sub(b, Relaxed);
        self.counters.stored_samples.fetch_sub(smp, Relaxed);
        self.counters.stored_other.fetch_sub(o, Relaxed);
        bump(&self.counters.wal_rolled_back, b + o);
        if let Some(w) = self.segment.take() {
            let id = w.id();
            match w.abandon() {
                Ok(0) => {
                    let p = wal::segment_path(&self.store.wal_dir(), id);
                    if std::fs::remove_file(&p).is_ok() && id + 1 == self.next_segment {
                        self.next_segment -= 1;
                    }
                }
                Ok(kept) => {
                    tracing::warn!(
                        segment = id,
                        kept,
                        "WAL segment given up after a failed write"
                    );
                    self.queue_compaction(id);
                }
                Err(e) => {
                    // The unsynced tail may stay: replay cuts a torn one, and an intact record
                    // of the group comes back as what it is, a stored batch never acknowledged.
                    tracing::error!(error = %e, segment = id, "could not cut the WAL segment back");
                    self.queue_compaction(id);
                }
            }
        }
        tracing::warn!(
            sessions = n,
            batches = b,
            "group not made durable: forgotten"
        );
    }

    /// Milliseconds on the monotonic clock since this ingestor opened.
    fn mono_ms(&self) -> u64 {
        self.clock.elapsed().as_millis() as u64
    }

    /// Rolls the segment when it is big or old enough, queueing it for compaction.
    pub fn maybe_roll(&mut self) -> Result<(), CloudError> {
        let due = self.segment.as_ref().is_some_and(|w| {
            w.bytes() >= self.cfg.roll_bytes
                || (w.records() > 0
                    && self.segment_opened.elapsed().as_secs_f64() >= self.cfg.roll_s)
        });
        if due {
            self.roll()?;
        }
        self.maybe_label()
    }

    /// Every few seconds: live sessions quiet for `label_after_quiet_s` go to the compactor
    /// thread for labelling (after the current segment is rolled, so that their data are all
    /// compacted before they are rewritten).
    fn maybe_label(&mut self) -> Result<(), CloudError> {
        if !self.cfg.label || self.last_label_check.elapsed() < Duration::from_secs(5) {
            return Ok(());
        }
        self.last_label_check = Instant::now();
        let quiet_ms = (self.cfg.label_after_quiet_s * 1000.0) as u64;
        let now = self.mono_ms();
        // A session not heard from in this run counts as quiet since the start.
        let ready: Vec<SessionMeta> = self
            .sessions
            .iter()
            .filter(|(k, m)| {
                m.source == "live"
                    && m.layout.is_some()
                    && self.last_data.get(*k).copied().unwrap_or(0) + quiet_ms < now
                    && !self.sent_for_labels.contains(*k)
            })
            .map(|(_, m)| m.clone())
            .collect();
        if ready.is_empty() {
            return Ok(());
        }
        self.roll()?;
        for m in &ready {
            self.sent_for_labels
                .insert((m.fleet.clone(), m.device.clone(), m.session.clone()));
        }
        *self.pending.lock().expect("pending") += 1;
        send(&self.jobs, Job::Label { sessions: ready });
        Ok(())
    }

    /// Closes the current segment (if it holds anything) and queues it for compaction.
    pub fn roll(&mut self) -> Result<(), CloudError> {
        if let Some(w) = self.segment.take() {
            if w.records() == 0 {
                let p = wal::segment_path(&self.store.wal_dir(), w.id());
                drop(w);
                std::fs::remove_file(&p).map_err(CloudError::io(&p))?;
                self.next_segment -= 1;
                return Ok(());
            }
            let id = w.close()?;
            self.queue_compaction(id);
        }
        Ok(())
    }

    fn queue_compaction(&mut self, segment: u64) {
        let state = StoreState {
            compacted_through: Some(segment),
            sessions: self.sessions.values().cloned().collect(),
        };
        *self.pending.lock().expect("pending") += 1;
        send(&self.jobs, Job::Compact { segment, state });
    }

    /// A handle that runs Parquet writes on this store's compactor thread.
    pub fn table_writer(&self) -> TableWriter {
        TableWriter {
            jobs: self.jobs.clone(),
            pending: self.pending.clone(),
        }
    }

    /// Jobs waiting for the compactor thread (segments, labelling, table writes).
    pub fn pending_compactions(&self) -> u64 {
        *self.pending.lock().expect("pending")
    }

    /// Rolls the last segment, waits for every compaction, and releases the store.
    pub fn close(mut self) -> Result<(), CloudError> {
        self.commit()?;
        self.roll()?;
        self.closing
            .store(true, std::sync::atomic::Ordering::SeqCst);
        self.jobs.lock().map(|mut j| j.take()).ok();
        if let Some(h) = self.compactor.take() {
            h.join()
                .map_err(|_| CloudError::Thread("compactor panicked".into()))?;
        }
        Ok(())
    }
}

impl Drop for Ingestor {
    fn drop(&mut self) {
        self.closing
            .store(true, std::sync::atomic::Ordering::SeqCst);
        self.jobs.lock().map(|mut j| j.take()).ok();
        if let Some(h) = self.compactor.take() {
            let _ = h.join();
        }
    }
}

fn ack_of(key: &SessionKey, seq: u64) -> Ack {
    Ack {
        fleet: key.0.clone(),
        device: key.1.clone(),
        session: key.2.clone(),
        seq,
    }
}

fn skip_stale_gap(m: &mut SessionMeta, now: u64, timeout_ms: u64, counters: &Counters) {
    let gap = m.covered().first_gap();
    let Some((lo, hi)) = gap else {
        m.gap_since_ms = None;
        m.gap_seen = None;
        return;
    };
    // A new gap, or one whose ends moved (it is being filled): its timeout starts now.
    let since = match m.gap_since_ms {
        Some(since) if m.gap_seen == Some((lo, hi)) => since,
        _ => {
            m.gap_since_ms = Some(now);
            m.gap_seen = Some((lo, hi));
            return;
        }
    };
    if now.saturating_sub(since) >= timeout_ms {
        tracing::warn!(
            device = %m.device, session = %m.session, from = lo, to = hi,
            "gap unchanged for the gap timeout: given up on and acknowledged"
        );
        m.skipped.insert_range(lo, hi);
        bump(&counters.gaps_skipped, (hi - lo).saturating_add(1));
        m.gap_since_ms = None;
        m.gap_seen = None;
    }
}

fn compactor_loop(
    store: Store,
    rx: Receiver<Job>,
    counters: Arc<Counters>,
    pending: Arc<Mutex<u64>>,
    calibration: Option<std::path::PathBuf>,
    closing: Arc<std::sync::atomic::AtomicBool>,
) {
    // Once a segment cannot be compacted, later ones are left in the WAL too: the state's
    // compacted-through mark must never pass a segment that is not in Parquet.
    let mut stuck = false;
    let closing_now = || closing.load(std::sync::atomic::Ordering::SeqCst);
    let mut cals: std::collections::BTreeMap<String, crate::labels::calibration::Calibration> =
        Default::default();
    for job in rx {
        match job {
            Job::Compact { segment, state } => {
                let _span = tracing::info_span!("compact", segment).entered();
                // A failing segment (a full disk) is retried with a growing pause, up to 30 s,
                // for as long as the ingestor runs (later segments wait behind it), so the
                // store catches up by itself once space returns; at close, three attempts.
                let mut attempt = 0u32;
                while !stuck {
                    attempt += 1;
                    match catch_panic("compaction", &counters, || {
                        store.compact_segment(segment, &state)
                    }) {
                        Ok(r) => {
                            tracing::debug!(?r, "compacted");
                            bump(&counters.compacted_segments, 1);
                            bump(&counters.quarantined, r.quarantined);
                            break;
                        }
                        Err(e) => {
                            // The segment stays in the WAL: compacted again at the next start.
                            tracing::error!(error = %e, attempt, "compaction failed");
                            bump(&counters.compaction_errors, 1);
                            if closing_now() && attempt >= 3 {
                                tracing::error!(
                                    "compaction stopped; the WAL keeps the data until a restart"
                                );
                                stuck = true;
                            } else {
                                let pause = Duration::from_secs((1u64 << attempt.min(5)).min(30));
                                let t = Instant::now();
                                while t.elapsed() < pause && !(closing_now() && attempt >= 3) {
                                    std::thread::sleep(Duration::from_millis(100));
                                }
                            }
                        }
                    }
                }
            }
            Job::Label { sessions } if !stuck => {
                let _span = tracing::info_span!("label", sessions = sessions.len()).entered();
                let r = catch_panic("labelling", &counters, || {
                    crate::labels::relabel::label_sessions(
                        &store,
                        &sessions,
                        |layout, rate| {
                            let key = format!("{layout}@{rate}");
                            if let Some(c) = cals.get(&key) {
                                return Ok(c.clone());
                            }
                            let c = match &calibration {
                                Some(p) => crate::labels::calibration::Calibration::read(p)?,
                                None => {
                                    crate::labels::calibration::Calibration::shipped(layout, rate)?
                                }
                            };
                            cals.insert(key, c.clone());
                            Ok(c)
                        },
                        false,
                        |_, _, _| {},
                    )
                });
                match r {
                    Ok(rep) => bump(&counters.labelled_sessions, rep.sessions),
                    Err(e) => {
                        tracing::error!(error = %e, "labelling failed");
                        bump(&counters.label_errors, 1);
                    }
                }
            }
            Job::Label { .. } => {}
            Job::Table { what, write, done } => {
                let _span = tracing::info_span!("table", what).entered();
                let r = catch_panic("table write", &counters, write);
                if let Err(e) = &r {
                    tracing::error!(error = %e, "table write failed");
                }
                let _ = done.send(r);
            }
        }
        *pending.lock().expect("pending") -= 1;
    }
}
