//! The agent end to end on loopback Zenoh: the outbox across a restart, signed model and
//! template updates (accepted, rejected, rolled back) while estimates keep flowing.
//!
//! The acknowledging peer here is a small test peer standing in for the cloud's ingest: it
//! stores each batch once by (session, seq) and acknowledges the highest contiguous seq.

use ed25519_dalek::SigningKey;
use exo_edge::agent::{Agent, AgentConfig, AgentReport};
use exo_edge::source::SourceConfig;
use exo_schemas::keys::{device_key, Stream};
use exo_schemas::messages::JsonMessage;
use exo_schemas::{
    signing, Ack, DeviceStatus, ImuBatch, ModelManifest, ModelUpdate, PhaseEstimate,
};
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};
use zenoh::Wait;

const FLEET: &str = "test";
const DEVICE: &str = "exo-t1";

/// The agent binary's allocator (the loop thread's blocks recycled), as `exo-edge run` has it.
#[global_allocator]
static ALLOC: exo_edge::rtalloc::RtAlloc = exo_edge::rtalloc::RtAlloc;

fn fixture(name: &str) -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
        .join("tests/fixtures")
        .join(name)
}

fn free_port() -> u16 {
    exo_net::free_loopback_port().expect("a free loopback port")
}

fn key() -> SigningKey {
    SigningKey::from_bytes(&[7u8; 32])
}

fn base_config(spool: &Path, connect: Option<u16>) -> AgentConfig {
    let mut cfg = AgentConfig {
        fleet: FLEET.into(),
        device: DEVICE.into(),
        source: SourceConfig::Sim {
            layout: "hipexo10".into(),
            rate_hz: 100.0,
            seed: 3,
            subject: 0,
            minutes: 2.0,
            looping: true,
            walk: 0,
        },
        fleet_public_key: Some(hex::encode(key().verifying_key().as_bytes())),
        speed: 4.0,
        fleet_prior: false,
        ..Default::default()
    };
    cfg.spool.dir = spool.to_path_buf();
    cfg.spool.resend_after_s = 1.0;
    // The fixture is a `ci`-budget model (seconds of training): its (cos, sin) pair is far from
    // the unit circle. Loose output checks let it run, so that what these tests exercise is the
    // update machinery; non-finite outputs are still refused.
    cfg.core.checks.pair_norm = (0.05, 5.0);
    cfg.core.checks.stride_s = (0.2, 50.0);
    cfg.core.checks.standing_rate_hz = 0.0;
    if let Some(p) = connect {
        cfg.zenoh.connect = vec![format!("tcp/127.0.0.1:{p}")];
    }
    cfg
}

fn peer(port: u16) -> zenoh::Session {
    exo_net::ZenohConfig {
        listen: vec![exo_net::loopback(port)],
        ..Default::default()
    }
    .open()
    .expect("a listening peer on loopback")
}

/// Stored batches by session: seqs in arrival order, and how often each seq arrived.
#[derive(Default)]
struct Store {
    arrivals: BTreeMap<String, Vec<u64>>,
    stored: BTreeMap<String, BTreeMap<u64, usize>>,
}

/// The acknowledging test peer: subscribes to the device's batches, stores each once, acks
/// the highest contiguous seq of the session.
fn ack_peer(session: &zenoh::Session) -> (Arc<Mutex<Store>>, zenoh::pubsub::Subscriber<()>) {
    let store = Arc::new(Mutex::new(Store::default()));
    let s2 = store.clone();
    let ack_pub = session
        .declare_publisher(device_key(FLEET, DEVICE, Stream::Ack).unwrap())
        .wait()
        .unwrap();
    let sub = session
        .declare_subscriber(device_key(FLEET, DEVICE, Stream::Imu).unwrap())
        .callback(move |s| {
            let b = ImuBatch::decode(&s.payload().to_bytes()).expect("valid batch");
            let mut st = s2.lock().unwrap();
            st.arrivals
                .entry(b.session.clone())
                .or_default()
                .push(b.seq);
            let m = st.stored.entry(b.session.clone()).or_default();
            *m.entry(b.seq).or_default() += 1;
            let mut top = None;
            for (i, k) in m.keys().enumerate() {
                if *k != i as u64 {
                    break;
                }
                top = Some(*k);
            }
            if let Some(seq) = top {
                let ack = Ack {
                    fleet: FLEET.into(),
                    device: DEVICE.into(),
                    session: b.session.clone(),
                    seq,
                };
                ack_pub.put(ack.encode().unwrap()).wait().unwrap();
            }
        })
        .wait()
        .unwrap();
    (store, sub)
}

fn run_for(cfg: AgentConfig) -> AgentReport {
    Agent::start(cfg).unwrap().wait().unwrap()
}

#[test]
fn outbox_survives_a_restart_and_resends_exactly_once_in_order() {
    let spool = tempfile::tempdir().unwrap();
    // Run 1: nobody acknowledges (the cloud is down); every batch stays spooled.
    let mut c1 = base_config(spool.path(), None);
    c1.session = Some("run1".into());
    c1.duration_s = Some(3.0);
    c1.speed = 20.0;
    let r1 = run_for(c1);
    let st1 = r1.status.expect("status");
    let spooled = st1.spool_depth;
    assert!(spooled >= 29, "spooled {spooled}");

    // Run 2: the acknowledging peer is up; the agent restarts on the same spool.
    let port = free_port();
    let z = peer(port);
    let (store, _sub) = ack_peer(&z);
    let mut c2 = base_config(spool.path(), Some(port));
    c2.session = Some("run2".into());
    c2.duration_s = Some(12.0);
    c2.speed = 2.0;
    let r2 = run_for(c2);
    let st = store.lock().unwrap();
    let old = st.arrivals.get("run1").cloned().unwrap_or_default();
    assert_eq!(
        old,
        (0..spooled).collect::<Vec<_>>(),
        "run1 batches re-sent in order, each once"
    );
    assert!(st.stored["run1"].values().all(|n| *n == 1));
    let live = &st.stored["run2"];
    assert!(live.len() >= 100, "live batches {}", live.len());
    let s2 = r2.status.expect("status");
    assert_eq!(s2.counters["spool_recovered"], spooled);
    // Everything but possibly the last few live batches (acks in flight at the stop) is gone.
    assert!(s2.spool_depth <= 5, "spool depth {}", s2.spool_depth);
    assert_eq!(s2.counters["spool_dropped_batches"], 0);
}

fn signed_model(
    dir: &Path,
    version: u64,
    sk: &SigningKey,
    edit: impl Fn(&mut ModelManifest),
) -> Vec<u8> {
    let mut man =
        ModelManifest::decode(&std::fs::read(dir.join("manifest.json")).unwrap()).unwrap();
    man.version = version;
    edit(&mut man);
    signing::sign_manifest(sk, &mut man).unwrap();
    ModelUpdate {
        manifest: man,
        onnx: std::fs::read(dir.join("model.onnx")).unwrap(),
    }
    .encode()
    .unwrap()
}

/// The config with the fixture, signed as version 1, as the startup model (in a temporary
/// folder the caller keeps), running for up to 10 minutes.
fn with_startup_model(mut cfg: AgentConfig) -> (AgentConfig, tempfile::TempDir) {
    let dir = tempfile::tempdir().unwrap();
    let frame =
        ModelUpdate::decode(&signed_model(&fixture("tiny-hipexo10"), 1, &key(), |_| {})).unwrap();
    std::fs::write(
        dir.path().join("manifest.json"),
        frame.manifest.encode().unwrap(),
    )
    .unwrap();
    std::fs::write(dir.path().join("model.onnx"), &frame.onnx).unwrap();
    cfg.model = Some(dir.path().to_path_buf());
    cfg.duration_s = Some(600.0);
    (cfg, dir)
}

/// Listens to the device: phase estimates per second of wall time and the latest status.
struct Watch {
    phase_times: Arc<Mutex<Vec<Instant>>>,
    status: Arc<Mutex<Option<DeviceStatus>>>,
    _subs: Vec<zenoh::pubsub::Subscriber<()>>,
}

fn watch(z: &zenoh::Session) -> Watch {
    let phase_times = Arc::new(Mutex::new(Vec::new()));
    let status = Arc::new(Mutex::new(None));
    let (p2, s2) = (phase_times.clone(), status.clone());
    let a = z
        .declare_subscriber(device_key(FLEET, DEVICE, Stream::Phase).unwrap())
        .callback(move |s| {
            PhaseEstimate::decode(&s.payload().to_bytes()).expect("valid estimate");
            p2.lock().unwrap().push(Instant::now());
        })
        .wait()
        .unwrap();
    let b = z
        .declare_subscriber(device_key(FLEET, DEVICE, Stream::Status).unwrap())
        .callback(move |s| {
            *s2.lock().unwrap() = Some(DeviceStatus::decode(&s.payload().to_bytes()).unwrap());
        })
        .wait()
        .unwrap();
    Watch {
        phase_times,
        status,
        _subs: vec![a, b],
    }
}

fn wait_status(
    w: &Watch,
    what: &str,
    timeout_s: f64,
    f: impl Fn(&DeviceStatus) -> bool,
) -> DeviceStatus {
    let t0 = Instant::now();
    loop {
        if let Some(s) = w.status.lock().unwrap().clone() {
            if f(&s) {
                return s;
            }
        }
        assert!(
            t0.elapsed().as_secs_f64() < timeout_s,
            "timed out waiting for {what}: {:?}",
            w.status.lock().unwrap()
        );
        std::thread::sleep(Duration::from_millis(50));
    }
}

fn counter(s: &DeviceStatus, k: &str) -> u64 {
    s.counters.get(k).copied().unwrap_or(0)
}

#[test]
fn bad_model_updates_are_rejected_while_estimates_continue() {
    let spool = tempfile::tempdir().unwrap();
    let port = free_port();
    let z = peer(port);
    let w = watch(&z);
    let _acks = ack_peer(&z);
    let sk = key();
    let tiny = fixture("tiny-hipexo10");
    let (cfg, _start_dir) = with_startup_model(base_config(spool.path(), Some(port)));
    let agent = Agent::start(cfg).unwrap();
    let model_pub = z
        .declare_publisher(device_key(FLEET, DEVICE, Stream::Model).unwrap())
        .wait()
        .unwrap();
    wait_status(&w, "first status", 30.0, |s| s.model_version == 1);

    let forged = signed_model(&tiny, 2, &SigningKey::from_bytes(&[9u8; 32]), |_| {});
    let good = signed_model(&tiny, 2, &sk, |_| {});
    let truncated = good[..good.len() / 2].to_vec();
    // A consistent manifest for the 21-channel layout around the same graph.
    let wrong_layout = signed_model(&tiny, 3, &sk, |m| {
        m.layout = "paper21".into();
        m.inputs[0].shape = vec![1, 21, 50];
        m.normalisation.mean = vec![0.0; 21];
        m.normalisation.std = vec![1.0; 21];
    });
    // A look-back longer than the loop's window keeps (core.max_window, 400 by default).
    let too_long = signed_model(&tiny, 3, &sk, |m| {
        m.window = 500;
        m.inputs[0].shape = vec![1, 10, 500];
    });
    let nan = signed_model(&fixture("tiny-hipexo10-nan"), 4, &sk, |_| {});
    let cases: [(&str, Vec<u8>, &str); 5] = [
        ("forged", forged, "update_rejected_signature"),
        ("truncated", truncated, "update_rejected_malformed"),
        ("wrong layout", wrong_layout, "update_rejected_contract"),
        (
            "window over core.max_window",
            too_long,
            "update_rejected_contract",
        ),
        ("NaN-producing", nan, "update_rejected_canary"),
    ];
    let mut seen: Vec<&str> = Vec::new();
    for (what, bytes, ctr) in cases {
        seen.push(ctr);
        let n = seen.iter().filter(|c| **c == ctr).count() as u64;
        let before = w.phase_times.lock().unwrap().len();
        model_pub.put(bytes).wait().unwrap();
        let s = wait_status(&w, what, 60.0, |s| counter(s, ctr) >= n);
        assert_eq!(
            s.model_version, 1,
            "{what}: the running model keeps running"
        );
        let lu = s.last_update.clone().expect("outcome reported");
        assert!(!lu.accepted, "{what}: {lu:?}");
        if what.starts_with("window") {
            assert!(lu.reason.contains("window 500"), "{lu:?}");
        }
        let after = w.phase_times.lock().unwrap().len();
        assert!(after > before, "{what}: estimates kept flowing");
    }
    // A good, signed, newer model is canaried and swapped in.
    model_pub.put(good).wait().unwrap();
    let s = wait_status(&w, "accepted update", 60.0, |s| s.model_version == 2);
    assert!(s.last_update.as_ref().unwrap().accepted);
    assert_eq!(counter(&s, "update_model_accepted"), 1);
    assert!(
        counter(&s, "loop_alloc_ticks") >= 1,
        "the heartbeat counts them"
    );
    let rep = agent.stop().unwrap();
    assert!(rep.rt.counters.model_ticks > 0);
    // The loop thread called the system allocator only on the first ticks of each of its two
    // models (3 ticks each here: the blocks of a first run on a window, before the thread's
    // free lists have them); on every other tick tract's tensors were recycled, through the
    // rejected updates too.
    let rt = &rep.rt;
    assert!(rt.alloc.recycled >= rt.counters.model_ticks, "{rt:?}");
    assert!(rt.alloc_ticks <= 10, "{rt:?}");
}

/// An update to a model of another look-back (the 50-sample fixture running, the edge
/// default's 100-sample model arriving) is accepted, and its estimates start on the tick after
/// the swap with a full window: the loop's window already kept the samples, so none of the new
/// model's estimates is a warm-up one.
#[test]
fn an_update_to_another_look_back_runs_from_its_first_tick() {
    let spool = tempfile::tempdir().unwrap();
    let port = free_port();
    let z = peer(port);
    let w = watch(&z);
    let flags = Arc::new(Mutex::new(Vec::<(u64, u32)>::new()));
    let f2 = flags.clone();
    let _sub = z
        .declare_subscriber(device_key(FLEET, DEVICE, Stream::Phase).unwrap())
        .callback(move |s| {
            let e = PhaseEstimate::decode(&s.payload().to_bytes()).expect("valid estimate");
            f2.lock().unwrap().push((e.model_version, e.flags.0));
        })
        .wait()
        .unwrap();
    let (mut cfg, _start_dir) = with_startup_model(base_config(spool.path(), Some(port)));
    // The fixture and a trained model disagree on the phase; what is tested here is the window.
    cfg.canary.max_disagreement_pct = 100.0;
    let agent = Agent::start(cfg).unwrap();
    let model_pub = z
        .declare_publisher(device_key(FLEET, DEVICE, Stream::Model).unwrap())
        .wait()
        .unwrap();
    wait_status(&w, "first status", 30.0, |s| s.model_version == 1);
    let base = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("models/base-hipexo10");
    model_pub
        .put(signed_model(&base, 2, &key(), |m| {
            assert_eq!(m.window, 100)
        }))
        .wait()
        .unwrap();
    let s = wait_status(&w, "accepted update", 90.0, |s| s.model_version == 2);
    assert!(s.last_update.as_ref().unwrap().accepted, "{s:?}");
    let t0 = Instant::now();
    let v2 = loop {
        let v2: Vec<u32> = flags
            .lock()
            .unwrap()
            .iter()
            .filter(|(v, _)| *v == 2)
            .map(|(_, f)| *f)
            .collect();
        if v2.len() >= 200 || t0.elapsed().as_secs_f64() > 30.0 {
            break v2;
        }
        std::thread::sleep(Duration::from_millis(50));
    };
    assert!(v2.len() >= 200, "{} estimates of the new model", v2.len());
    assert!(
        v2.iter().all(|f| f & exo_schemas::PhaseFlags::WARMUP == 0),
        "warm-up after the swap"
    );
    let from_model = v2
        .iter()
        .filter(|f| *f & exo_schemas::PhaseFlags::FALLBACK == 0)
        .count();
    assert!(from_model > v2.len() / 2, "{from_model} of {}", v2.len());
    let rep = agent.stop().unwrap();
    assert_eq!(rep.rt.counters.model_errors, 0, "{:?}", rep.rt);
}

#[test]
fn a_model_that_trips_the_output_checks_after_the_swap_is_rolled_back() {
    let spool = tempfile::tempdir().unwrap();
    let port = free_port();
    let z = peer(port);
    let w = watch(&z);
    let sk = key();
    let (mut cfg, _start_dir) = with_startup_model(base_config(spool.path(), Some(port)));
    // A canary that lets everything through, so that only the loop's own watch can catch it.
    cfg.canary.min_windows = 0;
    cfg.canary.max_invalid_fraction = 1.0;
    cfg.canary.max_disagreement_pct = 100.0;
    let agent = Agent::start(cfg).unwrap();
    wait_status(&w, "first status", 30.0, |s| s.model_version == 1);
    let model_pub = z
        .declare_publisher(device_key(FLEET, DEVICE, Stream::Model).unwrap())
        .wait()
        .unwrap();
    model_pub
        .put(signed_model(&fixture("tiny-hipexo10-nan"), 5, &sk, |_| {}))
        .wait()
        .unwrap();
    let s = wait_status(&w, "rollback", 60.0, |s| {
        counter(s, "update_model_rolled_back") >= 1
    });
    assert_eq!(s.model_version, 1);
    let lu = s.last_update.clone().unwrap();
    assert_eq!(lu.version, 5);
    assert!(!lu.accepted && lu.reason.contains("rolled back"), "{lu:?}");
    // The restored model estimates again.
    let before = agent.status().unwrap().counters["model_ticks"];
    wait_status(&w, "model ticks after rollback", 30.0, |s| {
        counter(s, "model_ticks") > before + 50
    });
    agent.stop().unwrap();
}

#[test]
fn templates_are_verified_against_key_joint_and_limits() {
    let spool = tempfile::tempdir().unwrap();
    let port = free_port();
    let z = peer(port);
    let w = watch(&z);
    let sk = key();
    let mut cfg = base_config(spool.path(), Some(port));
    cfg.duration_s = Some(600.0);
    let agent = Agent::start(cfg).unwrap();
    wait_status(&w, "first status", 30.0, |_| true);
    let tpl_pub = z
        .declare_publisher(device_key(FLEET, DEVICE, Stream::Template).unwrap())
        .wait()
        .unwrap();
    let prior = exo_edge::template::FleetPrior::simulate("hipexo10", 100.0, 1, 2, 1.0).unwrap();
    let base = prior.templates[0][&exo_schemas::Terrain::LW].clone();
    let mk =
        |version: u64, key: &SigningKey, edit: &dyn Fn(&mut exo_schemas::TrajectoryTemplate)| {
            let mut t = base.clone();
            t.version = version;
            t.user = DEVICE.into();
            edit(&mut t);
            signing::sign_template(key, &mut t).unwrap();
            t.encode().unwrap()
        };
    let cases: Vec<(&str, Vec<u8>, &str)> = vec![
        (
            "forged",
            mk(2, &SigningKey::from_bytes(&[9u8; 32]), &|_| {}),
            "update_rejected_signature",
        ),
        (
            "wrong joint",
            mk(2, &sk, &|t| t.joint = "knee_l".into()),
            "update_rejected_contract",
        ),
        (
            "other user",
            mk(2, &sk, &|t| t.user = "exo-999".into()),
            "update_rejected_contract",
        ),
        (
            "over the velocity limit",
            mk(2, &sk, &|t| t.bounds.max_vel_deg_s = 2000.0),
            "update_rejected_limits",
        ),
        (
            "garbage",
            b"{\"kind\":\"TrajectoryTemplate\"".to_vec(),
            "update_rejected_malformed",
        ),
    ];
    for (what, bytes, ctr) in cases {
        tpl_pub.put(bytes).wait().unwrap();
        let s = wait_status(&w, what, 30.0, |s| counter(s, ctr) >= 1);
        assert!(!s.last_update.clone().unwrap().accepted, "{what}");
        assert!(s.template_versions.is_empty(), "{what}: nothing installed");
    }
    tpl_pub.put(mk(2, &sk, &|_| {})).wait().unwrap();
    let s = wait_status(&w, "installed template", 30.0, |s| {
        !s.template_versions.is_empty()
    });
    assert_eq!(s.template_versions.get("LW/hip_l"), Some(&2));
    // Not newer: rejected.
    tpl_pub.put(mk(2, &sk, &|_| {})).wait().unwrap();
    wait_status(&w, "stale template", 30.0, |s| {
        counter(s, "update_rejected_stale") >= 1
    });
    agent.stop().unwrap();
}

#[test]
fn the_example_config_parses_and_bad_configs_say_where() {
    let p = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("config/example.json5");
    let cfg = AgentConfig::read(&p).unwrap();
    assert_eq!(
        cfg.spool.full_policy,
        exo_edge::spool::FullPolicy::DropOldest
    );
    assert_eq!(cfg.batch_samples, 10);
    let d = tempfile::tempdir().unwrap();
    let bad = d.path().join("bad.json5");
    std::fs::write(&bad, "{ spool: { dir: 'x', fsync_evry: 3 } }").unwrap();
    let e = AgentConfig::read(&bad).unwrap_err().to_string();
    assert!(e.contains("fsync_evry") && e.contains("bad.json5"), "{e}");
    let c = AgentConfig {
        device: "bad/id".into(),
        ..Default::default()
    };
    assert!(Agent::start(c).is_err());
}

#[test]
fn dataset_replay_yields_every_sample_in_order_then_ends() {
    use exo_edge::source::{RecordingSource, SampleSource};
    let d = tempfile::tempdir().unwrap();
    let recs = exo_sim::simulate_sessions("hipexo10", 100.0, 5, 0..1, 0.5).unwrap();
    for r in &recs {
        exo_gait::dataset::write_recording(d.path(), r, true).unwrap();
    }
    exo_gait::dataset::DatasetInfo {
        format: "exo-dataset".into(),
        version: 1,
        layout: "hipexo10".into(),
        rate_hz: 100.0,
        source: "simulator".into(),
        seed: Some(5),
        generator: "test".into(),
        subjects: vec!["SIM001".into()],
        notes: serde_json::json!({}),
    }
    .write(d.path())
    .unwrap();
    let mut src = RecordingSource::dataset(d.path(), None, false).unwrap();
    assert_eq!(src.layout().id, "hipexo10");
    let mut x = [0f32; 10];
    let (mut n, mut last) = (0usize, -1.0f64);
    while let Some(t) = src.next_sample(&mut x).unwrap() {
        assert!(t > last, "time goes forward");
        assert_eq!(x[0], recs[0].channels[0][n], "sample {n}");
        last = t;
        n += 1;
    }
    assert_eq!(n, recs[0].len());
    // A missing folder is a typed error naming it.
    let e = RecordingSource::dataset(&d.path().join("nope"), None, false)
        .err()
        .unwrap()
        .to_string();
    assert!(e.contains("nope"), "{e}");
}

/// A simulated wearer whose driver stalls once (the thread sleeps 30 ms inside the read: the
/// CPU is taken from the loop, as a preemption or the host's steal would) and once takes
/// 30 ms of work (a busy read): two deadline misses, told apart by the thread's CPU clock.
struct StallingSource {
    inner: exo_edge::source::RecordingSource,
    n: u64,
}

impl exo_edge::source::SampleSource for StallingSource {
    fn layout(&self) -> &'static exo_schemas::SensorLayout {
        self.inner.layout()
    }
    fn rate_hz(&self) -> f64 {
        self.inner.rate_hz()
    }
    fn next_sample(
        &mut self,
        out: &mut [f32],
    ) -> Result<Option<f64>, exo_edge::source::SourceError> {
        self.n += 1;
        if self.n == 150 {
            std::thread::sleep(Duration::from_millis(30));
        }
        if self.n == 250 {
            let t0 = Instant::now();
            while t0.elapsed() < Duration::from_millis(30) {
                std::hint::spin_loop();
            }
        }
        self.inner.next_sample(out)
    }
    fn describe(&self) -> String {
        "simulator with one stall and one slow read".into()
    }
}

#[test]
fn a_deadline_miss_says_whether_the_loop_thread_was_run() {
    let dir = tempfile::tempdir().unwrap();
    let mut cfg = base_config(&dir.path().join("spool"), None);
    cfg.speed = 1.0;
    cfg.duration_s = Some(3.5);
    let source = StallingSource {
        inner: cfg.source.open().unwrap(),
        n: 0,
    };
    let rep = Agent::start_with(cfg, Box::new(source), None)
        .unwrap()
        .wait()
        .unwrap();
    let rt = rep.rt;
    eprintln!(
        "misses {} (thread not run {}), worst {:.0} µs wall / {:.0} µs CPU",
        rt.deadline_misses, rt.misses_not_run, rt.worst_miss_us, rt.worst_miss_cpu_us
    );
    assert!(rt.deadline_misses >= 2, "{rt:?}");
    assert!(rt.misses_not_run >= 1, "the stall: {rt:?}");
    assert!(
        rt.deadline_misses - rt.misses_not_run >= 1,
        "the slow read ran on the CPU: {rt:?}"
    );
    assert!(rt.worst_miss_us >= 30_000.0, "{rt:?}");
}
