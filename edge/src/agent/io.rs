//! The I/O thread: batches, the outbox, acks, publishing, heartbeats, templates, the Zenoh
//! session.

use super::*;
use exo_schemas::messages::status::PlanQuality;

pub(super) struct Net {
    pub(super) session: zenoh::Session,
    pub(super) imu: zenoh::pubsub::Publisher<'static>,
    pub(super) phase: zenoh::pubsub::Publisher<'static>,
    pub(super) event: zenoh::pubsub::Publisher<'static>,
    pub(super) target: zenoh::pubsub::Publisher<'static>,
    pub(super) status: zenoh::pubsub::Publisher<'static>,
    pub(super) _alive: zenoh::liveliness::LivelinessToken,
    pub(super) ack:
        zenoh::pubsub::Subscriber<zenoh::handlers::FifoChannelHandler<zenoh::sample::Sample>>,
    pub(super) model:
        zenoh::pubsub::Subscriber<zenoh::handlers::FifoChannelHandler<zenoh::sample::Sample>>,
    pub(super) template:
        zenoh::pubsub::Subscriber<zenoh::handlers::FifoChannelHandler<zenoh::sample::Sample>>,
}

pub(super) fn open_net(cfg: &AgentConfig) -> Result<Net, String> {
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

pub(super) struct Io {
    pub(super) cfg: AgentConfig,
    pub(super) session: String,
    pub(super) layout: &'static str,
    pub(super) rate_hz: f64,
    pub(super) joints: Joints,
    pub(super) key: Option<VerifyingKey>,
    pub(super) net: Option<Net>,
    pub(super) next_net_try: Instant,
    pub(super) spool: Spool,
    pub(super) seq: u64,
    pub(super) batch_t: Vec<f64>,
    pub(super) batch_x: Vec<f32>,
    pub(super) history: Arc<Mutex<History>>,
    pub(super) took: Vec<f32>,
    pub(super) took_i: usize,
    pub(super) last: Option<TickMsg>,
    pub(super) fallback_ticks: u64,
    pub(super) model_version: u64,
    pub(super) template_versions: BTreeMap<(Terrain, usize), u64>,
    pub(super) last_update: Option<UpdateOutcome>,
    pub(super) counters: IoCounters,
    pub(super) next_status: Instant,
    pub(super) cmd: SyncSender<Command>,
    pub(super) jobs: mpsc::Sender<Job>,
    pub(super) step_errors: Arc<AtomicU64>,
    /// The last walking tick's targets (for the next sample) and whether the step-wise
    /// predictor planned them.
    pub(super) plan_prev: Option<([f64; 2], bool)>,
    /// Σ (planned − measured)² and joint samples, [templates, stepwise].
    pub(super) plan_acc: [(f64, u64); 2],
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

    /// Scores the previous tick's plan against this sample's joint angles, and keeps this
    /// tick's plan for the next one.
    fn score_plan(&mut self, tk: &Tick, x: &[f32]) {
        if let Some((target, stepwise)) = self.plan_prev.take() {
            let ch = self.joints.channels;
            for (j, t) in target.iter().enumerate() {
                let meas = x.get(ch[j]).map(|v| (*v as f64).to_degrees());
                if let Some(m) = meas.filter(|m| m.is_finite() && t.is_finite()) {
                    let acc = &mut self.plan_acc[stepwise as usize];
                    acc.0 += (t - m).powi(2);
                    acc.1 += 1;
                }
            }
        }
        let walking = !tk.standing
            && tk.fault.is_none()
            && !tk.flags.has(PhaseFlags::WARMUP)
            && tk.target_deg.iter().all(|a| a.is_finite());
        self.plan_prev = walking.then_some((tk.target_deg, tk.stride_predictor_version > 0));
    }

    fn on_tick(&mut self, m: TickMsg) {
        let n = m.channels as usize;
        let x = &m.sample[..n];
        self.score_plan(&m.tick, x);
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
            if v.is_finite() && v.abs() <= exo_schemas::messages::imu::MAX_SAMPLE_ABS {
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
            ("spool_failed_appends", sc.failed_appends),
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
            planned_vs_measured: ["templates", "stepwise"]
                .iter()
                .zip(self.plan_acc)
                .filter(|(_, (_, n))| *n > 0)
                .map(|(k, (se, n))| {
                    let q = PlanQuality {
                        rmse_deg: ((se / n as f64).sqrt() as f32).min(360.0),
                        samples: n,
                    };
                    (k.to_string(), q)
                })
                .collect(),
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

pub(super) fn io_loop(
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
