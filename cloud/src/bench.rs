//! The ingest benchmark (`exo-cloud bench ingest`): simulated devices publishing `paper21`
//! batches (21 channels, 10 samples per batch, 10 batches per second per device) into the real
//! service over loopback, against plain Zenoh pub/sub of the same payloads in the same run.
//!
//! A trial publishes every device's batch each 100 ms for `seconds`; it is sustained when every
//! batch was stored and acknowledged and the publisher kept at least 95 % of the real-time
//! rate (publisher and service share the machine). The plain
//! baseline publishes the same payloads as fast as it can to a subscriber that only counts
//! them. Payloads are encoded before a trial starts, so encoding is not measured.

use crate::service::{CloudConfig, Service};
use crate::CloudError;
use exo_schemas::keys::{device_key, Stream};
use exo_schemas::messages::JsonMessage;
use exo_schemas::{Ack, ImuBatch};
use serde::Serialize;
use std::collections::HashMap;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};
use zenoh::Wait;

/// One trial.
#[derive(Debug, Clone, Serialize)]
pub struct Trial {
    /// Devices.
    pub devices: usize,
    /// Batches published.
    pub published: u64,
    /// Batches stored (counted by the service).
    pub stored: u64,
    /// Batches acknowledged by the end of the drain.
    pub acked: u64,
    /// Batches the writer queue dropped.
    pub queue_full: u64,
    /// Published batches per second achieved.
    pub batches_per_s: f64,
    /// Samples per second (× 21 channels).
    pub samples_per_s: f64,
    /// Publish-to-ack latency p50 (durable: after fsync), ms.
    pub ack_p50_ms: f64,
    /// Its p99, ms.
    pub ack_p99_ms: f64,
    /// Publish rate achieved over the 100 Hz target (devices × 10 batches/s), %.
    pub rate_achieved_pct: f64,
    /// Every batch stored and acknowledged, at ≥ 95 % of the target rate.
    pub sustained: bool,
}

/// The whole benchmark.
#[derive(Debug, Clone, Serialize)]
pub struct IngestBench {
    /// Plain Zenoh pub/sub of the same payloads, messages per second.
    pub plain_zenoh_msgs_per_s: f64,
    /// The largest sustained trial's batches per second over the plain rate.
    pub ratio_to_plain: f64,
    /// The trials.
    pub trials: Vec<Trial>,
    /// Payload bytes of one batch.
    pub batch_bytes: usize,
}

fn peer(
    listen: Option<u16>,
    connect: Option<u16>,
    via: Option<&str>,
) -> Result<zenoh::Session, CloudError> {
    let loopback = |p: u16| vec![exo_net::loopback(p)];
    let zc = match via {
        Some(r) => exo_net::ZenohConfig::client(r),
        None => exo_net::ZenohConfig {
            listen: listen.map(loopback).unwrap_or_default(),
            connect: connect.map(loopback).unwrap_or_default(),
            ..Default::default()
        },
    };
    Ok(zc.open()?)
}

fn free_port() -> u16 {
    exo_net::free_loopback_port().unwrap_or(17447)
}

/// One tick's (key, payload) per device.
type Tick = Vec<(String, Vec<u8>)>;

fn payloads(devices: usize, ticks: usize, session: &str) -> Result<Vec<Tick>, CloudError> {
    let l = exo_schemas::layout("paper21")?;
    let c = l.n_channels();
    let mut out = Vec::with_capacity(ticks);
    for k in 0..ticks {
        let mut tick = Vec::with_capacity(devices);
        for d in 0..devices {
            let dev = format!("dev{d:05}");
            let b = ImuBatch {
                fleet: "bench".into(),
                device: dev.clone(),
                session: session.into(),
                seq: k as u64,
                sample_rate_hz: 100.0,
                layout: "paper21".into(),
                t_s: (0..10).map(|i| (k * 10 + i) as f64 * 0.01).collect(),
                samples: (0..10 * c)
                    .map(|i| ((i + k + d) % 50) as f32 * 0.1)
                    .collect(),
            };
            tick.push((device_key("bench", &dev, Stream::Imu)?, b.encode()?));
        }
        out.push(tick);
    }
    Ok(out)
}

/// Runs the benchmark: the plain baseline, then one trial per entry of `devices`. With `via`
/// (a router endpoint, e.g. `tcp/127.0.0.1:7447`), the publisher, the subscriber and the service
/// are all clients of that router, as a fleet is deployed; otherwise they are direct peers.
pub fn run(
    devices: &[usize],
    seconds: f64,
    store_root: &std::path::Path,
    via: Option<&str>,
) -> Result<IngestBench, CloudError> {
    // Plain Zenoh: the same kind of payload, as fast as possible, to a counting subscriber.
    let sample = payloads(100, 20, "plain")?;
    let batch_bytes = sample[0][0].1.len();
    let port = free_port();
    let sub_s = peer(Some(port), None, via)?;
    let count = Arc::new(AtomicU64::new(0));
    let c2 = count.clone();
    let _sub = sub_s
        .declare_subscriber("exo/bench/*/imu")
        .callback(move |_| {
            c2.fetch_add(1, Ordering::Relaxed);
        })
        .wait()
        .map_err(|e| CloudError::Zenoh(e.to_string()))?;
    let pub_s = peer(None, Some(port), via)?;
    std::thread::sleep(Duration::from_millis(800));
    let t0 = Instant::now();
    let mut sent = 0u64;
    while t0.elapsed().as_secs_f64() < seconds.min(5.0) {
        for tick in &sample {
            for (k, p) in tick {
                let _ = pub_s
                    .put(k, p.clone())
                    .congestion_control(zenoh::qos::CongestionControl::Block)
                    .wait();
                sent += 1;
            }
        }
    }
    let elapsed = t0.elapsed().as_secs_f64();
    std::thread::sleep(Duration::from_millis(500));
    let received = count.load(Ordering::Relaxed);
    let plain = received.min(sent) as f64 / elapsed;
    drop(pub_s);
    drop(sub_s);

    let mut trials = Vec::new();
    for (i, &n) in devices.iter().enumerate() {
        let ticks = (seconds * 10.0).round() as usize;
        let session = format!("t{i}");
        let data = payloads(n, ticks, &session)?;
        let port = free_port();
        let root = store_root.join(format!("trial-{n}"));
        let _ = std::fs::remove_dir_all(&root);
        let mut cfg = CloudConfig {
            store: root,
            ..Default::default()
        };
        match via {
            Some(r) => {
                cfg.zenoh.mode = "client".into();
                cfg.zenoh.connect = vec![r.to_string()];
            }
            None => cfg.zenoh.listen = vec![format!("tcp/127.0.0.1:{port}")],
        }
        cfg.ingest.phase = false;
        cfg.ingest.events = false;
        let svc = Service::start(cfg)?;
        let dev = peer(None, Some(port), via)?;
        let sent_at: Arc<Mutex<HashMap<String, Vec<Instant>>>> = Arc::default();
        let lat: Arc<Mutex<Vec<f64>>> = Arc::default();
        let acked = Arc::new(AtomicU64::new(0));
        let (s2, l2, a2) = (sent_at.clone(), lat.clone(), acked.clone());
        let acks_seen: Arc<Mutex<HashMap<String, u64>>> = Arc::default();
        let k2 = acks_seen.clone();
        let _acks = dev
            .declare_subscriber("exo/bench/*/ack")
            .callback(move |s| {
                let Ok(a) = Ack::decode(&s.payload().to_bytes()) else {
                    return;
                };
                let now = Instant::now();
                let mut seen = k2.lock().expect("acks");
                let prev = seen.get(&a.device).copied();
                let from = prev.map_or(0, |p| p + 1);
                if prev.is_none_or(|p| a.seq > p) {
                    seen.insert(a.device.clone(), a.seq);
                    let times = s2.lock().expect("sent");
                    if let Some(v) = times.get(&a.device) {
                        let mut l = l2.lock().expect("lat");
                        for t in v.iter().take(a.seq as usize + 1).skip(from as usize) {
                            l.push(now.duration_since(*t).as_secs_f64() * 1e3);
                        }
                    }
                    a2.fetch_add(a.seq + 1 - from, Ordering::Relaxed);
                }
            })
            .wait()
            .map_err(|e| CloudError::Zenoh(e.to_string()))?;
        std::thread::sleep(Duration::from_millis(800));
        let t0 = Instant::now();
        let mut published = 0u64;
        for (k, tick) in data.into_iter().enumerate() {
            let due = t0 + Duration::from_millis(100 * k as u64);
            if let Some(w) = due.checked_duration_since(Instant::now()) {
                std::thread::sleep(w);
            }
            for (key, p) in tick {
                let dev_id = key.split('/').nth(2).unwrap_or_default().to_string();
                sent_at
                    .lock()
                    .expect("sent")
                    .entry(dev_id)
                    .or_default()
                    .push(Instant::now());
                // As the edge agent publishes batches: blocking congestion control.
                let _ = dev
                    .put(key, p)
                    .congestion_control(zenoh::qos::CongestionControl::Block)
                    .wait();
                published += 1;
            }
        }
        let pub_s = t0.elapsed().as_secs_f64();
        // Drain: wait for the acks to catch up (at most 10 s).
        let d0 = Instant::now();
        while acked.load(Ordering::Relaxed) < published && d0.elapsed() < Duration::from_secs(10) {
            std::thread::sleep(Duration::from_millis(50));
        }
        let snap = svc.counters().snapshot();
        svc.stop()?;
        let mut l = lat.lock().expect("lat").clone();
        let acked = acked.load(Ordering::Relaxed);
        let p = |v: &mut Vec<f64>, q: f64| exo_gait::metrics::percentile(v, q);
        let t = Trial {
            devices: n,
            published,
            stored: snap["stored_batches"],
            acked,
            queue_full: snap["queue_full"],
            batches_per_s: published as f64 / pub_s,
            samples_per_s: published as f64 * 10.0 / pub_s,
            ack_p50_ms: p(&mut l, 50.0),
            ack_p99_ms: p(&mut l, 99.0),
            rate_achieved_pct: 100.0 * published as f64 / pub_s / (n as f64 * 10.0),
            sustained: snap["stored_batches"] == published
                && acked == published
                && published as f64 / pub_s >= 0.95 * n as f64 * 10.0,
        };
        eprintln!("{t:?}");
        trials.push(t);
    }
    let best = trials
        .iter()
        .filter(|t| t.sustained)
        .map(|t| t.batches_per_s)
        .fold(0.0, f64::max);
    Ok(IngestBench {
        plain_zenoh_msgs_per_s: plain,
        ratio_to_plain: best / plain,
        trials,
        batch_bytes,
    })
}

/// The live-view benchmark (`exo-cloud bench live`): one device walking at 100 Hz (phase
/// estimates and planned targets) into the real service over loopback, `views` pages reading
/// its live view (`/api/live`) at once, and `heartbeats` more devices sending a heartbeat a
/// second. Each phase point's latency is from its publication (its `t_s` is the time since the
/// start of the run) to the arrival of the frame that carries it.
#[derive(Debug, Clone, Serialize)]
pub struct LiveBench {
    /// Live views open at once.
    pub views: usize,
    /// Devices sending heartbeats beside the walking one.
    pub heartbeat_devices: usize,
    /// Seconds measured.
    pub seconds: f64,
    /// Frames per second per view: the median over views.
    pub frames_per_s_median: f64,
    /// ... and the slowest view's.
    pub frames_per_s_min: f64,
    /// Phase points per second per view (median).
    pub points_per_s_median: f64,
    /// Publication → page latency over every point of every view, p50, ms.
    pub latency_p50_ms: f64,
    /// Its p95, ms.
    pub latency_p95_ms: f64,
    /// Its maximum, ms.
    pub latency_max_ms: f64,
    /// Phase estimates published.
    pub published: u64,
    /// Estimates the walking device could publish on time, % of 100 Hz.
    pub rate_achieved_pct: f64,
}

/// Runs the live-view benchmark.
pub fn live(views: usize, heartbeats: usize, seconds: f64) -> Result<LiveBench, CloudError> {
    use exo_schemas::{DeviceStatus, PhaseEstimate, PhaseFlags};
    use std::io::{Read, Write};
    let dir = std::env::temp_dir().join(format!("exo-bench-live-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    let port = free_port();
    let mut cfg = CloudConfig {
        store: dir.join("store"),
        ..Default::default()
    };
    cfg.zenoh.listen = vec![exo_net::loopback(port)];
    cfg.console.enabled = true;
    cfg.console.listen = std::net::SocketAddr::from(([127, 0, 0, 1], 0));
    let svc = Service::start(cfg)?;
    let addr = svc
        .console_addr()
        .ok_or_else(|| CloudError::Thread("the console did not start".into()))?;
    let dev = peer(None, Some(port), None)?;
    std::thread::sleep(Duration::from_millis(500));
    let t0 = Instant::now();
    let stop = Arc::new(std::sync::atomic::AtomicBool::new(false));
    // The pages: each reads frames and times every phase point in them.
    let readers: Vec<_> = (0..views)
        .map(|_| {
            let stop = stop.clone();
            std::thread::spawn(move || -> (u64, u64, Vec<f64>) {
                let Ok(mut s) = std::net::TcpStream::connect(addr) else {
                    return (0, 0, vec![]);
                };
                let _ = s.set_read_timeout(Some(Duration::from_millis(200)));
                let _ = write!(
                    s,
                    "GET /api/live?fleet=bench&device=walker HTTP/1.1\r\nHost: {addr}\r\n\r\n"
                );
                let (mut frames, mut points, mut lat) = (0u64, 0u64, Vec::new());
                let mut buf = vec![0u8; 1 << 16];
                let mut pending = String::new();
                while !stop.load(Ordering::Relaxed) {
                    let n = match s.read(&mut buf) {
                        Ok(0) => break,
                        Ok(n) => n,
                        Err(_) => continue,
                    };
                    let now = t0.elapsed().as_secs_f64();
                    pending.push_str(&String::from_utf8_lossy(&buf[..n]));
                    while let Some(i) = pending.find('\n') {
                        let line: String = pending.drain(..=i).collect();
                        let Some(data) = line.trim_end().strip_prefix("data: ") else {
                            continue;
                        };
                        let Ok(f) = serde_json::from_str::<crate::live::LiveFrame>(data) else {
                            continue;
                        };
                        frames += 1;
                        for p in &f.phase {
                            points += 1;
                            lat.push(1000.0 * (now - p.t_s));
                        }
                    }
                }
                (frames, points, lat)
            })
        })
        .collect();
    std::thread::sleep(Duration::from_millis(300));
    // Heartbeats of the other devices, once a second, on their own thread.
    let beat_dev = dev.clone();
    let beat_stop = stop.clone();
    let beater = std::thread::spawn(move || {
        let mut k = 0u64;
        while !beat_stop.load(Ordering::Relaxed) {
            for d in 0..heartbeats {
                let device = format!("dev{d:05}");
                let st = DeviceStatus {
                    fleet: "bench".into(),
                    device: device.clone(),
                    session: "s1".into(),
                    t_s: k as f64,
                    model_version: 1,
                    template_versions: Default::default(),
                    tick_p50_us: 300.0,
                    tick_p99_us: 600.0,
                    tick_max_us: 900.0,
                    deadline_misses: 0,
                    ticks: k * 100,
                    spool_depth: 0,
                    spool_bytes: 0,
                    fallback: false,
                    fallback_s: 0.0,
                    counters: Default::default(),
                    last_update: None,
                    planned_vs_measured: Default::default(),
                };
                if let (Ok(key), Ok(b)) =
                    (device_key("bench", &device, Stream::Status), st.encode())
                {
                    let _ = beat_dev.put(key, b).wait();
                }
            }
            k += 1;
            std::thread::sleep(Duration::from_secs(1));
        }
    });
    // The walking device, paced at 100 Hz on the same clock the pages time against.
    let key = device_key("bench", "walker", Stream::Phase)?;
    let start = t0.elapsed().as_secs_f64();
    let mut published = 0u64;
    let mut n = 0u64;
    while t0.elapsed().as_secs_f64() - start < seconds {
        let due = start + n as f64 * 0.01;
        let now = t0.elapsed().as_secs_f64();
        if now < due {
            std::thread::sleep(Duration::from_secs_f64(due - now));
        }
        let t_s = t0.elapsed().as_secs_f64();
        let phase = (t_s % 1.0) as f32;
        let e = PhaseEstimate {
            fleet: "bench".into(),
            device: "walker".into(),
            session: "s1".into(),
            t_s,
            phase,
            phase_rate_hz: 1.0,
            phase_rate_pct_per_sample: 1.0,
            g: [
                (std::f32::consts::TAU * phase).cos(),
                (std::f32::consts::TAU * phase).sin(),
                1.0,
            ],
            phase_other: (phase + 0.5) % 1.0,
            terrain: None,
            terrain_confidence: 0.0,
            model_version: 1,
            flags: PhaseFlags::default(),
        };
        dev.put(&key, e.encode()?)
            .wait()
            .map_err(|e| CloudError::Zenoh(e.to_string()))?;
        published += 1;
        n += 1;
    }
    std::thread::sleep(Duration::from_millis(500));
    stop.store(true, Ordering::Relaxed);
    let _ = beater.join();
    let mut fps = Vec::new();
    let mut pps = Vec::new();
    let mut lat = Vec::new();
    for r in readers {
        let (f, p, l) = r
            .join()
            .map_err(|_| CloudError::Thread("a reader panicked".into()))?;
        fps.push(f as f64 / seconds);
        pps.push(p as f64 / seconds);
        lat.extend(l);
    }
    let _ = svc.stop();
    let _ = std::fs::remove_dir_all(&dir);
    let median = |v: &mut Vec<f64>| {
        v.sort_by(|a, b| a.total_cmp(b));
        v.get(v.len() / 2).copied().unwrap_or(f64::NAN)
    };
    let pct = |v: &[f64], q: f64| {
        v.get(((v.len() as f64 - 1.0) * q).round() as usize)
            .copied()
            .unwrap_or(f64::NAN)
    };
    lat.sort_by(|a, b| a.total_cmp(b));
    Ok(LiveBench {
        views,
        heartbeat_devices: heartbeats,
        seconds,
        frames_per_s_median: median(&mut fps.clone()),
        frames_per_s_min: fps.iter().copied().fold(f64::INFINITY, f64::min),
        points_per_s_median: median(&mut pps),
        latency_p50_ms: pct(&lat, 0.5),
        latency_p95_ms: pct(&lat, 0.95),
        latency_max_ms: lat.last().copied().unwrap_or(f64::NAN),
        published,
        rate_achieved_pct: 100.0 * published as f64 / (seconds * 100.0),
    })
}
