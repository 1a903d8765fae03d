//! The write-ahead log: what the ingest has accepted, durable before it is acknowledged.
//!
//! # On disk
//! `STORE/wal/seg-{id:010}.wal`, segments of records
//! `[b"EXOW"][kind u8][received Unix ms u64 LE][payload length u32 LE][crc32 u32 LE][payload]`,
//! the crc covering kind, time and payload. An `imu` payload is the device's `ImuBatch`
//! exactly as received (an Arrow IPC stream), the other kinds their JSON messages.
//!
//! # Durability
//! The ingest appends a group of records, calls `fdatasync` once, and only then publishes the
//! `Ack`s the group earned, so an acknowledged batch is on disk. A crash can leave a torn last
//! record; [`read_segment`] stops at it and reports it, and every record before it is kept.
//! A segment is deleted only after the compactor has written its Parquet files and recorded
//! that in the store state.

use crate::CloudError;
use std::fs::{File, OpenOptions};
use std::io::{BufWriter, Read, Write};
use std::path::{Path, PathBuf};

const MAGIC: &[u8; 4] = b"EXOW";
const HEADER: usize = 4 + 1 + 8 + 4 + 4;
/// Largest record payload accepted when reading (a longer length field is corruption).
pub const MAX_RECORD: usize = 8 * 1024 * 1024;

/// What a record holds.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord)]
#[repr(u8)]
pub enum RecordKind {
    /// An `ImuBatch` (Arrow IPC).
    Imu = 1,
    /// A `PhaseEstimate` (JSON).
    Phase = 2,
    /// A `GaitEvent` (JSON).
    Event = 3,
    /// A `DeviceStatus` (JSON).
    Status = 4,
}

impl RecordKind {
    fn from_u8(b: u8) -> Option<RecordKind> {
        Some(match b {
            1 => RecordKind::Imu,
            2 => RecordKind::Phase,
            3 => RecordKind::Event,
            4 => RecordKind::Status,
            _ => return None,
        })
    }
}

/// One record read back.
#[derive(Debug, Clone, PartialEq)]
pub struct Record {
    /// Its kind.
    pub kind: RecordKind,
    /// When the ingest received it, Unix ms.
    pub received_ms: u64,
    /// The payload.
    pub payload: Vec<u8>,
}

/// Path of segment `id` in `dir`.
pub fn segment_path(dir: &Path, id: u64) -> PathBuf {
    dir.join(format!("seg-{id:010}.wal"))
}

/// The segment ids present in `dir`, ascending.
pub fn list_segments(dir: &Path) -> Result<Vec<u64>, CloudError> {
    let mut ids = Vec::new();
    let rd = match std::fs::read_dir(dir) {
        Ok(rd) => rd,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(ids),
        Err(e) => return Err(CloudError::io(dir)(e)),
    };
    for e in rd.flatten() {
        let name = e.file_name().to_string_lossy().to_string();
        if let Some(id) = name
            .strip_prefix("seg-")
            .and_then(|s| s.strip_suffix(".wal"))
            .and_then(|s| s.parse::<u64>().ok())
        {
            ids.push(id);
        }
    }
    ids.sort_unstable();
    Ok(ids)
}

fn crc(kind: u8, received_ms: u64, payload: &[u8]) -> u32 {
    let mut h = crc32fast::Hasher::new();
    h.update(&[kind]);
    h.update(&received_ms.to_le_bytes());
    h.update(payload);
    h.finalize()
}

/// The segment being written.
pub struct SegmentWriter {
    id: u64,
    path: PathBuf,
    out: BufWriter<File>,
    bytes: u64,
    records: u64,
    dirty: bool,
    /// Bytes and records up to the last successful sync (what is durable).
    synced_bytes: u64,
    synced_records: u64,
}

impl SegmentWriter {
    /// Creates segment `id` in `dir` (refuses to overwrite an existing one).
    pub fn create(dir: &Path, id: u64) -> Result<SegmentWriter, CloudError> {
        std::fs::create_dir_all(dir).map_err(CloudError::io(dir))?;
        let path = segment_path(dir, id);
        let f = OpenOptions::new()
            .write(true)
            .create_new(true)
            .open(&path)
            .map_err(CloudError::io(&path))?;
        sync_dir(dir)?;
        Ok(SegmentWriter {
            id,
            path,
            out: BufWriter::with_capacity(1 << 20, f),
            bytes: 0,
            records: 0,
            dirty: false,
            synced_bytes: 0,
            synced_records: 0,
        })
    }

    /// Segment id.
    pub fn id(&self) -> u64 {
        self.id
    }

    /// Bytes written so far.
    pub fn bytes(&self) -> u64 {
        self.bytes
    }

    /// Records written so far.
    pub fn records(&self) -> u64 {
        self.records
    }

    /// Appends one record (buffered; durable after [`sync`](Self::sync)).
    pub fn append(
        &mut self,
        kind: RecordKind,
        received_ms: u64,
        payload: &[u8],
    ) -> Result<(), CloudError> {
        if payload.len() > MAX_RECORD {
            return Err(CloudError::format(
                &self.path,
                format!("record of {} bytes exceeds {MAX_RECORD}", payload.len()),
            ));
        }
        let mut h = [0u8; HEADER];
        h[..4].copy_from_slice(MAGIC);
        h[4] = kind as u8;
        h[5..13].copy_from_slice(&received_ms.to_le_bytes());
        h[13..17].copy_from_slice(&(payload.len() as u32).to_le_bytes());
        h[17..21].copy_from_slice(&crc(kind as u8, received_ms, payload).to_le_bytes());
        self.out
            .write_all(&h)
            .and_then(|_| self.out.write_all(payload))
            .map_err(CloudError::io(&self.path))?;
        self.bytes += (HEADER + payload.len()) as u64;
        self.records += 1;
        self.dirty = true;
        Ok(())
    }

    /// Flushes and `fdatasync`s what was appended (a no-op when nothing was).
    pub fn sync(&mut self) -> Result<(), CloudError> {
        if !self.dirty {
            return Ok(());
        }
        self.out.flush().map_err(CloudError::io(&self.path))?;
        self.out
            .get_ref()
            .sync_data()
            .map_err(CloudError::io(&self.path))?;
        self.dirty = false;
        self.synced_bytes = self.bytes;
        self.synced_records = self.records;
        Ok(())
    }

    /// Records durable at the last successful sync.
    pub fn synced_records(&self) -> u64 {
        self.synced_records
    }

    /// Gives the segment up after a failed write or sync (a full disk, an I/O error): what was
    /// not yet written is dropped unwritten, and the file is cut back to what the last
    /// successful sync made durable, so that no record of the failed group (acknowledged to
    /// no one) is read back, and nothing torn sits before records a later segment holds.
    /// Cutting a file needs no free space. Returns the records kept.
    pub fn abandon(self) -> Result<u64, CloudError> {
        let (file, _unwritten) = self.out.into_parts();
        file.set_len(self.synced_bytes)
            .and_then(|_| file.sync_data())
            .map_err(CloudError::io(&self.path))?;
        Ok(self.synced_records)
    }

    /// Syncs and closes the segment.
    pub fn close(mut self) -> Result<u64, CloudError> {
        self.sync()?;
        Ok(self.id)
    }
}

/// What reading a segment found.
#[derive(Debug, Default)]
pub struct SegmentRead {
    /// The intact records, in order.
    pub records: Vec<Record>,
    /// Bytes after the last intact record (a torn or corrupt tail), cut at recovery.
    pub torn_bytes: u64,
}

/// Reads every intact record of a segment; stops at the first torn or corrupt one.
pub fn read_segment(path: &Path) -> Result<SegmentRead, CloudError> {
    let mut f = File::open(path).map_err(CloudError::io(path))?;
    let mut buf = Vec::new();
    f.read_to_end(&mut buf).map_err(CloudError::io(path))?;
    let mut out = SegmentRead::default();
    let mut at = 0usize;
    while at < buf.len() {
        let rest = &buf[at..];
        if rest.len() < HEADER || &rest[..4] != MAGIC {
            break;
        }
        let Some(kind) = RecordKind::from_u8(rest[4]) else {
            break;
        };
        let received_ms = u64::from_le_bytes(rest[5..13].try_into().expect("8 bytes"));
        let len = u32::from_le_bytes(rest[13..17].try_into().expect("4 bytes")) as usize;
        let sum = u32::from_le_bytes(rest[17..21].try_into().expect("4 bytes"));
        if len > MAX_RECORD || rest.len() < HEADER + len {
            break;
        }
        let payload = &rest[HEADER..HEADER + len];
        if crc(kind as u8, received_ms, payload) != sum {
            break;
        }
        out.records.push(Record {
            kind,
            received_ms,
            payload: payload.to_vec(),
        });
        at += HEADER + len;
    }
    out.torn_bytes = (buf.len() - at) as u64;
    Ok(out)
}

/// `fsync`s a folder so that created, renamed or deleted entries are durable.
pub fn sync_dir(dir: &Path) -> Result<(), CloudError> {
    File::open(dir)
        .and_then(|d| d.sync_all())
        .map_err(CloudError::io(dir))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn records_round_trip_and_a_torn_tail_is_cut() {
        let dir = tempfile::tempdir().unwrap();
        let mut w = SegmentWriter::create(dir.path(), 7).unwrap();
        w.append(RecordKind::Imu, 1, b"first").unwrap();
        w.append(RecordKind::Status, 2, b"{\"x\":1}").unwrap();
        w.close().unwrap();
        let p = segment_path(dir.path(), 7);
        // A torn third record: a header and half a payload.
        let mut bytes = std::fs::read(&p).unwrap();
        let good = bytes.len();
        bytes.extend_from_slice(MAGIC);
        bytes.extend_from_slice(&[1, 0, 0, 0, 0, 0, 0, 0, 0, 100, 0, 0, 0, 0, 0, 0, 0, 9, 9]);
        std::fs::write(&p, &bytes).unwrap();
        let r = read_segment(&p).unwrap();
        assert_eq!(r.records.len(), 2);
        assert_eq!(r.records[0].payload, b"first");
        assert_eq!(r.records[1].kind, RecordKind::Status);
        assert_eq!(r.records[1].received_ms, 2);
        assert_eq!(r.torn_bytes, (bytes.len() - good) as u64);
        assert_eq!(list_segments(dir.path()).unwrap(), vec![7]);
        // An existing segment is never overwritten.
        assert!(SegmentWriter::create(dir.path(), 7).is_err());
    }

    #[test]
    fn a_flipped_byte_stops_reading_at_that_record() {
        let dir = tempfile::tempdir().unwrap();
        let mut w = SegmentWriter::create(dir.path(), 1).unwrap();
        for i in 0..5u8 {
            w.append(RecordKind::Phase, i as u64, &[i; 32]).unwrap();
        }
        w.close().unwrap();
        let p = segment_path(dir.path(), 1);
        let mut bytes = std::fs::read(&p).unwrap();
        bytes[2 * (HEADER + 32) + HEADER + 5] ^= 0xff;
        std::fs::write(&p, &bytes).unwrap();
        let r = read_segment(&p).unwrap();
        assert_eq!(r.records.len(), 2);
        assert_eq!(r.torn_bytes, 3 * (HEADER + 32) as u64);
    }
}
