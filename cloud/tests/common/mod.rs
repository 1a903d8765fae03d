//! Helpers shared by the cloud's integration tests (each test file is its own crate and takes
//! what it uses).
#![allow(dead_code)]

use exo_schemas::messages::JsonMessage;
use exo_schemas::Ack;
use std::collections::BTreeMap;
use std::sync::{Arc, Mutex};
use zenoh::Wait;

/// Simulated hipexo10 walking of `subjects` at 100 Hz (`minutes` each, `seed`), written as a
/// dataset folder at `data` (docs/datasets.md); the recordings.
pub fn write_sim_dataset(
    data: &std::path::Path,
    seed: u64,
    subjects: std::ops::Range<usize>,
    minutes: f64,
) -> Vec<exo_gait::recording::Recording> {
    let recs = exo_sim::simulate_sessions("hipexo10", 100.0, seed, subjects, minutes).unwrap();
    for r in &recs {
        exo_gait::dataset::write_recording(data, r, true).unwrap();
    }
    exo_gait::dataset::DatasetInfo {
        format: "exo-dataset".into(),
        version: 1,
        layout: "hipexo10".into(),
        rate_hz: 100.0,
        source: "simulator".into(),
        seed: Some(seed),
        generator: "test".into(),
        subjects: recs.iter().map(|r| r.subject.clone()).collect(),
        notes: serde_json::json!({}),
    }
    .write(data)
    .unwrap();
    recs
}

/// A free TCP port on loopback.
pub fn free_port() -> u16 {
    exo_net::free_loopback_port().expect("a free loopback port")
}

/// A device-side peer connected to one service only: no multicast and no gossip, so that the
/// services of tests running in parallel in this process never mesh with each other.
pub fn peer(connect: u16) -> zenoh::Session {
    let mut c = exo_net::ZenohConfig {
        connect: vec![exo_net::loopback(connect)],
        ..Default::default()
    }
    .build()
    .unwrap();
    exo_net::set(&mut c, "scouting/gossip/enabled", &false).unwrap();
    exo_net::open(c).unwrap()
}

/// The highest acknowledged seq per `device/session`, as the acks arrive.
pub fn ack_watch(
    s: &zenoh::Session,
) -> (
    Arc<Mutex<BTreeMap<String, u64>>>,
    zenoh::pubsub::Subscriber<()>,
) {
    let acks: Arc<Mutex<BTreeMap<String, u64>>> = Arc::default();
    let a2 = acks.clone();
    let sub = s
        .declare_subscriber("exo/*/*/ack")
        .callback(move |smp| {
            if let Ok(a) = Ack::decode(&smp.payload().to_bytes()) {
                let mut m = a2.lock().unwrap();
                let e = m.entry(format!("{}/{}", a.device, a.session)).or_insert(0);
                *e = (*e).max(a.seq);
            }
        })
        .wait()
        .unwrap();
    (acks, sub)
}
