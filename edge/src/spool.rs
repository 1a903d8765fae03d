//! The outbox: every `ImuBatch` is appended to a local spool before it is published and
//! deleted only once an `Ack` covers it, so no sample is lost to an outage or a restart.
//!
//! # On disk
//! `DIR/seg-{n:016}.spool` segment files of records
//! `[b"EXOS"][u32 LE length][u32 LE crc32 of the payload][payload]`, the payload being the
//! encoded `ImuBatch` (Arrow IPC). A segment holds at most `segment_batches` records; acked
//! segments are deleted whole. `DIR/acks.json` keeps the highest acknowledged seq per session
//! (written atomically through a rename), so a restart does not re-send what was acknowledged.
//!
//! # What a power cut can lose
//! The active segment is `fsync`ed every `fsync_every` appends, at each segment roll and on
//! shutdown. A power cut loses at most the batches appended since the last fsync (by default
//! 10 batches = 100 ms × 10 = 1 s of samples at 100 Hz with 10 samples per batch); a torn last
//! record is detected by its length and checksum at the next start, counted and cut off, and
//! every record before it is kept. A lost `acks.json` update only causes a re-send, which the
//! cloud deduplicates by (session, seq).
//!
//! # Re-sending
//! A record not acknowledged `resend_after_s` after it was sent is sent again, oldest first.
//! While no `Ack` has arrived for `resend_after_s` (the cloud looks unreachable) the spool
//! sends only one probe (the oldest record) per `resend_after_s`; once acks flow again it
//! re-sends the backlog at up to `resend_per_s` batches per second, in order, while live
//! batches keep flowing.
//!
//! # Size cap
//! When the unacknowledged bytes exceed `max_bytes`, the policy decides: `drop_oldest`
//! deletes the oldest segment (its batches are counted in `dropped_batches` and logged), or
//! `reject_new` stops spooling new batches (still published live, counted in
//! `rejected_batches`). Never a silent loss.

use std::collections::{BTreeMap, VecDeque};
use std::fs::{File, OpenOptions};
use std::io::{Read, Seek, SeekFrom, Write};
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

const MAGIC: &[u8; 4] = b"EXOS";
const HEADER: usize = 12;

/// Errors of the spool.
#[derive(Debug, thiserror::Error)]
pub enum SpoolError {
    /// A spool file could not be read or written.
    #[error("spool {path}: {source}")]
    Io {
        /// The file.
        path: PathBuf,
        /// The error.
        source: std::io::Error,
    },
    /// The size cap was hit under the `reject_new` policy.
    #[error("spool full ({bytes} bytes ≥ cap {cap}): batch not spooled")]
    Full {
        /// Unacknowledged bytes.
        bytes: u64,
        /// The cap.
        cap: u64,
    },
    /// A record cannot be spooled.
    #[error("spool record: {0}")]
    Record(String),
}

fn io(path: &Path) -> impl FnOnce(std::io::Error) -> SpoolError + '_ {
    move |source| SpoolError::Io {
        path: path.to_path_buf(),
        source,
    }
}

/// What to do when the spool is full.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum FullPolicy {
    /// Delete the oldest segment (counted, logged).
    DropOldest,
    /// Keep the old data, stop spooling new batches (counted, logged).
    RejectNew,
}

/// Spool settings.
#[derive(Debug, Clone, serde::Serialize, serde::Deserialize, PartialEq)]
#[serde(deny_unknown_fields, default)]
pub struct SpoolConfig {
    /// Folder of the segment files.
    pub dir: PathBuf,
    /// Records per segment.
    pub segment_batches: usize,
    /// Cap on unacknowledged bytes.
    pub max_bytes: u64,
    /// Policy at the cap.
    pub full_policy: FullPolicy,
    /// fsync the active segment every this many appends (1: every batch).
    pub fsync_every: usize,
    /// Re-send a record not acknowledged this long after it was sent, s.
    pub resend_after_s: f64,
    /// Highest re-send rate while acks flow, batches per second.
    pub resend_per_s: f64,
}

impl Default for SpoolConfig {
    fn default() -> Self {
        SpoolConfig {
            dir: PathBuf::from("spool"),
            segment_batches: 100,
            max_bytes: 512 * 1024 * 1024,
            full_policy: FullPolicy::DropOldest,
            fsync_every: 10,
            resend_after_s: 3.0,
            resend_per_s: 50.0,
        }
    }
}

/// Counters of the spool.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
pub struct SpoolCounters {
    /// Records appended.
    pub appended: u64,
    /// Records acknowledged and removed.
    pub acked: u64,
    /// Records re-sent.
    pub resent: u64,
    /// Records recovered from disk at start.
    pub recovered: u64,
    /// Records deleted unacknowledged by `drop_oldest`.
    pub dropped_batches: u64,
    /// Batches not spooled under `reject_new`.
    pub rejected_batches: u64,
    /// Batches whose write failed (a full disk): published live, not durable on the device.
    pub failed_appends: u64,
    /// Bytes cut off torn or corrupt segment tails at start.
    pub truncated_bytes: u64,
    /// Acks for unknown sessions or already acknowledged seqs.
    pub stale_acks: u64,
}

#[derive(Debug, Clone)]
struct Entry {
    session: String,
    seq: u64,
    offset: u64,
    len: u32,
    acked: bool,
    last_sent: Option<Instant>,
}

#[derive(Debug)]
struct Segment {
    id: u64,
    path: PathBuf,
    entries: Vec<Entry>,
    bytes: u64,
}

impl Segment {
    fn unacked(&self) -> usize {
        self.entries.iter().filter(|e| !e.acked).count()
    }
}

/// A record to (re)send.
#[derive(Debug, Clone, PartialEq)]
pub struct Outgoing {
    /// Session id.
    pub session: String,
    /// Sequence number.
    pub seq: u64,
    /// The encoded batch.
    pub payload: Vec<u8>,
}

/// The spool of one device.
#[derive(Debug)]
pub struct Spool {
    cfg: SpoolConfig,
    segments: VecDeque<Segment>,
    active: Option<File>,
    next_id: u64,
    since_sync: usize,
    acks: BTreeMap<String, u64>,
    last_ack: Option<Instant>,
    last_probe: Option<Instant>,
    tokens: f64,
    last_refill: Instant,
    counters: SpoolCounters,
}

/// Header of an encoded `ImuBatch`: (session, seq), read without decoding the samples.
pub type KeyOf = fn(&[u8]) -> Option<(String, u64)>;

fn imu_key(payload: &[u8]) -> Option<(String, u64)> {
    exo_schemas::ImuBatch::decode(payload)
        .ok()
        .map(|b| (b.session, b.seq))
}

impl Spool {
    /// Opens (creating) the spool folder and recovers the unacknowledged records in it.
    pub fn open(cfg: SpoolConfig) -> Result<Spool, SpoolError> {
        Spool::open_with(cfg, imu_key)
    }

    /// [`open`](Self::open) with another way of reading (session, seq) from a payload.
    pub fn open_with(cfg: SpoolConfig, key_of: KeyOf) -> Result<Spool, SpoolError> {
        let _span = tracing::info_span!("spool_open", dir = %cfg.dir.display()).entered();
        std::fs::create_dir_all(&cfg.dir).map_err(io(&cfg.dir))?;
        let acks_path = cfg.dir.join("acks.json");
        let acks: BTreeMap<String, u64> = match std::fs::read(&acks_path) {
            Ok(b) => serde_json::from_slice(&b).unwrap_or_else(|e| {
                tracing::warn!(error = %e, "acks.json unreadable: unacknowledged batches will be re-sent");
                BTreeMap::new()
            }),
            Err(_) => BTreeMap::new(),
        };
        let mut files: Vec<(u64, PathBuf)> = std::fs::read_dir(&cfg.dir)
            .map_err(io(&cfg.dir))?
            .flatten()
            .filter_map(|e| {
                let name = e.file_name().to_string_lossy().to_string();
                let id = name.strip_prefix("seg-")?.strip_suffix(".spool")?;
                Some((id.parse().ok()?, e.path()))
            })
            .collect();
        files.sort();
        let mut sp = Spool {
            next_id: files.last().map(|f| f.0 + 1).unwrap_or(0),
            cfg,
            segments: VecDeque::new(),
            active: None,
            since_sync: 0,
            acks,
            last_ack: None,
            last_probe: None,
            tokens: 0.0, // set below
            last_refill: Instant::now(),
            counters: SpoolCounters::default(),
        };
        sp.tokens = sp.cfg.resend_per_s.max(1.0);
        for (id, path) in files {
            let seg = sp.recover_segment(id, &path, key_of)?;
            if seg.unacked() == 0 {
                std::fs::remove_file(&path).map_err(io(&path))?;
            } else {
                sp.counters.recovered += seg.unacked() as u64;
                sp.segments.push_back(seg);
            }
        }
        if sp.counters.recovered > 0 {
            tracing::info!(
                batches = sp.counters.recovered,
                "recovered unacknowledged batches"
            );
        }
        Ok(sp)
    }

    fn recover_segment(
        &mut self,
        id: u64,
        path: &Path,
        key_of: KeyOf,
    ) -> Result<Segment, SpoolError> {
        let bytes = std::fs::read(path).map_err(io(path))?;
        let mut entries = Vec::new();
        let mut off = 0usize;
        while off + HEADER <= bytes.len() {
            if &bytes[off..off + 4] != MAGIC {
                break;
            }
            let len = u32::from_le_bytes(bytes[off + 4..off + 8].try_into().unwrap_or([0; 4]));
            let crc = u32::from_le_bytes(bytes[off + 8..off + 12].try_into().unwrap_or([0; 4]));
            let end = off + HEADER + len as usize;
            if end > bytes.len() {
                break;
            }
            let payload = &bytes[off + HEADER..end];
            if crc32fast::hash(payload) != crc {
                break;
            }
            let Some((session, seq)) = key_of(payload) else {
                break;
            };
            let acked = self.acks.get(&session).is_some_and(|a| seq <= *a);
            entries.push(Entry {
                session,
                seq,
                offset: off as u64,
                len,
                acked,
                last_sent: None,
            });
            off = end;
        }
        if off < bytes.len() {
            let cut = (bytes.len() - off) as u64;
            tracing::warn!(segment = %path.display(), bytes = cut, "cutting a torn or corrupt segment tail");
            self.counters.truncated_bytes += cut;
            let f = OpenOptions::new()
                .write(true)
                .open(path)
                .map_err(io(path))?;
            f.set_len(off as u64).map_err(io(path))?;
            f.sync_all().map_err(io(path))?;
        }
        Ok(Segment {
            id,
            path: path.to_path_buf(),
            entries,
            bytes: off as u64,
        })
    }

    /// Unacknowledged records.
    pub fn depth(&self) -> u64 {
        self.segments.iter().map(|s| s.unacked() as u64).sum()
    }

    /// Bytes on disk of segments holding unacknowledged records.
    pub fn bytes(&self) -> u64 {
        self.segments.iter().map(|s| s.bytes).sum()
    }

    /// The counters.
    pub fn counters(&self) -> SpoolCounters {
        self.counters
    }

    /// The settings.
    pub fn config(&self) -> &SpoolConfig {
        &self.cfg
    }

    /// Appends one record (before it is published); marks it sent now.
    pub fn append(&mut self, session: &str, seq: u64, payload: &[u8]) -> Result<(), SpoolError> {
        if payload.len() > u32::MAX as usize {
            return Err(SpoolError::Record(format!("{} bytes", payload.len())));
        }
        while self.bytes() + payload.len() as u64 + HEADER as u64 > self.cfg.max_bytes {
            match self.cfg.full_policy {
                FullPolicy::RejectNew => {
                    self.counters.rejected_batches += 1;
                    tracing::warn!(session, seq, "spool full: batch published but not spooled");
                    return Err(SpoolError::Full {
                        bytes: self.bytes(),
                        cap: self.cfg.max_bytes,
                    });
                }
                FullPolicy::DropOldest => {
                    let Some(seg) = self.segments.pop_front() else {
                        break;
                    };
                    if self.segments.is_empty() {
                        self.active = None;
                    }
                    let n = seg.unacked() as u64;
                    self.counters.dropped_batches += n;
                    tracing::warn!(
                        segment = seg.id,
                        batches = n,
                        "spool full: dropping the oldest segment"
                    );
                    std::fs::remove_file(&seg.path).map_err(io(&seg.path))?;
                }
            }
        }
        let need_new = match self.segments.back() {
            None => true,
            Some(s) => self.active.is_none() || s.entries.len() >= self.cfg.segment_batches,
        };
        if need_new {
            self.roll()?;
        }
        let seg = self.segments.back_mut().expect("rolled");
        let file = self.active.as_mut().expect("active segment");
        let mut rec = Vec::with_capacity(HEADER + payload.len());
        rec.extend_from_slice(MAGIC);
        rec.extend_from_slice(&(payload.len() as u32).to_le_bytes());
        rec.extend_from_slice(&crc32fast::hash(payload).to_le_bytes());
        rec.extend_from_slice(payload);
        if let Err(e) = file.write_all(&rec) {
            // A full disk (or another write error) may have left part of the record: cut it
            // off, and put the next record in a new segment, so that no record ever lands
            // behind a torn one (recovery would cut it off with the tail).
            let _ = file.set_len(seg.bytes);
            let path = seg.path.clone();
            self.active = None;
            self.counters.failed_appends += 1;
            return Err(io(&path)(e));
        }
        seg.entries.push(Entry {
            session: session.to_string(),
            seq,
            offset: seg.bytes,
            len: payload.len() as u32,
            acked: false,
            last_sent: Some(Instant::now()),
        });
        seg.bytes += rec.len() as u64;
        self.counters.appended += 1;
        self.since_sync += 1;
        if self.since_sync >= self.cfg.fsync_every.max(1) {
            self.sync()?;
        }
        Ok(())
    }

    fn roll(&mut self) -> Result<(), SpoolError> {
        self.sync()?;
        let id = self.next_id;
        self.next_id += 1;
        let path = self.cfg.dir.join(format!("seg-{id:016}.spool"));
        let f = OpenOptions::new()
            .create(true)
            .append(true)
            .open(&path)
            .map_err(io(&path))?;
        self.active = Some(f);
        self.segments.push_back(Segment {
            id,
            path,
            entries: Vec::new(),
            bytes: 0,
        });
        self.gc()?;
        Ok(())
    }

    /// fsyncs the active segment.
    pub fn sync(&mut self) -> Result<(), SpoolError> {
        if let (Some(f), Some(s)) = (self.active.as_ref(), self.segments.back()) {
            f.sync_data().map_err(io(&s.path))?;
        }
        self.since_sync = 0;
        Ok(())
    }

    /// Applies an acknowledgement: every record of `session` up to `seq` is durable upstream.
    /// Returns how many records it removed.
    pub fn ack(&mut self, session: &str, seq: u64) -> Result<u64, SpoolError> {
        self.last_ack = Some(Instant::now());
        let prev = self.acks.get(session).copied();
        if prev.is_some_and(|p| seq <= p) {
            self.counters.stale_acks += 1;
            return Ok(0);
        }
        let mut n = 0;
        for seg in self.segments.iter_mut() {
            for e in seg.entries.iter_mut() {
                if !e.acked && e.session == session && e.seq <= seq {
                    e.acked = true;
                    n += 1;
                }
            }
        }
        if n == 0
            && !self
                .segments
                .iter()
                .any(|s| s.entries.iter().any(|e| e.session == session))
        {
            self.counters.stale_acks += 1;
        }
        self.acks.insert(session.to_string(), seq);
        self.counters.acked += n;
        self.write_acks()?;
        self.gc()?;
        Ok(n)
    }

    fn write_acks(&mut self) -> Result<(), SpoolError> {
        // Keep the watermarks of sessions that still have records, plus the newest few.
        let live: std::collections::BTreeSet<&str> = self
            .segments
            .iter()
            .flat_map(|s| s.entries.iter().map(|e| e.session.as_str()))
            .collect();
        let keep: BTreeMap<String, u64> = self
            .acks
            .iter()
            .filter(|(k, _)| live.contains(k.as_str()))
            .map(|(k, v)| (k.clone(), *v))
            .collect();
        let text = serde_json::to_vec(&if keep.is_empty() { &self.acks } else { &keep })
            .map_err(|e| SpoolError::Record(e.to_string()))?;
        let tmp = self.cfg.dir.join("acks.json.tmp");
        let dst = self.cfg.dir.join("acks.json");
        std::fs::write(&tmp, text).map_err(io(&tmp))?;
        std::fs::rename(&tmp, &dst).map_err(io(&dst))
    }

    /// Deletes fully acknowledged segments (never the active one while it can still grow).
    fn gc(&mut self) -> Result<(), SpoolError> {
        let n = self.segments.len();
        let mut keep = VecDeque::with_capacity(n);
        for (i, seg) in std::mem::take(&mut self.segments).into_iter().enumerate() {
            let is_active = i + 1 == n && self.active.is_some();
            let full = seg.entries.len() >= self.cfg.segment_batches;
            if seg.unacked() == 0 && (!is_active || full) {
                if is_active {
                    self.active = None;
                }
                std::fs::remove_file(&seg.path).map_err(io(&seg.path))?;
            } else {
                keep.push_back(seg);
            }
        }
        self.segments = keep;
        Ok(())
    }

    /// Records due for (re)sending now, oldest first, within the rate limit.
    pub fn due(&mut self, now: Instant) -> Result<Vec<Outgoing>, SpoolError> {
        let after = Duration::from_secs_f64(self.cfg.resend_after_s.max(0.01));
        let link_up = self.last_ack.is_some_and(|t| now.duration_since(t) < after);
        // The bucket fills at `resend_per_s` up to one second's worth, also while the link is
        // down, so the backlog starts going out the moment acks flow again.
        let dt = now
            .saturating_duration_since(self.last_refill)
            .as_secs_f64();
        let cap = self.cfg.resend_per_s.max(1.0);
        self.tokens = (self.tokens + dt * self.cfg.resend_per_s).min(cap);
        self.last_refill = now;
        let budget = if link_up {
            self.tokens.floor() as usize
        } else {
            match self.last_probe {
                Some(t) if now.saturating_duration_since(t) < after => 0,
                _ => 1,
            }
        };
        if budget == 0 {
            return Ok(Vec::new());
        }
        let mut picks = Vec::new();
        'outer: for (si, seg) in self.segments.iter().enumerate() {
            for (ei, e) in seg.entries.iter().enumerate() {
                if picks.len() >= budget {
                    break 'outer;
                }
                let due = !e.acked
                    && e.last_sent
                        .is_none_or(|t| now.saturating_duration_since(t) >= after);
                if due {
                    picks.push((si, ei));
                }
            }
        }
        let mut out = Vec::with_capacity(picks.len());
        for (si, ei) in picks {
            let seg = &mut self.segments[si];
            let e = &mut seg.entries[ei];
            let mut f = File::open(&seg.path).map_err(io(&seg.path))?;
            f.seek(SeekFrom::Start(e.offset + HEADER as u64))
                .map_err(io(&seg.path))?;
            let mut payload = vec![0u8; e.len as usize];
            f.read_exact(&mut payload).map_err(io(&seg.path))?;
            e.last_sent = Some(now);
            out.push(Outgoing {
                session: e.session.clone(),
                seq: e.seq,
                payload,
            });
        }
        if link_up {
            self.tokens -= out.len() as f64;
        } else if !out.is_empty() {
            self.last_probe = Some(now);
        }
        self.counters.resent += out.len() as u64;
        Ok(out)
    }
}

impl Drop for Spool {
    fn drop(&mut self) {
        if let Err(e) = self.sync() {
            tracing::warn!(error = %e, "spool sync at shutdown failed");
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn key(p: &[u8]) -> Option<(String, u64)> {
        let s = std::str::from_utf8(p).ok()?;
        let (a, b) = s.split_once(':')?;
        Some((a.to_string(), b.parse().ok()?))
    }

    fn cfg(dir: &Path) -> SpoolConfig {
        SpoolConfig {
            dir: dir.to_path_buf(),
            segment_batches: 4,
            resend_after_s: 0.05,
            ..Default::default()
        }
    }

    fn put(sp: &mut Spool, s: &str, seq: u64) {
        sp.append(s, seq, format!("{s}:{seq}").as_bytes()).unwrap();
    }

    #[test]
    fn a_full_disk_loses_only_the_batches_written_while_it_was_full() {
        // The segment the spool writes next is a link to /dev/full: every write to it fails
        // with ENOSPC from the kernel, as on a full disk. The one after it is a plain file
        // (space has returned).
        if !Path::new("/dev/full").exists() {
            eprintln!("skipped: no /dev/full on this system");
            return;
        }
        let d = tempfile::tempdir().unwrap();
        let mut sp = Spool::open_with(cfg(d.path()), key).unwrap();
        for i in 0..4 {
            put(&mut sp, "s1", i);
        }
        // Segment 0 holds 0..=3 (four per segment); the next append rolls to segment 1.
        let full = d.path().join(format!("seg-{:016}.spool", 1));
        std::os::unix::fs::symlink("/dev/full", &full).unwrap();
        let e = sp.append("s1", 4, b"s1:4").unwrap_err();
        assert!(e.to_string().contains("space"), "{e}");
        assert_eq!(sp.counters().failed_appends, 1);
        for i in 5..9 {
            put(&mut sp, "s1", i);
        }
        assert_eq!(sp.depth(), 8, "every batch but the one written while full");
        drop(sp);
        // The empty segment was collected with its link; remove it if it was not.
        let _ = std::fs::remove_file(&full);
        let mut sp = Spool::open_with(cfg(d.path()), key).unwrap();
        assert_eq!(sp.counters().recovered, 8);
        assert_eq!(
            sp.counters().truncated_bytes,
            0,
            "no record behind a torn one"
        );
        let mut seqs = Vec::new();
        let t0 = Instant::now() + Duration::from_secs(10);
        for k in 0..20 {
            for r in sp.due(t0 + Duration::from_secs(k)).unwrap() {
                seqs.push(key(&r.payload).unwrap().1);
            }
            if seqs.len() >= 8 {
                break;
            }
            sp.ack("s1", seqs.last().copied().unwrap_or(0)).ok();
        }
        seqs.sort();
        seqs.dedup();
        assert_eq!(seqs, vec![0, 1, 2, 3, 5, 6, 7, 8]);
    }

    #[test]
    fn ack_removes_and_restart_recovers_only_unacked() {
        let d = tempfile::tempdir().unwrap();
        {
            let mut sp = Spool::open_with(cfg(d.path()), key).unwrap();
            for i in 0..10 {
                put(&mut sp, "s1", i);
            }
            assert_eq!(sp.depth(), 10);
            assert_eq!(sp.ack("s1", 5).unwrap(), 6);
            assert_eq!(sp.depth(), 4);
            assert_eq!(sp.ack("s1", 3).unwrap(), 0);
            assert_eq!(sp.counters().stale_acks, 1);
        }
        let mut sp = Spool::open_with(cfg(d.path()), key).unwrap();
        assert_eq!(sp.depth(), 4);
        assert_eq!(sp.counters().recovered, 4);
        // Recovered records are sent first (one probe while no ack has arrived).
        let out = sp.due(Instant::now()).unwrap();
        assert_eq!(out.len(), 1);
        assert_eq!(out[0].payload, b"s1:6");
        sp.ack("s1", 6).unwrap();
        let seqs: Vec<u64> = sp
            .due(Instant::now())
            .unwrap()
            .iter()
            .map(|o| o.seq)
            .collect();
        assert_eq!(seqs, vec![7, 8, 9]);
        sp.ack("s1", 9).unwrap();
        assert_eq!(sp.depth(), 0);
        assert!(sp
            .due(Instant::now() + Duration::from_secs(1))
            .unwrap()
            .is_empty());
    }

    #[test]
    fn torn_tail_is_cut_and_counted() {
        let d = tempfile::tempdir().unwrap();
        {
            let mut sp = Spool::open_with(cfg(d.path()), key).unwrap();
            for i in 0..3 {
                put(&mut sp, "s", i);
            }
        }
        let seg = d.path().join("seg-0000000000000000.spool");
        let mut bytes = std::fs::read(&seg).unwrap();
        let n = bytes.len();
        bytes.truncate(n - 2); // a power cut in the middle of the last record
        std::fs::write(&seg, &bytes).unwrap();
        let sp = Spool::open_with(cfg(d.path()), key).unwrap();
        assert_eq!(sp.depth(), 2);
        assert!(sp.counters().truncated_bytes > 0);
    }

    #[test]
    fn corrupt_record_is_not_replayed() {
        let d = tempfile::tempdir().unwrap();
        {
            let mut sp = Spool::open_with(cfg(d.path()), key).unwrap();
            for i in 0..3 {
                put(&mut sp, "s", i);
            }
        }
        let seg = d.path().join("seg-0000000000000000.spool");
        let mut bytes = std::fs::read(&seg).unwrap();
        let last = bytes.len() - 1;
        bytes[last] ^= 0xff;
        std::fs::write(&seg, &bytes).unwrap();
        let sp = Spool::open_with(cfg(d.path()), key).unwrap();
        assert_eq!(sp.depth(), 2);
    }

    #[test]
    fn cap_policies_count_their_losses() {
        let d = tempfile::tempdir().unwrap();
        let mut c = cfg(d.path());
        c.max_bytes = 8 * (HEADER as u64 + 6);
        let mut sp = Spool::open_with(c.clone(), key).unwrap();
        for i in 0..20 {
            put(&mut sp, "s", i);
        }
        assert!(sp.bytes() <= c.max_bytes);
        assert!(sp.counters().dropped_batches >= 8);
        assert_eq!(sp.depth() + sp.counters().dropped_batches, 20);

        let d2 = tempfile::tempdir().unwrap();
        let mut c2 = cfg(d2.path());
        c2.max_bytes = c.max_bytes;
        c2.full_policy = FullPolicy::RejectNew;
        let mut sp2 = Spool::open_with(c2, key).unwrap();
        let mut rejected = 0;
        for i in 0..20u64 {
            if sp2.append("s", i, format!("s:{i}").as_bytes()).is_err() {
                rejected += 1;
            }
        }
        assert_eq!(sp2.counters().rejected_batches, rejected);
        assert_eq!(sp2.depth() + rejected, 20);
    }

    #[test]
    fn backlog_is_resent_in_order_at_a_bounded_rate() {
        let d = tempfile::tempdir().unwrap();
        let mut c = cfg(d.path());
        c.resend_per_s = 10.0;
        c.resend_after_s = 5.0;
        let mut sp = Spool::open_with(c, key).unwrap();
        for i in 0..40 {
            put(&mut sp, "s", i);
        }
        // Nothing is due before resend_after_s.
        assert!(sp.due(Instant::now()).unwrap().is_empty());
        // Six seconds later, with acks flowing (of other sessions' live data), for one second.
        let t0 = Instant::now() + Duration::from_secs(6);
        let mut seen = Vec::new();
        for k in 0..20 {
            let now = t0 + Duration::from_millis(50 * k);
            sp.last_ack = Some(now);
            seen.extend(sp.due(now).unwrap().into_iter().map(|o| o.seq));
        }
        // At most one second's burst plus 10 per second, in order, each once.
        assert!(seen.len() <= 20 && seen.len() >= 10, "{}", seen.len());
        assert_eq!(seen, (0..seen.len() as u64).collect::<Vec<_>>());
    }
}
