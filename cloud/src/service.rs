//! `exo-cloud serve`: the Zenoh side of the service. Subscribers decode and check every
//! message and queue it to the single writer thread ([`Ingestor`]), which group-commits to the
//! WAL and publishes the `Ack`s; a query thread answers `exo/cloud/query/**`.
//!
//! # Queries over Zenoh
//! `get exo/cloud/query/<name>?fleet=F;device=D;session=S;format=json|csv|table` runs a
//! built-in query ([`crate::analytics::BUILTIN`]); `exo/cloud/query/sql` runs the SQL text in
//! the query payload; `exo/cloud/query/ingest` returns the ingest counters; `…/tables` the
//! table names. Replies are UTF-8 text in the requested format (JSON by default) or, with
//! `format=arrow`, an Arrow IPC stream; a failing query gets an error reply with the reason.

use crate::analytics::{self, Format, QueryParams, Tables};
use crate::ingest::{catch_panic, Counters, Incoming, IngestConfig, Ingestor};
use crate::store::{now_ms, Store};
use crate::CloudError;
use exo_schemas::keys::{self, parse_device_key, Stream};
use exo_schemas::messages::JsonMessage;
use exo_schemas::{DeviceStatus, GaitEvent, ImuBatch, PhaseEstimate, SchemaError};
use serde::{Deserialize, Serialize};
use std::path::PathBuf;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::mpsc::{Receiver, RecvTimeoutError, SyncSender, TrySendError};
use std::sync::Arc;
use std::time::{Duration, Instant};
use zenoh::Wait;

/// The cloud's configuration (`exo-cloud serve --config F`, JSON5).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct CloudConfig {
    /// The store folder.
    pub store: PathBuf,
    /// Zenoh.
    pub zenoh: exo_net::ZenohConfig,
    /// Device key prefixes this instance ingests, `exo/<fleet>/<device>` with wildcards
    /// (default `exo/*/*`: everything). Shards split the fleet by these.
    pub subscribe: Vec<String>,
    /// Ingest tuning.
    pub ingest: IngestConfig,
    /// Answer `exo/cloud/query/**`.
    pub queryable: bool,
    /// Seconds between two counter lines in the log (and `state/ingest-stats.json`).
    pub stats_period_s: f64,
    /// The fleet signing key (`fleet.key`): with it, a device whose heartbeat reports an older
    /// model than the registry deployed to it gets the deployed model again.
    pub signing_key: Option<PathBuf>,
    /// Least seconds between two re-pushes to one device.
    pub repush_interval_s: f64,
    /// The per-wearer fine-tuning worker (needs `signing_key`).
    pub finetune: crate::finetune::WorkerConfig,
    /// The fleet console (HTTP, loopback).
    pub console: crate::console::ConsoleConfig,
}

impl Default for CloudConfig {
    fn default() -> Self {
        CloudConfig {
            store: PathBuf::from("store"),
            zenoh: exo_net::ZenohConfig::default(),
            subscribe: vec!["exo/*/*".into()],
            ingest: IngestConfig::default(),
            queryable: true,
            stats_period_s: 10.0,
            signing_key: None,
            repush_interval_s: 60.0,
            finetune: Default::default(),
            console: Default::default(),
        }
    }
}

impl CloudConfig {
    /// Reads a JSON5 config file (unknown fields are errors naming the field).
    pub fn from_file(path: &std::path::Path) -> Result<CloudConfig, CloudError> {
        let text = std::fs::read_to_string(path).map_err(CloudError::io(path))?;
        let cfg: CloudConfig = json5::from_str(&text).map_err(|e| CloudError::Config {
            field: path.display().to_string(),
            reason: e.to_string(),
        })?;
        Ok(cfg)
    }

    /// Checks the values.
    pub fn validate(&self) -> Result<(), CloudError> {
        self.ingest.validate()?;
        if self.subscribe.is_empty() {
            return Err(CloudError::Config {
                field: "subscribe".into(),
                reason: "at least one key prefix".into(),
            });
        }
        for s in &self.subscribe {
            let parts: Vec<&str> = s.split('/').collect();
            if parts.len() != 3 || parts[0] != keys::ROOT || parts.iter().any(|p| p.is_empty()) {
                return Err(CloudError::Config {
                    field: "subscribe".into(),
                    reason: format!("`{s}` is not exo/<fleet>/<device> (wildcards allowed)"),
                });
            }
        }
        if self.finetune.enabled && self.signing_key.is_none() {
            return Err(CloudError::Config {
                field: "finetune.enabled".into(),
                reason: "the fine-tuning worker pushes signed models: set signing_key".into(),
            });
        }
        if self.finetune.enabled && cfg!(not(feature = "trainer")) {
            return Err(CloudError::Config {
                field: "finetune.enabled".into(),
                reason: "this build has no embedded Python (feature `trainer`)".into(),
            });
        }
        let p = &self.finetune.policy;
        if p.holdout.is_nan() || p.holdout <= 0.0 || p.holdout >= 1.0 {
            return Err(CloudError::Config {
                field: "finetune.policy.holdout".into(),
                reason: format!(
                    "{} is not a fraction in (0, 1): the held-out part decides deployment",
                    p.holdout
                ),
            });
        }
        if p.seconds.is_nan() || p.seconds <= 0.0 {
            return Err(CloudError::Config {
                field: "finetune.policy.seconds".into(),
                reason: format!("{} is not a positive training budget", p.seconds),
            });
        }
        if !crate::finetune::ADAPT.contains(&p.adapt.as_str()) {
            return Err(CloudError::Config {
                field: "finetune.policy.adapt".into(),
                reason: format!(
                    "{:?} is not one of {}",
                    p.adapt,
                    crate::finetune::ADAPT.join(", ")
                ),
            });
        }
        if !(0.0..0.5).contains(&p.label_gate) {
            return Err(CloudError::Config {
                field: "finetune.policy.label_gate".into(),
                reason: format!(
                    "{} is not a gait-cycle fraction in [0, 0.5) (0: off)",
                    p.label_gate
                ),
            });
        }
        if !(0.0..=1.0).contains(&p.wise) {
            return Err(CloudError::Config {
                field: "finetune.policy.wise".into(),
                reason: format!(
                    "{} is not the fraction of the fine-tune's change to keep, in [0, 1]",
                    p.wise
                ),
            });
        }
        self.console.validate()?;
        if self.stats_period_s.is_nan() || self.stats_period_s <= 0.0 {
            return Err(CloudError::Config {
                field: "stats_period_s".into(),
                reason: "must be positive".into(),
            });
        }
        Ok(())
    }
}

/// A running service.
pub struct Service {
    stop: Arc<AtomicBool>,
    writer: Option<std::thread::JoinHandle<Result<(), CloudError>>>,
    query: Option<std::thread::JoinHandle<()>>,
    reconciler: Option<std::thread::JoinHandle<()>>,
    worker: Option<std::thread::JoinHandle<()>>,
    session: zenoh::Session,
    counters: Arc<Counters>,
    subscribers: Vec<zenoh::pubsub::Subscriber<()>>,
    queryable: Option<zenoh::query::Queryable<()>>,
    console: Option<crate::console::Console>,
}

fn zerr(e: impl std::fmt::Display) -> CloudError {
    CloudError::Zenoh(e.to_string())
}

/// Decodes and checks one message published on `key`; counts what it rejects.
pub fn decode_message(key: &str, bytes: &[u8], counters: &Counters) -> Option<Incoming> {
    counters.received.fetch_add(1, Ordering::Relaxed);
    let Ok((fleet, device, stream)) = parse_device_key(key) else {
        counters.malformed.fetch_add(1, Ordering::Relaxed);
        return None;
    };
    let b = bytes.to_vec();
    let r: Result<Incoming, SchemaError> = match stream {
        Stream::Imu => ImuBatch::decode(bytes).map(|m| Incoming::Imu(Box::new(m), b)),
        Stream::Phase => PhaseEstimate::decode(bytes).map(|m| Incoming::Phase(Box::new(m), b)),
        Stream::Event => GaitEvent::decode(bytes).map(|m| Incoming::Event(Box::new(m), b)),
        Stream::Status => DeviceStatus::decode(bytes).map(|m| Incoming::Status(Box::new(m), b)),
        _ => return None,
    };
    match r {
        Ok(m) => {
            let (f, d, _) = m.session();
            if f != fleet || d != device {
                tracing::warn!(key, payload_device = %d, "ids differ from the key: rejected");
                counters.key_mismatch.fetch_add(1, Ordering::Relaxed);
                return None;
            }
            Some(m)
        }
        Err(SchemaError::Oversized { .. }) => {
            counters.oversized.fetch_add(1, Ordering::Relaxed);
            None
        }
        Err(e) => {
            tracing::debug!(key, error = %e, "malformed payload");
            counters.malformed.fetch_add(1, Ordering::Relaxed);
            None
        }
    }
}

impl Service {
    /// Opens the store (recovering the WAL), opens Zenoh, subscribes and starts serving.
    #[tracing::instrument(skip_all, fields(store = %cfg.store.display()))]
    pub fn start(cfg: CloudConfig) -> Result<Service, CloudError> {
        cfg.validate()?;
        let counters = Arc::new(Counters::default());
        let store = Store::open(&cfg.store)?;
        let mut ingestor = Ingestor::open(store.clone(), cfg.ingest.clone(), counters.clone())?;
        let session = cfg.zenoh.open()?;
        let (tx, rx) = std::sync::mpsc::sync_channel::<Incoming>(cfg.ingest.queue);
        let mut streams = vec![Stream::Imu];
        if cfg.ingest.phase {
            streams.push(Stream::Phase);
        }
        if cfg.ingest.events {
            streams.push(Stream::Event);
        }
        if cfg.ingest.status {
            streams.push(Stream::Status);
        }
        let mut subscribers = Vec::new();
        // Heartbeats also go to the reconciler (a thread of its own: it reads files and pushes).
        let (status_tx, status_rx) = std::sync::mpsc::sync_channel::<Box<DeviceStatus>>(4096);
        let reconciler = match &cfg.signing_key {
            Some(p) => {
                let key = exo_schemas::signing::files::read(p).map_err(|e| CloudError::Config {
                    field: "signing_key".into(),
                    reason: format!("{}: {e}", p.display()),
                })?;
                let mut rec = crate::rollout::Reconciler::new(
                    &store,
                    key,
                    Duration::from_secs_f64(cfg.repush_interval_s.max(0.0)),
                );
                let s = session.clone();
                let c = counters.clone();
                Some(
                    std::thread::Builder::new()
                        .name("rollout".into())
                        .spawn(move || {
                            for st in status_rx {
                                let _ = catch_panic("rollout", &c, || {
                                    if let Err(e) = rec.on_status(&s, &st.fleet, &st.device, st.model_version) {
                                        tracing::warn!(device = %st.device, error = %e, "re-push failed");
                                    }
                                    if let Err(e) = rec.on_templates(&s, &st.fleet, &st.device, &st.template_versions) {
                                        tracing::warn!(device = %st.device, error = %e, "template re-push failed");
                                    }
                                    Ok(())
                                });
                            }
                        })
                        .map_err(|e| CloudError::Thread(e.to_string()))?,
                )
            }
            None => None,
        };
        let status_tx = reconciler.as_ref().map(|_| status_tx);
        let beats = Arc::new(crate::console::Heartbeats::default());
        // The console's live view reads the same validated messages (and the planned targets,
        // which are not stored).
        let live = cfg
            .console
            .enabled
            .then(|| Arc::new(crate::live::LiveHub::default()));
        let admission = Arc::new(crate::ingest::Admission::new(&cfg.ingest));
        let online_s = cfg.console.online_s;
        for prefix in &cfg.subscribe {
            if let Some(hub) = &live {
                let hub = hub.clone();
                let sub = session
                    .declare_subscriber(format!("{prefix}/{}", Stream::Target.suffix()))
                    .callback(move |sample| {
                        let key = sample.key_expr().as_str();
                        let bytes = sample.payload().to_bytes();
                        match (
                            parse_device_key(key),
                            exo_schemas::JointTarget::decode(&bytes),
                        ) {
                            (Ok((f, d, _)), Ok(t)) if t.fleet == f && t.device == d => {
                                hub.on_target(&t)
                            }
                            _ => {
                                hub.refused.fetch_add(1, Ordering::Relaxed);
                            }
                        }
                    })
                    .wait()
                    .map_err(zerr)?;
                subscribers.push(sub);
            }
            for s in &streams {
                let key = format!("{prefix}/{}", s.suffix());
                let tx: SyncSender<Incoming> = tx.clone();
                let c = counters.clone();
                let stx = status_tx.clone();
                let hb = beats.clone();
                let adm = admission.clone();
                let lv = live.clone();
                let sub = session
                    .declare_subscriber(key.clone())
                    .callback(move |sample| {
                        if !adm.admit(sample.key_expr().as_str(), &c) {
                            return;
                        }
                        let bytes = sample.payload().to_bytes();
                        if let Some(m) = decode_message(sample.key_expr().as_str(), &bytes, &c) {
                            if let Some(hub) = &lv {
                                match &m {
                                    Incoming::Phase(p, _) => hub.on_phase(p),
                                    Incoming::Event(e, _) => hub.on_event(e),
                                    Incoming::Imu(b, _) => hub.on_imu(b),
                                    Incoming::Status(..) => {}
                                }
                            }
                            if let Incoming::Status(st, _) = &m {
                                hb.record(st, online_s);
                                if let Some(stx) = &stx {
                                    let _ = stx.try_send(st.clone());
                                }
                            }
                            if let Err(TrySendError::Full(_)) = tx.try_send(m) {
                                c.queue_full.fetch_add(1, Ordering::Relaxed);
                            }
                        }
                    })
                    .wait()
                    .map_err(zerr)?;
                subscribers.push(sub);
            }
        }
        drop(tx);
        drop(status_tx);
        // Devices waiting on acks from before a restart resume at once.
        for a in ingestor.all_acks() {
            put_ack(&session, &a);
        }
        let stop = Arc::new(AtomicBool::new(false));
        // The worker's registry tables are written by the ingestor's compactor thread.
        #[cfg(feature = "trainer")]
        let tables = ingestor.table_writer();
        let writer = {
            let stop = stop.clone();
            let session = session.clone();
            let counters = counters.clone();
            let cfg = cfg.clone();
            std::thread::Builder::new()
                .name("writer".into())
                .spawn(move || writer_loop(ingestor, rx, session, stop, counters, cfg))
                .map_err(|e| CloudError::Thread(e.to_string()))?
        };
        let (queryable, query) = if cfg.queryable {
            let (qtx, qrx) = std::sync::mpsc::sync_channel::<zenoh::query::Query>(64);
            let q = session
                .declare_queryable(keys::query_space())
                .callback(move |q| {
                    if let Err(TrySendError::Full(q)) = qtx.try_send(q) {
                        let _ = q.reply_err("busy: too many queries queued").wait();
                    }
                })
                .wait()
                .map_err(zerr)?;
            let root = cfg.store.clone();
            let c = counters.clone();
            let h = std::thread::Builder::new()
                .name("query".into())
                .spawn(move || query_loop(qrx, root, c))
                .map_err(|e| CloudError::Thread(e.to_string()))?;
            (Some(q), Some(h))
        } else {
            (None, None)
        };
        let console = if cfg.console.enabled {
            Some(crate::console::Console::start(
                &cfg.console,
                cfg.store.clone(),
                counters.clone(),
                beats,
                live.clone().unwrap_or_default(),
            )?)
        } else {
            None
        };
        #[cfg(feature = "trainer")]
        let worker = if cfg.finetune.enabled {
            let (st, s, stop, c) = (store.clone(), session.clone(), stop.clone(), cfg.clone());
            let counters = counters.clone();
            Some(
                std::thread::Builder::new()
                    .name("finetune".into())
                    .spawn(move || finetune_worker(st, s, stop, c, counters, tables))
                    .map_err(|e| CloudError::Thread(e.to_string()))?,
            )
        } else {
            None
        };
        #[cfg(not(feature = "trainer"))]
        let worker = None;
        tracing::info!(subscribe = ?cfg.subscribe, "serving");
        Ok(Service {
            worker,
            stop,
            writer: Some(writer),
            query,
            reconciler,
            session,
            counters,
            subscribers,
            queryable,
            console,
        })
    }

    /// The console's address, when it serves.
    pub fn console_addr(&self) -> Option<std::net::SocketAddr> {
        self.console.as_ref().map(|c| c.addr)
    }

    /// The ingest counters.
    pub fn counters(&self) -> &Arc<Counters> {
        &self.counters
    }

    /// Whether the writer is still running.
    pub fn is_running(&self) -> bool {
        self.writer.as_ref().is_some_and(|w| !w.is_finished())
    }

    /// Stops: unsubscribes, commits and compacts what is in the WAL, closes Zenoh.
    pub fn stop(mut self) -> Result<(), CloudError> {
        if let Some(c) = self.console.take() {
            c.stop();
        }
        self.subscribers.clear();
        self.queryable = None;
        self.stop.store(true, Ordering::SeqCst);
        let r = match self.writer.take() {
            Some(h) => h
                .join()
                .map_err(|_| CloudError::Thread("writer panicked".into()))?,
            None => Ok(()),
        };
        if let Some(h) = self.query.take() {
            let _ = h.join();
        }
        if let Some(h) = self.reconciler.take() {
            let _ = h.join();
        }
        if let Some(h) = self.worker.take() {
            let _ = h.join();
        }
        let _ = self.session.close().wait();
        r
    }
}

/// Every `period_s`: each labelled live wearer's templates are refitted against the fleet's,
/// and the wearer goes through the fine-tuning policy (from their deployed personal model, or
/// the fleet base); what is deployed is signed and pushed. The round itself is
/// [`crate::improve`]'s; this thread only schedules it.
#[cfg(feature = "trainer")]
fn finetune_worker(
    store: Store,
    session: zenoh::Session,
    stop: Arc<AtomicBool>,
    cfg: CloudConfig,
    counters: Arc<Counters>,
    tables: crate::ingest::TableWriter,
) {
    use crate::improve;
    let mut attempts = crate::finetune::Attempts::default();
    let w = &cfg.finetune;
    let key = match cfg
        .signing_key
        .as_deref()
        .map(exo_schemas::signing::files::read)
    {
        Some(Ok(k)) => k,
        other => {
            tracing::error!(?other, "fine-tuning worker: no signing key; not running");
            return;
        }
    };
    let push = crate::rollout::ZenohPush {
        session: &session,
        key: &key,
    };
    let venv = w
        .venv
        .clone()
        .or_else(|| std::env::var_os("EXO_VENV").map(PathBuf::from));
    let mut trainer: Option<crate::trainer::Trainer> = None;
    let mut next = Instant::now() + Duration::from_secs_f64(w.period_s.min(5.0));
    while !stop.load(Ordering::SeqCst) {
        if Instant::now() < next {
            std::thread::sleep(Duration::from_millis(100));
            continue;
        }
        next = Instant::now() + Duration::from_secs_f64(w.period_s.max(1.0));
        if trainer.is_none() {
            match crate::trainer::Trainer::start(venv.clone()) {
                Ok(t) => trainer = Some(t),
                Err(e) => {
                    tracing::error!(error = %e, "fine-tuning worker: Python did not start");
                    continue;
                }
            }
        }
        let t = trainer.as_ref().expect("started");
        let (Ok(state), Ok(labelled)) = (
            store.load_state(),
            crate::labels::relabel::LabelledSet::load(&store),
        ) else {
            continue;
        };
        let mut wearers: Vec<(String, String)> = state
            .sessions
            .iter()
            .filter(|m| m.source == "live" && labelled.contains(m))
            .map(|m| (m.fleet.clone(), m.device.clone()))
            .collect();
        wearers.sort();
        wearers.dedup();
        let reg = crate::rollout::Registry::routed(&store, tables.clone());
        // Each wearer's labelled samples, read once per round: the fleet templates come from
        // all of them, the refit and the fine-tune from each.
        let datas: Vec<((String, String), crate::wearer::WearerData)> = wearers
            .into_iter()
            .filter_map(|(f, d)| {
                let data = crate::wearer::wearer_data(&store, &f, &d).ok()?;
                Some(((f, d), data))
            })
            .collect();
        let all: Vec<&crate::wearer::WearerData> = datas.iter().map(|x| &x.1).collect();
        let priors = improve::fleet_priors(&all);
        let fleet_base = improve::fleet_base(w);
        for ((fleet, device), data) in &datas {
            let (fleet, device) = (fleet.as_str(), device.as_str());
            if let Err(e) = catch_panic("template refit", &counters, || {
                improve::refit_round(&reg, &push, fleet, device, data, &priors)
            }) {
                tracing::warn!(device, error = %e, "template refit failed");
            }
            if stop.load(Ordering::SeqCst) {
                break;
            }
            let personal = improve::personal_model(&reg, fleet, device);
            let Some((base, reference)) = improve::starting_point(personal, fleet_base.clone())
            else {
                tracing::warn!(
                    device,
                    "no base model to fine-tune from (set finetune.base_checkpoint)"
                );
                continue;
            };
            match catch_panic("fine-tune", &counters, || {
                improve::finetune_round(
                    &reg,
                    t,
                    &push,
                    fleet,
                    device,
                    data,
                    &base,
                    reference.as_ref(),
                    &w.anchor,
                    &w.policy,
                    &mut attempts,
                )
            }) {
                Ok(Ok(r)) => {
                    tracing::info!(device, version = r.version, decision = %r.decision, reason = %r.reason, "fine-tune")
                }
                Ok(Err(improve::Skip::TooFewStrides { new, .. })) => {
                    tracing::info!(device, new, "too few new labelled strides to fine-tune")
                }
                Ok(Err(improve::Skip::TooRecent)) => {}
                Err(e) => tracing::warn!(device, error = %e, "fine-tune round failed"),
            }
        }
    }
}

fn put_ack(session: &zenoh::Session, a: &exo_schemas::Ack) {
    if let (Ok(key), Ok(bytes)) = (
        keys::device_key(&a.fleet, &a.device, Stream::Ack),
        a.encode(),
    ) {
        if let Err(e) = session.put(key, bytes).wait() {
            tracing::warn!(error = %e, "ack not published");
        }
    }
}

fn writer_loop(
    mut ing: Ingestor,
    rx: Receiver<Incoming>,
    session: zenoh::Session,
    stop: Arc<AtomicBool>,
    counters: Arc<Counters>,
    cfg: CloudConfig,
) -> Result<(), CloudError> {
    let mut last_stats = Instant::now();
    let stats_path = cfg.store.join("state").join("ingest-stats.json");
    let handle = |ing: &mut Ingestor, m: Incoming| {
        if let Err(e) = ing.accept(m, now_ms()) {
            tracing::error!(error = %e, "WAL append failed; not acknowledged");
        }
    };
    while !stop.load(Ordering::SeqCst) {
        match rx.recv_timeout(Duration::from_millis(50)) {
            Ok(m) => {
                handle(&mut ing, m);
                for _ in 1..cfg.ingest.max_group {
                    match rx.try_recv() {
                        Ok(m) => handle(&mut ing, m),
                        Err(_) => break,
                    }
                }
                match ing.commit() {
                    Ok(acks) => {
                        for a in &acks {
                            put_ack(&session, a);
                        }
                    }
                    Err(e) => {
                        tracing::error!(error = %e, "WAL sync failed; group not acknowledged")
                    }
                }
            }
            Err(RecvTimeoutError::Timeout) => {}
            Err(RecvTimeoutError::Disconnected) => break,
        }
        if let Err(e) = ing.maybe_roll() {
            tracing::error!(error = %e, "WAL roll failed");
        }
        if last_stats.elapsed().as_secs_f64() >= cfg.stats_period_s {
            last_stats = Instant::now();
            let snap = counters.snapshot();
            tracing::info!(counters = ?snap, sessions = ing.sessions().len(), "ingest");
            let text = serde_json::to_vec_pretty(&serde_json::json!({
                "t_ms": now_ms(),
                "sessions": ing.sessions().len(),
                "pending_compactions": ing.pending_compactions(),
                "counters": snap,
            }))
            .unwrap_or_default();
            let _ = crate::store::write_atomic(&stats_path, &text);
        }
    }
    // Drain what is queued, then make it durable and compact it.
    while let Ok(m) = rx.try_recv() {
        handle(&mut ing, m);
    }
    if let Ok(acks) = ing.commit() {
        for a in &acks {
            put_ack(&session, a);
        }
    }
    ing.close()
}

fn query_loop(rx: Receiver<zenoh::query::Query>, root: PathBuf, counters: Arc<Counters>) {
    for q in rx {
        let key = q.key_expr().as_str().to_string();
        let name = key.rsplit('/').next().unwrap_or_default().to_string();
        let params = q.parameters();
        let arrow = params.get("format") == Some("arrow");
        let format = match params.get("format") {
            None | Some("json") | Some("arrow") => Format::Json,
            Some("csv") => Format::Csv,
            Some("table") => Format::Table,
            Some("markdown") => Format::Markdown,
            Some(other) => {
                let _ = q
                    .reply_err(format!(
                        "unknown format `{other}` (json, csv, table, arrow)"
                    ))
                    .wait();
                continue;
            }
        };
        let render = |df: polars::prelude::DataFrame| -> Result<Vec<u8>, CloudError> {
            if arrow {
                analytics::to_arrow_ipc(&df)
            } else {
                Ok(analytics::render(&df, format).into_bytes())
            }
        };
        let p = QueryParams {
            fleet: params.get("fleet").map(String::from),
            device: params.get("device").map(String::from),
            session: params.get("session").map(String::from),
        };
        // A panic inside a query (a bug, or the query engine's) fails that query only.
        let result = catch_panic("query", &counters, || match name.as_str() {
            "ingest" => serde_json::to_vec_pretty(&counters.snapshot())
                .map_err(|e| CloudError::query("ingest", e)),
            "tables" => {
                Tables::open(&root).map(|t| serde_json::to_vec(&t.names()).unwrap_or_default())
            }
            "sql" => {
                let sql = q
                    .payload()
                    .map(|p| String::from_utf8_lossy(&p.to_bytes()).to_string())
                    .unwrap_or_default();
                Tables::open(&root)
                    .and_then(|t| t.sql(&sql))
                    .and_then(render)
            }
            _ => Tables::open(&root)
                .and_then(|t| t.builtin(&name, &p))
                .and_then(render),
        });
        let r = match result {
            Ok(text) => q.reply(q.key_expr().clone(), text).wait(),
            Err(e) => q.reply_err(e.to_string()).wait(),
        };
        if let Err(e) = r {
            tracing::warn!(error = %e, "query reply failed");
        }
    }
}
