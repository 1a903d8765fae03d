//! The agent: the real-time loop on its own OS thread, the I/O thread (Zenoh, outbox, status),
//! the updater thread (verification, loading and canary of model updates) and, with the
//! step-wise planner, the planner thread (the next stride's curves at each gait event).
//! One file per thread: [`config`] (the config file), `rt` (the loop and the planner thread),
//! `io`, `updater`; this file starts and stops them.
//!
//! ```text
//!  source ──► [rt thread] LoopCore.tick ──► actuator
//!                │  ▲ commands (swap model / template: one pointer, between two ticks)
//!        TickMsg │  │
//!                ▼  │
//!            [io thread] ── ImuBatch ──► spool (append, fsync) ──► Zenoh put
//!                │   ◄── Ack (delete acknowledged segments) / re-send backlog
//!                │   ── PhaseEstimate, GaitEvent, JointTarget, DeviceStatus, liveliness
//!                │   ◄── TrajectoryTemplate (verified here) ── ModelUpdate bytes
//!                ▼
//!          [updater thread] verify signature + contract → tract load → canary → swap
//!
//!  [rt thread] ── StepRequest (at an event) ──► [planner thread] tract ── StepPlan ──► [rt]
//! ```
//!
//! The loop thread owns the core and the source; it never touches the network or a lock,
//! never allocates per tick (channels are bounded arrays of plain `Copy` messages; replaced
//! models and templates are sent back to be dropped elsewhere), and never blocks on the other
//! threads (`try_send`; a full queue is counted, not waited on).

pub mod config;
mod io;
mod rt;
mod updater;

pub use config::{AgentConfig, PlannerConfig, Strategy};
pub use io::IoCounters;
use io::*;
use rt::*;
pub use rt::{Actuator, Command, PublishActuator, Retired, RtEvent, RtSummary, TickMsg};
use updater::*;

use crate::checks::CheckConfig;
use crate::core::{CoreConfig, Counters, Joints, LoopCore, TemplateSet, Tick};
use crate::engine::model::PhaseModel;
use crate::engine::stride::StridePredictor;
use crate::rtalloc::{self, AllocStats};
use crate::source::{SampleSource, SourceConfig};
use crate::spool::{Spool, SpoolConfig, SpoolCounters};
use crate::stepwise::{StepPlan, StepRequest};
use crate::update::{
    canary, check_contract, verify_model_update, verify_template_update, CanaryConfig, Contract,
    History, TemplateLimits, UpdateError,
};
use ed25519_dalek::VerifyingKey;
use exo_gait::metrics::percentile;
use exo_schemas::keys::{device_key, Stream};
use exo_schemas::messages::{status::UpdateOutcome, JsonMessage};
use exo_schemas::{
    signing, DeviceStatus, GaitEvent, GaitEventKind, ImuBatch, JointTarget, Leg, ModelManifest,
    PhaseEstimate, PhaseFlags, Terrain, TrajectoryTemplate,
};
use std::collections::BTreeMap;
use std::path::PathBuf;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::mpsc::{self, Receiver, RecvTimeoutError, SyncSender, TryRecvError, TrySendError};
use std::sync::{Arc, Mutex};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};
use zenoh::Wait;

/// Most channels a sample may have.
pub const MAX_CHANNELS: usize = 32;

/// Errors starting or running the agent.
#[derive(Debug, thiserror::Error)]
pub enum AgentError {
    /// The configuration is invalid.
    #[error("config: {0}")]
    Config(String),
    /// The source could not be opened.
    #[error(transparent)]
    Source(#[from] crate::source::SourceError),
    /// The startup model could not be loaded.
    #[error("startup model {path}: {reason}")]
    Model {
        /// The folder.
        path: PathBuf,
        /// Why.
        reason: String,
    },
    /// The spool could not be opened.
    #[error(transparent)]
    Spool(#[from] crate::spool::SpoolError),
    /// A thread could not be started or ended abnormally.
    #[error("thread {0}")]
    Thread(String),
}

/// Figures of a finished run (what `exo-edge run --report` writes; the demo's report reads it
/// back with this type).
#[derive(Debug, Clone, serde::Serialize, serde::Deserialize)]
pub struct AgentReport {
    /// The loop's figures.
    pub rt: RtSummary,
    /// The last status.
    pub status: Option<DeviceStatus>,
    /// Spool counters.
    pub spool: SpoolCounters,
    /// Session id.
    pub session: String,
}

/// A running agent.
pub struct Agent {
    stop: Arc<AtomicBool>,
    rt: Option<JoinHandle<RtSummary>>,
    io: Option<JoinHandle<(Option<DeviceStatus>, SpoolCounters)>>,
    updater: Option<JoinHandle<()>>,
    planner: Option<JoinHandle<()>>,
    status: Arc<Mutex<Option<DeviceStatus>>>,
    session: String,
}

/// Reads and verifies the startup model folder once: (manifest, ONNX bytes).
fn read_startup_model(
    cfg: &AgentConfig,
    key: Option<&VerifyingKey>,
) -> Result<Option<(ModelManifest, Vec<u8>)>, AgentError> {
    let Some(dir) = &cfg.model else {
        return Ok(None);
    };
    let err = |reason: String| AgentError::Model {
        path: dir.clone(),
        reason,
    };
    let man =
        std::fs::read(dir.join("manifest.json")).map_err(|e| err(format!("manifest.json: {e}")))?;
    let man = ModelManifest::decode(&man).map_err(|e| err(format!("manifest.json: {e}")))?;
    if cfg.require_signed_model {
        let key = key.ok_or_else(|| {
            err("require_signed_model is set but no fleet public key is configured".into())
        })?;
        signing::verify_manifest(key, &man).map_err(|e| err(format!("signature: {e}")))?;
    }
    let onnx =
        std::fs::read(dir.join("model.onnx")).map_err(|e| err(format!("model.onnx: {e}")))?;
    Ok(Some((man, onnx)))
}

fn read_templates(
    cfg: &AgentConfig,
    key: Option<&VerifyingKey>,
    joints: &Joints,
) -> Result<TemplateSet, AgentError> {
    let mut set = TemplateSet::default();
    for p in &cfg.templates {
        let bytes = std::fs::read(p)
            .map_err(|e| AgentError::Config(format!("template {}: {e}", p.display())))?;
        let key =
            key.ok_or_else(|| AgentError::Config("templates need the fleet public key".into()))?;
        let (slot, t) = verify_template_update(
            &bytes,
            key,
            joints,
            &cfg.device,
            &cfg.template_limits,
            |_, _| None,
        )
        .map_err(|e| AgentError::Config(format!("template {}: {e}", p.display())))?;
        set.set(slot, t);
    }
    Ok(set)
}

impl Agent {
    /// Starts the three threads with the default (publishing) actuator.
    pub fn start(cfg: AgentConfig) -> Result<Agent, AgentError> {
        let source = Box::new(cfg.source.open()?);
        Agent::start_with(cfg, source, None)
    }

    /// Starts the agent on `source`, with `actuator` (default: publish the plans).
    pub fn start_with(
        mut cfg: AgentConfig,
        source: Box<dyn SampleSource>,
        actuator: Option<Box<dyn Actuator>>,
    ) -> Result<Agent, AgentError> {
        let session = cfg.session.clone().unwrap_or_else(|| {
            let ms = std::time::SystemTime::now()
                .duration_since(std::time::UNIX_EPOCH)
                .map(|d| d.as_millis())
                .unwrap_or(0);
            format!("s{ms}")
        });
        exo_schemas::keys::validate_origin(&cfg.fleet, &cfg.device, &session)
            .map_err(|e| AgentError::Config(e.to_string()))?;
        cfg.session = Some(session.clone());
        let layout = source.layout();
        let rate_hz = source.rate_hz();
        if layout.n_channels() > MAX_CHANNELS {
            return Err(AgentError::Config(format!(
                "layout {} has {} channels, at most {MAX_CHANNELS}",
                layout.id,
                layout.n_channels()
            )));
        }
        let key = cfg.public_key()?;
        let joints = Joints::of(layout);
        let startup = read_startup_model(&cfg, key.as_ref())?;
        // Two instances of the startup model: the loop's, and the updater's reference for
        // canary comparisons.
        let load = |(man, onnx): &(ModelManifest, Vec<u8>)| {
            PhaseModel::load(man, onnx).map_err(|e| AgentError::Model {
                path: cfg.model.clone().unwrap_or_default(),
                reason: e.to_string(),
            })
        };
        let mut model = startup.as_ref().map(load).transpose()?;
        if let Some(m) = model.as_mut() {
            m.set_streaming(cfg.stream_embedding);
        }
        let window = model.as_ref().map(|m| m.window()).unwrap_or(100);
        let contract = Contract {
            layout: layout.id.into(),
            rate_hz,
            channels: layout.n_channels(),
            window,
            max_window: cfg.core.max_window.max(window),
        };
        if let Some(m) = &model {
            check_contract(m.manifest(), &contract).map_err(|e| AgentError::Model {
                path: cfg.model.clone().unwrap_or_default(),
                reason: e.to_string(),
            })?;
        }
        let reference = startup.as_ref().map(load).transpose()?;
        let mut core_cfg = cfg.core.clone();
        let mut templates = read_templates(&cfg, key.as_ref(), &joints)?;
        if cfg.templates.is_empty() && cfg.fleet_prior {
            let prior = crate::template::FleetPrior::simulate(layout.id, rate_hz, 0, 6, 3.0)
                .map_err(|e| AgentError::Config(format!("fleet prior: {e}")))?;
            templates = prior.template_set();
            core_cfg.fallback_event_phase = prior.event_phase;
        }
        let mut template_versions = BTreeMap::new();
        for (t, s, v) in templates.versions() {
            template_versions.insert((t, s), v);
        }
        let model_version = model.as_ref().map(|m| m.manifest().version).unwrap_or(0);
        let mut core = LoopCore::new(layout, rate_hz, window, core_cfg, model, templates);
        let step_errors = Arc::new(AtomicU64::new(0));
        let mut planner = None;
        let mut step = None;
        if cfg.planner.strategy == Strategy::Stepwise {
            let dir = cfg.planner.stride_predictor.as_ref().ok_or_else(|| {
                AgentError::Config(
                    "planner.strategy is stepwise but planner.stride_predictor is not set \
                     (the folder `exo-train stride` exported)"
                        .into(),
                )
            })?;
            let sp = StridePredictor::load_dir(dir).map_err(|e| {
                AgentError::Config(format!("planner.stride_predictor {}: {e}", dir.display()))
            })?;
            let want: Vec<&str> = layout.joints.iter().map(|j| j.channel).collect();
            if sp.manifest().layout != layout.id || sp.manifest().joints != want {
                return Err(AgentError::Config(format!(
                    "planner.stride_predictor {}: made for layout {} joints {:?}, the source is {} with {:?}",
                    dir.display(),
                    sp.manifest().layout,
                    sp.manifest().joints,
                    layout.id,
                    want
                )));
            }
            core.enable_stepwise(sp.manifest().history, sp.manifest().event_rule);
            let (req_tx, req_rx) = mpsc::sync_channel::<StepRequest>(2);
            let (plan_tx, plan_rx) = mpsc::sync_channel::<StepPlan>(2);
            let errors = step_errors.clone();
            planner = Some(
                std::thread::Builder::new()
                    .name("exo-planner".into())
                    .spawn(move || planner_loop(sp, req_rx, plan_tx, errors))
                    .map_err(|e| AgentError::Thread(format!("planner: {e}")))?,
            );
            step = Some(StepChannels {
                requests: req_tx,
                plans: plan_rx,
            });
        }
        let spool = Spool::open(cfg.spool.clone())?;
        let stop = Arc::new(AtomicBool::new(false));
        let (out_tx, out_rx) = mpsc::sync_channel::<TickMsg>(cfg.queue_ticks.max(16));
        let (cmd_tx, cmd_rx) = mpsc::sync_channel::<Command>(8);
        let (ev_tx, ev_rx) = mpsc::sync_channel::<RtEvent>(64);
        let (target_tx, target_rx) = mpsc::sync_channel::<Tick>(cfg.queue_ticks.max(16));
        let (job_tx, job_rx) = mpsc::channel::<Job>();
        let (outcome_tx, outcome_rx) = mpsc::channel::<Outcome>();
        let history = Arc::new(Mutex::new(History::new(
            layout.n_channels(),
            (cfg.canary.seconds * rate_hz).ceil() as usize + contract.max_window,
        )));
        let deadline =
            Duration::from_secs_f64(cfg.deadline_ms.unwrap_or(1000.0 / rate_hz) / 1000.0);
        tracing::info!(
            fleet = %cfg.fleet, device = %cfg.device, session = %session,
            source = %source.describe(), model_version, "agent starting"
        );
        let actuator = actuator.unwrap_or_else(|| {
            Box::new(PublishActuator {
                tx: target_tx,
                dropped: 0,
            })
        });
        let rt_parts = RtParts {
            source,
            core,
            actuator,
            out: out_tx,
            cmd: cmd_rx,
            ev: ev_tx,
            stop: stop.clone(),
            speed: cfg.speed,
            duration_s: cfg.duration_s,
            deadline,
            canary: cfg.canary,
            rt_priority: cfg.rt_priority,
            lock_memory: cfg.lock_memory,
            step,
        };
        let rt = std::thread::Builder::new()
            .name("exo-rt".into())
            .spawn(move || rt_loop(rt_parts))
            .map_err(|e| AgentError::Thread(format!("rt: {e}")))?;
        let updater = Updater {
            key,
            contract,
            checks: cfg.core.checks,
            canary: cfg.canary,
            history: history.clone(),
            cmd: cmd_tx.clone(),
            out: outcome_tx,
            reference,
            previous: None,
            stream_embedding: cfg.stream_embedding,
            stop: stop.clone(),
        };
        let updater = std::thread::Builder::new()
            .name("exo-updater".into())
            .spawn(move || updater.run(job_rx))
            .map_err(|e| AgentError::Thread(format!("updater: {e}")))?;
        let status = Arc::new(Mutex::new(None));
        let status2 = status.clone();
        let io = Io {
            session: session.clone(),
            layout: layout.id,
            rate_hz,
            joints,
            key,
            net: None,
            next_net_try: Instant::now(),
            spool,
            seq: 0,
            batch_t: Vec::with_capacity(cfg.batch_samples),
            batch_x: Vec::with_capacity(cfg.batch_samples * layout.n_channels()),
            history,
            took: vec![0.0; (10.0 * rate_hz) as usize],
            took_i: 0,
            last: None,
            fallback_ticks: 0,
            model_version,
            template_versions,
            last_update: None,
            counters: IoCounters::default(),
            next_status: Instant::now(),
            cmd: cmd_tx,
            jobs: job_tx,
            step_errors,
            plan_prev: None,
            plan_acc: [(0.0, 0); 2],
            cfg,
        };
        let io = std::thread::Builder::new()
            .name("exo-io".into())
            .spawn(move || io_loop(io, out_rx, target_rx, ev_rx, outcome_rx, status2))
            .map_err(|e| AgentError::Thread(format!("io: {e}")))?;
        Ok(Agent {
            stop,
            rt: Some(rt),
            io: Some(io),
            updater: Some(updater),
            planner,
            status,
            session,
        })
    }

    /// The session id.
    pub fn session(&self) -> &str {
        &self.session
    }

    /// The latest status (refreshed every status period).
    pub fn status(&self) -> Option<DeviceStatus> {
        self.status.lock().ok().and_then(|s| s.clone())
    }

    /// Whether the loop has ended (source exhausted or duration reached).
    pub fn finished(&self) -> bool {
        self.rt.as_ref().is_none_or(|h| h.is_finished())
    }

    /// Waits for the loop to end on its own, then stops the other threads.
    pub fn wait(mut self) -> Result<AgentReport, AgentError> {
        let rt = self
            .rt
            .take()
            .ok_or_else(|| AgentError::Thread("already joined".into()))?
            .join()
            .map_err(|_| AgentError::Thread("rt panicked".into()))?;
        self.finish(rt)
    }

    /// Stops the loop and waits for the threads.
    pub fn stop(self) -> Result<AgentReport, AgentError> {
        self.stop.store(true, Ordering::Relaxed);
        self.wait()
    }

    fn finish(&mut self, rt: RtSummary) -> Result<AgentReport, AgentError> {
        // The loop's channels are closed now: the I/O thread drains, flushes and returns.
        let (status, spool) = self
            .io
            .take()
            .ok_or_else(|| AgentError::Thread("already joined".into()))?
            .join()
            .map_err(|_| AgentError::Thread("io panicked".into()))?;
        self.stop.store(true, Ordering::Relaxed);
        if let Some(u) = self.updater.take() {
            u.join()
                .map_err(|_| AgentError::Thread("updater panicked".into()))?;
        }
        if let Some(p) = self.planner.take() {
            p.join()
                .map_err(|_| AgentError::Thread("planner panicked".into()))?;
        }
        Ok(AgentReport {
            rt,
            status,
            spool,
            session: self.session.clone(),
        })
    }
}

impl Drop for Agent {
    fn drop(&mut self) {
        self.stop.store(true, Ordering::Relaxed);
        if let Some(h) = self.rt.take() {
            let _ = h.join();
        }
        if let Some(h) = self.io.take() {
            let _ = h.join();
        }
        if let Some(h) = self.updater.take() {
            let _ = h.join();
        }
        if let Some(h) = self.planner.take() {
            let _ = h.join();
        }
    }
}
