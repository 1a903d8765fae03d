//! `ImuBatch`: a block of samples as an Arrow IPC stream.

use super::in_range;
use crate::keys;
use crate::{layout, SchemaError};
use arrow_array::{Array, ArrayRef, Float32Array, Float64Array, RecordBatch};
use arrow_buffer::Buffer;
use arrow_ipc::reader::StreamDecoder;
use arrow_ipc::writer::StreamWriter;
use arrow_schema::{DataType, Field, Schema};
use std::collections::HashMap;
use std::sync::Arc;

/// Largest accepted `ImuBatch` payload.
pub const MAX_IMU_BATCH_BYTES: usize = 4 * 1024 * 1024;
/// Most samples in one batch.
pub const MAX_BATCH_SAMPLES: usize = 10_000;
/// Largest magnitude a sample may have (beyond it a value is treated as corrupt).
pub const MAX_SAMPLE_ABS: f32 = 1.0e4;
/// Largest batch seq (2^53 − 1: exact as a JSON number for every client). A device at 100
/// batches a second reaches it after 2.8 million years.
pub const MAX_SEQ: u64 = (1 << 53) - 1;

/// A block of consecutive samples of one device session.
///
/// Samples may be NaN (a sensor reported no value; the cloud stores it as such), never
/// infinite. Timestamps are strictly increasing within the batch.
#[derive(Debug, Clone, PartialEq)]
pub struct ImuBatch {
    /// Fleet id.
    pub fleet: String,
    /// Device id.
    pub device: String,
    /// Session id.
    pub session: String,
    /// Sequence number, increasing by one per batch within a device session, from 0.
    pub seq: u64,
    /// Nominal sample rate, Hz.
    pub sample_rate_hz: f32,
    /// Sensor layout id.
    pub layout: String,
    /// Time of each sample, seconds since the session start.
    pub t_s: Vec<f64>,
    /// Samples, row-major `[N, C]` in layout channel order.
    pub samples: Vec<f32>,
}

const IMU_KIND: &str = "ImuBatch";
/// Schema version of [`ImuBatch`].
pub const IMU_BATCH_VERSION: u32 = 1;

impl ImuBatch {
    /// Number of samples N.
    pub fn n_samples(&self) -> usize {
        self.t_s.len()
    }

    /// Time of the first sample.
    pub fn t0_s(&self) -> f64 {
        self.t_s.first().copied().unwrap_or(0.0)
    }

    /// Sample `i` as a channel slice (panics if out of range; callers iterate `0..n_samples`).
    pub fn sample(&self, i: usize) -> &[f32] {
        let c = self.samples.len() / self.t_s.len().max(1);
        &self.samples[i * c..(i + 1) * c]
    }

    /// Checks ids, layout, shape, finiteness and timestamp order.
    pub fn validate(&self) -> Result<(), SchemaError> {
        keys::validate_origin(&self.fleet, &self.device, &self.session)?;
        let l = layout(&self.layout)?;
        in_range("sample_rate_hz", self.sample_rate_hz as f64, 1.0, 10_000.0)?;
        if self.seq > MAX_SEQ {
            return Err(SchemaError::Invalid {
                field: "seq",
                reason: format!("{} is beyond the largest seq {MAX_SEQ}", self.seq),
            });
        }
        let n = self.t_s.len();
        if n == 0 {
            return Err(SchemaError::Invalid {
                field: "t_s",
                reason: "empty batch".into(),
            });
        }
        if n > MAX_BATCH_SAMPLES {
            return Err(SchemaError::Oversized {
                what: "ImuBatch samples",
                len: n,
                max: MAX_BATCH_SAMPLES,
            });
        }
        if self.samples.len() != n * l.n_channels() {
            return Err(SchemaError::ChannelMismatch {
                layout: l.id.into(),
                expected: l.n_channels(),
                found: self.samples.len() / n,
            });
        }
        for (i, t) in self.t_s.iter().enumerate() {
            if !t.is_finite() || *t < 0.0 {
                return Err(SchemaError::NonFinite {
                    field: "t_s",
                    index: i,
                });
            }
            if i > 0 && *t <= self.t_s[i - 1] {
                return Err(SchemaError::NonMonotonic {
                    field: "t_s",
                    index: i,
                });
            }
        }
        for (i, x) in self.samples.iter().enumerate() {
            if x.is_infinite() || x.abs() > MAX_SAMPLE_ABS {
                return Err(SchemaError::NonFinite {
                    field: "samples",
                    index: i,
                });
            }
        }
        Ok(())
    }

    /// Validates and encodes as an Arrow IPC stream.
    pub fn encode(&self) -> Result<Vec<u8>, SchemaError> {
        self.validate()?;
        let l = layout(&self.layout)?;
        let c = l.n_channels();
        let n = self.n_samples();
        let mut fields = Vec::with_capacity(c + 1);
        fields.push(Field::new("t_s", DataType::Float64, false));
        for ch in &l.channels {
            fields.push(Field::new(&ch.name, DataType::Float32, false));
        }
        let meta: HashMap<String, String> = [
            ("exo.kind", IMU_KIND.to_string()),
            ("exo.v", IMU_BATCH_VERSION.to_string()),
            ("exo.fleet", self.fleet.clone()),
            ("exo.device", self.device.clone()),
            ("exo.session", self.session.clone()),
            ("exo.seq", self.seq.to_string()),
            ("exo.sample_rate_hz", self.sample_rate_hz.to_string()),
            ("exo.layout", self.layout.clone()),
        ]
        .into_iter()
        .map(|(k, v)| (k.to_string(), v))
        .collect();
        let schema = Arc::new(Schema::new_with_metadata(fields, meta));
        let mut cols: Vec<ArrayRef> = Vec::with_capacity(c + 1);
        cols.push(Arc::new(Float64Array::from(self.t_s.clone())));
        for j in 0..c {
            let col: Vec<f32> = (0..n).map(|i| self.samples[i * c + j]).collect();
            cols.push(Arc::new(Float32Array::from(col)));
        }
        let batch = RecordBatch::try_new(schema.clone(), cols)
            .map_err(|e| SchemaError::Arrow(e.to_string()))?;
        let mut out = Vec::with_capacity(1024 + n * (c * 4 + 8));
        {
            let mut w = StreamWriter::try_new(&mut out, &schema)
                .map_err(|e| SchemaError::Arrow(e.to_string()))?;
            w.write(&batch)
                .map_err(|e| SchemaError::Arrow(e.to_string()))?;
            w.finish().map_err(|e| SchemaError::Arrow(e.to_string()))?;
        }
        Ok(out)
    }

    /// Decodes untrusted bytes: size cap, one record batch, layout, then [`validate`](Self::validate).
    pub fn decode(bytes: &[u8]) -> Result<ImuBatch, SchemaError> {
        if bytes.len() > MAX_IMU_BATCH_BYTES {
            return Err(SchemaError::Oversized {
                what: IMU_KIND,
                len: bytes.len(),
                max: MAX_IMU_BATCH_BYTES,
            });
        }
        if bytes.len() < 8 {
            return Err(SchemaError::Truncated {
                what: IMU_KIND,
                len: bytes.len(),
            });
        }
        // The IPC decoder validates buffers and bounds its allocations; catching a panic here
        // is a second line of defence so that a decoder bug cannot take a service down.
        match std::panic::catch_unwind(|| decode_imu(bytes)) {
            Ok(r) => r,
            Err(_) => Err(SchemaError::Arrow(
                "IPC decoder rejected the payload".into(),
            )),
        }
    }
}

/// Checks the framing of an IPC stream before the decoder sees it: every message carries the
/// continuation marker and metadata version 5 (what Arrow writers have produced since 1.0),
/// the stream is one `Schema` message, one `RecordBatch` message and the end-of-stream marker,
/// with nothing after it. Other header types (`NONE`, dictionaries, tensors) are refused.
fn check_ipc_stream(bytes: &[u8]) -> Result<(), SchemaError> {
    use arrow_ipc::{MessageHeader, MetadataVersion};
    let bad = |reason: String| SchemaError::Arrow(reason);
    let (mut pos, mut schemas, mut batches) = (0usize, 0u32, 0u32);
    loop {
        let rest = &bytes[pos..];
        if rest.len() < 8 {
            return Err(SchemaError::Truncated {
                what: IMU_KIND,
                len: bytes.len(),
            });
        }
        let word = |i: usize| u32::from_le_bytes([rest[i], rest[i + 1], rest[i + 2], rest[i + 3]]);
        if word(0) != 0xFFFF_FFFF {
            return Err(bad(format!(
                "message at byte {pos} has no continuation marker (legacy or not an IPC stream)"
            )));
        }
        let len = word(4) as usize;
        if len == 0 {
            pos += 8;
            break;
        }
        if len > rest.len() - 8 || !len.is_multiple_of(8) {
            return Err(bad(format!(
                "message at byte {pos}: metadata length {len} does not fit or is not 8-aligned"
            )));
        }
        let msg = arrow_ipc::root_as_message(&rest[8..8 + len])
            .map_err(|e| bad(format!("message at byte {pos}: {e}")))?;
        if msg.version() != MetadataVersion::V5 {
            return Err(bad(format!(
                "message at byte {pos}: metadata version {:?}, this build reads V5",
                msg.version()
            )));
        }
        match msg.header_type() {
            MessageHeader::Schema if schemas == 0 && batches == 0 => schemas += 1,
            MessageHeader::RecordBatch if schemas == 1 && batches == 0 => batches += 1,
            h => {
                return Err(bad(format!(
                    "message at byte {pos}: header type {h:?} where the stream needs {}",
                    if schemas == 0 {
                        "Schema"
                    } else if batches == 0 {
                        "RecordBatch"
                    } else {
                        "the end-of-stream marker"
                    }
                )))
            }
        }
        let body = usize::try_from(msg.bodyLength())
            .ok()
            .filter(|b| *b <= rest.len() - 8 - len)
            .ok_or_else(|| {
                bad(format!(
                    "message at byte {pos}: body length {} does not fit",
                    msg.bodyLength()
                ))
            })?;
        pos += 8 + len + body;
    }
    if pos != bytes.len() {
        return Err(bad(format!(
            "{} bytes after the end-of-stream marker",
            bytes.len() - pos
        )));
    }
    if batches != 1 {
        return Err(bad("no record batch".into()));
    }
    Ok(())
}

/// A non-negative integer written canonically (decimal digits, no sign, no leading zero).
fn canonical_u64(field: &'static str, s: &str) -> Result<u64, SchemaError> {
    let ok = !s.is_empty()
        && s.len() <= 20
        && s.bytes().all(|b| b.is_ascii_digit())
        && (s == "0" || !s.starts_with('0'));
    ok.then(|| s.parse().ok())
        .flatten()
        .ok_or(SchemaError::Invalid {
            field,
            reason: format!(
                "`{}` is not a canonical non-negative integer",
                s.chars().take(24).collect::<String>()
            ),
        })
}

/// A positive decimal number written plainly (`100`, `200.5`: digits with at most one point).
fn plain_decimal(field: &'static str, s: &str) -> Result<f32, SchemaError> {
    let mut parts = s.splitn(2, '.');
    let int = parts.next().unwrap_or("");
    let frac = parts.next();
    let digits = |p: &str| !p.is_empty() && p.len() <= 24 && p.bytes().all(|b| b.is_ascii_digit());
    let ok = digits(int) && frac.is_none_or(digits);
    ok.then(|| s.parse().ok())
        .flatten()
        .ok_or(SchemaError::Invalid {
            field,
            reason: format!(
                "`{}` is not a plain decimal number",
                s.chars().take(24).collect::<String>()
            ),
        })
}

fn decode_imu(bytes: &[u8]) -> Result<ImuBatch, SchemaError> {
    check_ipc_stream(bytes)?;
    let arrow = |e: arrow_schema::ArrowError| SchemaError::Arrow(e.to_string());
    let mut decoder = StreamDecoder::new();
    let mut buf = Buffer::from(bytes.to_vec());
    let mut batch: Option<RecordBatch> = None;
    while !buf.is_empty() {
        let before = buf.len();
        match decoder.decode(&mut buf).map_err(arrow)? {
            Some(b) => {
                if batch.is_some() {
                    return Err(SchemaError::Arrow("more than one record batch".into()));
                }
                batch = Some(b);
            }
            None if buf.len() == before => break,
            None => {}
        }
    }
    decoder.finish().map_err(|_| SchemaError::Truncated {
        what: IMU_KIND,
        len: bytes.len(),
    })?;
    let schema = decoder.schema().ok_or(SchemaError::Truncated {
        what: IMU_KIND,
        len: bytes.len(),
    })?;
    let batch = batch.ok_or(SchemaError::Arrow("no record batch".into()))?;
    let meta = schema.metadata();
    let get = |k: &'static str| {
        meta.get(k).map(String::as_str).ok_or(SchemaError::Invalid {
            field: k,
            reason: "missing from the schema metadata".into(),
        })
    };
    let kind = get("exo.kind")?;
    if kind != IMU_KIND {
        return Err(SchemaError::WrongKind {
            expected: IMU_KIND,
            found: kind.chars().take(40).collect(),
        });
    }
    let v = canonical_u64("exo.v", get("exo.v")?)?;
    if v != u64::from(IMU_BATCH_VERSION) {
        return Err(SchemaError::UnknownVersion {
            kind: IMU_KIND,
            found: v,
            supported: IMU_BATCH_VERSION,
        });
    }
    let layout_id = get("exo.layout")?;
    let l = layout(layout_id)?;
    let c = l.n_channels();
    if schema.fields().len() != c + 1 {
        return Err(SchemaError::ChannelMismatch {
            layout: l.id.into(),
            expected: c,
            found: schema.fields().len().saturating_sub(1),
        });
    }
    for (i, f) in schema.fields().iter().enumerate() {
        let (expected, ty) = if i == 0 {
            ("t_s", DataType::Float64)
        } else {
            (l.channels[i - 1].name.as_str(), DataType::Float32)
        };
        if f.name() != expected {
            return Err(SchemaError::ChannelName {
                layout: l.id.into(),
                index: i,
                expected: expected.into(),
                found: f.name().chars().take(64).collect(),
            });
        }
        if *f.data_type() != ty {
            return Err(SchemaError::Invalid {
                field: "column type",
                reason: format!("column `{expected}` is {}, expected {ty}", f.data_type()),
            });
        }
    }
    let n = batch.num_rows();
    if n > MAX_BATCH_SAMPLES {
        return Err(SchemaError::Oversized {
            what: "ImuBatch samples",
            len: n,
            max: MAX_BATCH_SAMPLES,
        });
    }
    let t_col = batch
        .column(0)
        .as_any()
        .downcast_ref::<Float64Array>()
        .ok_or(SchemaError::Arrow("t_s is not f64".into()))?;
    if t_col.null_count() > 0 {
        return Err(SchemaError::Invalid {
            field: "t_s",
            reason: "null timestamps".into(),
        });
    }
    let t_s = t_col.values().to_vec();
    let mut samples = vec![0f32; n * c];
    for j in 0..c {
        let col = batch
            .column(j + 1)
            .as_any()
            .downcast_ref::<Float32Array>()
            .ok_or(SchemaError::Arrow("channel is not f32".into()))?;
        if col.null_count() > 0 {
            return Err(SchemaError::Invalid {
                field: "samples",
                reason: format!(
                    "nulls in `{}` (use NaN for a missing value)",
                    l.channels[j].name
                ),
            });
        }
        for (i, x) in col.values().iter().enumerate() {
            samples[i * c + j] = *x;
        }
    }
    let seq = canonical_u64("exo.seq", get("exo.seq")?)?;
    let sample_rate_hz = plain_decimal("exo.sample_rate_hz", get("exo.sample_rate_hz")?)?;
    let b = ImuBatch {
        fleet: get("exo.fleet")?.into(),
        device: get("exo.device")?.into(),
        session: get("exo.session")?.into(),
        seq,
        sample_rate_hz,
        layout: layout_id.into(),
        t_s,
        samples,
    };
    b.validate()?;
    Ok(b)
}
