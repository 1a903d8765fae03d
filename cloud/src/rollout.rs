//! Signed rollout and the model registry.
//!
//! The cloud signs every model manifest and template with the fleet key
//! ([`exo_schemas::signing::files`]: `fleet.key`, mode 0600; `fleet.pub` is what devices pin)
//! and puts it on the device's `model` / `template` key. Every attempt is recorded in the
//! registry, deployed or not, with the reason:
//!
//! ```text
//! STORE/models/<fleet>/<device>/v<version>/{model.onnx, manifest.json, checkpoint.pt}
//! STORE/state/registry.jsonl           one JSON record per attempt (append, fsync)
//! STORE/tables/models/models.parquet   the same as a table (SQL `models`)
//! STORE/state/templates.jsonl          one record per template pushed
//! STORE/tables/templates/templates.parquet
//! ```

use crate::store::{now_ms, write_parquet, Store};
use crate::CloudError;
use arrow::array::{ArrayRef, BooleanArray, Float64Array, RecordBatch, StringArray, UInt64Array};
use arrow::datatypes::{DataType, Field, Schema};
use ed25519_dalek::SigningKey;
use exo_schemas::keys::{device_key, Stream};
use exo_schemas::messages::JsonMessage;
use exo_schemas::{signing, ModelManifest, ModelUpdate, TrajectoryTemplate};
use serde::{Deserialize, Serialize};
use std::io::Write;
use std::path::{Path, PathBuf};
use std::sync::Arc;
use zenoh::Wait;

/// One registry record: a model the cloud made for a device, and what became of it.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ModelRecord {
    /// When, Unix ms.
    pub t_ms: u64,
    /// Fleet id.
    pub fleet: String,
    /// Device id.
    pub device: String,
    /// Model id.
    pub model_id: String,
    /// Version.
    pub version: u64,
    /// Version it was trained from.
    pub parent_version: Option<u64>,
    /// sha256 of the ONNX file.
    pub sha256: String,
    /// What became of it.
    pub decision: Decision,
    /// Why.
    pub reason: String,
    /// Metrics before and after, training data, …
    pub details: serde_json::Value,
}

/// What became of a model the cloud made for a device (a registry record's `decision`, written
/// as `deployed`, `rejected` or `failed`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Decision {
    /// Better on the wearer's held-out walking by the policy's rule: signed and pushed.
    Deployed,
    /// Trained, but the policy's rule said no (the record's reason says which part).
    Rejected,
    /// Training or export failed (the reason is the error).
    Failed,
}

impl Decision {
    /// The name the registry and the `models` table use.
    pub fn as_str(self) -> &'static str {
        match self {
            Decision::Deployed => "deployed",
            Decision::Rejected => "rejected",
            Decision::Failed => "failed",
        }
    }
}

impl std::fmt::Display for Decision {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.as_str())
    }
}

/// Where the improvement loop's results go to the device: a signed model or template put on
/// its key. [`ZenohPush`] is the service's; the loop itself ([`crate::improve`]) never holds a
/// Zenoh session.
pub trait Push {
    /// Signs `manifest` (its `key_id` and signature are set) and sends the model.
    fn model(
        &self,
        fleet: &str,
        device: &str,
        manifest: &mut ModelManifest,
        onnx: Vec<u8>,
    ) -> Result<(), CloudError>;
    /// Signs `template` and sends it.
    fn template(
        &self,
        fleet: &str,
        device: &str,
        template: &mut TrajectoryTemplate,
    ) -> Result<(), CloudError>;
}

/// [`Push`] over a Zenoh session, signing with the fleet key.
pub struct ZenohPush<'a> {
    /// The session to put on.
    pub session: &'a zenoh::Session,
    /// The fleet's signing key.
    pub key: &'a SigningKey,
}

impl Push for ZenohPush<'_> {
    fn model(
        &self,
        fleet: &str,
        device: &str,
        manifest: &mut ModelManifest,
        onnx: Vec<u8>,
    ) -> Result<(), CloudError> {
        push_model(self.session, self.key, fleet, device, manifest, onnx)
    }

    fn template(
        &self,
        fleet: &str,
        device: &str,
        template: &mut TrajectoryTemplate,
    ) -> Result<(), CloudError> {
        push_template(self.session, self.key, fleet, device, template)
    }
}

/// A template pushed to a device.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TemplateRecord {
    /// When, Unix ms.
    pub t_ms: u64,
    /// Fleet id.
    pub fleet: String,
    /// Device id.
    pub device: String,
    /// Template id.
    pub id: String,
    /// Version.
    pub version: u64,
    /// Terrain code.
    pub terrain: String,
    /// Joint.
    pub joint: String,
    /// Provenance (strides, prior weight, fit RMS, …).
    pub provenance: serde_json::Value,
}

/// The registry of a store. Its records (`state/*.jsonl`) are the truth; its tables
/// (`models`, `templates`) are rewritten from them after every record, directly
/// ([`Registry::of`]: a tool that holds the store, or reads only) or on the store's compactor
/// thread ([`Registry::routed`]: the service, whose ingestor holds the store), so that a store
/// has one Parquet writer at a time.
#[derive(Clone)]
pub struct Registry {
    root: PathBuf,
    tables: PathBuf,
    writer: Option<crate::ingest::TableWriter>,
}

fn append_jsonl(path: &Path, value: &impl Serialize) -> Result<(), CloudError> {
    let dir = path.parent().expect("a file path");
    std::fs::create_dir_all(dir).map_err(CloudError::io(dir))?;
    let mut f = std::fs::OpenOptions::new()
        .create(true)
        .append(true)
        .open(path)
        .map_err(CloudError::io(path))?;
    let line = serde_json::to_string(value).map_err(|e| CloudError::format(path, e))? + "\n";
    f.write_all(line.as_bytes()).map_err(CloudError::io(path))?;
    f.sync_data().map_err(CloudError::io(path))
}

fn read_jsonl<T: for<'de> Deserialize<'de>>(path: &Path) -> Result<Vec<T>, CloudError> {
    let text = match std::fs::read_to_string(path) {
        Ok(t) => t,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(vec![]),
        Err(e) => return Err(CloudError::io(path)(e)),
    };
    // A torn last line (a crash mid-append) is skipped; every complete record is kept.
    Ok(text
        .lines()
        .filter_map(|l| serde_json::from_str(l).ok())
        .collect())
}

impl Registry {
    /// The registry of `store`, writing its tables itself.
    pub fn of(store: &Store) -> Registry {
        Registry {
            root: store.root().to_path_buf(),
            tables: store.tables_dir(),
            writer: None,
        }
    }

    /// The registry of `store`, its tables written by the store's compactor thread (`writer`:
    /// [`crate::ingest::Ingestor::table_writer`]).
    pub fn routed(store: &Store, writer: crate::ingest::TableWriter) -> Registry {
        Registry {
            writer: Some(writer),
            ..Registry::of(store)
        }
    }

    /// Rewrites one of the tables: on the compactor thread when routed, else here.
    fn refresh(
        &self,
        what: &'static str,
        write: fn(&Registry) -> Result<(), CloudError>,
    ) -> Result<(), CloudError> {
        match &self.writer {
            Some(w) => {
                let direct = Registry {
                    writer: None,
                    ..self.clone()
                };
                w.write(what, move || write(&direct))
            }
            None => write(self),
        }
    }

    /// Every model record, oldest first.
    pub fn models(&self) -> Result<Vec<ModelRecord>, CloudError> {
        read_jsonl(&self.root.join("state").join("registry.jsonl"))
    }

    /// The model deployed last to a device (its files and record).
    pub fn deployed(&self, fleet: &str, device: &str) -> Result<Option<ModelRecord>, CloudError> {
        Ok(self
            .models()?
            .into_iter()
            .rev()
            .find(|r| r.fleet == fleet && r.device == device && r.decision == Decision::Deployed))
    }

    /// The highest version ever made for a device (deployed or not).
    pub fn last_version(&self, fleet: &str, device: &str) -> Result<u64, CloudError> {
        Ok(self
            .models()?
            .iter()
            .filter(|r| r.fleet == fleet && r.device == device)
            .map(|r| r.version)
            .max()
            .unwrap_or(0))
    }

    /// Folder of a device's model version.
    pub fn model_dir(&self, fleet: &str, device: &str, version: u64) -> PathBuf {
        self.root
            .join("models")
            .join(fleet)
            .join(device)
            .join(format!("v{version}"))
    }

    /// Keeps a model's files (ONNX, manifest, checkpoint) under `models/`.
    pub fn keep_files(
        &self,
        fleet: &str,
        device: &str,
        manifest: &ModelManifest,
        onnx: &[u8],
        checkpoint: Option<&[u8]>,
    ) -> Result<PathBuf, CloudError> {
        let dir = self.model_dir(fleet, device, manifest.version);
        crate::store::write_atomic(&dir.join("model.onnx"), onnx)?;
        crate::store::write_atomic(&dir.join("manifest.json"), &manifest.encode()?)?;
        if let Some(c) = checkpoint {
            crate::store::write_atomic(&dir.join("checkpoint.pt"), c)?;
        }
        Ok(dir)
    }

    /// Appends a model record and refreshes the `models` table.
    pub fn record(&self, r: &ModelRecord) -> Result<(), CloudError> {
        append_jsonl(&self.root.join("state").join("registry.jsonl"), r)?;
        self.refresh("models", Registry::write_models_table)
    }

    /// Writes the `models` table from the registry's records (also how `exo-cloud fsck`
    /// rebuilds it).
    pub fn write_models_table(&self) -> Result<(), CloudError> {
        let all = self.models()?;
        let s = |f: fn(&ModelRecord) -> String| -> ArrayRef {
            Arc::new(StringArray::from_iter_values(all.iter().map(f)))
        };
        let schema = Arc::new(Schema::new(vec![
            Field::new("t_ms", DataType::UInt64, false),
            Field::new("fleet", DataType::Utf8, false),
            Field::new("device", DataType::Utf8, false),
            Field::new("model_id", DataType::Utf8, false),
            Field::new("version", DataType::UInt64, false),
            Field::new("parent_version", DataType::UInt64, true),
            Field::new("sha256", DataType::Utf8, false),
            Field::new("decision", DataType::Utf8, false),
            Field::new("deployed", DataType::Boolean, false),
            Field::new("reason", DataType::Utf8, false),
            Field::new("start", DataType::Utf8, true),
            Field::new("heldout_before_pct", DataType::Float64, true),
            Field::new("heldout_after_pct", DataType::Float64, true),
            Field::new("heldout_base_pct", DataType::Float64, true),
            Field::new("anchor_before_pct", DataType::Float64, true),
            Field::new("anchor_after_pct", DataType::Float64, true),
            Field::new("strides", DataType::UInt64, true),
            Field::new("new_strides", DataType::UInt64, true),
            Field::new("train_seconds", DataType::Float64, true),
            Field::new("key_id", DataType::Utf8, true),
            Field::new("details", DataType::Utf8, false),
        ]));
        // The round's figures out of its details, as columns the queries can use.
        let fig = |k: &'static str| -> ArrayRef {
            Arc::new(Float64Array::from_iter(all.iter().map(|r| {
                r.details
                    .get(k)
                    .and_then(|m| m.get("phase_rmse_pct"))
                    .and_then(|v| v.as_f64())
            })))
        };
        let cols: Vec<ArrayRef> = vec![
            Arc::new(UInt64Array::from_iter_values(all.iter().map(|r| r.t_ms))),
            s(|r| r.fleet.clone()),
            s(|r| r.device.clone()),
            s(|r| r.model_id.clone()),
            Arc::new(UInt64Array::from_iter_values(all.iter().map(|r| r.version))),
            Arc::new(UInt64Array::from_iter(all.iter().map(|r| r.parent_version))),
            s(|r| r.sha256.clone()),
            s(|r| r.decision.as_str().to_string()),
            Arc::new(BooleanArray::from_iter(
                all.iter().map(|r| Some(r.decision == Decision::Deployed)),
            )),
            s(|r| r.reason.clone()),
            Arc::new(StringArray::from_iter(all.iter().map(|r| {
                r.details.get("start").and_then(|v| v.as_str()).map(|v| {
                    if v == "reference" {
                        "fleet base"
                    } else {
                        "running model"
                    }
                })
            }))),
            fig("before"),
            fig("after"),
            fig("reference"),
            fig("anchor_before"),
            fig("anchor_after"),
            // The training data and the signature, for the registry.
            Arc::new(UInt64Array::from_iter(
                all.iter()
                    .map(|r| r.details.get("strides").and_then(|v| v.as_u64())),
            )),
            Arc::new(UInt64Array::from_iter(
                all.iter()
                    .map(|r| r.details.get("new_strides").and_then(|v| v.as_u64())),
            )),
            Arc::new(Float64Array::from_iter(all.iter().map(|r| {
                r.details.get("train_seconds").and_then(|v| v.as_f64())
            }))),
            Arc::new(StringArray::from_iter(
                all.iter()
                    .map(|r| r.details.get("key_id").and_then(|v| v.as_str())),
            )),
            s(|r| r.details.to_string()),
        ];
        let batch = RecordBatch::try_new(schema, cols)
            .map_err(|e| CloudError::format(Path::new("models"), e))?;
        write_parquet(&self.tables.join("models").join("models.parquet"), &batch)
    }

    /// Every template record, oldest first.
    pub fn templates(&self) -> Result<Vec<TemplateRecord>, CloudError> {
        read_jsonl(&self.root.join("state").join("templates.jsonl"))
    }

    /// Where the signed template `id` version `version` of a device is kept.
    pub fn template_path(&self, fleet: &str, device: &str, id: &str, version: u64) -> PathBuf {
        self.root
            .join("models")
            .join(fleet)
            .join(device)
            .join("templates")
            .join(format!("{id}-v{version}.json"))
    }

    /// Keeps a signed template (what [`Reconciler`] re-pushes) and records it.
    pub fn keep_template(
        &self,
        fleet: &str,
        device: &str,
        t: &TrajectoryTemplate,
    ) -> Result<(), CloudError> {
        crate::store::write_atomic(
            &self.template_path(fleet, device, &t.id, t.version),
            &t.encode()?,
        )?;
        self.record_template(&template_record(fleet, device, t))
    }

    /// Appends a template record and refreshes the `templates` table.
    pub fn record_template(&self, r: &TemplateRecord) -> Result<(), CloudError> {
        append_jsonl(&self.root.join("state").join("templates.jsonl"), r)?;
        self.refresh("templates", Registry::write_templates_table)
    }

    /// Writes the `templates` table from the template records (also how `exo-cloud fsck`
    /// rebuilds it).
    pub fn write_templates_table(&self) -> Result<(), CloudError> {
        let all = self.templates()?;
        let s = |f: fn(&TemplateRecord) -> String| -> ArrayRef {
            Arc::new(StringArray::from_iter_values(all.iter().map(f)))
        };
        let schema = Arc::new(Schema::new(vec![
            Field::new("t_ms", DataType::UInt64, false),
            Field::new("fleet", DataType::Utf8, false),
            Field::new("device", DataType::Utf8, false),
            Field::new("id", DataType::Utf8, false),
            Field::new("version", DataType::UInt64, false),
            Field::new("terrain", DataType::Utf8, false),
            Field::new("joint", DataType::Utf8, false),
            Field::new("provenance", DataType::Utf8, false),
        ]));
        let cols: Vec<ArrayRef> = vec![
            Arc::new(UInt64Array::from_iter_values(all.iter().map(|r| r.t_ms))),
            s(|r| r.fleet.clone()),
            s(|r| r.device.clone()),
            s(|r| r.id.clone()),
            Arc::new(UInt64Array::from_iter_values(all.iter().map(|r| r.version))),
            s(|r| r.terrain.clone()),
            s(|r| r.joint.clone()),
            s(|r| r.provenance.to_string()),
        ];
        let batch = RecordBatch::try_new(schema, cols)
            .map_err(|e| CloudError::format(Path::new("templates"), e))?;
        write_parquet(
            &self.tables.join("templates").join("templates.parquet"),
            &batch,
        )
    }
}

/// Whether a push stamped `t_ms` (wall clock) is younger than `min`. A stamp in the future
/// means the wall clock stepped back since: not young, so a device still running an older
/// version is not left without its model for as long as the step.
fn pushed_within(t_ms: u64, min: std::time::Duration) -> bool {
    let now = now_ms();
    now >= t_ms && now - t_ms < min.as_millis() as u64
}

/// Signs `manifest` and puts the `ModelUpdate` on the device's model key.
pub fn push_model(
    session: &zenoh::Session,
    key: &SigningKey,
    fleet: &str,
    device: &str,
    manifest: &mut ModelManifest,
    onnx: Vec<u8>,
) -> Result<(), CloudError> {
    if signing::sha256_hex(&onnx) != manifest.onnx_sha256 {
        return Err(CloudError::Config {
            field: "model".into(),
            reason: "the ONNX bytes do not match the manifest's sha256".into(),
        });
    }
    signing::sign_manifest(key, manifest)?;
    let frame = ModelUpdate {
        manifest: manifest.clone(),
        onnx,
    }
    .encode()?;
    let k = device_key(fleet, device, Stream::Model)?;
    session
        .put(k, frame)
        .wait()
        .map_err(|e| CloudError::Zenoh(e.to_string()))
}

/// Signs `template` and puts it on the device's template key.
pub fn push_template(
    session: &zenoh::Session,
    key: &SigningKey,
    fleet: &str,
    device: &str,
    template: &mut TrajectoryTemplate,
) -> Result<(), CloudError> {
    signing::sign_template(key, template)?;
    let k = device_key(fleet, device, Stream::Template)?;
    session
        .put(k, template.encode()?)
        .wait()
        .map_err(|e| CloudError::Zenoh(e.to_string()))
}

/// A template record of `t` pushed to `device` now.
pub fn template_record(fleet: &str, device: &str, t: &TrajectoryTemplate) -> TemplateRecord {
    TemplateRecord {
        t_ms: now_ms(),
        fleet: fleet.into(),
        device: device.into(),
        id: t.id.clone(),
        version: t.version,
        terrain: t.terrain.code().into(),
        joint: t.joint.clone(),
        provenance: serde_json::to_value(&t.provenance).unwrap_or_default(),
    }
}

/// A JSON-lines file read again only when its modification time changes (the reconciler
/// looks at the registry on every heartbeat).
struct Cached<T> {
    stamp: Option<std::time::SystemTime>,
    rows: Vec<T>,
}

impl<T> Default for Cached<T> {
    fn default() -> Self {
        Cached {
            stamp: None,
            rows: Vec::new(),
        }
    }
}

impl<T: for<'de> Deserialize<'de>> Cached<T> {
    fn get(&mut self, path: &Path) -> Result<&[T], CloudError> {
        let stamp = std::fs::metadata(path).and_then(|m| m.modified()).ok();
        if stamp.is_none() || stamp != self.stamp {
            self.rows = read_jsonl(path)?;
            self.stamp = stamp;
        }
        Ok(&self.rows)
    }
}

/// Keeps devices on the model the registry deployed to them: given each device's reported
/// model version (from its heartbeat), re-pushes the deployed model when the device runs an
/// older one (it was offline at the push, or rolled back), at most once per `min_interval`.
pub struct Reconciler {
    registry: Registry,
    key: SigningKey,
    min_interval: std::time::Duration,
    last_push: std::collections::HashMap<(String, String), std::time::Instant>,
    models: Cached<ModelRecord>,
    templates: Cached<TemplateRecord>,
    /// Pushes made.
    pub pushes: u64,
}

impl Reconciler {
    /// A reconciler for `store`, signing with `key`.
    pub fn new(store: &Store, key: SigningKey, min_interval: std::time::Duration) -> Reconciler {
        Reconciler {
            registry: Registry::of(store),
            key,
            min_interval,
            last_push: Default::default(),
            models: Cached::default(),
            templates: Cached::default(),
            pushes: 0,
        }
    }

    fn deployed(&mut self, fleet: &str, device: &str) -> Result<Option<ModelRecord>, CloudError> {
        let p = self.registry.root.join("state").join("registry.jsonl");
        Ok(self
            .models
            .get(&p)?
            .iter()
            .rev()
            .find(|r| r.fleet == fleet && r.device == device && r.decision == Decision::Deployed)
            .cloned())
    }

    /// Re-pushes the newest kept template of each (terrain, joint) the device runs an older
    /// version of (`running`: its heartbeat's `TERRAIN/joint` → version). Returns how many.
    pub fn on_templates(
        &mut self,
        session: &zenoh::Session,
        fleet: &str,
        device: &str,
        running: &std::collections::BTreeMap<String, u64>,
    ) -> Result<u64, CloudError> {
        let k = (fleet.to_string(), format!("{device}#templates"));
        if self
            .last_push
            .get(&k)
            .is_some_and(|t| t.elapsed() < self.min_interval)
        {
            return Ok(0);
        }
        let mut newest: std::collections::BTreeMap<(String, String), &TemplateRecord> =
            Default::default();
        let p = self.registry.root.join("state").join("templates.jsonl");
        let all: Vec<TemplateRecord> = self
            .templates
            .get(&p)?
            .iter()
            .filter(|r| r.fleet == fleet && r.device == device)
            .cloned()
            .collect();
        for r in all.iter() {
            let e = newest
                .entry((r.terrain.clone(), r.joint.clone()))
                .or_insert(r);
            if r.version > e.version {
                *e = r;
            }
        }
        let mut n = 0;
        for ((terrain, joint), r) in newest {
            let young = pushed_within(r.t_ms, self.min_interval);
            if young
                || running
                    .get(&format!("{terrain}/{joint}"))
                    .is_some_and(|v| *v >= r.version)
            {
                continue;
            }
            let p = self.registry.template_path(fleet, device, &r.id, r.version);
            let Ok(bytes) = std::fs::read(&p) else {
                continue;
            };
            session
                .put(device_key(fleet, device, Stream::Template)?, bytes)
                .wait()
                .map_err(|e| CloudError::Zenoh(e.to_string()))?;
            n += 1;
        }
        if n > 0 {
            tracing::info!(fleet, device, n, "re-pushed templates");
            self.last_push.insert(k, std::time::Instant::now());
            self.pushes += n;
        }
        Ok(n)
    }

    /// Handles one heartbeat: re-pushes when the device is behind. Returns whether it pushed.
    pub fn on_status(
        &mut self,
        session: &zenoh::Session,
        fleet: &str,
        device: &str,
        running_version: u64,
    ) -> Result<bool, CloudError> {
        let Some(rec) = self.deployed(fleet, device)? else {
            return Ok(false);
        };
        // A heartbeat sent before the device took a fresh push is not a reason to push again:
        // the record's own push counts as the last one.
        let young = pushed_within(rec.t_ms, self.min_interval);
        if running_version >= rec.version || young {
            return Ok(false);
        }
        let k = (fleet.to_string(), device.to_string());
        if self
            .last_push
            .get(&k)
            .is_some_and(|t| t.elapsed() < self.min_interval)
        {
            return Ok(false);
        }
        let dir = self.registry.model_dir(fleet, device, rec.version);
        let onnx = std::fs::read(dir.join("model.onnx")).map_err(CloudError::io(&dir))?;
        let man = std::fs::read(dir.join("manifest.json")).map_err(CloudError::io(&dir))?;
        let mut man = ModelManifest::decode(&man)?;
        push_model(session, &self.key, fleet, device, &mut man, onnx)?;
        tracing::info!(
            fleet,
            device,
            running_version,
            deployed = rec.version,
            "re-pushed the deployed model"
        );
        self.last_push.insert(k, std::time::Instant::now());
        self.pushes += 1;
        Ok(true)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_push_stamped_in_the_future_is_not_young() {
        const HOUR: u64 = 3_600_000;
        let min = std::time::Duration::from_secs(10);
        let now = now_ms();
        assert!(pushed_within(now - 1_000, min));
        assert!(!pushed_within(now - HOUR, min));
        assert!(
            !pushed_within(now + HOUR, min),
            "the wall clock stepped back an hour after the push"
        );
    }
}
