//! ed25519 signatures over canonical bytes of manifests and templates.
//!
//! The canonical bytes are a domain-separation prefix followed by the message's JSON
//! encoding with `signature` set to `None`: fields in declaration order, maps sorted, floats
//! in shortest round-trip form, so the same value always gives the same bytes. Devices pin
//! the fleet's public key; [`key_id`] names it in manifests so a rotation is visible.

use crate::messages::{manifest::ModelManifest, template::TrajectoryTemplate, JsonMessage};
use crate::SchemaError;
use base64::Engine;
use ed25519_dalek::{Signature, Signer, SigningKey, Verifier, VerifyingKey};
use sha2::{Digest, Sha256};

const MANIFEST_DOMAIN: &[u8] = b"exo.ModelManifest.v1\0";
const TEMPLATE_DOMAIN: &[u8] = b"exo.TrajectoryTemplate.v1\0";

/// Lower-case hex sha256 of `bytes`.
pub fn sha256_hex(bytes: &[u8]) -> String {
    hex::encode(Sha256::digest(bytes))
}

/// Short id of a public key: hex of its first 8 bytes.
pub fn key_id(key: &VerifyingKey) -> String {
    hex::encode(&key.as_bytes()[..8])
}

/// Parses a 32-byte public key from hex (64 digits) or base64.
pub fn parse_public_key(text: &str) -> Result<VerifyingKey, SchemaError> {
    let t = text.trim();
    let bytes = if t.len() == 64 {
        hex::decode(t).map_err(|e| SchemaError::BadSignature(format!("public key hex: {e}")))?
    } else {
        base64::engine::general_purpose::STANDARD
            .decode(t)
            .map_err(|e| SchemaError::BadSignature(format!("public key base64: {e}")))?
    };
    let arr: [u8; 32] = bytes
        .as_slice()
        .try_into()
        .map_err(|_| SchemaError::BadSignature("public key is not 32 bytes".into()))?;
    VerifyingKey::from_bytes(&arr).map_err(|e| SchemaError::BadSignature(e.to_string()))
}

fn canonical<T: JsonMessage + Clone>(
    domain: &[u8],
    msg: &T,
    clear: impl FnOnce(&mut T),
) -> Result<Vec<u8>, SchemaError> {
    let mut m = msg.clone();
    clear(&mut m);
    let mut out = domain.to_vec();
    out.extend(serde_json::to_vec(&m).map_err(|e| SchemaError::Json(e.to_string()))?);
    Ok(out)
}

/// The bytes a manifest signature covers.
pub fn manifest_signing_bytes(m: &ModelManifest) -> Result<Vec<u8>, SchemaError> {
    canonical(MANIFEST_DOMAIN, m, |m| m.signature = None)
}

/// The bytes a template signature covers.
pub fn template_signing_bytes(t: &TrajectoryTemplate) -> Result<Vec<u8>, SchemaError> {
    canonical(TEMPLATE_DOMAIN, t, |t| t.signature = None)
}

fn sign_bytes(key: &SigningKey, bytes: &[u8]) -> String {
    base64::engine::general_purpose::STANDARD.encode(key.sign(bytes).to_bytes())
}

fn verify_bytes(key: &VerifyingKey, bytes: &[u8], sig: Option<&str>) -> Result<(), SchemaError> {
    let sig = sig.ok_or_else(|| SchemaError::BadSignature("unsigned".into()))?;
    let raw = base64::engine::general_purpose::STANDARD
        .decode(sig)
        .map_err(|e| SchemaError::BadSignature(format!("base64: {e}")))?;
    let sig = Signature::from_slice(&raw).map_err(|e| SchemaError::BadSignature(e.to_string()))?;
    key.verify(bytes, &sig)
        .map_err(|_| SchemaError::BadSignature("does not verify with the pinned key".into()))
}

/// Sets `key_id` and `signature` of a manifest.
pub fn sign_manifest(key: &SigningKey, m: &mut ModelManifest) -> Result<(), SchemaError> {
    m.key_id = key_id(&key.verifying_key());
    let bytes = manifest_signing_bytes(m)?;
    m.signature = Some(sign_bytes(key, &bytes));
    Ok(())
}

/// Checks a manifest's signature against the pinned public key.
pub fn verify_manifest(key: &VerifyingKey, m: &ModelManifest) -> Result<(), SchemaError> {
    verify_bytes(key, &manifest_signing_bytes(m)?, m.signature.as_deref())
}

/// Sets `key_id` and `signature` of a template.
pub fn sign_template(key: &SigningKey, t: &mut TrajectoryTemplate) -> Result<(), SchemaError> {
    t.key_id = key_id(&key.verifying_key());
    let bytes = template_signing_bytes(t)?;
    t.signature = Some(sign_bytes(key, &bytes));
    Ok(())
}

/// Checks a template's signature against the pinned public key.
pub fn verify_template(key: &VerifyingKey, t: &TrajectoryTemplate) -> Result<(), SchemaError> {
    verify_bytes(key, &template_signing_bytes(t)?, t.signature.as_deref())
}

/// Key files of a fleet: `DIR/fleet.key` (the secret key in hex, mode 0600) and
/// `DIR/fleet.pub` (the public key in hex, what devices pin).
pub mod files {
    use ed25519_dalek::SigningKey;
    use std::io::{Error, ErrorKind, Result};
    use std::path::Path;

    /// Writes a new key pair into `dir`; refuses to overwrite an existing secret key.
    pub fn generate(dir: &Path) -> Result<SigningKey> {
        std::fs::create_dir_all(dir)?;
        let sk = dir.join("fleet.key");
        if sk.exists() {
            return Err(Error::new(
                ErrorKind::AlreadyExists,
                format!("{} exists; refusing to overwrite a fleet key", sk.display()),
            ));
        }
        let key = SigningKey::generate(&mut rand::rngs::OsRng);
        write_secret(&sk, &key)?;
        std::fs::write(
            dir.join("fleet.pub"),
            hex::encode(key.verifying_key().as_bytes()) + "\n",
        )?;
        Ok(key)
    }

    fn write_secret(path: &Path, key: &SigningKey) -> Result<()> {
        use std::io::Write;
        let mut opts = std::fs::OpenOptions::new();
        opts.write(true).create_new(true);
        #[cfg(unix)]
        {
            use std::os::unix::fs::OpenOptionsExt;
            opts.mode(0o600);
        }
        let mut f = opts.open(path)?;
        f.write_all((hex::encode(key.to_bytes()) + "\n").as_bytes())?;
        f.sync_all()
    }

    /// Reads a secret key file (hex), refusing one that others can read.
    pub fn read(path: &Path) -> Result<SigningKey> {
        #[cfg(unix)]
        {
            use std::os::unix::fs::PermissionsExt;
            let mode = std::fs::metadata(path)?.permissions().mode();
            if mode & 0o077 != 0 {
                return Err(Error::new(
                    ErrorKind::PermissionDenied,
                    format!(
                        "{} is readable by others (mode {:o}); chmod 600 it",
                        path.display(),
                        mode & 0o777
                    ),
                ));
            }
        }
        let text = std::fs::read_to_string(path)?;
        let bytes = hex::decode(text.trim())
            .map_err(|e| Error::new(ErrorKind::InvalidData, format!("{}: {e}", path.display())))?;
        let arr: [u8; 32] = bytes.as_slice().try_into().map_err(|_| {
            Error::new(
                ErrorKind::InvalidData,
                format!("{}: not a 32-byte key", path.display()),
            )
        })?;
        Ok(SigningKey::from_bytes(&arr))
    }

    /// Rotates the fleet key: the current pair is kept as `fleet-<key id>.key`/`.pub`
    /// (retired: to verify what it signed), a new pair takes its place. Returns (old id, new key).
    pub fn rotate(dir: &Path) -> Result<(String, SigningKey)> {
        let old = read(&dir.join("fleet.key"))?;
        let id = super::key_id(&old.verifying_key());
        std::fs::rename(dir.join("fleet.key"), dir.join(format!("fleet-{id}.key")))?;
        std::fs::rename(dir.join("fleet.pub"), dir.join(format!("fleet-{id}.pub")))?;
        Ok((id, generate(dir)?))
    }
}
