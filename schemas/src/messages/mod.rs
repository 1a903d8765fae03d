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
//!
//! One file per wire format: [`phase`] ([`PhaseEstimate`]), [`event`] ([`GaitEvent`]),
//! [`target`] ([`JointTarget`]), [`ack`] ([`Ack`]), [`status`] ([`DeviceStatus`]),
//! [`manifest`] ([`ModelManifest`]), [`template`] ([`TrajectoryTemplate`]), [`imu`]
//! ([`ImuBatch`]) and [`update`] ([`ModelUpdate`]); this file holds the common vocabulary,
//! the field checks and the JSON framing they share.

pub mod ack;
pub mod event;
pub mod imu;
pub mod manifest;
pub mod phase;
pub mod status;
pub mod target;
pub mod template;
pub mod update;

use crate::SchemaError;
use serde::de::DeserializeOwned;
use serde::{Deserialize, Serialize};

#[cfg(doc)]
use {
    ack::Ack, event::GaitEvent, imu::ImuBatch, manifest::ModelManifest, phase::PhaseEstimate,
    status::DeviceStatus, target::JointTarget, template::TrajectoryTemplate, update::ModelUpdate,
};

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

pub(crate) fn finite(field: &'static str, x: f64) -> Result<(), SchemaError> {
    if x.is_finite() {
        Ok(())
    } else {
        Err(SchemaError::NonFinite { field, index: 0 })
    }
}

pub(crate) fn all_finite<'a>(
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

pub(crate) fn in_range(field: &'static str, x: f64, lo: f64, hi: f64) -> Result<(), SchemaError> {
    finite(field, x)?;
    if x < lo || x > hi {
        return Err(SchemaError::Invalid {
            field,
            reason: format!("{x} outside [{lo}, {hi}]"),
        });
    }
    Ok(())
}

pub(crate) fn unit_phase(field: &'static str, x: f32) -> Result<(), SchemaError> {
    finite(field, x as f64)?;
    if !(0.0..1.0).contains(&x) {
        return Err(SchemaError::Invalid {
            field,
            reason: format!("{x} outside [0, 1)"),
        });
    }
    Ok(())
}

pub(crate) fn known_flags(flags: PhaseFlags) -> Result<(), SchemaError> {
    if flags.0 & !PhaseFlags::ALL != 0 {
        return Err(SchemaError::Invalid {
            field: "flags",
            reason: format!("undefined bits {:#x}", flags.0 & !PhaseFlags::ALL),
        });
    }
    Ok(())
}

pub(crate) fn short_text(field: &'static str, s: &str, max: usize) -> Result<(), SchemaError> {
    if s.len() > max {
        return Err(SchemaError::Oversized {
            what: field,
            len: s.len(),
            max,
        });
    }
    Ok(())
}

pub(crate) fn check_sha256_hex(field: &'static str, s: &str) -> Result<(), SchemaError> {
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
