//! Helpers shared by the cloud's integration tests (each test file is its own crate and takes
//! what it uses).
#![allow(dead_code)]

use exo_schemas::messages::JsonMessage;
use exo_schemas::Ack;
use std::collections::BTreeMap;
use std::sync::{Arc, Mutex};
use zenoh::Wait;

/// A free TCP port on loopback.
pub fn free_port() -> u16 {
    std::net::TcpListener::bind("127.0.0.1:0")
        .unwrap()
        .local_addr()
        .unwrap()
        .port()
}

/// A device-side peer connected to one service only: no multicast and no gossip, so that the
/// services of tests running in parallel in this process never mesh with each other.
pub fn peer(connect: u16) -> zenoh::Session {
    let mut c = zenoh::Config::default();
    c.insert_json5("mode", r#""peer""#).unwrap();
    c.insert_json5("scouting/multicast/enabled", "false")
        .unwrap();
    c.insert_json5("scouting/gossip/enabled", "false").unwrap();
    c.insert_json5(
        "connect/endpoints",
        &format!(r#"["tcp/127.0.0.1:{connect}"]"#),
    )
    .unwrap();
    zenoh::open(c).wait().unwrap()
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
