//! Per-wearer fine-tuning in-process: the cloud embeds CPython (pyo3) and calls the training
//! package (`exo_train.api`) on one dedicated Python thread.
//!
//! The samples go to Python as an Arrow record batch through the Arrow C Data Interface (no
//! CSV, no temporary file); the call returns the new model's ONNX bytes, its manifest and the
//! metrics before and after on the wearer's most recent held-out data. A Python exception
//! becomes [`CloudError::Python`] carrying its type, message and traceback; the thread and
//! the service keep running. The GIL is taken only on that thread, only during a job.

use crate::CloudError;
use arrow::array::RecordBatch;
use arrow::pyarrow::ToPyArrow;
use exo_schemas::messages::JsonMessage;
use exo_schemas::ModelManifest;
use pyo3::prelude::*;
use pyo3::types::PyDict;
use std::path::{Path, PathBuf};
use std::sync::mpsc::{Receiver, Sender};

/// A fine-tuning job.
#[derive(Debug, Clone)]
pub struct FineTuneRequest {
    /// The model to start from (a torch checkpoint of the training package).
    pub base_checkpoint: Vec<u8>,
    /// The wearer's labelled samples: `session`, `t_s`, the layout's channels, `phase`,
    /// `phase_rate`, `terrain`, `transition`.
    pub samples: RecordBatch,
    /// Layout id.
    pub layout: String,
    /// Sample rate, Hz.
    pub rate_hz: f64,
    /// Training time budget, s.
    pub seconds: f64,
    /// Most recent fraction of each session held out for the metrics.
    pub holdout: f64,
    /// Model id of the result.
    pub model_id: String,
    /// Its version.
    pub version: u64,
    /// The version it was fine-tuned from.
    pub parent_version: Option<u64>,
    /// Torch threads.
    pub threads: usize,
    /// What the wearer's data may change (`exo_train.api.ADAPT`: `all`, `head`, `norm-bias`,
    /// `input`, `input+head`).
    pub adapt: String,
    /// Label gate in gait cycles (0: off; `exo_train.api.fine_tune`'s `label_gate`).
    pub label_gate: f64,
    /// The fraction of the weights' change kept (`exo_train.api.fine_tune`'s `wise`; 1: all).
    pub wise: f64,
    /// The fleet base when `base_checkpoint` is the wearer's deployed model: scored on the same
    /// held-out walking, and the round starts from it when it scores better on the inner
    /// validation set.
    pub reference_checkpoint: Option<Vec<u8>>,
    /// Its version (the result's parent when the round started from it).
    pub reference_version: Option<u64>,
    /// Other wearers' labelled recordings (dataset folders) the terrains are checked on.
    pub anchor: Vec<PathBuf>,
}

/// What a fine-tuning job returns.
#[derive(Debug, Clone)]
pub struct FineTuneResult {
    /// The exported model (verified against torch by the export).
    pub onnx: Vec<u8>,
    /// Its manifest (unsigned).
    pub manifest: ModelManifest,
    /// The new torch checkpoint (the next fine-tune's base).
    pub checkpoint: Vec<u8>,
    /// Metrics of the starting model on the held-out data.
    pub before: serde_json::Value,
    /// Metrics of the new model on the same data.
    pub after: serde_json::Value,
    /// Training seconds.
    pub seconds: f64,
    /// What the round started from: `init` (the request's base) or `reference`.
    pub start: String,
    /// The new model's parent version (the reference's when the round started from it).
    pub parent_version: Option<u64>,
    /// Metrics of the reference on the held-out data (null without one).
    pub reference: serde_json::Value,
    /// Metrics on the anchor recordings of the reference (else the start) before, and of the
    /// new model after (null without anchor data).
    pub anchor_before: serde_json::Value,
    /// See `anchor_before`.
    pub anchor_after: serde_json::Value,
}

struct InitRequest {
    samples: RecordBatch,
    layout: String,
    rate_hz: f64,
    preset: String,
    window: usize,
}

enum Job {
    FineTune(
        Box<FineTuneRequest>,
        Sender<Result<FineTuneResult, CloudError>>,
    ),
    Init(Box<InitRequest>, Sender<Result<Vec<u8>, CloudError>>),
}

/// The dedicated Python thread.
pub struct Trainer {
    tx: Option<Sender<Job>>,
    handle: Option<std::thread::JoinHandle<()>>,
}

fn py_err(py: Python<'_>, e: PyErr) -> CloudError {
    let kind = e
        .get_type(py)
        .name()
        .map(|n| n.to_string())
        .unwrap_or_else(|_| "Exception".into());
    let message = e.value(py).to_string();
    let traceback = e
        .traceback(py)
        .and_then(|tb| tb.format().ok())
        .unwrap_or_default();
    CloudError::Python {
        kind,
        message,
        traceback,
    }
}

fn setup(py: Python<'_>, venv: Option<&Path>) -> PyResult<()> {
    if let Some(v) = venv {
        let site = py.import("site")?;
        for sp in crate::doctor::glob_site_packages(v) {
            site.call_method1("addsitedir", (sp,))?;
        }
    }
    py.import("exo_train.api")?;
    Ok(())
}

/// (onnx, manifest JSON, checkpoint, before JSON, after JSON, seconds) from Python.
type RawResult = (Vec<u8>, String, Vec<u8>, String, f64);

fn run_fine_tune(py: Python<'_>, r: &FineTuneRequest) -> Result<FineTuneResult, CloudError> {
    let go = || -> PyResult<RawResult> {
        let api = py.import("exo_train.api")?;
        let table = r.samples.to_pyarrow(py)?;
        let kw = PyDict::new(py);
        kw.set_item("seconds", r.seconds)?;
        kw.set_item("holdout", r.holdout)?;
        kw.set_item("threads", r.threads.max(1))?;
        kw.set_item("model_id", &r.model_id)?;
        kw.set_item("version", r.version)?;
        kw.set_item("parent_version", r.parent_version)?;
        kw.set_item("adapt", r.adapt.as_str())?;
        kw.set_item("label_gate", r.label_gate)?;
        kw.set_item("wise", r.wise)?;
        if let Some(c) = &r.reference_checkpoint {
            kw.set_item("reference_ckpt", pyo3::types::PyBytes::new(py, c))?;
            kw.set_item("reference_version", r.reference_version)?;
        }
        if !r.anchor.is_empty() {
            let dirs: Vec<String> = r.anchor.iter().map(|p| p.display().to_string()).collect();
            kw.set_item("anchor_dirs", dirs)?;
        }
        let base = pyo3::types::PyBytes::new(py, &r.base_checkpoint);
        let out = api
            .getattr("fine_tune_onnx")?
            .call((base, table, r.layout.as_str(), r.rate_hz), Some(&kw))?;
        // Everything but the bytes, as one JSON text.
        let json = py.import("json")?;
        let meta = PyDict::new(py);
        for k in [
            "before",
            "after",
            "start",
            "parent_version",
            "reference",
            "anchor_before",
            "anchor_after",
        ] {
            meta.set_item(k, out.get_item(k)?)?;
        }
        Ok((
            out.get_item("onnx")?.extract()?,
            out.get_item("manifest")?.extract()?,
            out.get_item("checkpoint")?.extract()?,
            json.call_method1("dumps", (meta,))?.extract()?,
            out.get_item("seconds")?.extract()?,
        ))
    };
    let (onnx, manifest, checkpoint, meta, seconds) = go().map_err(|e| py_err(py, e))?;
    let manifest = ModelManifest::decode(manifest.as_bytes())?;
    let mut meta: serde_json::Value =
        serde_json::from_str(&meta).unwrap_or(serde_json::Value::Null);
    let mut take = |k: &str| {
        meta.get_mut(k)
            .map(serde_json::Value::take)
            .unwrap_or_default()
    };
    Ok(FineTuneResult {
        onnx,
        manifest,
        checkpoint,
        before: take("before"),
        after: take("after"),
        start: take("start").as_str().unwrap_or("init").to_string(),
        parent_version: take("parent_version").as_u64(),
        reference: take("reference"),
        anchor_before: take("anchor_before"),
        anchor_after: take("anchor_after"),
        seconds,
    })
}

impl Trainer {
    /// Starts the Python thread with the training package from `venv` (its site-packages are
    /// added to the path); fails if `exo_train` does not import.
    pub fn start(venv: Option<PathBuf>) -> Result<Trainer, CloudError> {
        let (tx, rx) = std::sync::mpsc::channel::<Job>();
        let (ready_tx, ready_rx) = std::sync::mpsc::channel::<Result<(), CloudError>>();
        let handle = std::thread::Builder::new()
            .name("python".into())
            .spawn(move || {
                let r = Python::attach(|py| setup(py, venv.as_deref()).map_err(|e| py_err(py, e)));
                let ok = r.is_ok();
                let _ = ready_tx.send(r);
                if ok {
                    python_loop(rx);
                }
            })
            .map_err(|e| CloudError::Thread(e.to_string()))?;
        ready_rx
            .recv()
            .map_err(|_| CloudError::Thread("python thread ended during start".into()))??;
        Ok(Trainer {
            tx: Some(tx),
            handle: Some(handle),
        })
    }

    /// Runs a fine-tuning job (blocks the caller until it ends; the GIL is held only by the
    /// Python thread).
    #[tracing::instrument(skip_all, fields(model = %req.model_id, version = req.version))]
    pub fn fine_tune(&self, req: FineTuneRequest) -> Result<FineTuneResult, CloudError> {
        let (tx, rx) = std::sync::mpsc::channel();
        self.send(Job::FineTune(Box::new(req), tx))?;
        rx.recv()
            .map_err(|_| CloudError::Thread("python thread ended".into()))?
    }

    /// An untrained model of `preset` over windows of `window` samples, with normalisation
    /// fitted on `samples` (a base where no trained one exists).
    pub fn init_checkpoint(
        &self,
        samples: RecordBatch,
        layout: &str,
        rate_hz: f64,
        preset: &str,
        window: usize,
    ) -> Result<Vec<u8>, CloudError> {
        let (tx, rx) = std::sync::mpsc::channel();
        let req = InitRequest {
            samples,
            layout: layout.into(),
            rate_hz,
            preset: preset.into(),
            window,
        };
        self.send(Job::Init(Box::new(req), tx))?;
        rx.recv()
            .map_err(|_| CloudError::Thread("python thread ended".into()))?
    }

    fn send(&self, job: Job) -> Result<(), CloudError> {
        self.tx
            .as_ref()
            .ok_or_else(|| CloudError::Thread("trainer stopped".into()))?
            .send(job)
            .map_err(|_| CloudError::Thread("python thread ended".into()))
    }
}

impl Drop for Trainer {
    fn drop(&mut self) {
        self.tx = None;
        if let Some(h) = self.handle.take() {
            let _ = h.join();
        }
    }
}

fn python_loop(rx: Receiver<Job>) {
    for job in rx {
        match job {
            Job::FineTune(req, reply) => {
                let r = Python::attach(|py| run_fine_tune(py, &req));
                let _ = reply.send(r);
            }
            Job::Init(req, reply) => {
                let r = Python::attach(|py| {
                    let go = || -> PyResult<Vec<u8>> {
                        let api = py.import("exo_train.api")?;
                        let t = req.samples.to_pyarrow(py)?;
                        let pa = py.import("pyarrow")?;
                        let table = pa
                            .getattr("Table")?
                            .call_method1("from_batches", (vec![t],))?;
                        api.getattr("init_checkpoint")?
                            .call1((
                                table,
                                req.layout.as_str(),
                                req.rate_hz,
                                req.preset.as_str(),
                                req.window,
                            ))?
                            .extract()
                    };
                    go().map_err(|e| py_err(py, e))
                });
                let _ = reply.send(r);
            }
        }
    }
}
