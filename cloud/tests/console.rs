//! The fleet console on a real service: a device's heartbeats over a real Zenoh session reach
//! the overview and `/metrics`; the ingest counters there equal the service's; a query answers
//! as `exo-cloud query` does; a bind off loopback is refused.

mod common;

use common::{free_port, peer};
use exo_cloud::service::{CloudConfig, Service};
use exo_schemas::keys::{self, Stream};
use exo_schemas::messages::{status::DeviceStatus, JsonMessage};
use std::collections::BTreeMap;
use std::io::{Read, Write};
use std::time::{Duration, Instant};
use zenoh::Wait;

/// GET `path` from `addr` (HTTP/1.1, one request per connection): (status, body).
fn get(addr: std::net::SocketAddr, path: &str) -> (u16, String) {
    let mut s = std::net::TcpStream::connect(addr).unwrap();
    s.set_read_timeout(Some(Duration::from_secs(20))).unwrap();
    write!(
        s,
        "GET {path} HTTP/1.1\r\nHost: {addr}\r\nConnection: close\r\n\r\n"
    )
    .unwrap();
    let mut raw = Vec::new();
    s.read_to_end(&mut raw).unwrap();
    let text = String::from_utf8_lossy(&raw).to_string();
    let (head, body) = text.split_once("\r\n\r\n").unwrap_or((&text, ""));
    let status = head
        .split_whitespace()
        .nth(1)
        .and_then(|c| c.parse().ok())
        .unwrap_or(0);
    // The body may be chunked: keep only what parses (the endpoints answer in one chunk).
    let body = if head
        .to_ascii_lowercase()
        .contains("transfer-encoding: chunked")
    {
        let mut out = String::new();
        let mut rest = body;
        while let Some((len, tail)) = rest.split_once("\r\n") {
            let n = usize::from_str_radix(len.trim(), 16).unwrap_or(0);
            if n == 0 {
                break;
            }
            out.push_str(&tail[..n.min(tail.len())]);
            rest = tail.get(n + 2..).unwrap_or("");
        }
        out
    } else {
        body.to_string()
    };
    (status, body)
}

fn status(device: &str, model_version: u64, misses: u64) -> DeviceStatus {
    DeviceStatus {
        fleet: "clinic".into(),
        device: device.into(),
        session: "s1".into(),
        t_s: 12.0,
        model_version,
        template_versions: BTreeMap::from([("LW/hip_l".to_string(), 2)]),
        tick_p50_us: 350.0,
        tick_p99_us: 620.0,
        tick_max_us: 900.0,
        deadline_misses: misses,
        ticks: 1200,
        spool_depth: 1,
        spool_bytes: 4096,
        fallback: false,
        fallback_s: 0.0,
        counters: BTreeMap::from([("updates_rejected".to_string(), 0)]),
        last_update: None,
        planned_vs_measured: Default::default(),
    }
}

/// A service with its console on a free loopback port, and a device's Zenoh session connected
/// to it: (service, console address, device session).
fn console_service(dir: &std::path::Path) -> (Service, std::net::SocketAddr, zenoh::Session) {
    let port = free_port();
    let mut cfg = CloudConfig {
        store: dir.join("store"),
        ..Default::default()
    };
    cfg.zenoh.listen = vec![format!("tcp/127.0.0.1:{port}")];
    cfg.console.enabled = true;
    cfg.console.listen = "127.0.0.1:0".parse().unwrap();
    let svc = Service::start(cfg).unwrap();
    let addr = svc.console_addr().expect("the console serves");
    let dev = peer(port);
    std::thread::sleep(Duration::from_millis(500));
    (svc, addr, dev)
}

#[test]
fn the_console_shows_the_devices_heartbeats_and_the_ingest_counters() {
    let dir = tempfile::tempdir().unwrap();
    let (svc, addr, dev) = console_service(dir.path());

    // The page itself, and no device yet.
    let (code, page) = get(addr, "/");
    assert_eq!(code, 200);
    assert!(page.contains("exo fleet console") && page.contains("/api/devices"));
    let (code, body) = get(addr, "/api/devices");
    assert_eq!((code, body.as_str()), (200, "[]"));

    // Two devices' heartbeats: one healthy, one missing deadlines.
    let t0 = Instant::now();
    let rows = loop {
        for (d, v, m) in [("exo-1", 3, 0), ("exo-2", 4, 7)] {
            let key = keys::device_key("clinic", d, Stream::Status).unwrap();
            dev.put(key, status(d, v, m).encode().unwrap())
                .wait()
                .unwrap();
        }
        std::thread::sleep(Duration::from_millis(300));
        let (_, body) = get(addr, "/api/devices");
        let rows: Vec<serde_json::Value> = serde_json::from_str(&body).unwrap();
        if rows.len() == 2 || t0.elapsed() > Duration::from_secs(20) {
            break rows;
        }
    };
    assert_eq!(rows.len(), 2, "{rows:?}");
    let by: BTreeMap<&str, &serde_json::Value> = rows
        .iter()
        .map(|r| (r["device"].as_str().unwrap(), r))
        .collect();
    assert_eq!(by["exo-1"]["model_version"], 3);
    assert_eq!(by["exo-2"]["model_version"], 4);
    assert_eq!(by["exo-1"]["online"], true);
    assert_eq!(by["exo-1"]["problems"].as_array().unwrap().len(), 0);
    assert_eq!(by["exo-2"]["problems"][0], "7 deadline misses");
    assert_eq!(by["exo-1"]["tick_p99_us"], 620.0);

    // /metrics: the Prometheus text format, every ingest counter equal to the service's own.
    let (code, text) = get(addr, "/metrics");
    assert_eq!(code, 200);
    let mut values = BTreeMap::new();
    for line in text
        .lines()
        .filter(|l| !l.starts_with('#') && !l.is_empty())
    {
        let (name, v) = line.rsplit_once(' ').expect("name value");
        let v: f64 = v.parse().unwrap_or_else(|_| panic!("not a number: {line}"));
        values.insert(name.to_string(), v);
    }
    assert_eq!(values["exo_devices_online"], 2.0);
    assert_eq!(
        values[r#"exo_device_deadline_misses{fleet="clinic",device="exo-2"}"#],
        7.0
    );
    assert_eq!(
        values[r#"exo_device_model_version{fleet="clinic",device="exo-1"}"#],
        3.0
    );
    let snap = svc.counters().snapshot();
    assert!(snap["received"] >= 2);
    for (name, v) in &snap {
        // The counters only grow; none moved between the scrape and the snapshot (no traffic).
        assert_eq!(
            values[&format!("exo_ingest_{name}_total")],
            *v as f64,
            "{name}"
        );
    }
    // Every metric the shipped Grafana dashboard plots is one the console serves.
    let dash: serde_json::Value = serde_json::from_str(
        &std::fs::read_to_string(concat!(
            env!("CARGO_MANIFEST_DIR"),
            "/../deploy/grafana/exo-fleet.json"
        ))
        .unwrap(),
    )
    .unwrap();
    let served: std::collections::BTreeSet<&str> = text
        .lines()
        .filter_map(|l| l.strip_prefix("# TYPE "))
        .filter_map(|l| l.split_whitespace().next())
        .collect();
    let mut plotted = 0;
    for panel in dash["panels"].as_array().unwrap() {
        for target in panel["targets"].as_array().unwrap() {
            let expr = target["expr"].as_str().unwrap();
            for name in expr
                .split(|c: char| !(c.is_ascii_alphanumeric() || c == '_'))
                .filter(|w| w.starts_with("exo_"))
            {
                assert!(
                    served.contains(name),
                    "the dashboard's {name} (panel {}) is not served",
                    panel["title"]
                );
                plotted += 1;
            }
        }
    }
    assert!(plotted >= 20, "{plotted}");
    let (_, ingest) = get(addr, "/api/ingest");
    let ingest: BTreeMap<String, u64> = serde_json::from_str(&ingest).unwrap();
    assert_eq!(ingest["received"], snap["received"]);

    // The overview links each device to its wearer's page, which draws from the built-in
    // queries.
    assert!(
        page.contains("/wearer?fleet="),
        "no link to the wearer pages"
    );
    let (code, wearer) = get(addr, "/wearer?fleet=clinic&device=exo-1");
    assert_eq!(code, 200);
    for q in ["wearer-curve", "user-trends", "session-summary"] {
        assert!(wearer.contains(q), "the wearer page does not read {q}");
    }
    assert!(
        wearer.contains("/registry?fleet="),
        "the wearer page does not link to its registry"
    );
    // The registry page reads the `model-registry` query; with no round recorded yet the
    // query is a clear 400 that the page shows, not a crash.
    assert!(
        page.contains("href=\"/registry\""),
        "no link to the registry"
    );
    let (code, registry) = get(addr, "/registry?fleet=clinic&device=exo-1");
    assert_eq!(code, 200);
    assert!(registry.contains("/api/query/model-registry"), "{registry}");
    let (code, body) = get(addr, "/api/query/model-registry?fleet=clinic");
    assert_eq!(code, 400, "{body}");
    assert!(body.contains("models"), "{body}");
    // A built-in query, the same JSON as `exo-cloud query`; an unknown one is a 400, not a crash.
    let (code, body) = get(addr, "/api/query/tables-that-do-not-exist");
    assert_eq!(code, 400, "{body}");
    let (code, _) = get(addr, "/api/devices");
    assert_eq!(code, 200, "the console still serves after a failed query");
    svc.stop().unwrap();
}

#[test]
fn a_console_off_loopback_is_refused() {
    let mut cfg = CloudConfig::default();
    cfg.console.enabled = true;
    cfg.console.listen = "0.0.0.0:8470".parse().unwrap();
    let e = cfg.validate().unwrap_err().to_string();
    assert!(
        e.contains("console.listen") && e.contains("loopback"),
        "{e}"
    );
}

#[test]
fn a_config_with_the_console_round_trips_through_its_file() {
    // What `exo-fleet demo` writes for its cloud: the console on a loopback port.
    let dir = tempfile::tempdir().unwrap();
    let mut cfg = CloudConfig::default();
    cfg.console.enabled = true;
    cfg.console.listen = "127.0.0.1:48123".parse().unwrap();
    let p = dir.path().join("cloud.json5");
    std::fs::write(&p, serde_json::to_string_pretty(&cfg).unwrap()).unwrap();
    let back = CloudConfig::from_file(&p).unwrap();
    assert_eq!(back, cfg);
    back.validate().unwrap();
}

/// One wearer live: estimates, an event, planned targets and sample batches published by a
/// device over a real Zenoh session reach `/api/live` as server-sent events, decimated, with
/// the points' values as sent; the page that draws them is served and linked from the overview.
#[test]
fn the_live_view_streams_a_wearers_phase_events_and_planned_against_measured_angles() {
    use exo_schemas::{
        GaitEvent, GaitEventKind, ImuBatch, JointTarget, Leg, PhaseEstimate, PhaseFlags, Terrain,
    };
    let dir = tempfile::tempdir().unwrap();
    let (svc, addr, dev) = console_service(dir.path());
    let (code, page) = get(addr, "/live?fleet=clinic&device=exo-1");
    assert_eq!(code, 200);
    assert!(page.contains("/api/live") && page.contains("EventSource"));
    let (_, overview) = get(addr, "/");
    assert!(
        overview.contains("/live?fleet="),
        "no link to the live view"
    );
    let (code, _) = get(addr, "/api/live?fleet=clinic");
    assert_eq!(code, 400, "a live view needs the device");

    // The view opens before the device walks: the frames carry what arrives after.
    let mut sse = std::net::TcpStream::connect(addr).unwrap();
    sse.set_read_timeout(Some(Duration::from_secs(1))).unwrap();
    write!(
        sse,
        "GET /api/live?fleet=clinic&device=exo-1 HTTP/1.1\r\nHost: {addr}\r\n\r\n"
    )
    .unwrap();
    let put = |stream: Stream, bytes: Vec<u8>| {
        let key = keys::device_key("clinic", "exo-1", stream).unwrap();
        dev.put(key, bytes).wait().unwrap();
    };
    let walker = {
        let dev = dev.clone();
        std::thread::spawn(move || {
            let put = |stream: Stream, bytes: Vec<u8>| {
                let key = keys::device_key("clinic", "exo-1", stream).unwrap();
                dev.put(key, bytes).wait().unwrap();
            };
            // 3 s at 100 Hz: φ ramps once a second; a heel strike at each wrap; the planned hip
            // angle 10° ahead of the measured one; a batch of samples every second.
            let layout = exo_schemas::layout("hipexo10").unwrap();
            let [l, r] = layout.joint_channels().unwrap();
            let c = layout.n_channels();
            for n in 0..300u64 {
                let t = n as f64 * 0.01;
                let phase = (t % 1.0) as f32;
                put(
                    Stream::Phase,
                    PhaseEstimate {
                        fleet: "clinic".into(),
                        device: "exo-1".into(),
                        session: "s1".into(),
                        t_s: t,
                        phase,
                        phase_rate_hz: 1.0,
                        phase_rate_pct_per_sample: 1.0,
                        g: [
                            (std::f32::consts::TAU * phase).cos(),
                            (std::f32::consts::TAU * phase).sin(),
                            1.0,
                        ],
                        phase_other: (phase + 0.5) % 1.0,
                        terrain: Some(Terrain::LW),
                        terrain_confidence: 0.9,
                        model_version: 7,
                        flags: PhaseFlags::default(),
                    }
                    .encode()
                    .unwrap(),
                );
                put(
                    Stream::Target,
                    JointTarget {
                        fleet: "clinic".into(),
                        device: "exo-1".into(),
                        session: "s1".into(),
                        t_s: t,
                        phase_next: phase,
                        joints: ["hip_l".into(), "hip_r".into()],
                        target_deg: [Some(20.0), Some(-5.0)],
                        terrain: Some(Terrain::LW),
                        template_versions: [1, 1],
                        stride_predictor_version: 0,
                        flags: PhaseFlags::default(),
                    }
                    .encode()
                    .unwrap(),
                );
                if n % 100 == 0 && n > 0 {
                    put(
                        Stream::Event,
                        GaitEvent {
                            fleet: "clinic".into(),
                            device: "exo-1".into(),
                            session: "s1".into(),
                            t_s: t,
                            leg: Leg::Left,
                            event: GaitEventKind::HeelStrike,
                            stride_s: 1.0,
                            terrain: Some(Terrain::LW),
                            model_version: 7,
                        }
                        .encode()
                        .unwrap(),
                    );
                }
                if n % 100 == 99 {
                    let seq = n / 100;
                    let mut samples = vec![0f32; 100 * c];
                    for i in 0..100 {
                        samples[i * c + l] = 10f32.to_radians();
                        samples[i * c + r] = (-15f32).to_radians();
                    }
                    put(
                        Stream::Imu,
                        ImuBatch {
                            fleet: "clinic".into(),
                            device: "exo-1".into(),
                            session: "s1".into(),
                            seq,
                            sample_rate_hz: 100.0,
                            layout: "hipexo10".into(),
                            t_s: (0..100).map(|i| (seq * 100 + i) as f64 * 0.01).collect(),
                            samples,
                        }
                        .encode()
                        .unwrap(),
                    );
                }
                std::thread::sleep(Duration::from_millis(10));
            }
        })
    };
    // A forged target (ids that differ from its key) is refused, never shown.
    let forged = JointTarget {
        fleet: "clinic".into(),
        device: "exo-2".into(),
        session: "s1".into(),
        t_s: 0.0,
        phase_next: 0.0,
        joints: ["hip_l".into(), "hip_r".into()],
        target_deg: [Some(99.0), Some(99.0)],
        terrain: None,
        template_versions: [1, 1],
        stride_predictor_version: 0,
        flags: PhaseFlags::default(),
    };
    put(Stream::Target, forged.encode().unwrap());

    // Read frames for up to 20 s, until the walk is over and its last batch has arrived.
    let mut raw = String::new();
    let mut frames: Vec<serde_json::Value> = Vec::new();
    let t0 = Instant::now();
    let mut buf = [0u8; 65536];
    while t0.elapsed() < Duration::from_secs(20) {
        match sse.read(&mut buf) {
            Ok(0) => break,
            Ok(n) => raw.push_str(&String::from_utf8_lossy(&buf[..n])),
            Err(_) => {}
        }
        frames = raw
            .lines()
            .filter_map(|l| l.strip_prefix("data: "))
            .filter_map(|d| serde_json::from_str(d).ok())
            .collect();
        let last_measured = frames
            .iter()
            .filter_map(|f| f["measured"].as_array()?.last()?["t_s"].as_f64())
            .fold(0.0, f64::max);
        if walker.is_finished() && last_measured > 2.9 {
            break;
        }
    }
    walker.join().unwrap();
    assert!(
        raw.contains("content-type: text/event-stream"),
        "{}",
        &raw[..raw.len().min(400)]
    );
    assert!(frames.len() >= 5, "{} frames", frames.len());
    let all = |k: &str| -> Vec<serde_json::Value> {
        frames
            .iter()
            .flat_map(|f| f[k].as_array().cloned().unwrap_or_default())
            .collect()
    };
    let (phase, events, planned, measured) =
        (all("phase"), all("events"), all("planned"), all("measured"));
    // 3 s at 100 Hz, at most 25 points a second: about 75 phase points, none sent twice.
    assert!(
        (60..=80).contains(&phase.len()),
        "{} phase points",
        phase.len()
    );
    let seqs: Vec<u64> = phase.iter().map(|p| p["seq"].as_u64().unwrap()).collect();
    assert!(
        seqs.windows(2).all(|w| w[0] < w[1]),
        "a point was sent twice: {seqs:?}"
    );
    let p = &phase[phase.len() / 2];
    assert_eq!(p["model_version"], 7);
    assert_eq!(p["terrain"], "LW");
    assert_eq!(p["phase_rate_hz"], 1.0);
    let t = p["t_s"].as_f64().unwrap();
    assert!((p["phase"].as_f64().unwrap() - t % 1.0).abs() < 1e-3, "{p}");
    assert_eq!(events.len(), 2, "{events:?}");
    assert_eq!(events[0]["event"], "heel_strike");
    assert_eq!(events[0]["leg"], "left");
    assert!((60..=80).contains(&planned.len()), "{}", planned.len());
    assert!(planned
        .iter()
        .all(|p| p["deg"][0] == 20.0 && p["deg"][1] == -5.0));
    // Planned for the next sample: 10 ms after the target's time.
    assert!((planned[0]["t_s"].as_f64().unwrap() - 0.01).abs() < 1e-9);
    assert!((55..=80).contains(&measured.len()), "{}", measured.len());
    for m in &measured {
        assert!((m["deg"][0].as_f64().unwrap() - 10.0).abs() < 1e-3, "{m}");
        assert!((m["deg"][1].as_f64().unwrap() + 15.0).abs() < 1e-3, "{m}");
    }
    assert_eq!(frames.last().unwrap()["joints"][0], "hip_l");
    // The view is counted while open.
    let (_, metrics) = get(addr, "/metrics");
    assert!(metrics.contains("exo_console_live_views 1"), "{metrics}");
    drop(sse);
    svc.stop().unwrap();
}

/// `exo-cloud bench live` runs end to end (a short run: frames arrive at every view and carry
/// the walking device's points; its timings are for docs/benchmarks.md, not asserted here).
#[test]
fn the_live_view_benchmark_runs_and_reports_every_view() {
    let out = std::process::Command::new(env!("CARGO_BIN_EXE_exo-cloud"))
        .args([
            "bench",
            "live",
            "--views",
            "3",
            "--heartbeats",
            "20",
            "--seconds",
            "2",
        ])
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let r: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!(r["views"], 3);
    assert!(r["frames_per_s_min"].as_f64().unwrap() > 0.0, "{r}");
    assert!(r["points_per_s_median"].as_f64().unwrap() > 0.0, "{r}");
    assert!(r["published"].as_u64().unwrap() >= 150, "{r}");
    assert!(r["latency_p50_ms"].as_f64().unwrap().is_finite(), "{r}");
}

/// The wearer page's templates: the newest version of each refit template kept for the wearer,
/// with the fleet template it was fitted against, read from the registry's signed files.
#[test]
fn the_wearer_page_plots_each_refit_template_against_the_fleet_template() {
    use exo_cloud::rollout::Registry;
    use exo_schemas::TrajectoryTemplate;
    let dir = tempfile::tempdir().unwrap();
    let store = exo_cloud::store::Store::open(&dir.path().join("store")).unwrap();
    let golden: TrajectoryTemplate = {
        use exo_schemas::messages::JsonMessage;
        TrajectoryTemplate::decode(
            &std::fs::read(concat!(
                env!("CARGO_MANIFEST_DIR"),
                "/../schemas/tests/golden/trajectory_template.json"
            ))
            .unwrap(),
        )
        .unwrap()
    };
    let reg = Registry::of(&store);
    let n = golden.angles_deg.len();
    for version in [1, 2] {
        let mut t = golden.clone();
        t.id = "exo-1-lw-hip_l".into();
        t.version = version;
        t.angles_deg = golden
            .angles_deg
            .iter()
            .map(|a| a + version as f64)
            .collect();
        t.provenance
            .insert("prior_angles_deg".into(), serde_json::json!(vec![5.0; n]));
        t.provenance
            .insert("holdout_refit_rms_deg".into(), serde_json::json!(2.5));
        t.provenance
            .insert("holdout_fleet_rms_deg".into(), serde_json::json!(4.0));
        reg.keep_template("clinic", "exo-1", &t).unwrap();
    }
    // Another wearer's template is not this wearer's.
    let mut other = golden.clone();
    other.id = "exo-2-lw-hip_l".into();
    reg.keep_template("clinic", "exo-2", &other).unwrap();
    drop(store);
    let (svc, addr, _dev) = console_service(dir.path());
    let (code, body) = get(addr, "/api/templates?fleet=clinic&device=exo-1");
    assert_eq!(code, 200, "{body}");
    let rows: Vec<serde_json::Value> = serde_json::from_str(&body).unwrap();
    assert_eq!(rows.len(), 1, "{rows:?}");
    let r = &rows[0];
    assert_eq!(r["id"], "exo-1-lw-hip_l");
    assert_eq!(r["version"], 2, "the newest version");
    assert!((r["angles_deg"][0].as_f64().unwrap() - (golden.angles_deg[0] + 2.0)).abs() < 1e-9);
    assert_eq!(r["fleet_angles_deg"].as_array().unwrap().len(), n);
    assert_eq!(r["fleet_angles_deg"][3], 5.0);
    assert_eq!(r["holdout_refit_rms_deg"], 2.5);
    let (code, _) = get(addr, "/api/templates?fleet=clinic");
    assert_eq!(code, 400);
    let (_, page) = get(addr, "/wearer?fleet=clinic&device=exo-1");
    assert!(
        page.contains("/api/templates"),
        "the wearer page does not plot them"
    );
    svc.stop().unwrap();
}
