use thiserror::Error;

/// Everything that can be wrong with bytes or values crossing a boundary.
#[derive(Debug, Error, Clone, PartialEq)]
pub enum SchemaError {
    /// The layout id is not one this build knows.
    #[error("unknown sensor layout `{0}` (known: paper21, hipexo10)")]
    UnknownLayout(String),
    /// The message carries a schema version this build cannot read.
    #[error("{kind}: unsupported schema version {found} (this build reads {supported})")]
    UnknownVersion {
        /// Message kind.
        kind: &'static str,
        /// Version found in the payload.
        found: u64,
        /// Version this build reads.
        supported: u32,
    },
    /// The payload is a different message kind than expected.
    #[error("expected a {expected} message, found `{found}`")]
    WrongKind {
        /// Kind the decoder reads.
        expected: &'static str,
        /// Kind found in the payload.
        found: String,
    },
    /// The payload ends before the message does.
    #[error("{what}: truncated payload ({len} bytes)")]
    Truncated {
        /// What was being read.
        what: &'static str,
        /// Bytes available.
        len: usize,
    },
    /// The payload or one of its parts is larger than the cap.
    #[error("{what}: {len} exceeds the cap of {max}")]
    Oversized {
        /// What was too large.
        what: &'static str,
        /// Its size.
        len: usize,
        /// The cap.
        max: usize,
    },
    /// The number or names of channels do not match the layout.
    #[error("layout {layout}: expected {expected} channels, found {found}")]
    ChannelMismatch {
        /// Layout id.
        layout: String,
        /// Channels the layout has.
        expected: usize,
        /// Channels found.
        found: usize,
    },
    /// A channel is named differently from the layout.
    #[error("layout {layout}: channel {index} is `{found}`, expected `{expected}`")]
    ChannelName {
        /// Layout id.
        layout: String,
        /// Position of the channel.
        index: usize,
        /// Name the layout expects.
        expected: String,
        /// Name found.
        found: String,
    },
    /// A value that must be finite is NaN or infinite.
    #[error("{field}: non-finite value at index {index}")]
    NonFinite {
        /// Field name.
        field: &'static str,
        /// Position of the value (0 for scalars).
        index: usize,
    },
    /// Timestamps are not strictly increasing.
    #[error("{field}: timestamps not strictly increasing at index {index}")]
    NonMonotonic {
        /// Field name.
        field: &'static str,
        /// First index that is not after its predecessor.
        index: usize,
    },
    /// A fleet, device, session or user id is empty, too long or has reserved characters.
    #[error("invalid {what} id `{id}`: {reason}")]
    BadId {
        /// Which id.
        what: &'static str,
        /// The offending id (truncated to 80 chars).
        id: String,
        /// Why it is refused.
        reason: &'static str,
    },
    /// A field holds a value outside its allowed range.
    #[error("{field}: {reason}")]
    Invalid {
        /// Field name.
        field: &'static str,
        /// What is wrong with it.
        reason: String,
    },
    /// A signature is missing, malformed, or does not verify with the pinned key.
    #[error("signature: {0}")]
    BadSignature(String),
    /// The sha256 of the ONNX bytes differs from the manifest's.
    #[error("onnx sha256 mismatch: manifest says {expected}, bytes hash to {found}")]
    DigestMismatch {
        /// Digest in the manifest.
        expected: String,
        /// Digest of the bytes received.
        found: String,
    },
    /// The JSON could not be parsed into the message.
    #[error("json: {0}")]
    Json(String),
    /// The Arrow IPC stream could not be decoded or has the wrong shape.
    #[error("arrow ipc: {0}")]
    Arrow(String),
}

impl SchemaError {
    /// A short, stable label for counters (`"oversized"`, `"bad_signature"`, …).
    pub fn counter_label(&self) -> &'static str {
        match self {
            SchemaError::UnknownLayout(_) => "unknown_layout",
            SchemaError::UnknownVersion { .. } => "unknown_version",
            SchemaError::WrongKind { .. } => "wrong_kind",
            SchemaError::Truncated { .. } => "truncated",
            SchemaError::Oversized { .. } => "oversized",
            SchemaError::ChannelMismatch { .. } | SchemaError::ChannelName { .. } => {
                "channel_mismatch"
            }
            SchemaError::NonFinite { .. } => "non_finite",
            SchemaError::NonMonotonic { .. } => "non_monotonic",
            SchemaError::BadId { .. } => "bad_id",
            SchemaError::Invalid { .. } => "invalid",
            SchemaError::BadSignature(_) => "bad_signature",
            SchemaError::DigestMismatch { .. } => "digest_mismatch",
            SchemaError::Json(_) => "json",
            SchemaError::Arrow(_) => "arrow",
        }
    }
}
