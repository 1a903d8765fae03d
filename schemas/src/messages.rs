//! Wire messages. Each has a kind and an explicit schema version that the decoder checks.
//!
//! * [`ImuBatch`] is an Arrow IPC stream: one record batch with a `t_s` (f64) column and one
//!   f32 column per layout channel, named as the layout names it; the header fields travel
//!   in the schema metadata under `exo.*`. Any Arrow reader decodes it
//!   (`pyarrow.ipc.open_stream(payload).read_all()`).
//! * The control messages are JSON objects with `"kind"` and `"v"` fields (see [`JsonMessage`]).
//! * [`ModelUpdate`] frames a [`ModelManifest`] with the ONNX bytes it describes.
//!
//! Decoders cap the payload size before parsing and validate every field after it; they are
//! strict: a JSON message with an unknown or repeated field, or nested deeper than
//! [`MAX_JSON_DEPTH`], is refused, and an `ImuBatch` must be an IPC stream of metadata version 5
//! holding exactly one schema and one record batch, with canonical integers in its header.

use crate::{keys, layout, SchemaError};
use arrow_array::{Array, ArrayRef, Float32Array, Float64Array, RecordBatch};
use arrow_buffer::Buffer;
use arrow_ipc::reader::StreamDecoder;
use arrow_ipc::writer::StreamWriter;
use arrow_schema::{DataType, Field, Schema};
use serde::de::DeserializeOwned;
use serde::{Deserialize, Serialize};
use std::collections::{BTreeMap, HashMap};
use std::sync::Arc;

// ---------------------------------------------------------------------------------------------
// Common vocabulary

/// Terrain classes, in the order of a model's terrain head.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord, Serialize, Deserialize)]
pub enum Terrain {
    /// Level walking.
    LW,
    /// Stair ascent.
    SA,
    /// Stair descent.
    SD,
    /// Slope (ramp) ascent.
    SLA,
    /// Slope (ramp) descent.
    SLD,
    /// Standing.
    ST,
}

impl Terrain {
    /// Every class in head order.
    pub const ALL: [Terrain; 6] = [
        Terrain::LW,
        Terrain::SA,
        Terrain::SD,
        Terrain::SLA,
        Terrain::SLD,
        Terrain::ST,
    ];

    /// The dataset code (`LW`, `SA`, `SD`, `SLA`, `SLD`, `ST`).
    pub fn code(self) -> &'static str {
        match self {
            Terrain::LW => "LW",
            Terrain::SA => "SA",
            Terrain::SD => "SD",
            Terrain::SLA => "SLA",
            Terrain::SLD => "SLD",
            Terrain::ST => "ST",
        }
    }

    /// Parses a dataset code.
    pub fn from_code(code: &str) -> Result<Terrain, SchemaError> {
        Terrain::ALL
            .into_iter()
            .find(|t| t.code() == code)
            .ok_or_else(|| SchemaError::Invalid {
                field: "terrain",
                reason: format!(
                    "unknown terrain code `{}`",
                    code.chars().take(16).collect::<String>()
                ),
            })
    }

    /// Position in the terrain head.
    pub fn index(self) -> usize {
        self as usize
    }
}

/// Left or right leg.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Leg {
    /// Left leg.
    Left,
    /// Right leg.
    Right,
}

/// Bit flags of a [`PhaseEstimate`].
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(transparent)]
pub struct PhaseFlags(pub u32);

impl PhaseFlags {
    /// The estimate comes from the time-based fallback, not the model.
    pub const FALLBACK: u32 = 1;
    /// The input window held invalid samples (NaN, saturation, stuck channel, gap).
    pub const INPUT_INVALID: u32 = 2;
    /// The model output failed its checks (G norm, rate bounds).
    pub const OUTPUT_INVALID: u32 = 4;
    /// The window is not full yet.
    pub const WARMUP: u32 = 8;
    /// The tick that produced it missed its deadline.
    pub const DEADLINE_MISS: u32 = 16;
    /// All defined bits.
    pub const ALL: u32 = 31;

    /// Whether a flag is set.
    pub fn has(self, bit: u32) -> bool {
        self.0 & bit != 0
    }
}

fn finite(field: &'static str, x: f64) -> Result<(), SchemaError> {
    if x.is_finite() {
        Ok(())
    } else {
        Err(SchemaError::NonFinite { field, index: 0 })
    }
}

fn all_finite<'a>(
    field: &'static str,
    xs: impl IntoIterator<Item = &'a f64>,
) -> Result<(), SchemaError> {
    for (index, x) in xs.into_iter().enumerate() {
        if !x.is_finite() {
            return Err(SchemaError::NonFinite { field, index });
        }
    }
    Ok(())
}

fn in_range(field: &'static str, x: f64, lo: f64, hi: f64) -> Result<(), SchemaError> {
    finite(field, x)?;
    if x < lo || x > hi {
        return Err(SchemaError::Invalid {
            field,
            reason: format!("{x} outside [{lo}, {hi}]"),
        });
    }
    Ok(())
}

fn unit_phase(field: &'static str, x: f32) -> Result<(), SchemaError> {
    finite(field, x as f64)?;
    if !(0.0..1.0).contains(&x) {
        return Err(SchemaError::Invalid {
            field,
            reason: format!("{x} outside [0, 1)"),
        });
    }
    Ok(())
}

fn known_flags(flags: PhaseFlags) -> Result<(), SchemaError> {
    if flags.0 & !PhaseFlags::ALL != 0 {
        return Err(SchemaError::Invalid {
            field: "flags",
            reason: format!("undefined bits {:#x}", flags.0 & !PhaseFlags::ALL),
        });
    }
    Ok(())
}

fn short_text(field: &'static str, s: &str, max: usize) -> Result<(), SchemaError> {
    if s.len() > max {
        return Err(SchemaError::Oversized {
            what: field,
            len: s.len(),
            max,
        });
    }
    Ok(())
}

fn check_sha256_hex(field: &'static str, s: &str) -> Result<(), SchemaError> {
    if s.len() != 64 || !s.bytes().all(|b| b.is_ascii_hexdigit()) {
        return Err(SchemaError::Invalid {
            field,
            reason: "not 64 hex digits".into(),
        });
    }
    Ok(())
}

// ---------------------------------------------------------------------------------------------
// JSON messages

/// A control message encoded as a JSON object with `kind` and `v`.
pub trait JsonMessage: Serialize + DeserializeOwned {
    /// The `kind` field.
    const KIND: &'static str;
    /// The schema version this build writes and reads.
    const VERSION: u32;
    /// Largest accepted payload in bytes.
    const MAX_BYTES: usize;

    /// Checks every field; called by [`encode`](Self::encode) and [`decode`](Self::decode).
    fn validate(&self) -> Result<(), SchemaError>;

    /// Validates and serialises.
    fn encode(&self) -> Result<Vec<u8>, SchemaError> {
        self.validate()?;
        #[derive(Serialize)]
        struct Out<'a, T> {
            kind: &'static str,
            v: u32,
            #[serde(flatten)]
            body: &'a T,
        }
        let bytes = serde_json::to_vec(&Out {
            kind: Self::KIND,
            v: Self::VERSION,
            body: self,
        })
        .map_err(|e| SchemaError::Json(e.to_string()))?;
        if bytes.len() > Self::MAX_BYTES {
            return Err(SchemaError::Oversized {
                what: Self::KIND,
                len: bytes.len(),
                max: Self::MAX_BYTES,
            });
        }
        Ok(bytes)
    }

    /// Parses untrusted bytes: size cap, nesting (at most [`MAX_JSON_DEPTH`] levels), kind,
    /// version, no field the message does not define, no field twice, then
    /// [`validate`](Self::validate).
    fn decode(bytes: &[u8]) -> Result<Self, SchemaError> {
        if bytes.len() > Self::MAX_BYTES {
            return Err(SchemaError::Oversized {
                what: Self::KIND,
                len: bytes.len(),
                max: Self::MAX_BYTES,
            });
        }
        // A tree first: serde_json's recursion limit (128) bounds the parse, and the checks
        // below see every field, including those the struct would skip.
        let tree: serde_json::Value =
            serde_json::from_slice(bytes).map_err(|e| SchemaError::Json(e.to_string()))?;
        check_json_depth(&tree, MAX_JSON_DEPTH)?;
        let serde_json::Value::Object(obj) = &tree else {
            return Err(SchemaError::Json("not a JSON object".into()));
        };
        match obj.get("kind").map(|k| k.as_str()) {
            Some(Some(k)) if k == Self::KIND => {}
            Some(Some(k)) => {
                return Err(SchemaError::WrongKind {
                    expected: Self::KIND,
                    found: k.chars().take(40).collect(),
                })
            }
            Some(None) | None => {
                return Err(SchemaError::WrongKind {
                    expected: Self::KIND,
                    found: "<no kind field>".into(),
                })
            }
        }
        match obj.get("v").map(|v| v.as_u64()) {
            Some(Some(v)) if v == u64::from(Self::VERSION) => {}
            found => {
                return Err(SchemaError::UnknownVersion {
                    kind: Self::KIND,
                    found: found.flatten().unwrap_or(0),
                    supported: Self::VERSION,
                })
            }
        }
        if let Some(fields) = struct_fields::<Self>() {
            if let Some(k) = obj
                .keys()
                .find(|k| *k != "kind" && *k != "v" && !fields.contains(&k.as_str()))
            {
                return Err(SchemaError::Invalid {
                    field: "message",
                    reason: format!(
                        "unknown field `{}` in a {} message",
                        k.chars().take(40).collect::<String>(),
                        Self::KIND
                    ),
                });
            }
        }
        // The struct from the bytes themselves, so that a repeated field is an error.
        let msg: Self =
            serde_json::from_slice(bytes).map_err(|e| SchemaError::Json(e.to_string()))?;
        msg.validate()?;
        Ok(msg)
    }
}

/// Deepest nesting of arrays and objects a JSON message may have (the messages themselves
/// need 3; free-form maps such as a manifest's `training_data` get some room).
pub const MAX_JSON_DEPTH: usize = 16;

/// Refuses a JSON tree nested deeper than `max` (iteratively: no recursion on untrusted input).
fn check_json_depth(v: &serde_json::Value, max: usize) -> Result<(), SchemaError> {
    let mut stack = vec![(v, 1usize)];
    while let Some((v, d)) = stack.pop() {
        let children: Box<dyn Iterator<Item = &serde_json::Value>> = match v {
            serde_json::Value::Array(a) => Box::new(a.iter()),
            serde_json::Value::Object(o) => Box::new(o.values()),
            _ => continue,
        };
        if d > max {
            return Err(SchemaError::Invalid {
                field: "message",
                reason: format!("nested deeper than {max} levels"),
            });
        }
        stack.extend(children.map(|c| (c, d + 1)));
    }
    Ok(())
}

/// The field names a derived `Deserialize` struct accepts (`None` for a type that does not
/// deserialise as a struct, e.g. one with flattened fields).
fn struct_fields<T: DeserializeOwned>() -> Option<&'static [&'static str]> {
    use serde::de::{Error as _, Visitor};
    type E = serde::de::value::Error;
    /// A deserializer that only records the fields a struct asks for, then stops.
    struct Fields<'a>(&'a mut Option<&'static [&'static str]>);
    impl<'de> serde::Deserializer<'de> for Fields<'_> {
        type Error = E;
        fn deserialize_any<V: Visitor<'de>>(self, _: V) -> Result<V::Value, E> {
            Err(E::custom("not a struct"))
        }
        fn deserialize_struct<V: Visitor<'de>>(
            self,
            _: &'static str,
            fields: &'static [&'static str],
            _: V,
        ) -> Result<V::Value, E> {
            *self.0 = Some(fields);
            Err(E::custom("fields recorded"))
        }
        serde::forward_to_deserialize_any! {
            bool i8 i16 i32 i64 i128 u8 u16 u32 u64 u128 f32 f64 char str string bytes
            byte_buf option unit unit_struct newtype_struct seq tuple tuple_struct map enum
            identifier ignored_any
        }
    }
    let mut out = None;
    let _ = T::deserialize(Fields(&mut out));
    out
}

/// One phase estimate of the reference (left) leg, produced every sample.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct PhaseEstimate {
    /// Fleet id.
    pub fleet: String,
    /// Device id.
    pub device: String,
    /// Session id.
    pub session: String,
    /// Sample time in seconds since the session start.
    pub t_s: f64,
    /// Gait phase φ in [0, 1): 0 at heel strike of the reference leg.
    pub phase: f32,
    /// Phase rate φ' in 1/s (strides per second).
    pub phase_rate_hz: f32,
    /// Phase rate in % of the gait cycle per sample (the paper's φ' = 100 %/L).
    pub phase_rate_pct_per_sample: f32,
    /// The raw model output G = (cos 2πφ, sin 2πφ, φ'), φ' as the model emits it.
    pub g: [f32; 3],
    /// Phase of the other leg in [0, 1).
    pub phase_other: f32,
    /// Terrain estimate, when the model has a terrain head.
    pub terrain: Option<Terrain>,
    /// Probability of that terrain.
    pub terrain_confidence: f32,
    /// Version of the model that produced it (0 for the time-based fallback before any model).
    pub model_version: u64,
    /// [`PhaseFlags`] bits.
    pub flags: PhaseFlags,
}

impl JsonMessage for PhaseEstimate {
    const KIND: &'static str = "PhaseEstimate";
    const VERSION: u32 = 1;
    const MAX_BYTES: usize = 4 * 1024;

    fn validate(&self) -> Result<(), SchemaError> {
        keys::validate_origin(&self.fleet, &self.device, &self.session)?;
        in_range("t_s", self.t_s, 0.0, 1e9)?;
        unit_phase("phase", self.phase)?;
        unit_phase("phase_other", self.phase_other)?;
        in_range("phase_rate_hz", self.phase_rate_hz as f64, 0.0, 10.0)?;
        in_range(
            "phase_rate_pct_per_sample",
            self.phase_rate_pct_per_sample as f64,
            0.0,
            100.0,
        )?;
        for (index, g) in self.g.iter().enumerate() {
            if !g.is_finite() {
                return Err(SchemaError::NonFinite { field: "g", index });
            }
        }
        in_range(
            "terrain_confidence",
            self.terrain_confidence as f64,
            0.0,
            1.0,
        )?;
        known_flags(self.flags)
    }
}

/// Kind of gait event.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum GaitEventKind {
    /// Initial contact: the phase wrapped from > 97 % to < 3 %.
    HeelStrike,
    /// End of stance.
    ToeOff,
}

/// A detected gait event.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct GaitEvent {
    /// Fleet id.
    pub fleet: String,
    /// Device id.
    pub device: String,
    /// Session id.
    pub session: String,
    /// Time of the event in seconds since the session start.
    pub t_s: f64,
    /// Which leg.
    pub leg: Leg,
    /// Event kind.
    pub event: GaitEventKind,
    /// Duration of the stride this event closes, in seconds (0 for the first).
    pub stride_s: f32,
    /// Terrain of the template activated at this event.
    pub terrain: Option<Terrain>,
    /// Version of the model whose estimate triggered it.
    pub model_version: u64,
}

impl JsonMessage for GaitEvent {
    const KIND: &'static str = "GaitEvent";
    const VERSION: u32 = 1;
    const MAX_BYTES: usize = 4 * 1024;

    fn validate(&self) -> Result<(), SchemaError> {
        keys::validate_origin(&self.fleet, &self.device, &self.session)?;
        in_range("t_s", self.t_s, 0.0, 1e9)?;
        in_range("stride_s", self.stride_s as f64, 0.0, 60.0)
    }
}

/// The planned joint angles for the next sample, θ(φ_{n+1}) of the active templates: what the
/// edge hands to its actuator interface (the default interface publishes it).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct JointTarget {
    /// Fleet id.
    pub fleet: String,
    /// Device id.
    pub device: String,
    /// Session id.
    pub session: String,
    /// Time of the sample the plan is for (one period after the estimate), s since the session start.
    pub t_s: f64,
    /// Predicted reference-leg phase φ_{n+1} = φ_n + φ'_n, in [0, 1).
    pub phase_next: f32,
    /// Joint names, reference leg first (`hip_l`, `hip_r` or `thigh_l`, `thigh_r`).
    pub joints: [String; 2],
    /// Target angles, degrees; `None` where no template is installed or the estimate is not
    /// usable (warm-up, standing).
    pub target_deg: [Option<f32>; 2],
    /// Terrain of the templates used.
    pub terrain: Option<Terrain>,
    /// Versions of the templates used (0: none, or the step-wise planner's curve).
    pub template_versions: [u64; 2],
    /// Version of the step-wise predictor whose next-stride curve was used (0: the templates).
    #[serde(default)]
    pub stride_predictor_version: u64,
    /// [`PhaseFlags`] bits of the estimate it was planned from.
    pub flags: PhaseFlags,
}

impl JsonMessage for JointTarget {
    const KIND: &'static str = "JointTarget";
    const VERSION: u32 = 1;
    const MAX_BYTES: usize = 4 * 1024;

    fn validate(&self) -> Result<(), SchemaError> {
        keys::validate_origin(&self.fleet, &self.device, &self.session)?;
        in_range("t_s", self.t_s, 0.0, 1e9)?;
        unit_phase("phase_next", self.phase_next)?;
        for j in &self.joints {
            keys::validate_id("joint", j)?;
        }
        for a in self.target_deg.iter().flatten() {
            in_range("target_deg", *a as f64, -180.0, 180.0)?;
        }
        known_flags(self.flags)
    }
}

/// The cloud's acknowledgement: every batch of (device, session) up to `seq` is durable.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct Ack {
    /// Fleet id.
    pub fleet: String,
    /// Device id.
    pub device: String,
    /// Session id.
    pub session: String,
    /// Highest sequence number durably stored (all lower ones are stored too).
    pub seq: u64,
}

impl JsonMessage for Ack {
    const KIND: &'static str = "Ack";
    const VERSION: u32 = 1;
    const MAX_BYTES: usize = 1024;

    fn validate(&self) -> Result<(), SchemaError> {
        keys::validate_origin(&self.fleet, &self.device, &self.session)
    }
}

/// Outcome of the last model or template update a device processed.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct UpdateOutcome {
    /// `model` or `template`.
    pub what: String,
    /// Version of the candidate.
    pub version: u64,
    /// Whether it is now active.
    pub accepted: bool,
    /// Why it was rejected or rolled back, or `ok`.
    pub reason: String,
}

/// The device heartbeat.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct DeviceStatus {
    /// Fleet id.
    pub fleet: String,
    /// Device id.
    pub device: String,
    /// Session id.
    pub session: String,
    /// Time since the session start, seconds.
    pub t_s: f64,
    /// Version of the active model (0 when none).
    pub model_version: u64,
    /// Version of each active template by terrain code.
    pub template_versions: BTreeMap<String, u64>,
    /// Median tick duration, µs.
    pub tick_p50_us: f32,
    /// 99th percentile tick duration, µs.
    pub tick_p99_us: f32,
    /// Longest tick, µs.
    pub tick_max_us: f32,
    /// Ticks that overran the sample period.
    pub deadline_misses: u64,
    /// Ticks run.
    pub ticks: u64,
    /// Batches spooled and not yet acknowledged.
    pub spool_depth: u64,
    /// Bytes spooled and not yet acknowledged.
    pub spool_bytes: u64,
    /// Whether the fallback estimator is active.
    pub fallback: bool,
    /// Seconds spent in fallback this session.
    pub fallback_s: f64,
    /// Named counters (rejected updates, invalid samples, …).
    pub counters: BTreeMap<String, u64>,
    /// The last update processed.
    pub last_update: Option<UpdateOutcome>,
    /// Planned against measured joint angle this session, per planner that planned
    /// (`templates`, `stepwise`): the target planned at one sample against the angle measured
    /// at the next, both joints, walking samples only (the paper's trajectory metric, on the
    /// device). Absent before the first walking sample.
    #[serde(default, skip_serializing_if = "BTreeMap::is_empty")]
    pub planned_vs_measured: BTreeMap<String, PlanQuality>,
}

/// How close one planner's targets came to the measured joint angle.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PlanQuality {
    /// Root mean square of planned − measured, degrees.
    pub rmse_deg: f32,
    /// Joint samples it is over.
    pub samples: u64,
}

impl JsonMessage for DeviceStatus {
    const KIND: &'static str = "DeviceStatus";
    const VERSION: u32 = 1;
    const MAX_BYTES: usize = 64 * 1024;

    fn validate(&self) -> Result<(), SchemaError> {
        keys::validate_origin(&self.fleet, &self.device, &self.session)?;
        in_range("t_s", self.t_s, 0.0, 1e9)?;
        for (f, x) in [
            ("tick_p50_us", self.tick_p50_us),
            ("tick_p99_us", self.tick_p99_us),
            ("tick_max_us", self.tick_max_us),
        ] {
            in_range(f, x as f64, 0.0, 1e9)?;
        }
        in_range("fallback_s", self.fallback_s, 0.0, 1e9)?;
        if self.counters.len() > 256 || self.template_versions.len() > 64 {
            return Err(SchemaError::Oversized {
                what: "DeviceStatus maps",
                len: self.counters.len().max(self.template_versions.len()),
                max: 256,
            });
        }
        if let Some(u) = &self.last_update {
            short_text("last_update.reason", &u.reason, 1024)?;
        }
        if self.planned_vs_measured.len() > 8 {
            return Err(SchemaError::Oversized {
                what: "DeviceStatus.planned_vs_measured",
                len: self.planned_vs_measured.len(),
                max: 8,
            });
        }
        for (k, q) in &self.planned_vs_measured {
            keys::validate_id("planned_vs_measured key", k)?;
            in_range(
                "planned_vs_measured.rmse_deg",
                q.rmse_deg as f64,
                0.0,
                360.0,
            )?;
        }
        Ok(())
    }
}

/// Name, shape and element type of one model input or output.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct TensorSpec {
    /// Tensor name in the ONNX graph.
    pub name: String,
    /// Fixed shape.
    pub shape: Vec<usize>,
    /// Element type (`float32`).
    pub dtype: String,
}

/// Where the normalisation baked into the graph was fitted.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Normalisation {
    /// `baked` when the graph normalises raw SI samples itself.
    pub mode: String,
    /// Subjects of the training split the statistics come from.
    pub fitted_on: Vec<String>,
    /// Per-channel mean (layout order).
    pub mean: Vec<f64>,
    /// Per-channel standard deviation (layout order).
    pub std: Vec<f64>,
}

/// Describes a trained model; signed by the cloud, checked by the edge before loading.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ModelManifest {
    /// Model id (e.g. `base-paper21` or `user-<device>`).
    pub id: String,
    /// Monotone version number.
    pub version: u64,
    /// Version this one was fine-tuned from (lineage), if any.
    pub parent_version: Option<u64>,
    /// Architecture (`tctst`, `bilstm`, …) and preset.
    pub architecture: String,
    /// Sensor layout id.
    pub layout: String,
    /// Sample rate the model expects, Hz.
    pub sample_rate_hz: f32,
    /// Look-back window L_B in samples.
    pub window: usize,
    /// Input tensors (`imu` [1, C, L_B]).
    pub inputs: Vec<TensorSpec>,
    /// Output tensors (`g` [1, 3], optionally `terrain` [1, 6]).
    pub outputs: Vec<TensorSpec>,
    /// Unit of the third output: `pct_per_sample` (the paper's 100 %/L) or `per_s`.
    pub phase_rate_unit: String,
    /// Class order of the terrain output, if present.
    pub terrain_classes: Vec<Terrain>,
    /// Normalisation provenance.
    pub normalisation: Normalisation,
    /// Lower-case hex sha256 of the ONNX bytes.
    pub onnx_sha256: String,
    /// Training data summary (datasets, subjects, windows, …).
    pub training_data: BTreeMap<String, serde_json::Value>,
    /// Evaluation metrics (e.g. `val_phase_rmse_pct`).
    pub metrics: BTreeMap<String, f64>,
    /// Creation time, RFC 3339.
    pub created_at: String,
    /// Id of the signing key (hex of its first 8 public-key bytes).
    pub key_id: String,
    /// Base64 ed25519 signature over [`crate::signing::manifest_signing_bytes`].
    pub signature: Option<String>,
}

impl JsonMessage for ModelManifest {
    const KIND: &'static str = "ModelManifest";
    const VERSION: u32 = 1;
    const MAX_BYTES: usize = 256 * 1024;

    fn validate(&self) -> Result<(), SchemaError> {
        keys::validate_id("model", &self.id)?;
        let l = layout(&self.layout)?;
        in_range("sample_rate_hz", self.sample_rate_hz as f64, 1.0, 10_000.0)?;
        if self.window == 0 || self.window > 4096 {
            return Err(SchemaError::Invalid {
                field: "window",
                reason: format!("{} outside 1..=4096", self.window),
            });
        }
        let input = self.inputs.first().ok_or(SchemaError::Invalid {
            field: "inputs",
            reason: "no input".into(),
        })?;
        if input.shape != [1, l.n_channels(), self.window] || input.dtype != "float32" {
            return Err(SchemaError::Invalid {
                field: "inputs",
                reason: format!(
                    "first input must be float32 [1, {}, {}], found {} {:?}",
                    l.n_channels(),
                    self.window,
                    input.dtype,
                    input.shape
                ),
            });
        }
        let g = self.outputs.first().ok_or(SchemaError::Invalid {
            field: "outputs",
            reason: "no output".into(),
        })?;
        if g.shape != [1, 3] {
            return Err(SchemaError::Invalid {
                field: "outputs",
                reason: format!("first output must be [1, 3], found {:?}", g.shape),
            });
        }
        if let Some(t) = self.outputs.get(1) {
            if t.shape != [1, self.terrain_classes.len()] || self.terrain_classes.is_empty() {
                return Err(SchemaError::Invalid {
                    field: "outputs",
                    reason: "terrain output shape does not match terrain_classes".into(),
                });
            }
        }
        if !matches!(self.phase_rate_unit.as_str(), "pct_per_sample" | "per_s") {
            return Err(SchemaError::Invalid {
                field: "phase_rate_unit",
                reason: format!("unknown unit `{}`", self.phase_rate_unit),
            });
        }
        let c = l.n_channels();
        if self.normalisation.mean.len() != c || self.normalisation.std.len() != c {
            return Err(SchemaError::ChannelMismatch {
                layout: l.id.into(),
                expected: c,
                found: self.normalisation.mean.len(),
            });
        }
        all_finite("normalisation.mean", &self.normalisation.mean)?;
        all_finite("normalisation.std", &self.normalisation.std)?;
        all_finite("metrics", self.metrics.values())?;
        check_sha256_hex("onnx_sha256", &self.onnx_sha256)?;
        short_text("created_at", &self.created_at, 64)?;
        short_text("key_id", &self.key_id, 64)?;
        Ok(())
    }
}

/// Bounds a template must respect on its whole phase grid.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct TemplateBounds {
    /// Lowest joint angle, degrees.
    pub min_deg: f64,
    /// Highest joint angle, degrees.
    pub max_deg: f64,
    /// Largest |dθ/dt| at the nominal stride duration, degrees per second.
    pub max_vel_deg_s: f64,
    /// Stride duration the velocity bound assumes, seconds.
    pub nominal_stride_s: f64,
}

/// A periodic joint trajectory θ(φ) for one user, terrain and joint.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TrajectoryTemplate {
    /// Template id.
    pub id: String,
    /// Monotone version number.
    pub version: u64,
    /// User (device) id, or `fleet` for the fleet-average template.
    pub user: String,
    /// Terrain it applies to.
    pub terrain: Terrain,
    /// Joint (`thigh_l`, `thigh_r`, `hip_l`, `hip_r`).
    pub joint: String,
    /// Angles in degrees on the uniform phase grid φ_k = k / n, k = 0..n.
    pub angles_deg: Vec<f64>,
    /// Basis of `coefficients` (`fourier`: a0, a1, b1, a2, b2, …).
    pub basis: String,
    /// Fitted basis coefficients.
    pub coefficients: Vec<f64>,
    /// Bounds the fit was constrained to.
    pub bounds: TemplateBounds,
    /// How it was made (strides used, solver, prior weight, …).
    pub provenance: BTreeMap<String, serde_json::Value>,
    /// Id of the signing key.
    pub key_id: String,
    /// Base64 ed25519 signature over [`crate::signing::template_signing_bytes`].
    pub signature: Option<String>,
}

impl TrajectoryTemplate {
    /// θ at phase `phase` (any real; wrapped into [0, 1)), linear between grid points.
    pub fn angle_at(&self, phase: f64) -> f64 {
        angle_on_grid(&self.angles_deg, phase)
    }
}

/// θ at phase `phase` (any real; wrapped into [0, 1)) of angles on the uniform grid
/// φ_k = k / n, linear between grid points and around the cycle; 0 for an empty grid. The one
/// interpolation every planner uses (templates and the step-wise predictor's curves).
pub fn angle_on_grid<T: Copy + Into<f64>>(grid: &[T], phase: f64) -> f64 {
    let n = grid.len();
    if n == 0 {
        return 0.0;
    }
    let x = phase.rem_euclid(1.0) * n as f64;
    let i = (x.floor() as usize).min(n - 1);
    let f = x - i as f64;
    let a: f64 = grid[i].into();
    let b: f64 = grid[(i + 1) % n].into();
    a + (b - a) * f
}

impl JsonMessage for TrajectoryTemplate {
    const KIND: &'static str = "TrajectoryTemplate";
    const VERSION: u32 = 1;
    const MAX_BYTES: usize = 256 * 1024;

    fn validate(&self) -> Result<(), SchemaError> {
        keys::validate_id("template", &self.id)?;
        keys::validate_id("user", &self.user)?;
        keys::validate_id("joint", &self.joint)?;
        if self.angles_deg.len() < 8 || self.angles_deg.len() > 4096 {
            return Err(SchemaError::Invalid {
                field: "angles_deg",
                reason: format!("{} grid points, expected 8..=4096", self.angles_deg.len()),
            });
        }
        if self.coefficients.len() > 1024 {
            return Err(SchemaError::Oversized {
                what: "coefficients",
                len: self.coefficients.len(),
                max: 1024,
            });
        }
        all_finite("angles_deg", &self.angles_deg)?;
        all_finite("coefficients", &self.coefficients)?;
        let b = self.bounds;
        in_range("bounds.min_deg", b.min_deg, -180.0, 180.0)?;
        in_range("bounds.max_deg", b.max_deg, b.min_deg, 180.0)?;
        in_range("bounds.max_vel_deg_s", b.max_vel_deg_s, 0.0, 5000.0)?;
        in_range("bounds.nominal_stride_s", b.nominal_stride_s, 0.1, 10.0)?;
        // Tolerance for the solver's feasibility accuracy.
        let tol = 1e-3;
        let n = self.angles_deg.len();
        for (i, a) in self.angles_deg.iter().enumerate() {
            if *a < b.min_deg - tol || *a > b.max_deg + tol {
                return Err(SchemaError::Invalid {
                    field: "angles_deg",
                    reason: format!("grid point {i} = {a}° outside the angle bounds"),
                });
            }
            let next = self.angles_deg[(i + 1) % n];
            let vel = (next - a) * n as f64 / b.nominal_stride_s;
            if vel.abs() > b.max_vel_deg_s * (1.0 + 1e-3) + tol {
                return Err(SchemaError::Invalid {
                    field: "angles_deg",
                    reason: format!("velocity {vel:.1}°/s at grid point {i} exceeds the bound"),
                });
            }
        }
        if !matches!(self.basis.as_str(), "fourier" | "grid") {
            return Err(SchemaError::Invalid {
                field: "basis",
                reason: format!("unknown basis `{}`", self.basis),
            });
        }
        short_text("key_id", &self.key_id, 64)?;
        Ok(())
    }
}

// ---------------------------------------------------------------------------------------------
// ImuBatch (Arrow IPC)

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

// ---------------------------------------------------------------------------------------------
// ModelUpdate (framed manifest + ONNX)

/// Magic bytes opening a [`ModelUpdate`].
pub const MODEL_UPDATE_MAGIC: &[u8; 8] = b"EXOMODEL";
/// Frame version of [`ModelUpdate`].
pub const MODEL_UPDATE_VERSION: u16 = 1;
/// Largest accepted ONNX file.
pub const MAX_ONNX_BYTES: usize = 128 * 1024 * 1024;

/// A model push: the manifest and the ONNX bytes whose sha256 it records.
///
/// Frame: `EXOMODEL` | u16 LE version | u32 LE manifest length | manifest JSON | ONNX bytes.
#[derive(Debug, Clone, PartialEq)]
pub struct ModelUpdate {
    /// The (signed) manifest.
    pub manifest: ModelManifest,
    /// The ONNX file.
    pub onnx: Vec<u8>,
}

impl ModelUpdate {
    /// Validates the manifest and frames it with the ONNX bytes.
    pub fn encode(&self) -> Result<Vec<u8>, SchemaError> {
        let m = self.manifest.encode()?;
        if self.onnx.len() > MAX_ONNX_BYTES {
            return Err(SchemaError::Oversized {
                what: "onnx",
                len: self.onnx.len(),
                max: MAX_ONNX_BYTES,
            });
        }
        let mut out = Vec::with_capacity(14 + m.len() + self.onnx.len());
        out.extend_from_slice(MODEL_UPDATE_MAGIC);
        out.extend_from_slice(&MODEL_UPDATE_VERSION.to_le_bytes());
        out.extend_from_slice(&(m.len() as u32).to_le_bytes());
        out.extend_from_slice(&m);
        out.extend_from_slice(&self.onnx);
        Ok(out)
    }

    /// Parses a frame and checks that the ONNX bytes hash to the manifest's sha256.
    /// The signature is checked separately, against the pinned key
    /// ([`crate::signing::verify_manifest`]).
    pub fn decode(bytes: &[u8]) -> Result<ModelUpdate, SchemaError> {
        if bytes.len() > MAX_ONNX_BYTES + ModelManifest::MAX_BYTES + 14 {
            return Err(SchemaError::Oversized {
                what: "ModelUpdate",
                len: bytes.len(),
                max: MAX_ONNX_BYTES + ModelManifest::MAX_BYTES + 14,
            });
        }
        if bytes.len() < 14 {
            return Err(SchemaError::Truncated {
                what: "ModelUpdate",
                len: bytes.len(),
            });
        }
        if &bytes[..8] != MODEL_UPDATE_MAGIC {
            return Err(SchemaError::WrongKind {
                expected: "ModelUpdate",
                found: "no EXOMODEL magic".into(),
            });
        }
        let v = u16::from_le_bytes([bytes[8], bytes[9]]);
        if v != MODEL_UPDATE_VERSION {
            return Err(SchemaError::UnknownVersion {
                kind: "ModelUpdate",
                found: v.into(),
                supported: MODEL_UPDATE_VERSION.into(),
            });
        }
        let mlen = u32::from_le_bytes([bytes[10], bytes[11], bytes[12], bytes[13]]) as usize;
        if mlen > ModelManifest::MAX_BYTES {
            return Err(SchemaError::Oversized {
                what: "ModelManifest",
                len: mlen,
                max: ModelManifest::MAX_BYTES,
            });
        }
        let rest = &bytes[14..];
        if rest.len() < mlen {
            return Err(SchemaError::Truncated {
                what: "ModelUpdate manifest",
                len: rest.len(),
            });
        }
        let manifest = ModelManifest::decode(&rest[..mlen])?;
        let onnx = rest[mlen..].to_vec();
        if onnx.is_empty() {
            return Err(SchemaError::Truncated {
                what: "ModelUpdate onnx",
                len: 0,
            });
        }
        let found = crate::signing::sha256_hex(&onnx);
        if !found.eq_ignore_ascii_case(&manifest.onnx_sha256) {
            return Err(SchemaError::DigestMismatch {
                expected: manifest.onnx_sha256.clone(),
                found,
            });
        }
        Ok(ModelUpdate { manifest, onnx })
    }
}
