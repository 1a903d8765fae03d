//! The loop thread (pacing, swaps, deadlines, rollback), its messages and the step-wise
//! planner thread it talks to.

use super::*;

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
    pub(super) tx: SyncSender<Tick>,
    pub(super) dropped: u64,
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

pub(super) struct RtParts {
    pub(super) source: Box<dyn SampleSource>,
    pub(super) core: LoopCore,
    pub(super) actuator: Box<dyn Actuator>,
    pub(super) out: SyncSender<TickMsg>,
    pub(super) cmd: Receiver<Command>,
    pub(super) ev: SyncSender<RtEvent>,
    pub(super) stop: Arc<AtomicBool>,
    pub(super) speed: f64,
    pub(super) duration_s: Option<f64>,
    pub(super) deadline: Duration,
    pub(super) canary: CanaryConfig,
    pub(super) rt_priority: Option<i32>,
    pub(super) lock_memory: bool,
    pub(super) step: Option<StepChannels>,
}

/// The loop's side of the step-wise planner thread: requests out, predicted strides back
/// (bounded queues of plain values: no allocation, never a wait).
pub(super) struct StepChannels {
    pub(super) requests: SyncSender<StepRequest>,
    pub(super) plans: Receiver<StepPlan>,
}

/// The planner thread: runs the step-wise predictor on each request and hands the curve back.
/// Ends when the loop drops its request sender.
pub(super) fn planner_loop(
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
#[derive(Debug, Clone, Copy, Default, serde::Serialize, serde::Deserialize)]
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

pub(super) fn rt_loop(mut p: RtParts) -> RtSummary {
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
