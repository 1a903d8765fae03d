//! The fleet under mTLS and access control, end to end on loopback: a real `exo-router`
//! process with the committed site-router config, certificates issued by the committed PKI
//! script, the ACL generated from an inventory; the real cloud service and a real edge agent.
//! A device may stream only as itself: its own data are stored, what it publishes on another
//! device's keys is denied by the router and nothing of it is stored; it cannot push models;
//! a model pushed on the right key by the cloud identity but signed with a key the device does
//! not pin is rejected by the edge; a peer without a fleet certificate cannot connect at all.

use exo_cloud::analytics::Tables;
use exo_cloud::service::{CloudConfig, Service};
use exo_edge::agent::{Agent, AgentConfig};
use exo_edge::source::SourceConfig;
use exo_fleet::procs::{free_port, wait_listening, Proc};
use exo_router::acl::{router_config, Device, Inventory};
use exo_schemas::keys::{device_key, Stream};
use exo_schemas::ImuBatch;
use serde_json::{json, Value};
use std::path::{Path, PathBuf};
use std::time::Duration;
use zenoh::Wait;

const FLEET: &str = "clinic";

fn repo() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../..")
}

fn issue(pki: &Path, args: &[&str]) {
    let out = std::process::Command::new("bash")
        .arg(repo().join("deploy/pki/issue.sh"))
        .args(args.iter().take(1))
        .arg(pki)
        .args(args.iter().skip(1))
        .output()
        .expect("running issue.sh");
    assert!(
        out.status.success(),
        "issue.sh {args:?}: {}",
        String::from_utf8_lossy(&out.stderr)
    );
}

fn read_json5(p: &Path) -> Value {
    json5::from_str(&std::fs::read_to_string(p).unwrap()).unwrap()
}

/// A client config from the committed device/cloud file, pointed at this test's router and
/// certificates.
fn client_config(dir: &Path, template: &str, pki: &Path, name: &str, port: u16) -> PathBuf {
    let mut c = read_json5(&repo().join("deploy/zenoh").join(template));
    c["connect"]["endpoints"] = json!([format!("tls/localhost:{port}")]);
    let tls = &mut c["transport"]["link"]["tls"];
    tls["root_ca_certificate"] = json!(pki.join("ca.pem"));
    tls["connect_certificate"] = json!(pki.join(format!("{name}.pem")));
    tls["connect_private_key"] = json!(pki.join(format!("{name}.key")));
    let p = dir.join(format!("{name}-zenoh.json5"));
    std::fs::write(&p, c.to_string()).unwrap();
    p
}

fn batch(device: &str, session: &str, seq: u64) -> ImuBatch {
    ImuBatch {
        fleet: FLEET.into(),
        device: device.into(),
        session: session.into(),
        seq,
        sample_rate_hz: 100.0,
        layout: "hipexo10".into(),
        t_s: (0..10).map(|i| (seq * 10 + i) as f64 / 100.0).collect(),
        samples: vec![0.1; 100],
    }
}

#[test]
fn under_mtls_and_acl_a_device_streams_only_as_itself() {
    if std::process::Command::new("openssl")
        .arg("version")
        .output()
        .is_err()
    {
        eprintln!("SKIPPED: openssl is not installed (the PKI script needs it)");
        return;
    }
    let dir = tempfile::tempdir().unwrap();
    let pki = dir.path().join("pki");
    issue(&pki, &["ca"]);
    issue(
        &pki,
        &["router", "site-router", "DNS:localhost", "IP:127.0.0.1"],
    );
    for d in ["exo-01", "exo-02"] {
        issue(&pki, &["device", d]);
    }
    issue(&pki, &["cloud", "cloud"]);

    // The committed site-router config with this test's endpoint and files, and the ACL
    // generated from the inventory.
    let port = free_port().unwrap();
    let base = dir.path().join("site-base.json5");
    let mut b = read_json5(&repo().join("deploy/zenoh/site-router.json5"));
    b["listen"]["endpoints"] = json!([format!("tls/127.0.0.1:{port}")]);
    b["connect"]["endpoints"] = json!([]);
    let tls = &mut b["transport"]["link"]["tls"];
    tls["root_ca_certificate"] = json!(pki.join("ca.pem"));
    for (k, f) in [
        ("listen_certificate", "site-router.pem"),
        ("listen_private_key", "site-router.key"),
        ("connect_certificate", "site-router.pem"),
        ("connect_private_key", "site-router.key"),
    ] {
        tls[k] = json!(pki.join(f));
    }
    std::fs::write(&base, b.to_string()).unwrap();
    let inv = Inventory {
        fleet: FLEET.into(),
        cloud_cert_cn: "cloud".into(),
        analyst_cert_cns: vec![],
        devices: ["exo-01", "exo-02"]
            .map(|id| Device {
                id: id.into(),
                cert_cn: None,
            })
            .to_vec(),
    };
    let router_cfg = dir.path().join("site-router.json5");
    std::fs::write(
        &router_cfg,
        router_config(&inv, Some(&base)).unwrap().to_string(),
    )
    .unwrap();
    let mut router = Proc::spawn(
        "router",
        &Path::new(env!("CARGO_BIN_EXE_exo-fleet")).with_file_name("exo-router"),
        &[
            "serve".into(),
            "--config".into(),
            router_cfg.display().to_string(),
        ],
        &dir.path().join("router.log"),
        &[("RUST_LOG", "info".into())],
    )
    .unwrap();
    wait_listening(port, Duration::from_secs(20), "the router").unwrap();

    // The cloud, as the cloud identity.
    let store = dir.path().join("store");
    let mut cc = CloudConfig {
        store: store.clone(),
        subscribe: vec![format!("exo/{FLEET}/*")],
        ..Default::default()
    };
    cc.zenoh.mode = "client".into();
    cc.zenoh.config_file = Some(client_config(
        dir.path(),
        "cloud-client.json5",
        &pki,
        "cloud",
        port,
    ));
    cc.ingest.roll_s = 1.0;
    let svc = Service::start(cc).unwrap();

    // exo-01, with its own certificate, streams as itself.
    let dev_cfg = client_config(dir.path(), "device.json5", &pki, "exo-01", port);
    let mut ac = AgentConfig {
        fleet: FLEET.into(),
        device: "exo-01".into(),
        source: SourceConfig::Sim {
            layout: "hipexo10".into(),
            rate_hz: 100.0,
            seed: 3,
            subject: 0,
            minutes: 1.0,
            looping: true,
            walk: 0,
        },
        speed: 4.0,
        // Longer than the test needs: the agent is stopped once the forged push is counted (a
        // loaded machine takes seconds over the mTLS handshakes before the push is sent).
        duration_s: Some(240.0),
        fleet_prior: false,
        ..Default::default()
    };
    ac.zenoh.mode = "client".into();
    ac.zenoh.config_file = Some(dev_cfg.clone());
    let fleet_key = ed25519_dalek::SigningKey::from_bytes(&[5u8; 32]);
    ac.fleet_public_key = Some(hex::encode(fleet_key.verifying_key().as_bytes()));
    ac.spool.dir = dir.path().join("spool");
    ac.spool.resend_after_s = 1.0;
    let agent = Agent::start(ac).unwrap();
    let agent_started = std::time::Instant::now();

    // The same certificate, trying to be exo-02 and to push a model to exo-02.
    let mut zc = zenoh::Config::from_file(&dev_cfg).unwrap();
    zc.insert_json5("mode", "\"client\"").unwrap();
    let rogue = zenoh::open(zc)
        .wait()
        .expect("exo-01's certificate connects");
    let forged_key = device_key(FLEET, "exo-02", Stream::Imu).unwrap();
    let model_key = device_key(FLEET, "exo-02", Stream::Model).unwrap();
    let seen_model = std::sync::Arc::new(std::sync::atomic::AtomicU64::new(0));
    // exo-02's model key as the cloud would see it: nothing may arrive there from exo-01.
    let watcher = {
        let mut zc = zenoh::Config::from_file(client_config(
            dir.path(),
            "cloud-client.json5",
            &pki,
            "cloud",
            port,
        ))
        .unwrap();
        zc.insert_json5("mode", "\"client\"").unwrap();
        zenoh::open(zc).wait().unwrap()
    };
    let s = seen_model.clone();
    let _sub = watcher
        .declare_subscriber(&model_key)
        .callback(move |_| {
            s.fetch_add(1, std::sync::atomic::Ordering::SeqCst);
        })
        .wait()
        .unwrap();
    std::thread::sleep(Duration::from_secs(1));
    // The agent's session is up (and its subscriptions with it) once its batches reach the
    // cloud; a put before that would be lost, not refused (the mTLS handshake of a debug build
    // on a loaded machine can take longer than the second above).
    let t0 = std::time::Instant::now();
    while svc
        .counters()
        .received
        .load(std::sync::atomic::Ordering::SeqCst)
        == 0
    {
        assert!(
            t0.elapsed() < Duration::from_secs(15),
            "no batch of exo-01 reached the cloud in 15 s"
        );
        std::thread::sleep(Duration::from_millis(50));
    }
    // The cloud identity may push models; one signed with another key is refused by the edge.
    let (push, frame) = {
        use exo_schemas::messages::JsonMessage;
        let fixture = repo().join("edge/tests/fixtures/tiny-hipexo10");
        let mut man = exo_schemas::ModelManifest::decode(
            &std::fs::read(fixture.join("manifest.json")).unwrap(),
        )
        .unwrap();
        man.version = 7;
        let rogue_key = ed25519_dalek::SigningKey::from_bytes(&[6u8; 32]);
        exo_schemas::signing::sign_manifest(&rogue_key, &mut man).unwrap();
        let frame = exo_schemas::ModelUpdate {
            manifest: man,
            onnx: std::fs::read(fixture.join("model.onnx")).unwrap(),
        }
        .encode()
        .unwrap();
        // A client drops a put no subscriber is known to match, and the router may tell the
        // cloud's session of exo-01's model subscription a moment after exo-01's first batches
        // arrive: wait until the push has somewhere to go, so a refusal is what is measured.
        let push = watcher
            .declare_publisher(device_key(FLEET, "exo-01", Stream::Model).unwrap())
            .congestion_control(zenoh::qos::CongestionControl::Block)
            .wait()
            .unwrap();
        let t0 = std::time::Instant::now();
        while !push.matching_status().wait().unwrap().matching() {
            assert!(
                t0.elapsed() < Duration::from_secs(15),
                "exo-01's model subscription did not reach the cloud's session in 15 s"
            );
            std::thread::sleep(Duration::from_millis(50));
        }
        push.put(frame.clone()).wait().unwrap();
        (push, frame)
    };
    // Control: the same session's puts on its own key do reach the cloud.
    let own_key = device_key(FLEET, "exo-01", Stream::Imu).unwrap();
    for seq in 0..5 {
        rogue
            .put(&own_key, batch("exo-01", "control", seq).encode().unwrap())
            .congestion_control(zenoh::qos::CongestionControl::Block)
            .wait()
            .unwrap();
    }
    for seq in 0..50 {
        rogue
            .put(&forged_key, batch("exo-02", "s1", seq).encode().unwrap())
            .congestion_control(zenoh::qos::CongestionControl::Block)
            .wait()
            .unwrap();
        rogue.put(&model_key, vec![7u8; 64]).wait().unwrap();
        std::thread::sleep(Duration::from_millis(20));
    }

    // No certificate at all: the router does not let it in.
    let mut bare: Value = read_json5(&dev_cfg);
    let tls = bare["transport"]["link"]["tls"].as_object_mut().unwrap();
    tls.remove("connect_certificate");
    tls.remove("connect_private_key");
    let mut zc = zenoh::Config::from_json5(&bare.to_string()).unwrap();
    zc.insert_json5("mode", "\"client\"").unwrap();
    assert!(
        zenoh::open(zc).wait().is_err(),
        "a client without a fleet certificate opened a session"
    );

    // The refusal is counted by the running agent (its status is refreshed every status
    // period); at least 20 s of walking (5 s at 4x) are streamed before it is stopped.
    // A push is best effort (the cloud's rollout pushes again until the device's status shows
    // the outcome; a loaded machine has been seen to lose one): push again every 3 s, as it does.
    let t0 = std::time::Instant::now();
    let mut pushes = 1;
    loop {
        let counted = agent
            .status()
            .is_some_and(|s| s.counters.contains_key("update_rejected_signature"));
        if counted && agent_started.elapsed() >= Duration::from_secs_f64(5.5) {
            break;
        }
        if !counted && t0.elapsed() >= Duration::from_secs(3 * pushes) {
            push.put(frame.clone()).wait().unwrap();
            pushes += 1;
        }
        assert!(
            !agent.finished() && t0.elapsed() < Duration::from_secs(30),
            "the edge never counted the forged model: {:?}",
            agent.status().map(|s| s.counters)
        );
        std::thread::sleep(Duration::from_millis(100));
    }
    let rep = agent.stop().unwrap();
    assert!(rep.rt.ticks >= 1900, "{} ticks", rep.rt.ticks);
    let st = rep.status.clone().unwrap();
    let refused = st.counters.get("update_rejected_signature").copied();
    assert!(
        refused.is_some_and(|n| (1..=pushes).contains(&n)),
        "the forged model was refused by the edge ({pushes} pushes): {:?}",
        st.counters
    );
    assert_eq!(st.counters.get("update_model_accepted"), None);
    assert_eq!(st.model_version, 0, "no model was installed");
    std::thread::sleep(Duration::from_secs(2));
    let received = svc.counters().snapshot();
    svc.stop().unwrap();
    drop(rogue);
    drop(push);
    drop(watcher);
    router.stop(Duration::from_secs(10)).unwrap();

    assert_eq!(
        seen_model.load(std::sync::atomic::Ordering::SeqCst),
        0,
        "a device put a model on another device's key"
    );
    let log = std::fs::read_to_string(dir.path().join("router.log")).unwrap_or_default();
    let tail = &log[log.len().saturating_sub(4000)..];
    let t = Tables::open(&store).unwrap();
    let df = t
        .sql("SELECT device, COUNT(*) AS n FROM samples GROUP BY device")
        .unwrap_or_else(|e| {
            panic!(
                "{e}: nothing stored; cloud {received:?}; agent {:?} {:?}; router log:\n{tail}",
                rep.status.as_ref().map(|s| &s.counters),
                rep.spool
            )
        });
    let devs: Vec<String> = (0..df.height())
        .map(|i| {
            df.column("device")
                .unwrap()
                .str()
                .unwrap()
                .get(i)
                .unwrap()
                .to_string()
        })
        .collect();
    assert_eq!(
        devs,
        vec!["exo-01".to_string()],
        "only exo-01's own stream is stored ({received:?})"
    );
    let n = df
        .column("n")
        .unwrap()
        .cast(&polars::prelude::DataType::UInt64)
        .unwrap()
        .u64()
        .unwrap()
        .get(0)
        .unwrap();
    assert!(n >= 1500, "exo-01 stored {n} samples of {}", rep.rt.ticks);
    assert_eq!(
        received["key_mismatch"], 0,
        "the forged batches never reached the cloud"
    );
    let ctl = t
        .sql("SELECT COUNT(*) AS n FROM samples WHERE device = 'exo-01' AND session = 'control'")
        .unwrap();
    assert_eq!(
        ctl.column("n")
            .unwrap()
            .cast(&polars::prelude::DataType::UInt64)
            .unwrap()
            .u64()
            .unwrap()
            .get(0),
        Some(50),
        "the same session's batches on its own key were stored (the denial is the ACL's)"
    );
}
