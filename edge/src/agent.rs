//! The agent: the real-time loop on its own OS thread, the I/O thread (Zenoh, outbox, status)
//! and the updater thread (verification, loading and canary of model updates).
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
//! ```
//!
//! The loop thread owns the core and the source; it never touches the network or a lock,
//! never allocates per tick (channels are bounded arrays of plain `Copy` messages; replaced
//! models and templates are sent back to be dropped elsewhere), and never blocks on the other
//! threads (`try_send`; a full queue is counted, not waited on).

use crate::checks::CheckConfig;
use crate::core::{CoreConfig, Counters, Joints, LoopCore, TemplateSet, Tick};
use crate::model::PhaseModel;
use crate::rtalloc::{self, AllocStats};
use crate::source::{SampleSource, SourceConfig};
use crate::spool::{Spool, SpoolConfig, SpoolCounters};
use crate::stepwise::{StepPlan, StepRequest, StridePredictor};
use crate::update::{
    canary, check_contract, verify_model_update, verify_template_update, CanaryConfig, Contract,
    History, TemplateLimits, UpdateError,
};
use ed25519_dalek::VerifyingKey;
use exo_gait::metrics::percentile;
use exo_schemas::keys::{device_key, Stream};
use exo_schemas::messages::{JsonMessage, UpdateOutcome};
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

/// The agent's configuration (`exo-edge run --config F`, JSON5).
#[derive(Debug, Clone, serde::Serialize, serde::Deserialize, PartialEq)]
#[serde(deny_unknown_fields, default)]
pub struct AgentConfig {
    /// Fleet id.
    pub fleet: String,
    /// Device id.
    pub device: String,
    /// Session id (default: `s` + the start time in Unix milliseconds).
    pub session: Option<String>,
    /// Sample source.
    pub source: SourceConfig,
    /// Startup model folder (`manifest.json` + `model.onnx`); none: time-based estimation
    /// until a model update arrives.
    pub model: Option<PathBuf>,
    /// Refuse a startup model whose manifest does not verify with the fleet key.
    pub require_signed_model: bool,
    /// The fleet's ed25519 public key (hex or base64), pinned.
    pub fleet_public_key: Option<String>,
    /// ... or a file holding it.
    pub fleet_public_key_file: Option<PathBuf>,
    /// Signed template files (JSON) installed at start.
    pub templates: Vec<PathBuf>,
    /// Without template files: templates and fallback calibration from the simulated fleet
    /// population (built at start, a few seconds).
    pub fleet_prior: bool,
    /// Clock: 1 = real time, N = N× faster (tests, demos), 0 = as fast as possible.
    pub speed: f64,
    /// Stop after this many seconds of samples (default: run until the source ends or a stop).
    pub duration_s: Option<f64>,
    /// Samples per `ImuBatch`.
    pub batch_samples: usize,
    /// Seconds between `DeviceStatus` heartbeats.
    pub status_period_s: f64,
    /// Publish every `PhaseEstimate` (else only in the status).
    pub publish_phase: bool,
    /// Tick deadline, ms (default: the sample period).
    pub deadline_ms: Option<f64>,
    /// Ticks the loop → I/O queue holds (a full queue is counted, never waited on).
    pub queue_ticks: usize,
    /// Run the loop thread under SCHED_FIFO at this priority (1–99; Linux, needs
    /// CAP_SYS_NICE). Without it the loop runs at normal priority. A failure is logged and the
    /// loop runs at normal priority.
    pub rt_priority: Option<i32>,
    /// Lock the process's memory when the loop starts (`mlockall`, current and future pages;
    /// Linux, needs CAP_IPC_LOCK or a large enough RLIMIT_MEMLOCK), so that no tick waits for
    /// a page the kernel has swapped out, and pre-fault the loop thread's stack. A failure is
    /// logged and the loop runs unlocked (`RtSummary::memory_locked` says which).
    pub lock_memory: bool,
    /// Compute the TCTST embedding's convolutions one new column per sample (the model's
    /// graph after them in tract) when the model allows it and matches its full graph at load;
    /// `false` runs the whole graph every tick (for comparison).
    pub stream_embedding: bool,
    /// Zenoh.
    pub zenoh: exo_net::ZenohConfig,
    /// Outbox.
    pub spool: SpoolConfig,
    /// Loop core.
    pub core: CoreConfig,
    /// Canary and rollback of model updates.
    pub canary: CanaryConfig,
    /// Safety limits applied to templates.
    pub template_limits: TemplateLimits,
    /// Which planner makes the joint targets.
    pub planner: PlannerConfig,
}

/// The trajectory planner's strategy.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Strategy {
    /// Terrain templates θ(φ) (the paper's strategy 1; the per-wearer refit replaces them).
    #[default]
    Templates,
    /// The step-wise predictor's next-stride curve at each heel strike of either leg (the
    /// paper's strategy 2), the templates until it has a stride history.
    Stepwise,
}

/// The planner section of the agent's config.
#[derive(Debug, Clone, Default, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct PlannerConfig {
    /// `templates` (default) or `stepwise`.
    pub strategy: Strategy,
    /// With `stepwise`: the folder `exo-train stride` exported (`stride.json` +
    /// `stride.onnx`), for the source's layout.
    pub stride_predictor: Option<PathBuf>,
}

impl Default for AgentConfig {
    fn default() -> Self {
        AgentConfig {
            fleet: "lab".into(),
            device: "exo-001".into(),
            session: None,
            source: SourceConfig::default(),
            model: None,
            require_signed_model: true,
            fleet_public_key: None,
            fleet_public_key_file: None,
            templates: vec![],
            fleet_prior: true,
            speed: 1.0,
            duration_s: None,
            batch_samples: 10,
            status_period_s: 1.0,
            publish_phase: true,
            deadline_ms: None,
            queue_ticks: 4096,
            rt_priority: None,
            lock_memory: false,
            stream_embedding: true,
            zenoh: exo_net::ZenohConfig::default(),
            spool: SpoolConfig::default(),
            core: CoreConfig::default(),
            canary: CanaryConfig::default(),
            template_limits: TemplateLimits::default(),
            planner: PlannerConfig::default(),
        }
    }
}

impl AgentConfig {
    /// Reads a JSON5 config file.
    pub fn read(path: &std::path::Path) -> Result<AgentConfig, AgentError> {
        let text = std::fs::read_to_string(path)
            .map_err(|e| AgentError::Config(format!("{}: {e}", path.display())))?;
        json5::from_str(&text).map_err(|e| AgentError::Config(format!("{}: {e}", path.display())))
    }

    /// The pinned fleet key, if configured.
    pub fn public_key(&self) -> Result<Option<VerifyingKey>, AgentError> {
        let text = match (&self.fleet_public_key, &self.fleet_public_key_file) {
            (Some(k), _) => k.clone(),
            (None, Some(p)) => std::fs::read_to_string(p).map_err(|e| {
                AgentError::Config(format!("fleet_public_key_file {}: {e}", p.display()))
            })?,
            (None, None) => return Ok(None),
        };
        signing::parse_public_key(&text)
            .map(Some)
            .map_err(|e| AgentError::Config(format!("fleet public key: {e}")))
    }
}

/// A command to the loop thread.
pub enum Command {
    /// Swap in a loaded, verified, canaried model.
    Model(Box<PhaseModel>),
    /// Install a verified template in joint slot `.0`.
    Template(usize, Box<TrajectoryTemplate>),
}

/// What the loop thread reports besides ticks.
pub enum RtEvent {
    /// A model is now running.
    ModelSwapped {
        /// Its version.
        version: u64,
    },
    /// A model was refused by the loop (another input shape).
    ModelRefused {
        /// Its version.
        version: u64,
    },
    /// The new model tripped the output checks: the previous one runs again.
    RolledBack {
        /// The rolled-back version.
        bad: u64,
        /// The version running again (0: none).
        restored: u64,
        /// Invalid outputs seen.
        invalid: u64,
    },
    /// A template is installed.
    TemplateInstalled {
        /// Terrain.
        terrain: Terrain,
        /// Joint slot.
        slot: usize,
        /// Version.
        version: u64,
    },
    /// Something replaced, to be dropped off the loop thread.
    Retired(Retired),
}

/// Objects the loop no longer needs.
pub enum Retired {
    /// A model.
    Model(Box<PhaseModel>),
    /// A template.
    Template(Box<TrajectoryTemplate>),
}

/// One tick as the loop hands it to the I/O thread (plain data, no heap).
#[derive(Debug, Clone, Copy)]
pub struct TickMsg {
    /// The tick.
    pub tick: Tick,
    /// The sample.
    pub sample: [f32; MAX_CHANNELS],
    /// Its channels.
    pub channels: u8,
    /// Tick duration (commands + source read + core + actuator), µs.
    pub took_us: f32,
    /// Deadline misses so far.
    pub deadline_misses: u64,
    /// Ticks that started more than one period late so far.
    pub late_starts: u64,
    /// Ticks the I/O queue could not take so far.
    pub queue_full: u64,
    /// Source read errors so far.
    pub source_errors: u64,
    /// Ticks so far in which the loop thread called the system allocator
    /// ([`RtSummary::alloc_ticks`]).
    pub alloc_ticks: u64,
    /// Core counters.
    pub counters: Counters,
}

/// The interface to the joint actuators: called on the loop thread with every tick's plan.
/// Implementations must not block or allocate.
pub trait Actuator: Send {
    /// Hands over the plan of this tick.
    fn command(&mut self, tick: &Tick);
}

/// The default actuator: forwards every plan to the I/O thread, which publishes it as a
/// `JointTarget`.
pub struct PublishActuator {
    tx: SyncSender<Tick>,
    dropped: u64,
}

impl PublishActuator {
    /// Plans the I/O queue could not take.
    pub fn dropped(&self) -> u64 {
        self.dropped
    }
}

impl Actuator for PublishActuator {
    fn command(&mut self, tick: &Tick) {
        if self.tx.try_send(*tick).is_err() {
            self.dropped += 1;
        }
    }
}

struct RtParts {
    source: Box<dyn SampleSource>,
    core: LoopCore,
    actuator: Box<dyn Actuator>,
    out: SyncSender<TickMsg>,
    cmd: Receiver<Command>,
    ev: SyncSender<RtEvent>,
    stop: Arc<AtomicBool>,
    speed: f64,
    duration_s: Option<f64>,
    deadline: Duration,
    canary: CanaryConfig,
    rt_priority: Option<i32>,
    lock_memory: bool,
    step: Option<StepChannels>,
}

/// The loop's side of the step-wise planner thread: requests out, predicted strides back
/// (bounded queues of plain values: no allocation, never a wait).
struct StepChannels {
    requests: SyncSender<StepRequest>,
    plans: Receiver<StepPlan>,
}

/// The planner thread: runs the step-wise predictor on each request and hands the curve back.
/// Ends when the loop drops its request sender.
fn planner_loop(
    model: StridePredictor,
    requests: Receiver<StepRequest>,
    plans: SyncSender<StepPlan>,
    errors: Arc<AtomicU64>,
) {
    let _span = tracing::info_span!("stride_planner", version = model.manifest().version).entered();
    for r in requests {
        match model.predict(&r) {
            Ok(p) => {
                if plans.try_send(p).is_err() {
                    errors.fetch_add(1, Ordering::Relaxed);
                }
            }
            Err(e) => {
                let n = errors.fetch_add(1, Ordering::Relaxed) + 1;
                if n == 1 || n.is_multiple_of(1000) {
                    tracing::warn!(error = %e, count = n, "stride prediction failed");
                }
            }
        }
    }
}

/// Locks the process's current and future pages in memory.
fn lock_memory() -> Result<(), String> {
    #[cfg(target_os = "linux")]
    {
        // SAFETY: mlockall takes flags only.
        let rc = unsafe { libc::mlockall(libc::MCL_CURRENT | libc::MCL_FUTURE) };
        if rc == 0 {
            Ok(())
        } else {
            Err(std::io::Error::last_os_error().to_string())
        }
    }
    #[cfg(not(target_os = "linux"))]
    {
        Err("memory locking is only implemented on Linux".into())
    }
}

/// Stack the loop thread touches before its first tick, bytes.
const STACK_PREFAULT: usize = 256 * 1024;

/// Touches [`STACK_PREFAULT`] bytes of the calling thread's stack, so that its pages are
/// present (and, with the memory locked, stay so) before the first tick.
#[inline(never)]
fn prefault_stack() {
    let mut block = [0u8; STACK_PREFAULT];
    for i in (0..STACK_PREFAULT).step_by(4096) {
        block[i] = 1;
    }
    std::hint::black_box(&mut block);
}

/// Puts the calling thread under SCHED_FIFO at `prio`.
fn set_realtime(prio: i32) -> Result<(), String> {
    #[cfg(target_os = "linux")]
    {
        let param = libc::sched_param {
            sched_priority: prio.clamp(1, 99),
        };
        // SAFETY: pthread_self() is the calling thread; `param` outlives the call.
        let rc =
            unsafe { libc::pthread_setschedparam(libc::pthread_self(), libc::SCHED_FIFO, &param) };
        if rc == 0 {
            Ok(())
        } else {
            Err(std::io::Error::from_raw_os_error(rc).to_string())
        }
    }
    #[cfg(not(target_os = "linux"))]
    {
        let _ = prio;
        Err("real-time scheduling is only implemented on Linux".into())
    }
}

/// What the loop thread measured.
#[derive(Debug, Clone, Copy, Default, serde::Serialize)]
pub struct RtSummary {
    /// Ticks.
    pub ticks: u64,
    /// Ticks longer than the deadline.
    pub deadline_misses: u64,
    /// Of those, the ticks in which the loop thread ran for less than half the deadline
    /// (its thread CPU clock against the wall clock): the kernel took the CPU from it (a
    /// preemption, a sleep in a driver) rather than the tick's work being too long. Time a
    /// hypervisor takes from the whole virtual CPU is not seen by the guest and is charged to
    /// the thread's CPU clock (`edge/bench/clock_gap_probe.c` measures whether it is), so such
    /// misses are not counted here.
    pub misses_not_run: u64,
    /// The longest tick over the deadline, µs (0 without a miss).
    pub worst_miss_us: f64,
    /// The loop thread's CPU time during that tick, µs.
    pub worst_miss_cpu_us: f64,
    /// That tick's number (0-based).
    pub worst_miss_tick: u64,
    /// Its sample's time, s.
    pub worst_miss_t_s: f64,
    /// Ticks started more than one period late.
    pub late_starts: u64,
    /// Ticks the I/O queue could not take.
    pub queue_full: u64,
    /// Source read errors.
    pub source_errors: u64,
    /// Time of the last sample, s.
    pub last_t_s: f64,
    /// Core counters.
    pub counters: Counters,
    /// The loop thread's allocations ([`crate::rtalloc`]): `system` counts those that went to
    /// the system allocator (start-up, the first ticks with a model, the first ticks of a new
    /// model), `recycled` those served from the thread's own free lists. Zeros when the
    /// program does not install [`crate::rtalloc::RtAlloc`].
    pub alloc: AllocStats,
    /// Ticks in which the loop thread called the system allocator.
    pub alloc_ticks: u64,
    /// The last of them (0-based tick number), if any.
    pub alloc_last_tick: Option<u64>,
    /// The process's memory was locked for the loop ([`AgentConfig::lock_memory`]).
    pub memory_locked: bool,
    /// Step-wise requests the planner thread's queue could not take (it was still busy).
    pub step_requests_dropped: u64,
}

/// CPU time the calling thread has run, µs (`None` where the clock is unavailable). One
/// `clock_gettime` per call, no allocation.
fn thread_cpu_us() -> Option<f64> {
    #[cfg(unix)]
    {
        let mut ts = libc::timespec {
            tv_sec: 0,
            tv_nsec: 0,
        };
        // SAFETY: `ts` is a valid out-pointer; the call has no other effect.
        if unsafe { libc::clock_gettime(libc::CLOCK_THREAD_CPUTIME_ID, &mut ts) } == 0 {
            return Some(ts.tv_sec as f64 * 1e6 + ts.tv_nsec as f64 * 1e-3);
        }
    }
    None
}

fn rt_loop(mut p: RtParts) -> RtSummary {
    // Tract's tensors recycled tick after tick (with `RtAlloc` installed); the guard returns the
    // thread's cached blocks when the loop ends.
    let _loop_alloc = rtalloc::enter_loop_thread();
    let mut s = RtSummary::default();
    if p.lock_memory {
        match lock_memory() {
            Ok(()) => {
                s.memory_locked = true;
                tracing::info!("memory locked (mlockall)");
            }
            Err(e) => tracing::warn!(error = %e, "mlockall refused; memory not locked"),
        }
        prefault_stack();
    }
    if let Some(prio) = p.rt_priority {
        match set_realtime(prio) {
            Ok(()) => tracing::info!(prio, "loop thread under SCHED_FIFO"),
            Err(e) => tracing::warn!(prio, error = %e, "SCHED_FIFO refused; normal priority"),
        }
    }
    let period_s = 1.0 / p.source.rate_hz();
    let n_ch = p.source.layout().n_channels().min(MAX_CHANNELS);
    let mut buf = [0f32; MAX_CHANNELS];
    let mut previous: Option<Box<PhaseModel>> = None;
    // (until t, invalid count at the swap) while a new model is watched.
    let mut watch: Option<(f64, u64)> = None;
    let start = Instant::now();
    let step = if p.speed > 0.0 {
        Some(period_s / p.speed)
    } else {
        None
    };
    let mut consecutive_errors = 0u32;
    let retire = |ev: &SyncSender<RtEvent>, r: Retired| {
        // A full event queue drops the object here; the queue is sized so it does not fill.
        let _ = ev.try_send(RtEvent::Retired(r));
    };
    loop {
        if p.stop.load(Ordering::Relaxed) {
            break;
        }
        if let Some(step) = step {
            if !p.source.paced() {
                let due = start + Duration::from_secs_f64(s.ticks as f64 * step);
                let now = Instant::now();
                if due > now {
                    std::thread::sleep(due - now);
                } else if (now - due).as_secs_f64() > step {
                    s.late_starts += 1;
                }
            }
        }
        let t0 = Instant::now();
        let cpu0 = thread_cpu_us();
        let sys0 = rtalloc::stats().system;
        loop {
            match p.cmd.try_recv() {
                Ok(Command::Model(m)) => {
                    let version = m.manifest().version;
                    match p.core.swap_model(m) {
                        Ok(prev) => {
                            if let Some(old) = previous.take() {
                                retire(&p.ev, Retired::Model(old));
                            }
                            previous = prev;
                            let c = p.core.counters();
                            watch = Some((
                                s.last_t_s + p.canary.rollback_window_s,
                                c.output_invalid + c.model_errors,
                            ));
                            let _ = p.ev.try_send(RtEvent::ModelSwapped { version });
                        }
                        Err(m) => {
                            retire(&p.ev, Retired::Model(m));
                            let _ = p.ev.try_send(RtEvent::ModelRefused { version });
                        }
                    }
                }
                Ok(Command::Template(slot, t)) => {
                    let (terrain, version) = (t.terrain, t.version);
                    if let Some(old) = p.core.set_template(slot, t) {
                        retire(&p.ev, Retired::Template(old));
                    }
                    let _ = p.ev.try_send(RtEvent::TemplateInstalled {
                        terrain,
                        slot,
                        version,
                    });
                }
                Err(_) => break,
            }
        }
        let t = match p.source.next_sample(&mut buf[..n_ch]) {
            Ok(Some(t)) => {
                consecutive_errors = 0;
                t
            }
            Ok(None) => break,
            Err(e) => {
                s.source_errors += 1;
                consecutive_errors += 1;
                if consecutive_errors == 1 || consecutive_errors.is_multiple_of(1000) {
                    tracing::warn!(error = %e, count = consecutive_errors, "source read failed");
                }
                continue;
            }
        };
        if let Some(st) = p.step.as_ref() {
            while let Ok(plan) = st.plans.try_recv() {
                p.core.install_step_plan(&plan);
            }
        }
        let mut tick = p.core.tick(t, &buf[..n_ch]);
        if let Some(st) = p.step.as_ref() {
            if let Some(r) = p.core.take_step_request() {
                if st.requests.try_send(*r).is_err() {
                    s.step_requests_dropped += 1;
                }
            }
        }
        s.ticks += 1;
        s.last_t_s = t;
        if let Some((until, base)) = watch {
            let c = p.core.counters();
            let bad = c.output_invalid + c.model_errors - base;
            if bad >= p.canary.rollback_invalid {
                let bad_version = tick.model_version;
                let restored = previous.as_ref().map(|m| m.manifest().version).unwrap_or(0);
                let removed = match previous.take() {
                    Some(prev) => match p.core.swap_model(prev) {
                        Ok(m) => m,
                        Err(prev) => {
                            retire(&p.ev, Retired::Model(prev));
                            p.core.take_model()
                        }
                    },
                    None => p.core.take_model(),
                };
                if let Some(m) = removed {
                    retire(&p.ev, Retired::Model(m));
                }
                let _ = p.ev.try_send(RtEvent::RolledBack {
                    bad: bad_version,
                    restored,
                    invalid: bad,
                });
                watch = None;
            } else if t > until {
                watch = None;
            }
        }
        p.actuator.command(&tick);
        let took = t0.elapsed();
        if took > p.deadline {
            s.deadline_misses += 1;
            let wall_us = took.as_secs_f64() * 1e6;
            let cpu_us = match (cpu0, thread_cpu_us()) {
                (Some(a), Some(b)) => b - a,
                _ => wall_us,
            };
            if cpu_us < 0.5 * p.deadline.as_secs_f64() * 1e6 {
                s.misses_not_run += 1;
            }
            if wall_us > s.worst_miss_us {
                s.worst_miss_us = wall_us;
                s.worst_miss_cpu_us = cpu_us;
                s.worst_miss_tick = s.ticks - 1;
                s.worst_miss_t_s = t;
            }
            tick.flags = PhaseFlags(tick.flags.0 | PhaseFlags::DEADLINE_MISS);
        }
        if rtalloc::stats().system != sys0 {
            s.alloc_ticks += 1;
            s.alloc_last_tick = Some(s.ticks - 1);
        }
        let msg = TickMsg {
            tick,
            sample: buf,
            channels: n_ch as u8,
            took_us: took.as_secs_f32() * 1e6,
            deadline_misses: s.deadline_misses,
            late_starts: s.late_starts,
            queue_full: s.queue_full,
            source_errors: s.source_errors,
            alloc_ticks: s.alloc_ticks,
            counters: p.core.counters(),
        };
        match p.out.try_send(msg) {
            Ok(()) => {}
            Err(TrySendError::Full(_)) => s.queue_full += 1,
            Err(TrySendError::Disconnected(_)) => break,
        }
        if p.duration_s.is_some_and(|d| t >= d) {
            break;
        }
    }
    s.counters = p.core.counters();
    s.alloc = rtalloc::stats();
    s
}

/// Outcome of an update, as the updater reports it.
struct Outcome {
    outcome: UpdateOutcome,
    counter: &'static str,
}

enum Job {
    Model(Vec<u8>),
    RolledBack,
}

struct Updater {
    key: Option<VerifyingKey>,
    contract: Contract,
    checks: CheckConfig,
    canary: CanaryConfig,
    history: Arc<Mutex<History>>,
    cmd: SyncSender<Command>,
    out: mpsc::Sender<Outcome>,
    /// The running model's own instance for canary comparisons, and the one before it.
    reference: Option<PhaseModel>,
    previous: Option<PhaseModel>,
    /// [`AgentConfig::stream_embedding`] for the loop's instances.
    stream_embedding: bool,
    stop: Arc<AtomicBool>,
}

impl Updater {
    fn run(mut self, jobs: Receiver<Job>) {
        while !self.stop.load(Ordering::Relaxed) {
            match jobs.recv_timeout(Duration::from_millis(100)) {
                Ok(Job::Model(bytes)) => {
                    let _span = tracing::info_span!("model_update", bytes = bytes.len()).entered();
                    let res = self.try_model(&bytes);
                    let out = match res {
                        Ok((version, rep)) => {
                            tracing::info!(
                                version,
                                windows = rep.windows,
                                disagreement_pct = rep.disagreement_pct,
                                "model update accepted; swapping"
                            );
                            Outcome {
                                outcome: UpdateOutcome {
                                    what: "model".into(),
                                    version,
                                    accepted: true,
                                    reason: format!(
                                        "ok: canary {} windows ({} failed the output checks), \
                                         {:.2} % RMS from the running model",
                                        rep.windows, rep.invalid, rep.disagreement_pct
                                    ),
                                },
                                counter: "update_model_accepted",
                            }
                        }
                        Err((version, e)) => {
                            tracing::warn!(version, error = %e, "model update rejected");
                            Outcome {
                                outcome: UpdateOutcome {
                                    what: "model".into(),
                                    version,
                                    accepted: false,
                                    reason: e.to_string().chars().take(1000).collect(),
                                },
                                counter: e.counter(),
                            }
                        }
                    };
                    let _ = self.out.send(out);
                }
                Ok(Job::RolledBack) => {
                    std::mem::swap(&mut self.reference, &mut self.previous);
                    self.previous = None;
                }
                Err(RecvTimeoutError::Timeout) => {}
                Err(RecvTimeoutError::Disconnected) => break,
            }
        }
    }

    fn try_model(
        &mut self,
        bytes: &[u8],
    ) -> Result<(u64, crate::update::CanaryReport), (u64, UpdateError)> {
        let running = self
            .reference
            .as_ref()
            .map(|m| m.manifest().version)
            .unwrap_or(0);
        let key = self.key.ok_or((0, UpdateError::no_key()))?;
        let u = verify_model_update(bytes, &key, &self.contract, running).map_err(|e| (0, e))?;
        let version = u.manifest.version;
        let fail = |e| (version, e);
        let mut cand = PhaseModel::load(&u.manifest, &u.onnx)
            .map_err(UpdateError::Load)
            .map_err(fail)?;
        // Wait (bounded) for enough clean buffered samples.
        let longest = self
            .reference
            .as_ref()
            .map_or(cand.window(), |r| r.window().max(cand.window()));
        let need = longest + self.canary.min_windows * self.canary.stride.max(1);
        let waited = Instant::now();
        let hist = loop {
            let h = self
                .history
                .lock()
                .map(|h| h.clone())
                .unwrap_or_else(|p| p.into_inner().clone());
            if h.len() >= need
                || waited.elapsed().as_secs_f64() > self.canary.wait_s
                || self.stop.load(Ordering::Relaxed)
            {
                break h;
            }
            std::thread::sleep(Duration::from_millis(200));
        };
        let rep = canary(
            &mut cand,
            self.reference.as_mut(),
            &hist,
            &self.canary,
            &self.checks,
            self.contract.rate_hz,
        )
        .map_err(fail)?;
        // The loop gets its own instance; this one becomes the canary reference.
        let mut for_loop = PhaseModel::load(&u.manifest, &u.onnx)
            .map_err(UpdateError::Load)
            .map_err(fail)?;
        // Streamed only if the canary found it equal to the full graph on every window.
        for_loop.set_streaming(self.stream_embedding && rep.stream_mismatch == 0);
        match self.cmd.try_send(Command::Model(Box::new(for_loop))) {
            Ok(()) => {}
            Err(_) => {
                return Err(fail(UpdateError::Canary(
                    "the loop's command queue is full".into(),
                )))
            }
        }
        self.previous = self.reference.replace(cand);
        Ok((version, rep))
    }
}

struct Net {
    session: zenoh::Session,
    imu: zenoh::pubsub::Publisher<'static>,
    phase: zenoh::pubsub::Publisher<'static>,
    event: zenoh::pubsub::Publisher<'static>,
    target: zenoh::pubsub::Publisher<'static>,
    status: zenoh::pubsub::Publisher<'static>,
    _alive: zenoh::liveliness::LivelinessToken,
    ack: zenoh::pubsub::Subscriber<zenoh::handlers::FifoChannelHandler<zenoh::sample::Sample>>,
    model: zenoh::pubsub::Subscriber<zenoh::handlers::FifoChannelHandler<zenoh::sample::Sample>>,
    template: zenoh::pubsub::Subscriber<zenoh::handlers::FifoChannelHandler<zenoh::sample::Sample>>,
}

fn open_net(cfg: &AgentConfig) -> Result<Net, String> {
    let session = cfg.zenoh.open().map_err(|e| e.to_string())?;
    let key = |s: Stream| device_key(&cfg.fleet, &cfg.device, s).map_err(|e| e.to_string());
    let zerr = |e: zenoh::Error| format!("zenoh declare: {e}");
    let publisher = |s: Stream, block: bool| -> Result<zenoh::pubsub::Publisher<'static>, String> {
        let b = session.declare_publisher(key(s)?);
        let b = if block {
            b.congestion_control(zenoh::qos::CongestionControl::Block)
                .priority(zenoh::qos::Priority::DataHigh)
        } else {
            b
        };
        b.wait().map_err(zerr)
    };
    let sub = |s: Stream| session.declare_subscriber(key(s)?).wait().map_err(zerr);
    Ok(Net {
        imu: publisher(Stream::Imu, true)?,
        phase: publisher(Stream::Phase, false)?,
        event: publisher(Stream::Event, true)?,
        target: publisher(Stream::Target, false)?,
        status: publisher(Stream::Status, true)?,
        _alive: session
            .liveliness()
            .declare_token(key(Stream::Alive)?)
            .wait()
            .map_err(zerr)?,
        ack: sub(Stream::Ack)?,
        model: sub(Stream::Model)?,
        template: sub(Stream::Template)?,
        session,
    })
}

/// Counters of the I/O thread.
#[derive(Debug, Clone, Default, serde::Serialize)]
pub struct IoCounters {
    /// Batches published (live).
    pub batches_published: u64,
    /// Batches re-sent from the spool.
    pub batches_resent: u64,
    /// Batches that could not be encoded (counted, samples kept as NaN where not finite).
    pub batches_invalid: u64,
    /// Samples stored as NaN because they were infinite or beyond the wire's range.
    pub samples_non_finite: u64,
    /// Spool errors (I/O).
    pub spool_errors: u64,
    /// Publish errors.
    pub publish_errors: u64,
    /// Messages (estimates, events, targets) that failed validation and were not published.
    pub messages_invalid: u64,
    /// Acks that did not decode or were for another device.
    pub acks_invalid: u64,
    /// Zenoh session open failures.
    pub net_open_failures: u64,
    /// Named update counters (accepted, rejected by reason, rolled back).
    pub updates: BTreeMap<String, u64>,
}

struct Io {
    cfg: AgentConfig,
    session: String,
    layout: &'static str,
    rate_hz: f64,
    joints: Joints,
    key: Option<VerifyingKey>,
    net: Option<Net>,
    next_net_try: Instant,
    spool: Spool,
    seq: u64,
    batch_t: Vec<f64>,
    batch_x: Vec<f32>,
    history: Arc<Mutex<History>>,
    took: Vec<f32>,
    took_i: usize,
    last: Option<TickMsg>,
    fallback_ticks: u64,
    model_version: u64,
    template_versions: BTreeMap<(Terrain, usize), u64>,
    last_update: Option<UpdateOutcome>,
    counters: IoCounters,
    next_status: Instant,
    cmd: SyncSender<Command>,
    jobs: mpsc::Sender<Job>,
    step_errors: Arc<AtomicU64>,
}

impl Io {
    fn counter(&mut self, name: &str) {
        *self.counters.updates.entry(name.to_string()).or_default() += 1;
    }

    fn publish(&mut self, which: fn(&Net) -> &zenoh::pubsub::Publisher<'static>, bytes: Vec<u8>) {
        if let Some(net) = &self.net {
            if which(net).put(bytes).wait().is_err() {
                self.counters.publish_errors += 1;
            }
        }
    }

    fn on_tick(&mut self, m: TickMsg) {
        let n = m.channels as usize;
        let x = &m.sample[..n];
        let clean = m.tick.fault.is_none();
        if let Ok(mut h) = self.history.lock() {
            h.push(x, clean);
        }
        let k = self.took_i % self.took.len();
        self.took[k] = m.took_us;
        self.took_i += 1;
        if m.tick.flags.has(PhaseFlags::FALLBACK) {
            self.fallback_ticks += 1;
        }
        // Raw samples to the batch (non-finite or out-of-range values stored as NaN).
        if self.batch_t.last().is_some_and(|t| m.tick.t_s <= *t) {
            self.flush_batch();
        }
        self.batch_t.push(m.tick.t_s);
        for v in x {
            if v.is_finite() && v.abs() <= exo_schemas::messages::MAX_SAMPLE_ABS {
                self.batch_x.push(*v);
            } else {
                if !v.is_nan() {
                    self.counters.samples_non_finite += 1;
                }
                self.batch_x.push(f32::NAN);
            }
        }
        if self.batch_t.len() >= self.cfg.batch_samples.max(1) {
            self.flush_batch();
        }
        let tk = m.tick;
        if self.cfg.publish_phase {
            let est = PhaseEstimate {
                fleet: self.cfg.fleet.clone(),
                device: self.cfg.device.clone(),
                session: self.session.clone(),
                t_s: tk.t_s.max(0.0),
                phase: (tk.phase.rem_euclid(1.0) as f32).min(0.999_999),
                phase_rate_hz: tk.rate_hz.clamp(0.0, 10.0) as f32,
                phase_rate_pct_per_sample: tk.rate_pct_per_sample.clamp(0.0, 100.0) as f32,
                g: tk.g,
                phase_other: (tk.phase_other.rem_euclid(1.0) as f32).min(0.999_999),
                terrain: tk.terrain,
                terrain_confidence: tk.terrain_p.clamp(0.0, 1.0),
                model_version: tk.model_version,
                flags: tk.flags,
            };
            match est.encode() {
                Ok(b) => self.publish(|n| &n.phase, b),
                Err(_) => self.counters.messages_invalid += 1,
            }
        }
        if tk.heel_strike {
            let ev = GaitEvent {
                fleet: self.cfg.fleet.clone(),
                device: self.cfg.device.clone(),
                session: self.session.clone(),
                t_s: tk.t_s.max(0.0),
                leg: Leg::Left,
                event: GaitEventKind::HeelStrike,
                stride_s: (tk.stride_s as f32).clamp(0.0, 60.0),
                terrain: tk.terrain,
                model_version: tk.model_version,
            };
            match ev.encode() {
                Ok(b) => self.publish(|n| &n.event, b),
                Err(_) => self.counters.messages_invalid += 1,
            }
        }
        self.last = Some(m);
    }

    fn on_target(&mut self, tk: Tick) {
        let usable = !tk.flags.has(PhaseFlags::WARMUP) && !tk.standing;
        let deg = |a: f64| (usable && a.is_finite()).then_some(a.clamp(-180.0, 180.0) as f32);
        let msg = JointTarget {
            fleet: self.cfg.fleet.clone(),
            device: self.cfg.device.clone(),
            session: self.session.clone(),
            t_s: (tk.t_s + 1.0 / self.rate_hz).max(0.0),
            phase_next: (tk.phase_next.rem_euclid(1.0) as f32).min(0.999_999),
            joints: [self.joints.names[0].into(), self.joints.names[1].into()],
            target_deg: [deg(tk.target_deg[0]), deg(tk.target_deg[1])],
            terrain: tk.terrain,
            template_versions: tk.template_versions,
            stride_predictor_version: tk.stride_predictor_version,
            flags: tk.flags,
        };
        match msg.encode() {
            Ok(b) => self.publish(|n| &n.target, b),
            Err(_) => self.counters.messages_invalid += 1,
        }
    }

    fn flush_batch(&mut self) {
        if self.batch_t.is_empty() {
            return;
        }
        let b = ImuBatch {
            fleet: self.cfg.fleet.clone(),
            device: self.cfg.device.clone(),
            session: self.session.clone(),
            seq: self.seq,
            sample_rate_hz: self.rate_hz as f32,
            layout: self.layout.into(),
            t_s: std::mem::take(&mut self.batch_t),
            samples: std::mem::take(&mut self.batch_x),
        };
        self.batch_t.reserve(self.cfg.batch_samples);
        self.batch_x
            .reserve(self.cfg.batch_samples * b.samples.len() / b.t_s.len().max(1));
        let bytes = match b.encode() {
            Ok(x) => x,
            Err(e) => {
                tracing::warn!(error = %e, seq = b.seq, "batch not encodable");
                self.counters.batches_invalid += 1;
                return;
            }
        };
        self.seq += 1;
        // Durable first, then published.
        if let Err(e) = self.spool.append(&b.session, b.seq, &bytes) {
            if !matches!(e, crate::spool::SpoolError::Full { .. }) {
                tracing::warn!(error = %e, "spool append failed");
                self.counters.spool_errors += 1;
            }
        }
        self.counters.batches_published += 1;
        self.publish(|n| &n.imu, bytes);
    }

    fn poll_net(&mut self) {
        if self.net.is_none() && Instant::now() >= self.next_net_try {
            match open_net(&self.cfg) {
                Ok(n) => {
                    tracing::info!(zid = %n.session.zid(), "zenoh session open");
                    self.net = Some(n);
                }
                Err(e) => {
                    self.counters.net_open_failures += 1;
                    tracing::warn!(error = %e, "zenoh unavailable; spooling");
                    self.next_net_try =
                        Instant::now() + Duration::from_secs_f64(self.cfg.zenoh.retry_s.max(0.1));
                }
            }
        }
        let Some(net) = &self.net else { return };
        let mut acks = Vec::new();
        while let Ok(Some(s)) = net.ack.try_recv() {
            acks.push(s.payload().to_bytes().into_owned());
        }
        let mut models = Vec::new();
        while let Ok(Some(s)) = net.model.try_recv() {
            models.push(s.payload().to_bytes().into_owned());
        }
        let mut templates = Vec::new();
        while let Ok(Some(s)) = net.template.try_recv() {
            templates.push(s.payload().to_bytes().into_owned());
        }
        for a in acks {
            match exo_schemas::Ack::decode(&a) {
                Ok(ack) if ack.fleet == self.cfg.fleet && ack.device == self.cfg.device => {
                    if let Err(e) = self.spool.ack(&ack.session, ack.seq) {
                        tracing::warn!(error = %e, "spool ack failed");
                        self.counters.spool_errors += 1;
                    }
                }
                Ok(_) => self.counters.acks_invalid += 1,
                Err(e) => {
                    tracing::warn!(error = %e, "malformed ack");
                    self.counters.acks_invalid += 1;
                }
            }
        }
        for m in models {
            let _ = self.jobs.send(Job::Model(m));
        }
        for t in templates {
            self.on_template(&t);
        }
        match self.spool.due(Instant::now()) {
            Ok(out) => {
                for o in out {
                    self.counters.batches_resent += 1;
                    self.publish(|n| &n.imu, o.payload);
                }
            }
            Err(e) => {
                tracing::warn!(error = %e, "spool read failed");
                self.counters.spool_errors += 1;
            }
        }
    }

    fn on_template(&mut self, bytes: &[u8]) {
        let _span = tracing::info_span!("template_update", bytes = bytes.len()).entered();
        let res = match self.key {
            None => Err(UpdateError::no_key()),
            Some(key) => {
                let tv = &self.template_versions;
                verify_template_update(
                    bytes,
                    &key,
                    &self.joints,
                    &self.cfg.device,
                    &self.cfg.template_limits,
                    |t, s| tv.get(&(t, s)).copied(),
                )
            }
        };
        match res {
            Ok((slot, t)) => {
                let version = t.version;
                match self.cmd.try_send(Command::Template(slot, Box::new(t))) {
                    Ok(()) => {
                        self.counter("update_template_accepted");
                        self.last_update = Some(UpdateOutcome {
                            what: "template".into(),
                            version,
                            accepted: true,
                            reason: "ok".into(),
                        });
                    }
                    Err(_) => self.counter("update_rejected_queue_full"),
                }
            }
            Err(e) => {
                tracing::warn!(error = %e, "template update rejected");
                self.counter(e.counter());
                self.last_update = Some(UpdateOutcome {
                    what: "template".into(),
                    version: 0,
                    accepted: false,
                    reason: e.to_string().chars().take(1000).collect(),
                });
            }
        }
    }

    fn on_event(&mut self, e: RtEvent) {
        match e {
            RtEvent::ModelSwapped { version } => {
                tracing::info!(version, "model swapped in");
                self.model_version = version;
            }
            RtEvent::ModelRefused { version } => {
                self.counter("update_rejected_contract");
                self.last_update = Some(UpdateOutcome {
                    what: "model".into(),
                    version,
                    accepted: false,
                    reason: "the loop refused the input shape".into(),
                });
            }
            RtEvent::RolledBack {
                bad,
                restored,
                invalid,
            } => {
                tracing::warn!(bad, restored, invalid, "model rolled back");
                self.counter("update_model_rolled_back");
                self.model_version = restored;
                self.last_update = Some(UpdateOutcome {
                    what: "model".into(),
                    version: bad,
                    accepted: false,
                    reason: format!(
                        "rolled back to version {restored}: {invalid} invalid outputs after the swap"
                    ),
                });
                let _ = self.jobs.send(Job::RolledBack);
            }
            RtEvent::TemplateInstalled {
                terrain,
                slot,
                version,
            } => {
                self.template_versions.insert((terrain, slot), version);
            }
            RtEvent::Retired(r) => drop(r),
        }
    }

    fn status(&mut self) -> Option<DeviceStatus> {
        let m = self.last?;
        let n = self.took_i.min(self.took.len());
        let mut took: Vec<f64> = self.took[..n].iter().map(|x| *x as f64).collect();
        let p50 = percentile(&mut took, 50.0);
        let p99 = percentile(&mut took, 99.0);
        let max = took.iter().cloned().fold(0.0, f64::max);
        let c = m.counters;
        let sc = self.spool.counters();
        let mut counters = BTreeMap::new();
        for (k, v) in [
            ("sample_non_finite", c.sample_non_finite),
            ("sample_saturated", c.sample_saturated),
            ("sample_stuck", c.sample_stuck),
            ("sample_gap", c.sample_gap),
            ("output_invalid", c.output_invalid),
            ("model_errors", c.model_errors),
            ("heel_strikes", c.heel_strikes),
            ("step_requests", c.step_requests),
            ("step_no_history", c.step_no_history),
            ("step_plans", c.step_plans),
            ("step_stale", c.step_stale),
            ("step_errors", self.step_errors.load(Ordering::Relaxed)),
            ("model_ticks", c.model_ticks),
            ("fallback_ticks", c.fallback_ticks),
            ("late_starts", m.late_starts),
            ("queue_full", m.queue_full),
            ("source_errors", m.source_errors),
            ("loop_alloc_ticks", m.alloc_ticks),
            ("batches_published", self.counters.batches_published),
            ("batches_resent", self.counters.batches_resent),
            ("batches_invalid", self.counters.batches_invalid),
            ("samples_stored_nan", self.counters.samples_non_finite),
            ("spool_errors", self.counters.spool_errors),
            ("spool_dropped_batches", sc.dropped_batches),
            ("spool_rejected_batches", sc.rejected_batches),
            ("spool_recovered", sc.recovered),
            ("spool_truncated_bytes", sc.truncated_bytes),
            ("spool_acked", sc.acked),
            ("publish_errors", self.counters.publish_errors),
            ("messages_invalid", self.counters.messages_invalid),
            ("acks_invalid", self.counters.acks_invalid),
            ("net_open_failures", self.counters.net_open_failures),
        ] {
            counters.insert(k.to_string(), v);
        }
        for (k, v) in &self.counters.updates {
            counters.insert(k.clone(), *v);
        }
        Some(DeviceStatus {
            fleet: self.cfg.fleet.clone(),
            device: self.cfg.device.clone(),
            session: self.session.clone(),
            t_s: m.tick.t_s.max(0.0),
            model_version: self.model_version,
            template_versions: self
                .template_versions
                .iter()
                .map(|((t, s), v)| (format!("{}/{}", t.code(), self.joints.names[*s]), *v))
                .collect(),
            tick_p50_us: p50 as f32,
            tick_p99_us: p99 as f32,
            tick_max_us: max as f32,
            deadline_misses: m.deadline_misses,
            ticks: c.ticks,
            spool_depth: self.spool.depth(),
            spool_bytes: self.spool.bytes(),
            fallback: m.tick.flags.has(PhaseFlags::FALLBACK),
            fallback_s: self.fallback_ticks as f64 / self.rate_hz,
            counters,
            last_update: self.last_update.clone(),
        })
    }

    fn publish_status(&mut self) {
        if let Some(s) = self.status() {
            match s.encode() {
                Ok(b) => self.publish(|n| &n.status, b),
                Err(_) => self.counters.messages_invalid += 1,
            }
        }
    }
}

/// Figures of a finished run.
#[derive(Debug, Clone, serde::Serialize)]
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
    pub fn stop(mut self) -> Result<AgentReport, AgentError> {
        self.stop.store(true, Ordering::Relaxed);
        let rt = self
            .rt
            .take()
            .ok_or_else(|| AgentError::Thread("already joined".into()))?
            .join()
            .map_err(|_| AgentError::Thread("rt panicked".into()))?;
        self.finish(rt)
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

fn io_loop(
    mut io: Io,
    out: Receiver<TickMsg>,
    targets: Receiver<Tick>,
    events: Receiver<RtEvent>,
    outcomes: Receiver<Outcome>,
    status: Arc<Mutex<Option<DeviceStatus>>>,
) -> (Option<DeviceStatus>, SpoolCounters) {
    let period = Duration::from_secs_f64(io.cfg.status_period_s.max(0.05));
    let mut ended = false;
    while !ended {
        match out.recv_timeout(Duration::from_millis(10)) {
            Ok(m) => {
                io.on_tick(m);
                for _ in 0..512 {
                    match out.try_recv() {
                        Ok(m) => io.on_tick(m),
                        Err(TryRecvError::Empty) => break,
                        Err(TryRecvError::Disconnected) => {
                            ended = true;
                            break;
                        }
                    }
                }
            }
            Err(RecvTimeoutError::Timeout) => {}
            Err(RecvTimeoutError::Disconnected) => ended = true,
        }
        while let Ok(t) = targets.try_recv() {
            io.on_target(t);
        }
        while let Ok(e) = events.try_recv() {
            io.on_event(e);
        }
        while let Ok(o) = outcomes.try_recv() {
            io.counter(o.counter);
            io.last_update = Some(o.outcome);
        }
        io.poll_net();
        if Instant::now() >= io.next_status {
            io.next_status = Instant::now() + period;
            io.publish_status();
            if let Ok(mut s) = status.lock() {
                *s = io.status();
            }
        }
    }
    // Flush: the last partial batch, a final status.
    io.flush_batch();
    while let Ok(e) = events.try_recv() {
        io.on_event(e);
    }
    while let Ok(o) = outcomes.try_recv() {
        io.counter(o.counter);
        io.last_update = Some(o.outcome);
    }
    io.poll_net();
    io.publish_status();
    let st = io.status();
    if let Ok(mut s) = status.lock() {
        *s = st.clone();
    }
    if let Err(e) = io.spool.sync() {
        tracing::warn!(error = %e, "spool sync failed");
    }
    if let Some(net) = io.net.take() {
        let _ = net.session.close().wait();
    }
    (st, io.spool.counters())
}
