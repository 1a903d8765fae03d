//! `ModelUpdate`: a signed manifest framed with the ONNX bytes it describes.

use super::manifest::ModelManifest;
use super::JsonMessage;
use crate::SchemaError;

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
