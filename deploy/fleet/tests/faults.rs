//! Faults end to end on loopback, with a real `exo-router` process between the edge
//! agents and the cloud service: a 60 s partition (the router frozen with SIGSTOP, so packets go
//! unanswered and Zenoh's leases expire, as when a site loses its uplink) and then a router crash
//! (SIGKILL) and restart; and the `exo-cloud serve` process killed with SIGKILL mid-stream and
//! started again. After healing, every sample of every device is stored exactly once.

use exo_cloud::analytics::Tables;
use exo_cloud::service::{CloudConfig, Service};
use exo_edge::agent::{Agent, AgentConfig};
use exo_edge::source::SourceConfig;
use exo_fleet::procs::{free_port, spawn_router, Proc};
use polars::prelude::*;
use std::path::Path;
use std::time::{Duration, Instant};

fn router(port: u16, log: &Path) -> Proc {
    // `exo-router` is a binary of the same build, beside this package's own.
    let bin = Path::new(env!("CARGO_BIN_EXE_exo-fleet")).with_file_name("exo-router");
    spawn_router(&bin, port, log, &[("RUST_LOG", "info".into())]).unwrap()
}

fn signal(p: &Proc, sig: i32) {
    // SAFETY: kill(2) on our own child.
    unsafe {
        libc::kill(p.pid().unwrap() as libc::pid_t, sig);
    }
}

fn agent(device: &str, subject: usize, port: u16, spool: &Path, seconds: f64) -> AgentConfig {
    let mut c = AgentConfig {
        fleet: "site".into(),
        device: device.into(),
        source: SourceConfig::Sim {
            layout: "hipexo10".into(),
            rate_hz: 100.0,
            seed: 21,
            subject,
            minutes: 3.0,
            looping: true,
            walk: 0,
        },
        speed: 1.0,
        duration_s: Some(seconds),
        fleet_prior: false,
        ..Default::default()
    };
    c.zenoh.mode = "client".into();
    c.zenoh.connect = vec![format!("tcp/127.0.0.1:{port}")];
    c.zenoh.retry_s = 1.0;
    c.spool.dir = spool.to_path_buf();
    c.spool.resend_after_s = 1.0;
    c
}

#[test]
fn a_partition_and_a_router_restart_lose_nothing() {
    let dir = tempfile::tempdir().unwrap();
    let port = free_port().unwrap();
    let log = dir.path().join("router.log");
    let mut r = router(port, &log);
    let store = dir.path().join("store");
    let mut cc = CloudConfig {
        store: store.clone(),
        ..Default::default()
    };
    cc.zenoh.mode = "client".into();
    cc.zenoh.connect = vec![format!("tcp/127.0.0.1:{port}")];
    cc.ingest.roll_s = 1.0;
    let svc = Service::start(cc).unwrap();
    let devices = [("exo-a", 0usize), ("exo-b", 1usize)];
    let t0 = Instant::now();
    let agents: Vec<Agent> = devices
        .iter()
        .map(|(d, k)| Agent::start(agent(d, *k, port, &dir.path().join(d), 95.0)).unwrap())
        .collect();
    std::thread::sleep(Duration::from_secs(5));
    // The partition: the router stops answering for 60 s.
    signal(&r, libc::SIGSTOP);
    std::thread::sleep(Duration::from_secs(60));
    signal(&r, libc::SIGCONT);
    std::thread::sleep(Duration::from_secs(10));
    // The router crashes and comes back on the same port.
    signal(&r, libc::SIGKILL);
    let _ = r.wait_for(Duration::from_secs(5));
    std::thread::sleep(Duration::from_secs(3));
    let _r2 = router(port, &dir.path().join("router2.log"));
    let mut ticks = std::collections::BTreeMap::new();
    for (a, (d, _)) in agents.into_iter().zip(devices) {
        let session = a.session().to_string();
        let rep = a.wait().unwrap();
        assert!(
            rep.spool.resent > 0,
            "{d}: the batches of the outage were re-sent"
        );
        ticks.insert(d, (session, rep.rt.ticks));
    }
    eprintln!("walks done after {:?}", t0.elapsed());
    let t1 = Instant::now();
    flush(&devices, port, dir.path());
    eprintln!("flush runs took {:?}", t1.elapsed());
    std::thread::sleep(Duration::from_secs(2));
    svc.stop().unwrap();
    exactly_once(&store, &ticks);
}

/// Every sample of each (device → (session, ticks)) stored once, every seq present.
fn exactly_once(store: &Path, ticks: &std::collections::BTreeMap<&str, (String, u64)>) {
    let t = Tables::open(store).unwrap();
    for (d, (session, n)) in ticks {
        let df = t
            .sql(&format!(
                "SELECT COUNT(*) AS samples, COUNT(DISTINCT t_s) AS times, COUNT(DISTINCT seq) AS seqs, \
                 MAX(seq) AS max_seq FROM samples WHERE device = '{d}' AND session = '{session}'"
            ))
            .unwrap();
        let g = |c: &str| {
            df.column(c)
                .unwrap()
                .cast(&DataType::UInt64)
                .unwrap()
                .u64()
                .unwrap()
                .get(0)
                .unwrap_or(0)
        };
        assert_eq!(g("seqs"), g("max_seq") + 1, "{d}: every seq stored");
        assert_eq!(g("samples"), g("times"), "{d}: no sample stored twice");
        assert_eq!(g("samples"), *n, "{d}: every sample of the walk stored");
    }
}

/// Re-sends what was still unacknowledged when the walks ended (a short second run on the same
/// spools); then every spool is empty.
fn flush(devices: &[(&str, usize)], port: u16, dir: &Path) {
    for (d, k) in devices {
        let rep = Agent::start(agent(d, *k, port, &dir.join(d), 5.0))
            .unwrap()
            .wait()
            .unwrap();
        let st = rep.status.unwrap();
        assert_eq!(st.counters["spool_dropped_batches"], 0, "{d}");
        assert!(st.spool_depth <= 5, "{d}: spool depth {}", st.spool_depth);
    }
}

fn cloud_process(port: u16, store: &Path, dir: &Path, log: &str) -> Proc {
    let exe = std::env::current_exe().unwrap();
    let bin = exe.parent().unwrap().parent().unwrap().join("exo-cloud");
    assert!(bin.exists(), "{} is not built", bin.display());
    let cfg = dir.join("cloud.json5");
    let mut c = CloudConfig {
        store: store.to_path_buf(),
        ..Default::default()
    };
    c.zenoh.mode = "client".into();
    c.zenoh.connect = vec![format!("tcp/127.0.0.1:{port}")];
    c.ingest.roll_s = 1.0;
    std::fs::write(&cfg, serde_json::to_string(&c).unwrap()).unwrap();
    Proc::spawn(
        "cloud",
        &bin,
        &["serve".into(), "--config".into(), cfg.display().to_string()],
        &dir.join(log),
        &[("RUST_LOG", "info".into())],
    )
    .unwrap()
}

#[test]
fn the_cloud_process_killed_mid_stream_loses_nothing() {
    let dir = tempfile::tempdir().unwrap();
    let port = free_port().unwrap();
    let _r = router(port, &dir.path().join("router.log"));
    let store = dir.path().join("store");
    let mut cloud = cloud_process(port, &store, dir.path(), "cloud1.log");
    let devices = [("exo-c", 2usize), ("exo-d", 3usize)];
    let agents: Vec<Agent> = devices
        .iter()
        .map(|(d, k)| Agent::start(agent(d, *k, port, &dir.path().join(d), 30.0)).unwrap())
        .collect();
    std::thread::sleep(Duration::from_secs(8));
    signal(&cloud, libc::SIGKILL);
    let _ = cloud.wait_for(Duration::from_secs(5));
    std::thread::sleep(Duration::from_secs(3));
    let mut cloud = cloud_process(port, &store, dir.path(), "cloud2.log");
    let mut ticks = std::collections::BTreeMap::new();
    for (a, (d, _)) in agents.into_iter().zip(devices) {
        let session = a.session().to_string();
        let rep = a.wait().unwrap();
        assert!(
            rep.spool.resent > 0,
            "{d}: the unacknowledged batches were re-sent"
        );
        ticks.insert(d, (session, rep.rt.ticks));
    }
    flush(&devices, port, dir.path());
    std::thread::sleep(Duration::from_secs(2));
    cloud.stop(Duration::from_secs(60)).unwrap();
    exactly_once(&store, &ticks);
}
