//! Edge agents streaming into the real cloud service over loopback Zenoh: every batch stored
//! exactly once, across a restart of the cloud in the middle of the stream, and the stored
//! estimates scored against the stored labels by the cloud's own query.

use exo_cloud::analytics::Tables;
use exo_cloud::service::{CloudConfig, Service};
use exo_edge::agent::{Agent, AgentConfig};
use exo_edge::source::SourceConfig;
use polars::prelude::*;
use std::collections::BTreeMap;
use std::path::Path;
use std::time::Duration;

fn free_port() -> u16 {
    std::net::TcpListener::bind("127.0.0.1:0")
        .unwrap()
        .local_addr()
        .unwrap()
        .port()
}

fn cloud(port: u16, store: &Path) -> Service {
    let mut cfg = CloudConfig {
        store: store.to_path_buf(),
        ..Default::default()
    };
    cfg.zenoh.listen = vec![format!("tcp/127.0.0.1:{port}")];
    cfg.ingest.roll_s = 1.0;
    Service::start(cfg).unwrap()
}

fn agent(device: &str, subject: usize, port: u16, spool: &Path, seconds: f64) -> AgentConfig {
    let mut cfg = AgentConfig {
        fleet: "clinic".into(),
        device: device.into(),
        source: SourceConfig::Sim {
            layout: "hipexo10".into(),
            rate_hz: 100.0,
            seed: 11,
            subject,
            minutes: 2.0,
            looping: true,
        },
        speed: 5.0,
        duration_s: Some(seconds),
        fleet_prior: false,
        ..Default::default()
    };
    cfg.spool.dir = spool.to_path_buf();
    cfg.spool.resend_after_s = 1.0;
    cfg.zenoh.connect = vec![format!("tcp/127.0.0.1:{port}")];
    cfg
}

/// (device, session) → (distinct sample times, samples, distinct seqs, max seq) from the
/// stored Parquet.
fn stored(root: &Path) -> BTreeMap<(String, String), (u64, u64, u64, u64)> {
    let t = Tables::open(root).unwrap();
    let df = t
        .sql(
            "SELECT device, session, COUNT(*) AS samples, COUNT(DISTINCT seq) AS seqs, \
             MAX(seq) AS max_seq, COUNT(DISTINCT t_s) AS times FROM samples GROUP BY device, session",
        )
        .unwrap();
    let u = |c: &str| {
        df.column(c)
            .unwrap()
            .cast(&DataType::UInt64)
            .unwrap()
            .u64()
            .unwrap()
            .clone()
    };
    let (n, s, m, t) = (u("samples"), u("seqs"), u("max_seq"), u("times"));
    let d = df.column("device").unwrap().str().unwrap().clone();
    let ss = df.column("session").unwrap().str().unwrap().clone();
    (0..df.height())
        .map(|i| {
            (
                (
                    d.get(i).unwrap().to_string(),
                    ss.get(i).unwrap().to_string(),
                ),
                (
                    t.get(i).unwrap(),
                    n.get(i).unwrap(),
                    s.get(i).unwrap(),
                    m.get(i).unwrap(),
                ),
            )
        })
        .collect()
}

#[test]
fn agents_stream_into_the_cloud_exactly_once_across_a_cloud_restart() {
    let dir = tempfile::tempdir().unwrap();
    let store = dir.path().join("store");
    let port = free_port();
    let mut svc = cloud(port, &store);
    let devices = [("exo-a", 0usize), ("exo-b", 1usize)];
    let agents: Vec<Agent> = devices
        .iter()
        .map(|(d, k)| Agent::start(agent(d, *k, port, &dir.path().join(d), 60.0)).unwrap())
        .collect();
    // Mid-stream (about 25 s of samples in): the cloud goes away for 2 s and comes back.
    std::thread::sleep(Duration::from_secs(5));
    svc.stop().unwrap();
    std::thread::sleep(Duration::from_secs(2));
    svc = cloud(port, &store);
    let mut sessions = BTreeMap::new();
    for (a, (d, _)) in agents.into_iter().zip(devices) {
        let session = a.session().to_string();
        let r = a.wait().unwrap();
        assert!(r.rt.ticks >= 5900, "{d}: {} ticks", r.rt.ticks);
        assert!(
            r.spool.resent > 0,
            "{d}: the batches published while the cloud was down were re-sent"
        );
        sessions.insert(d.to_string(), (session, r.rt.ticks));
    }
    // The last batches' acks may still have been in flight when the agents stopped: a short
    // second run on each spool re-sends whatever was not acknowledged.
    for (d, k) in devices {
        let r = Agent::start(agent(d, k, port, &dir.path().join(d), 15.0))
            .unwrap()
            .wait()
            .unwrap();
        let st = r.status.unwrap();
        assert_eq!(st.counters["spool_dropped_batches"], 0);
        assert!(st.spool_depth <= 5, "{d}: spool depth {}", st.spool_depth);
    }
    svc.stop().unwrap();
    let got = stored(&store);
    for (d, (session, ticks)) in &sessions {
        let (times, samples, seqs, max_seq) = got[&(d.clone(), session.clone())];
        assert_eq!(seqs, max_seq + 1, "{d}: every seq 0..={max_seq} stored");
        assert_eq!(samples, times, "{d}: no sample stored twice");
        assert_eq!(samples, *ticks, "{d}: every sample of the walk stored");
    }
    let t = Tables::open(&store).unwrap();
    let sess = t
        .sql("SELECT COUNT(*) AS n FROM sessions WHERE source = 'live'")
        .unwrap();
    assert!(
        sess.column("n")
            .unwrap()
            .cast(&DataType::UInt64)
            .unwrap()
            .u64()
            .unwrap()
            .get(0)
            >= Some(4)
    );
    // Estimates and heartbeats were stored alongside.
    let est = t
        .sql("SELECT device, COUNT(*) AS n FROM estimates GROUP BY device")
        .unwrap();
    assert_eq!(est.height(), 2);
    let ov = t.builtin("fleet-overview", &Default::default()).unwrap();
    assert_eq!(ov.height(), 2, "{ov}");
}
