//! The per-sample work of the real-time loop, without threads or I/O: checks, window, model,
//! fallback, gait events and the trajectory planner. [`LoopCore::tick`] allocates nothing
//! itself; the only allocations of a tick are tract's own intermediate tensors inside the model
//! run, which [`crate::rtalloc`] serves from the loop thread's own free lists after the first
//! ticks (no call into the system allocator).

use crate::checks::{check_output, CheckConfig, SampleChecker, SampleFault};
use crate::engine::model::PhaseModel;
use crate::stepwise::{EventRule, StepPlan, StepRequest, StrideHistory};
use crate::tbe::{GaitEventRule, TimeBased};
use crate::window::RingWindow;
use exo_schemas::{PhaseFlags, SensorLayout, Terrain, TrajectoryTemplate};

/// Settings of the loop core.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct CoreConfig {
    /// Input and output checks.
    pub checks: CheckConfig,
    /// Refractory period of the gait-event rule, s.
    pub refractory_s: f64,
    /// Phase of the time-based detector's event (the hip/thigh flexion peak) before the loop
    /// has calibrated it against the model.
    pub fallback_event_phase: f64,
    /// Phase offset of the other leg, cycles.
    pub other_leg_offset: f64,
    /// Minimum terrain probability to switch templates.
    pub terrain_min_p: f32,
    /// Longest look-back, in samples, of a model that may replace the running one between two
    /// ticks (an update to another window length): the window keeps this many samples (at
    /// least the running model's), so a longer model reads its full window at once. 400 = 4 s
    /// at 100 Hz, 16 kB for 10 channels.
    pub max_window: usize,
}

impl Default for CoreConfig {
    fn default() -> Self {
        CoreConfig {
            checks: CheckConfig::default(),
            refractory_s: 0.5,
            fallback_event_phase: 0.5,
            other_leg_offset: 0.5,
            terrain_min_p: 0.5,
            max_window: 400,
        }
    }
}

/// The joints a layout drives and the channels that measure them.
#[derive(Debug, Clone, Copy)]
pub struct Joints {
    /// Joint names (`hip_l`/`hip_r` or `thigh_l`/`thigh_r`), reference leg first.
    pub names: [&'static str; 2],
    /// Their angle channels in the layout.
    pub channels: [usize; 2],
}

impl Joints {
    /// The joints a layout declares (`SensorLayout::joints`); a channel the layout lacks reads
    /// channel 0 (a generic benchmark layout).
    pub fn of(layout: &SensorLayout) -> Joints {
        let idx = |n: &str| layout.index_of(n).unwrap_or(0);
        Joints {
            names: layout.joints.map(|j| j.name),
            channels: layout.joints.map(|j| idx(j.channel)),
        }
    }
}

/// What one tick produced (plain data, no heap).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Tick {
    /// Sample time, s.
    pub t_s: f64,
    /// Reference-leg phase in [0, 1).
    pub phase: f64,
    /// Phase rate, strides per second.
    pub rate_hz: f64,
    /// Phase rate, % of the cycle per sample.
    pub rate_pct_per_sample: f64,
    /// The model's raw G (zeros in fallback).
    pub g: [f32; 3],
    /// The other leg's phase.
    pub phase_other: f64,
    /// Current terrain (from the model's head, else the last known).
    pub terrain: Option<Terrain>,
    /// Its probability.
    pub terrain_p: f32,
    /// [`PhaseFlags`] bits.
    pub flags: PhaseFlags,
    /// Version of the model in use (0: none).
    pub model_version: u64,
    /// A reference-leg heel strike at this sample.
    pub heel_strike: bool,
    /// Duration of the stride the heel strike closes, s (0 if none).
    pub stride_s: f64,
    /// The wearer stands (the model's rate is below the walking range).
    pub standing: bool,
    /// Planned joint angles θ(φ_{n+1}) for the two joints, degrees (NaN without a template).
    pub target_deg: [f64; 2],
    /// Predicted reference-leg phase φ_{n+1}.
    pub phase_next: f64,
    /// Versions of the templates planned from (0: none, or the step-wise planner's curve).
    pub template_versions: [u64; 2],
    /// Version of the step-wise predictor whose curve was planned from (0: the templates).
    pub stride_predictor_version: u64,
    /// The input fault of this sample, if any.
    pub fault: Option<SampleFault>,
}

/// Counters of the loop.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
pub struct Counters {
    /// Ticks.
    pub ticks: u64,
    /// Ticks estimated by the model.
    pub model_ticks: u64,
    /// Ticks in time-based fallback.
    pub fallback_ticks: u64,
    /// Samples rejected: NaN/Inf.
    pub sample_non_finite: u64,
    /// Samples rejected: saturation.
    pub sample_saturated: u64,
    /// Samples rejected: stuck channel.
    pub sample_stuck: u64,
    /// Time gaps.
    pub sample_gap: u64,
    /// Model outputs rejected.
    pub output_invalid: u64,
    /// Model run errors.
    pub model_errors: u64,
    /// Heel strikes.
    pub heel_strikes: u64,
    /// Step-wise planner: events (either leg) with a usable stride history, handed to the
    /// predictor.
    pub step_requests: u64,
    /// Step-wise planner: events without one (after a gap, a stop, irregular strides): the
    /// planner falls back to the templates until the next request is answered.
    pub step_no_history: u64,
    /// Step-wise planner: predicted strides installed.
    pub step_plans: u64,
    /// Step-wise planner: predictions that arrived after a newer event had superseded them.
    pub step_stale: u64,
}

/// Templates per terrain for the two joints.
#[derive(Debug, Clone, Default)]
pub struct TemplateSet {
    by_terrain: [[Option<Box<TrajectoryTemplate>>; 2]; 6],
}

impl TemplateSet {
    /// Installs `t` for joint slot `joint` (0 reference, 1 other); returns the previous one.
    pub fn set(&mut self, joint: usize, t: TrajectoryTemplate) -> Option<Box<TrajectoryTemplate>> {
        self.install(joint, Box::new(t))
    }

    /// Installs a boxed template without allocating (the real-time loop's path); returns the
    /// previous one, to be dropped off the loop thread.
    pub fn install(
        &mut self,
        joint: usize,
        t: Box<TrajectoryTemplate>,
    ) -> Option<Box<TrajectoryTemplate>> {
        let slot = &mut self.by_terrain[t.terrain.index()][joint.min(1)];
        slot.replace(t)
    }

    /// Version of the installed template of `terrain` (exactly, no fallback) for `joint`.
    pub fn version_of(&self, terrain: Terrain, joint: usize) -> Option<u64> {
        self.by_terrain[terrain.index()][joint.min(1)]
            .as_ref()
            .map(|t| t.version)
    }

    /// The template of `terrain` for `joint`, falling back to level walking.
    pub fn get(&self, terrain: Terrain, joint: usize) -> Option<&TrajectoryTemplate> {
        self.by_terrain[terrain.index()][joint]
            .as_deref()
            .or(self.by_terrain[Terrain::LW.index()][joint].as_deref())
    }

    /// Versions of the installed templates, per terrain and joint.
    pub fn versions(&self) -> impl Iterator<Item = (Terrain, usize, u64)> + '_ {
        Terrain::ALL.iter().flat_map(move |t| {
            (0..2).filter_map(move |j| {
                self.by_terrain[t.index()][j]
                    .as_ref()
                    .map(|x| (*t, j, x.version))
            })
        })
    }
}

/// The loop's state.
pub struct LoopCore {
    cfg: CoreConfig,
    rate_hz: f64,
    joints: Joints,
    checker: SampleChecker,
    window: RingWindow,
    model: Option<Box<PhaseModel>>,
    tbe: TimeBased,
    rule: GaitEventRule,
    templates: TemplateSet,
    since_fault: usize,
    terrain: Option<Terrain>,
    terrain_p: f32,
    last_hs: Option<f64>,
    last: Option<(f64, f64, f64)>,
    calib: (f64, f64),
    counters: Counters,
    stepwise: Option<Box<Stepwise>>,
}

/// The step-wise planner's state inside the loop: the stride history, the curve planned from,
/// and the event whose prediction is awaited.
#[derive(Debug)]
struct Stepwise {
    history: StrideHistory,
    current: Option<StepPlan>,
    awaited: Option<f64>,
}

impl LoopCore {
    /// A core for `layout` at `rate_hz` with window length `window` (the model's L when a
    /// model is given).
    pub fn new(
        layout: &SensorLayout,
        rate_hz: f64,
        window: usize,
        cfg: CoreConfig,
        model: Option<PhaseModel>,
        templates: TemplateSet,
    ) -> LoopCore {
        let window = model.as_ref().map(|m| m.window()).unwrap_or(window);
        LoopCore {
            checker: SampleChecker::new(layout, rate_hz, cfg.checks),
            window: RingWindow::with_capacity(layout.n_channels(), window, cfg.max_window),
            tbe: TimeBased::new(cfg.fallback_event_phase),
            rule: GaitEventRule::new(cfg.refractory_s),
            joints: Joints::of(layout),
            rate_hz,
            model: model.map(Box::new),
            templates,
            since_fault: usize::MAX,
            terrain: None,
            terrain_p: 0.0,
            last_hs: None,
            last: None,
            calib: (0.0, 0.0),
            counters: Counters::default(),
            stepwise: None,
            cfg,
        }
    }

    /// Turns the step-wise planner on for a predictor reading `k` strides cut by `rule`
    /// (allocates once, here). From then on every event of either leg with a usable history
    /// leaves a [`StepRequest`] ([`LoopCore::take_step_request`]); the loop plans from the
    /// templates until a [`StepPlan`] is installed ([`LoopCore::install_step_plan`]), then from
    /// that curve until a newer one replaces it or an event finds no usable history.
    pub fn enable_stepwise(&mut self, k: usize, rule: EventRule) {
        self.stepwise = Some(Box::new(Stepwise {
            history: StrideHistory::new(k, rule),
            current: None,
            awaited: None,
        }));
    }

    /// Turns the step-wise planner off (the templates plan again).
    pub fn disable_stepwise(&mut self) {
        self.stepwise = None;
    }

    /// The request left by this tick's event, once (None without the step-wise planner).
    pub fn take_step_request(&mut self) -> Option<&StepRequest> {
        self.stepwise.as_mut()?.history.take_request()
    }

    /// Installs the predictor's answer if it answers the latest request (a stale answer is
    /// counted and dropped); returns whether it was installed. Copies, no allocation.
    pub fn install_step_plan(&mut self, plan: &StepPlan) -> bool {
        let Some(sw) = self.stepwise.as_mut() else {
            return false;
        };
        if sw.awaited == Some(plan.t_s) {
            sw.current = Some(*plan);
            sw.awaited = None;
            self.counters.step_plans += 1;
            true
        } else {
            self.counters.step_stale += 1;
            false
        }
    }

    /// The counters so far.
    pub fn counters(&self) -> Counters {
        self.counters
    }

    /// The model in use.
    pub fn model(&self) -> Option<&PhaseModel> {
        self.model.as_deref()
    }

    /// The installed templates.
    pub fn templates(&self) -> &TemplateSet {
        &self.templates
    }

    /// The window (for canary checks of a candidate model).
    pub fn window(&self) -> &RingWindow {
        &self.window
    }

    /// The event phase the fallback currently uses.
    pub fn fallback_event_phase(&self) -> f64 {
        self.tbe.event_phase
    }

    /// Replaces the model between two ticks without allocating; returns the previous one (for
    /// rollback, and to be dropped off the loop thread). A model of another window length up
    /// to the window's capacity ([`CoreConfig::max_window`]) reads the samples kept, so it
    /// runs on the next tick when that many were pushed; a model of other channels or a
    /// longer window is handed back as `Err`.
    pub fn swap_model(
        &mut self,
        m: Box<PhaseModel>,
    ) -> Result<Option<Box<PhaseModel>>, Box<PhaseModel>> {
        if m.channels() != self.window.channels() || !self.window.set_len(m.window()) {
            return Err(m);
        }
        Ok(self.model.replace(m))
    }

    /// Removes the model (the loop continues on the time-based fallback).
    pub fn take_model(&mut self) -> Option<Box<PhaseModel>> {
        self.model.take()
    }

    /// Installs a template; returns the previous one of that terrain and joint.
    pub fn set_template(
        &mut self,
        joint: usize,
        t: Box<TrajectoryTemplate>,
    ) -> Option<Box<TrajectoryTemplate>> {
        self.templates.install(joint, t)
    }

    /// The joints the planner drives.
    pub fn joints(&self) -> Joints {
        self.joints
    }

    /// Processes one sample at time `t`.
    pub fn tick(&mut self, t: f64, x: &[f32]) -> Tick {
        self.counters.ticks += 1;
        let dt = 1.0 / self.rate_hz;
        let mut flags = 0u32;
        let fault = self.checker.check(t, x);
        if let Some(f) = fault {
            match f {
                SampleFault::NonFinite(_) => self.counters.sample_non_finite += 1,
                SampleFault::Saturated(_) => self.counters.sample_saturated += 1,
                SampleFault::Stuck(_) => self.counters.sample_stuck += 1,
                SampleFault::Gap => {
                    self.counters.sample_gap += 1;
                    self.window.clear();
                    self.rule.reset();
                    if let Some(sw) = self.stepwise.as_mut() {
                        sw.history.reset();
                        sw.current = None;
                        sw.awaited = None;
                    }
                }
            }
            self.since_fault = 0;
        } else {
            self.since_fault = self.since_fault.saturating_add(1);
        }
        self.window.push(x);
        if let Some(m) = self.model.as_mut() {
            m.observe(&self.window); // the streaming embedding's new columns
        }
        // The fallback always runs, so that it is ready the moment the model is not.
        let angle = x[self.joints.channels[0]] as f64;
        let peak = self.tbe.push(t, angle);

        let mut out: Option<(f64, f64, [f32; 3], bool)> = None;
        let window_clean = self.since_fault >= self.window.len();
        if !self.window.is_full() {
            flags |= PhaseFlags::WARMUP;
        } else if !window_clean {
            flags |= PhaseFlags::INPUT_INVALID;
        } else if let Some(m) = self.model.as_mut() {
            match m.infer(&self.window) {
                Ok(o) => {
                    let rate_hz = o.rate_pct_per_sample / 100.0 * self.rate_hz;
                    match check_output(&self.cfg.checks, o.g, o.pair_norm, rate_hz) {
                        Ok(standing) => {
                            if let Some((tr, p)) = o.terrain {
                                if p >= self.cfg.terrain_min_p {
                                    self.terrain = Some(tr);
                                    self.terrain_p = p;
                                }
                            }
                            out = Some((o.phase, rate_hz, o.g, standing));
                        }
                        Err(_) => {
                            self.counters.output_invalid += 1;
                            flags |= PhaseFlags::OUTPUT_INVALID;
                        }
                    }
                }
                Err(_) => {
                    self.counters.model_errors += 1;
                    flags |= PhaseFlags::OUTPUT_INVALID;
                }
            }
        }
        let model_version = self
            .model
            .as_ref()
            .map(|m| m.manifest().version)
            .unwrap_or(0);
        let (phase, rate_hz, g, standing) = match out {
            Some(v) => {
                self.counters.model_ticks += 1;
                // Calibrate the fallback's event phase against the model at each detected peak.
                if let (Some(tp), false) = (peak, v.3) {
                    let ph = (v.0 - (t - tp) * v.1).rem_euclid(1.0) * std::f64::consts::TAU;
                    self.calib = (0.9 * self.calib.0 + ph.cos(), 0.9 * self.calib.1 + ph.sin());
                    self.tbe.event_phase =
                        (self.calib.1.atan2(self.calib.0) / std::f64::consts::TAU).rem_euclid(1.0);
                }
                v
            }
            None => {
                self.counters.fallback_ticks += 1;
                flags |= PhaseFlags::FALLBACK;
                let e = self.tbe.estimate(t);
                if e.valid {
                    (e.phase, e.rate_hz, [0.0; 3], false)
                } else {
                    // No stride yet: hold the last estimate, advanced at its rate.
                    match self.last {
                        Some((lt, lp, lr)) if t - lt < 2.0 => {
                            ((lp + (t - lt) * lr).rem_euclid(1.0), lr, [0.0; 3], false)
                        }
                        _ => (0.0, 0.0, [0.0; 3], true),
                    }
                }
            }
        };
        self.last = Some((t, phase, rate_hz));
        let heel_strike = !standing && self.rule.push(t, phase);
        let mut stride_s = 0.0;
        if heel_strike {
            self.counters.heel_strikes += 1;
            if let Some(prev) = self.last_hs {
                stride_s = t - prev;
            }
            self.last_hs = Some(t);
        }
        let phase_other = (phase + self.cfg.other_leg_offset).rem_euclid(1.0);
        let next = phase + rate_hz * dt;
        let terrain = if standing {
            Some(Terrain::ST)
        } else {
            self.terrain
        };
        let mut stepwise_plan = None;
        if let Some(sw) = self.stepwise.as_mut() {
            let j = self.joints.channels;
            let ang = [(x[j[0]] as f64).to_degrees(), (x[j[1]] as f64).to_degrees()];
            let events = sw.history.push(t, phase, ang);
            if events.iter().any(|e| *e) {
                // A pending request replaces the awaited one; an event without a usable
                // history returns the plan to the templates.
                if sw.history.has_request() {
                    sw.awaited = Some(t);
                    self.counters.step_requests += 1;
                } else {
                    sw.current = None;
                    sw.awaited = None;
                    self.counters.step_no_history += 1;
                }
            }
            if standing {
                sw.current = None;
            }
            stepwise_plan = sw.current.as_ref();
        }
        let plan_t = terrain.unwrap_or(Terrain::LW);
        let target = |j: usize, ph: f64| {
            self.templates
                .get(plan_t, j)
                .map(|tpl| (tpl.angle_at(ph), tpl.version))
                .unwrap_or((f64::NAN, 0))
        };
        let (target_deg, v0, v1, stride_predictor_version) = match stepwise_plan {
            // A predicted stride holds both joints against the reference leg's phase.
            Some(p) => ([p.angle_at(0, next), p.angle_at(1, next)], 0, 0, p.version),
            None => {
                let (a0, v0) = target(0, next);
                let (a1, v1) = target(1, next + self.cfg.other_leg_offset);
                ([a0, a1], v0, v1, 0)
            }
        };
        Tick {
            t_s: t,
            phase,
            rate_hz,
            rate_pct_per_sample: 100.0 * rate_hz / self.rate_hz,
            g,
            phase_other,
            terrain,
            terrain_p: if standing { 1.0 } else { self.terrain_p },
            flags: PhaseFlags(flags),
            model_version,
            heel_strike,
            stride_s,
            standing,
            target_deg,
            phase_next: next.rem_euclid(1.0),
            template_versions: [v0, v1],
            stride_predictor_version,
            fault,
        }
    }
}
