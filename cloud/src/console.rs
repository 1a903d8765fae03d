//! The fleet console: an HTTP server started with the service (`exo-cloud serve --http ADDR`,
//! the `console` section of the config) for the people who run the fleet and for their
//! monitoring.
//!
//! - `/`: the fleet overview page (every asset embedded in the binary; it polls the JSON below);
//! - `/api/devices`: every device heard from — online or since when offline, model and template
//!   versions, tick p50/p99, deadline misses, spool depth, updates rejected, last update;
//! - `/api/ingest`: the ingest counters;
//! - `/api/query/{name}`: a built-in analytics query (`fleet`, `device`, `session` parameters),
//!   the same code and JSON as `exo-cloud query` and the Zenoh queryable;
//! - `/api/templates?fleet=F&device=D`: the wearer's refit templates, the newest version of
//!   each, with the fleet template each was fitted against (from the signed template files the
//!   registry keeps: the bytes the device received), for the wearer page's plots;
//! - `/live?fleet=F&device=D`: one wearer live — phase, phase rate, gait events, terrain
//!   estimate, planned against measured joint angles — drawn from `/api/live`, server-sent
//!   events of [`crate::live::LiveFrame`]s (at most [`LIVE_FPS`] a second, each with the points
//!   since the last);
//! - `/metrics`: the Prometheus text format — ingest counters, devices online, per-device gauges
//!   from the heartbeats.
//!
//! Read-only; it serves loopback only (a bind elsewhere is a configuration error until the
//! console speaks TLS with the fleet's PKI). Heartbeats reach it from the service's own
//! subscriber (no second Zenoh subscription); queries run on a blocking thread, never on the
//! ingest path. Nothing secret (keys, tokens) is in any page or metric.

use crate::analytics::{self, Format, QueryParams, Tables};
use crate::ingest::Counters;
use crate::CloudError;
use exo_schemas::messages::status::DeviceStatus;
use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;
use std::fmt::Write as _;
use std::net::SocketAddr;
use std::path::PathBuf;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::{Arc, RwLock};
use std::time::{SystemTime, UNIX_EPOCH};

/// The `console` section of the cloud config.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ConsoleConfig {
    /// Serve the console.
    pub enabled: bool,
    /// Address to listen on (loopback only).
    pub listen: SocketAddr,
    /// A device is online while its last heartbeat is at most this old, s.
    pub online_s: f64,
}

impl Default for ConsoleConfig {
    fn default() -> Self {
        ConsoleConfig {
            enabled: false,
            listen: SocketAddr::from(([127, 0, 0, 1], 8470)),
            online_s: 10.0,
        }
    }
}

impl ConsoleConfig {
    /// Loopback only, a positive online window.
    pub fn validate(&self) -> Result<(), CloudError> {
        if self.enabled && !self.listen.ip().is_loopback() {
            return Err(CloudError::Config {
                field: "console.listen".into(),
                reason: format!(
                    "{} is not a loopback address: the console is unauthenticated and serves \
                     loopback only (reach it through an SSH tunnel or a reverse proxy with TLS)",
                    self.listen
                ),
            });
        }
        if self.online_s.is_nan() || self.online_s <= 0.0 {
            return Err(CloudError::Config {
                field: "console.online_s".into(),
                reason: format!("{} is not a positive number of seconds", self.online_s),
            });
        }
        Ok(())
    }
}

/// The last heartbeat of every device, with when it arrived (ms since the Unix epoch) and
/// since when the device has been online.
#[derive(Debug, Default)]
pub struct Heartbeats {
    inner: RwLock<BTreeMap<(String, String), Beat>>,
}

/// Online/offline and the ages are decided on the monotonic clock (`seen`), so a step of the
/// wall clock neither takes the fleet offline nor keeps a silent device online; the wall-clock
/// stamps are what the page shows.
#[derive(Debug, Clone)]
struct Beat {
    status: DeviceStatus,
    seen: std::time::Instant,
    seen_ms: u64,
    online_since_ms: u64,
}

fn now_ms() -> u64 {
    SystemTime::now()
        .duration_since(UNIX_EPOCH)
        .map_or(0, |d| d.as_millis() as u64)
}

impl Heartbeats {
    /// Records a heartbeat (a validated `DeviceStatus` from the service's subscriber).
    pub fn record(&self, status: &DeviceStatus, online_s: f64) {
        let now = now_ms();
        let key = (status.fleet.clone(), status.device.clone());
        let Ok(mut m) = self.inner.write() else {
            return;
        };
        let since = match m.get(&key) {
            Some(b) if b.seen.elapsed().as_secs_f64() <= online_s => b.online_since_ms,
            _ => now,
        };
        m.insert(
            key,
            Beat {
                status: status.clone(),
                seen: std::time::Instant::now(),
                seen_ms: now,
                online_since_ms: since,
            },
        );
    }

    /// One row per device, as `/api/devices` serves them.
    pub fn devices(&self, online_s: f64) -> Vec<DeviceRow> {
        let Ok(m) = self.inner.read() else {
            return Vec::new();
        };
        m.values()
            .map(|b| {
                let s = &b.status;
                let age_s = b.seen.elapsed().as_secs_f64();
                let online = age_s <= online_s;
                let rejected = s
                    .counters
                    .iter()
                    .filter(|(k, _)| k.contains("rejected"))
                    .map(|(_, v)| *v)
                    .sum();
                let mut problems = Vec::new();
                if !online {
                    problems.push("offline".to_string());
                }
                if s.deadline_misses > 0 {
                    problems.push(format!("{} deadline misses", s.deadline_misses));
                }
                if s.fallback {
                    problems.push("fallback estimator".into());
                }
                if rejected > 0 {
                    problems.push(format!("{rejected} updates rejected"));
                }
                if s.spool_depth > 100 {
                    problems.push(format!("{} batches spooled", s.spool_depth));
                }
                DeviceRow {
                    fleet: s.fleet.clone(),
                    device: s.device.clone(),
                    session: s.session.clone(),
                    online,
                    last_seen_s_ago: age_s,
                    online_since_ms: online.then_some(b.online_since_ms),
                    offline_since_ms: (!online).then_some(b.seen_ms),
                    model_version: s.model_version,
                    template_versions: s.template_versions.clone(),
                    tick_p50_us: s.tick_p50_us,
                    tick_p99_us: s.tick_p99_us,
                    deadline_misses: s.deadline_misses,
                    spool_depth: s.spool_depth,
                    updates_rejected: rejected,
                    fallback: s.fallback,
                    last_update: s
                        .last_update
                        .as_ref()
                        .map(|u| format!("{} v{}: {}", u.what, u.version, u.reason)),
                    planned_vs_measured_deg: s
                        .planned_vs_measured
                        .iter()
                        .map(|(k, q)| (k.clone(), q.rmse_deg))
                        .collect(),
                    problems,
                }
            })
            .collect()
    }
}

/// A device of the fleet overview.
#[derive(Debug, Clone, Serialize)]
pub struct DeviceRow {
    /// Fleet id.
    pub fleet: String,
    /// Device id.
    pub device: String,
    /// Its current (or last) session.
    pub session: String,
    /// Heartbeat within `online_s`.
    pub online: bool,
    /// Seconds since its last heartbeat.
    pub last_seen_s_ago: f64,
    /// Online since (ms since the Unix epoch), when online.
    pub online_since_ms: Option<u64>,
    /// Offline since its last heartbeat (ms since the Unix epoch), when offline.
    pub offline_since_ms: Option<u64>,
    /// The model it runs.
    pub model_version: u64,
    /// Its templates' versions.
    pub template_versions: BTreeMap<String, u64>,
    /// Tick p50, µs.
    pub tick_p50_us: f32,
    /// Tick p99, µs.
    pub tick_p99_us: f32,
    /// Ticks that overran the sample period.
    pub deadline_misses: u64,
    /// Batches spooled, not yet acknowledged.
    pub spool_depth: u64,
    /// Updates the device refused (its `*rejected*` counters).
    pub updates_rejected: u64,
    /// The fallback estimator is active.
    pub fallback: bool,
    /// The last update it processed.
    pub last_update: Option<String>,
    /// Planned against measured hip angle this session, per planner (`templates`,
    /// `stepwise`), degrees (the heartbeat's `planned_vs_measured`).
    pub planned_vs_measured_deg: BTreeMap<String, f32>,
    /// What needs a look (offline, misses, fallback, rejected updates, a deep spool).
    pub problems: Vec<String>,
}

/// Requests served and failed, for `/metrics`.
#[derive(Debug, Default)]
pub struct ConsoleCounters {
    /// Requests answered.
    pub requests: AtomicU64,
    /// Queries that failed.
    pub query_errors: AtomicU64,
    /// Live views open now.
    pub live_views: AtomicU64,
    /// Live frames sent.
    pub live_frames: AtomicU64,
}

#[derive(Clone)]
struct AppState {
    store: PathBuf,
    counters: Arc<Counters>,
    beats: Arc<Heartbeats>,
    live: Arc<crate::live::LiveHub>,
    online_s: f64,
    own: Arc<ConsoleCounters>,
}

/// Most live frames a second per page (each carries every point since the last).
pub const LIVE_FPS: f64 = 25.0;

/// A per-device gauge: (name, help, value of a row).
type Gauge = (&'static str, &'static str, fn(&DeviceRow) -> f64);

/// The Prometheus text exposition of the ingest counters, the console's own and the heartbeats.
pub fn metrics_text(counters: &Counters, rows: &[DeviceRow], own: &ConsoleCounters) -> String {
    let mut out = String::new();
    for (name, v) in counters.snapshot() {
        let _ = writeln!(
            out,
            "# HELP exo_ingest_{name}_total Ingest counter `{name}` (exo-cloud query ingest).\n\
             # TYPE exo_ingest_{name}_total counter\nexo_ingest_{name}_total {v}"
        );
    }
    let online = rows.iter().filter(|r| r.online).count();
    let _ = writeln!(
        out,
        "# HELP exo_devices_online Devices whose last heartbeat is recent.\n\
         # TYPE exo_devices_online gauge\nexo_devices_online {online}\n\
         # HELP exo_devices_known Devices heard from since the service started.\n\
         # TYPE exo_devices_known gauge\nexo_devices_known {}",
        rows.len()
    );
    let gauges: [Gauge; 6] = [
        (
            "tick_p99_us",
            "Tick p99 of the device's 100 Hz loop, µs.",
            |r| r.tick_p99_us as f64,
        ),
        (
            "tick_p50_us",
            "Tick p50 of the device's 100 Hz loop, µs.",
            |r| r.tick_p50_us as f64,
        ),
        (
            "deadline_misses",
            "Ticks that overran the sample period.",
            |r| r.deadline_misses as f64,
        ),
        (
            "spool_depth",
            "Batches spooled on the device, not yet acknowledged.",
            |r| r.spool_depth as f64,
        ),
        (
            "model_version",
            "Version of the model the device runs.",
            |r| r.model_version as f64,
        ),
        ("online", "1 while the device's heartbeats arrive.", |r| {
            f64::from(u8::from(r.online))
        }),
    ];
    for (name, help, f) in gauges {
        let _ = writeln!(
            out,
            "# HELP exo_device_{name} {help}\n# TYPE exo_device_{name} gauge"
        );
        for r in rows {
            let _ = writeln!(
                out,
                "exo_device_{name}{{fleet=\"{}\",device=\"{}\"}} {}",
                label(&r.fleet),
                label(&r.device),
                f(r)
            );
        }
    }
    let _ = writeln!(
        out,
        "# HELP exo_console_requests_total HTTP requests the console answered.\n\
         # TYPE exo_console_requests_total counter\nexo_console_requests_total {}\n\
         # HELP exo_console_query_errors_total Console queries that failed.\n\
         # TYPE exo_console_query_errors_total counter\nexo_console_query_errors_total {}\n\
         # HELP exo_console_live_views Live views open.\n\
         # TYPE exo_console_live_views gauge\nexo_console_live_views {}\n\
         # HELP exo_console_live_frames_total Live frames sent.\n\
         # TYPE exo_console_live_frames_total counter\nexo_console_live_frames_total {}",
        own.requests.load(Ordering::Relaxed),
        own.query_errors.load(Ordering::Relaxed),
        own.live_views.load(Ordering::Relaxed),
        own.live_frames.load(Ordering::Relaxed)
    );
    out
}

/// A Prometheus label value, escaped (ids are validated key segments, but never trust).
fn label(s: &str) -> String {
    s.replace('\\', "\\\\")
        .replace('"', "\\\"")
        .replace('\n', "\\n")
}

const PAGE: &str = include_str!("console.html");
/// A wearer's page (`/wearer?fleet=F&device=D`): charts drawn from the built-in queries.
const WEARER_PAGE: &str = include_str!("console-wearer.html");
const REGISTRY_PAGE: &str = include_str!("console-registry.html");
/// One wearer live (`/live?fleet=F&device=D`), drawn from `/api/live`.
const LIVE_PAGE: &str = include_str!("console-live.html");

/// Counts a live view open for as long as it lives.
struct ViewGuard(Arc<ConsoleCounters>);

impl Drop for ViewGuard {
    fn drop(&mut self) {
        self.0.live_views.fetch_sub(1, Ordering::Relaxed);
    }
}

/// A running console.
pub struct Console {
    stop: Arc<AtomicBool>,
    handle: Option<std::thread::JoinHandle<()>>,
    /// The address it listens on (the configured one, or the port the OS chose for port 0).
    pub addr: SocketAddr,
}

impl Console {
    /// Binds `cfg.listen` and serves on a thread of its own (a current-thread tokio runtime).
    pub fn start(
        cfg: &ConsoleConfig,
        store: PathBuf,
        counters: Arc<Counters>,
        beats: Arc<Heartbeats>,
        live: Arc<crate::live::LiveHub>,
    ) -> Result<Console, CloudError> {
        use axum::extract::{Path, Query, State};
        use axum::http::{header, StatusCode};
        use axum::response::IntoResponse;
        use axum::routing::get;

        cfg.validate()?;
        let std_listener =
            std::net::TcpListener::bind(cfg.listen).map_err(|e| CloudError::Config {
                field: "console.listen".into(),
                reason: format!("{}: {e}", cfg.listen),
            })?;
        std_listener
            .set_nonblocking(true)
            .map_err(|e| CloudError::Thread(e.to_string()))?;
        let addr = std_listener
            .local_addr()
            .map_err(|e| CloudError::Thread(e.to_string()))?;
        let state = AppState {
            store,
            counters,
            beats,
            live,
            online_s: cfg.online_s,
            own: Arc::new(ConsoleCounters::default()),
        };
        let app = axum::Router::new()
            .route(
                "/",
                get(|State(s): State<AppState>| async move {
                    count(&s);
                    ([(header::CONTENT_TYPE, "text/html; charset=utf-8")], PAGE)
                }),
            )
            .route(
                "/wearer",
                get(|State(s): State<AppState>| async move {
                    count(&s);
                    (
                        [(header::CONTENT_TYPE, "text/html; charset=utf-8")],
                        WEARER_PAGE,
                    )
                }),
            )
            .route(
                "/registry",
                get(|State(s): State<AppState>| async move {
                    count(&s);
                    (
                        [(header::CONTENT_TYPE, "text/html; charset=utf-8")],
                        REGISTRY_PAGE,
                    )
                }),
            )
            .route(
                "/live",
                get(|State(s): State<AppState>| async move {
                    count(&s);
                    (
                        [(header::CONTENT_TYPE, "text/html; charset=utf-8")],
                        LIVE_PAGE,
                    )
                }),
            )
            .route(
                "/api/live",
                get(
                    |State(s): State<AppState>,
                     headers: axum::http::HeaderMap,
                     Query(q): Query<BTreeMap<String, String>>| async move {
                        count(&s);
                        let (Some(fleet), Some(device)) = (q.get("fleet"), q.get("device")) else {
                            return (StatusCode::BAD_REQUEST, "fleet and device are required")
                                .into_response();
                        };
                        // A browser that reconnects says where it was (`Last-Event-ID`).
                        let after = headers
                            .get("last-event-id")
                            .and_then(|v| v.to_str().ok())
                            .or(q.get("after").map(String::as_str))
                            .and_then(|a| a.parse().ok())
                            .unwrap_or(0u64);
                        live_events(s, fleet.clone(), device.clone(), after).into_response()
                    },
                ),
            )
            .route(
                "/api/templates",
                get(
                    |State(s): State<AppState>, Query(q): Query<BTreeMap<String, String>>| async move {
                        count(&s);
                        let (Some(fleet), Some(device)) = (q.get("fleet").cloned(), q.get("device").cloned())
                        else {
                            return (StatusCode::BAD_REQUEST, "fleet and device are required")
                                .into_response();
                        };
                        let root = s.store.clone();
                        let r = tokio::task::spawn_blocking(move || {
                            wearer_templates(&root, &fleet, &device)
                        })
                        .await;
                        match r {
                            Ok(Ok(rows)) => json(&rows),
                            Ok(Err(e)) => {
                                s.own.query_errors.fetch_add(1, Ordering::Relaxed);
                                (StatusCode::BAD_REQUEST, e.to_string()).into_response()
                            }
                            Err(e) => (StatusCode::INTERNAL_SERVER_ERROR, e.to_string()).into_response(),
                        }
                    },
                ),
            )
            .route(
                "/api/devices",
                get(|State(s): State<AppState>| async move {
                    count(&s);
                    json(&s.beats.devices(s.online_s))
                }),
            )
            .route(
                "/api/ingest",
                get(|State(s): State<AppState>| async move {
                    count(&s);
                    json(&s.counters.snapshot())
                }),
            )
            .route(
                "/metrics",
                get(|State(s): State<AppState>| async move {
                    count(&s);
                    let rows = s.beats.devices(s.online_s);
                    (
                        [(
                            header::CONTENT_TYPE,
                            "text/plain; version=0.0.4; charset=utf-8",
                        )],
                        metrics_text(&s.counters, &rows, &s.own),
                    )
                }),
            )
            .route(
                "/api/query/{name}",
                get(
                    |State(s): State<AppState>,
                     Path(name): Path<String>,
                     Query(q): Query<BTreeMap<String, String>>| async move {
                        count(&s);
                        let p = QueryParams {
                            fleet: q.get("fleet").cloned(),
                            device: q.get("device").cloned(),
                            session: q.get("session").cloned(),
                        };
                        let root = s.store.clone();
                        let r = tokio::task::spawn_blocking(move || {
                            Tables::open(&root)
                                .and_then(|t| t.builtin(&name, &p))
                                .map(|df| analytics::render(&df, Format::Json))
                        })
                        .await;
                        match r {
                            Ok(Ok(text)) => (
                                StatusCode::OK,
                                [(header::CONTENT_TYPE, "application/json")],
                                text,
                            )
                                .into_response(),
                            Ok(Err(e)) => {
                                s.own.query_errors.fetch_add(1, Ordering::Relaxed);
                                (StatusCode::BAD_REQUEST, e.to_string()).into_response()
                            }
                            Err(e) => {
                                s.own.query_errors.fetch_add(1, Ordering::Relaxed);
                                (StatusCode::INTERNAL_SERVER_ERROR, e.to_string()).into_response()
                            }
                        }
                    },
                ),
            )
            .with_state(state);
        let stop = Arc::new(AtomicBool::new(false));
        let stop2 = stop.clone();
        let handle = std::thread::Builder::new()
            .name("console".into())
            .spawn(move || {
                let rt = match tokio::runtime::Builder::new_current_thread()
                    .enable_all()
                    .build()
                {
                    Ok(rt) => rt,
                    Err(e) => {
                        tracing::error!(error = %e, "console runtime");
                        return;
                    }
                };
                rt.block_on(async move {
                    let listener = match tokio::net::TcpListener::from_std(std_listener) {
                        Ok(l) => l,
                        Err(e) => {
                            tracing::error!(error = %e, "console listener");
                            return;
                        }
                    };
                    let shutdown = async move {
                        while !stop2.load(Ordering::Relaxed) {
                            tokio::time::sleep(std::time::Duration::from_millis(100)).await;
                        }
                    };
                    if let Err(e) = axum::serve(listener, app)
                        .with_graceful_shutdown(shutdown)
                        .await
                    {
                        tracing::error!(error = %e, "console stopped");
                    }
                });
            })
            .map_err(|e| CloudError::Thread(e.to_string()))?;
        tracing::info!(%addr, "console serving");
        Ok(Console {
            stop,
            handle: Some(handle),
            addr,
        })
    }

    /// Stops serving and joins the thread.
    pub fn stop(mut self) {
        self.stop.store(true, Ordering::Relaxed);
        if let Some(h) = self.handle.take() {
            let _ = h.join();
        }
    }
}

impl Drop for Console {
    fn drop(&mut self) {
        self.stop.store(true, Ordering::Relaxed);
        if let Some(h) = self.handle.take() {
            let _ = h.join();
        }
    }
}

/// The server-sent events of one live view: every `1 / LIVE_FPS` s, a frame with the device's
/// points since the last one sent (none when nothing arrived); a comment line every 15 s keeps
/// proxies from closing a quiet view.
fn live_events(
    s: AppState,
    fleet: String,
    device: String,
    after: u64,
) -> axum::response::sse::Sse<
    impl futures_util::Stream<Item = Result<axum::response::sse::Event, std::convert::Infallible>>,
> {
    use axum::response::sse::{Event, KeepAlive, Sse};
    s.own.live_views.fetch_add(1, Ordering::Relaxed);
    let guard = ViewGuard(s.own.clone());
    let mut tick = tokio::time::interval(std::time::Duration::from_secs_f64(1.0 / LIVE_FPS));
    tick.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Skip);
    let stream = futures_util::stream::unfold(
        (s, fleet, device, after, tick, guard),
        |(s, fleet, device, mut after, mut tick, guard)| async move {
            loop {
                tick.tick().await;
                let Some(frame) = s.live.frame(&fleet, &device, after) else {
                    continue;
                };
                let empty = frame.phase.is_empty()
                    && frame.events.is_empty()
                    && frame.planned.is_empty()
                    && frame.measured.is_empty();
                if empty {
                    continue;
                }
                after = frame.seq;
                let ev = match serde_json::to_string(&frame) {
                    Ok(data) => Event::default().id(frame.seq.to_string()).data(data),
                    Err(_) => Event::default().comment("unencodable frame"),
                };
                s.own.live_frames.fetch_add(1, Ordering::Relaxed);
                return Some((Ok(ev), (s, fleet, device, after, tick, guard)));
            }
        },
    );
    Sse::new(stream).keep_alive(KeepAlive::new().interval(std::time::Duration::from_secs(15)))
}

/// A wearer's refit template as the wearer page plots it.
#[derive(Debug, Clone, Serialize)]
pub struct TemplateRow {
    /// Template id.
    pub id: String,
    /// Its newest version.
    pub version: u64,
    /// Terrain code.
    pub terrain: String,
    /// Joint.
    pub joint: String,
    /// The refit θ(φ), ° on the uniform phase grid.
    pub angles_deg: Vec<f64>,
    /// The fleet template it was fitted against (none for templates refitted before it was
    /// recorded).
    pub fleet_angles_deg: Option<Vec<f64>>,
    /// Strides it was fitted on.
    pub strides: Option<u64>,
    /// RMS against the wearer's newest strides: the fleet template's and the refit's, °.
    pub holdout_fleet_rms_deg: Option<f64>,
    /// ...
    pub holdout_refit_rms_deg: Option<f64>,
    /// When it was pushed, Unix ms.
    pub t_ms: u64,
}

/// The newest version of each of a wearer's refit templates, read from the registry's signed
/// template files (a file that no longer reads is left out, with a warning).
pub fn wearer_templates(
    store: &std::path::Path,
    fleet: &str,
    device: &str,
) -> Result<Vec<TemplateRow>, CloudError> {
    use exo_schemas::messages::JsonMessage;
    let store = crate::store::Store::open_existing(store)?;
    let reg = crate::rollout::Registry::of(&store);
    let mut newest: BTreeMap<String, crate::rollout::TemplateRecord> = BTreeMap::new();
    for r in reg.templates()? {
        if r.fleet == fleet && r.device == device {
            newest.insert(r.id.clone(), r);
        }
    }
    let mut rows = Vec::new();
    for r in newest.into_values() {
        let path = reg.template_path(fleet, device, &r.id, r.version);
        let t = match std::fs::read(&path)
            .map_err(|e| e.to_string())
            .and_then(|b| exo_schemas::TrajectoryTemplate::decode(&b).map_err(|e| e.to_string()))
        {
            Ok(t) => t,
            Err(e) => {
                tracing::warn!(path = %path.display(), error = %e, "template not shown");
                continue;
            }
        };
        let num = |k: &str| t.provenance.get(k).and_then(|v| v.as_f64());
        rows.push(TemplateRow {
            id: t.id.clone(),
            version: t.version,
            terrain: t.terrain.code().to_string(),
            joint: t.joint.clone(),
            angles_deg: t.angles_deg.clone(),
            fleet_angles_deg: t
                .provenance
                .get("prior_angles_deg")
                .and_then(|v| serde_json::from_value(v.clone()).ok()),
            strides: t.provenance.get("strides").and_then(|v| v.as_u64()),
            holdout_fleet_rms_deg: num("holdout_fleet_rms_deg"),
            holdout_refit_rms_deg: num("holdout_refit_rms_deg"),
            t_ms: r.t_ms,
        });
    }
    Ok(rows)
}

/// Counts a request.
fn count(s: &AppState) {
    s.own.requests.fetch_add(1, Ordering::Relaxed);
}

fn json<T: Serialize>(v: &T) -> axum::response::Response {
    use axum::http::{header, StatusCode};
    use axum::response::IntoResponse;
    match serde_json::to_string(v) {
        Ok(s) => (
            StatusCode::OK,
            [(header::CONTENT_TYPE, "application/json")],
            s,
        )
            .into_response(),
        Err(e) => (StatusCode::INTERNAL_SERVER_ERROR, e.to_string()).into_response(),
    }
}
