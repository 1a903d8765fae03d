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
    exo_net::free_loopback_port().expect("a free loopback port")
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
            walk: 0,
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
        // What is left is the tail whose acks were in flight when the run ended: at 5× speed
        // the agent publishes 50 batches/s; 11 were seen on a loaded machine and 42 with two
        // training runs beside the test (up to a second's worth allowed, against the 100 or so
        // batches of the outage). That the first sessions were re-sent whole is checked on the
        // store below.
        assert!(st.spool_depth <= 50, "{d}: spool depth {}", st.spool_depth);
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

/// The whole per-wearer loop on loopback: an agent streams into the cloud; the cloud labels
/// the stored walking, fine-tunes a model for that wearer through the embedded Python, decides
/// by its policy, signs it with the fleet key and pushes it; the agent verifies, canaries and
/// hot-swaps it while it keeps estimating.
#[test]
fn the_cloud_fine_tunes_a_wearer_and_the_agent_hot_swaps_the_signed_model() {
    use exo_cloud::finetune::{Policy, WorkerConfig};
    use exo_schemas::messages::JsonMessage;
    use exo_schemas::{signing, ModelManifest};
    let venv = std::env::var_os("EXO_VENV")
        .map(std::path::PathBuf::from)
        .unwrap_or_else(|| Path::new(env!("CARGO_MANIFEST_DIR")).join("../.venv"));
    if !venv.join("bin/python").exists() {
        eprintln!(
            "SKIPPED: no training venv at {} (run `make venv`)",
            venv.display()
        );
        return;
    }
    let dir = tempfile::tempdir().unwrap();
    let store = dir.path().join("store");
    let key = signing::files::generate(&dir.path().join("keys")).unwrap();
    // The device's startup model: the committed fixture, signed by the fleet key as v1.
    let fixture =
        Path::new(env!("CARGO_MANIFEST_DIR")).join("../edge/tests/fixtures/tiny-hipexo10");
    let model_dir = dir.path().join("model-v1");
    std::fs::create_dir_all(&model_dir).unwrap();
    let mut man =
        ModelManifest::decode(&std::fs::read(fixture.join("manifest.json")).unwrap()).unwrap();
    man.version = 1;
    signing::sign_manifest(&key, &mut man).unwrap();
    std::fs::write(model_dir.join("manifest.json"), man.encode().unwrap()).unwrap();
    std::fs::copy(fixture.join("model.onnx"), model_dir.join("model.onnx")).unwrap();

    let port = free_port();
    let svc = cloud(port, &store);
    let mut cfg = agent("exo-c", 2, port, &dir.path().join("spool"), 100_000.0);
    cfg.speed = 4.0;
    cfg.model = Some(model_dir);
    cfg.require_signed_model = true;
    cfg.fleet_public_key = Some(hex::encode(key.verifying_key().as_bytes()));
    // Both models here are seconds-of-training models: loose output checks, and a canary that
    // checks finiteness and validity but not agreement between two poor models.
    cfg.core.checks.pair_norm = (0.05, 5.0);
    cfg.core.checks.stride_s = (0.2, 50.0);
    cfg.core.checks.standing_rate_hz = 0.0;
    cfg.canary.max_disagreement_pct = 100.0;
    // An 8-second model (wall clock) fails the output checks on 28–31 % of the canary's
    // windows on an idle machine and has been seen at 71 %: the bound leaves room for that
    // and still rejects a model that is broken outright.
    cfg.canary.max_invalid_fraction = 0.8;
    cfg.canary.seconds = 5.0;
    cfg.canary.min_windows = 10;
    cfg.canary.rollback_invalid = 1_000_000;
    let agent = Agent::start(cfg).unwrap();
    // 100 s of walking (25 s at 4× on an idle machine), every batch of it acknowledged; on a
    // loaded machine the simulated clock runs behind, so wait for the ticks, not the time.
    let t0 = std::time::Instant::now();
    while t0.elapsed() < Duration::from_secs(300) {
        std::thread::sleep(Duration::from_millis(500));
        if agent
            .status()
            .is_some_and(|s| s.ticks >= 10_000 && s.spool_depth == 0)
        {
            break;
        }
    }
    // Label what is stored (the writer lock: the service pauses; the agent spools meanwhile).
    svc.stop().unwrap();
    let st = exo_cloud::store::Store::open_existing(&store).unwrap();
    let sim = exo_sim::simulate_sessions("hipexo10", 100.0, 5, 0..4, 3.0).unwrap();
    let cal = exo_cloud::labels::calibration::Calibration::fit(
        &sim,
        "simulator seed 5, 4 subjects × 3 min",
    )
    .unwrap();
    exo_cloud::labels::relabel::label_store(&st, |_, _| Ok(cal.clone()), false, |_, _, _| {})
        .unwrap();
    let trainer = exo_cloud::trainer::Trainer::start(Some(venv.clone())).unwrap();
    let data = exo_cloud::wearer::wearer_data(&st, "clinic", "exo-c").unwrap();
    assert!(data.strides >= 50, "{} labelled strides", data.strides);
    // No trained checkpoint is committed for the fixture: the fleet base is a fresh tiny model
    // whose normalisation is fitted on the fleet's data (this wearer's, here), standing in as v1.
    let base = dir.path().join("base.pt");
    std::fs::write(
        &base,
        trainer
            .init_checkpoint(data.batch.clone(), "hipexo10", 100.0, "tiny", man.window)
            .unwrap(),
    )
    .unwrap();
    drop(trainer);
    // The service again, now with its fine-tuning worker: it finds the labelled wearer,
    // fine-tunes, decides, signs and pushes on its own.
    let svc = {
        let mut cfg = CloudConfig {
            store: store.clone(),
            signing_key: Some(dir.path().join("keys/fleet.key")),
            // A push the reconnecting device missed is sent again after this long.
            repush_interval_s: 15.0,
            ..Default::default()
        };
        cfg.zenoh.listen = vec![format!("tcp/127.0.0.1:{port}")];
        cfg.ingest.roll_s = 1.0;
        cfg.finetune = WorkerConfig {
            enabled: true,
            period_s: 2.0,
            base_checkpoint: Some(base),
            base_version: 1,
            venv: Some(venv),
            anchor: Vec::new(),
            policy: Policy {
                min_new_strides: 20,
                min_improvement_pct: 1.0,
                seconds: 8.0,
                // The whole fine-tune (not the default's half, chosen for real wearers): what is
                // tested is the path to the device, and 8 s of training on a loaded machine
                // must clear the 1 % bar.
                wise: 1.0,
                ..Default::default()
            },
        };
        Service::start(cfg).unwrap()
    };
    // The device takes it.
    let t0 = std::time::Instant::now();
    loop {
        let s = agent.status();
        if s.as_ref().is_some_and(|s| s.model_version == 2) {
            // The model's outcome, or, when the poll comes late, the template update the same
            // worker pushes right after it.
            let u = s.unwrap().last_update.unwrap();
            let model_v2 = u.what == "model" && u.version == 2;
            assert!(u.accepted && (model_v2 || u.what == "template"), "{u:?}");
            eprintln!("v2 taken: {} ({})", u.reason, u.what);
            break;
        }
        assert!(
            // Generous: the fine-tune and the canary share the cores with the other tests.
            t0.elapsed() < Duration::from_secs(240),
            "the agent did not swap to v2: {:?}",
            s.map(|s| s.last_update)
        );
        std::thread::sleep(Duration::from_millis(200));
    }
    let t_reg = exo_cloud::rollout::Registry::of(&st);
    let deployed = t_reg
        .deployed("clinic", "exo-c")
        .unwrap()
        .expect("a deployed record");
    assert_eq!(
        (deployed.version, deployed.parent_version),
        (2, Some(1)),
        "{deployed:?}"
    );
    // The same worker refits the wearer's templates (both hips, each terrain with enough
    // strides) against the fleet templates, signs and pushes them; the agent installs them.
    let t0 = std::time::Instant::now();
    while agent
        .status()
        .and_then(|s| s.template_versions.get("LW/hip_l").copied())
        .is_none_or(|v| v < 1)
    {
        assert!(
            t0.elapsed() < Duration::from_secs(90),
            "the agent did not install the template: {:?}",
            agent.status().map(|s| (s.template_versions, s.counters))
        );
        std::thread::sleep(Duration::from_millis(200));
    }
    let templates = t_reg.templates().unwrap();
    assert!(
        templates.iter().any(|r| r.id == "exo-c-lw-hip_l")
            && templates.iter().any(|r| r.joint == "hip_r"),
        "{templates:?}"
    );
    let report = agent.stop().unwrap();
    assert_eq!(report.rt.counters.model_errors, 0);
    assert!(
        report.rt.counters.model_ticks > 1000,
        "{:?}",
        report.rt.counters
    );
    svc.stop().unwrap();
    // The registry has the attempt; the `models` table answers SQL.
    let t = Tables::open(&store).unwrap();
    let m = t
        .sql("SELECT device, version, decision FROM models WHERE deployed")
        .unwrap();
    assert_eq!(m.height(), 1, "{m}");
    // The round's figures are columns of the table: held out, before and after, and its start
    // (the fleet base was the device's running model).
    let r = t
        .sql("SELECT start, heldout_before_pct, heldout_after_pct FROM models WHERE deployed")
        .unwrap();
    let fig = |df: &polars::prelude::DataFrame, c: &str, i: usize| {
        df.column(c)
            .unwrap()
            .cast(&polars::prelude::DataType::Float64)
            .unwrap()
            .f64()
            .unwrap()
            .get(i)
    };
    assert_eq!(
        r.column("start").unwrap().str().unwrap().get(0),
        Some("running model"),
        "{r}"
    );
    let (b, a) = (
        fig(&r, "heldout_before_pct", 0).unwrap(),
        fig(&r, "heldout_after_pct", 0).unwrap(),
    );
    assert!(a < b, "{r}");
    // The wearer's curve across versions: the base's live estimates on the labelled walking,
    // and, when the walking v2 ran on is labelled already, v2's beside its round.
    let of_exo_c = |name: &str| {
        t.builtin(
            name,
            &exo_cloud::analytics::QueryParams {
                device: Some("exo-c".into()),
                ..Default::default()
            },
        )
        .unwrap()
    };
    let curve = of_exo_c("wearer-curve");
    let versions = curve
        .column("model_version")
        .unwrap()
        .cast(&polars::prelude::DataType::UInt64)
        .unwrap();
    let versions: Vec<u64> = versions.u64().unwrap().into_no_null_iter().collect();
    assert_eq!(versions.first(), Some(&1), "{curve}");
    let v1 = fig(&curve, "phase_rmse_pct", 0).unwrap();
    assert!(v1.is_finite() && v1 > 0.0 && v1 < 50.0, "{curve}");
    if let Some(i) = versions.iter().position(|v| *v == 2) {
        assert_eq!(
            curve.column("decision").unwrap().str().unwrap().get(i),
            Some("deployed"),
            "{curve}"
        );
        assert_eq!(fig(&curve, "heldout_after_pct", i), Some(a), "{curve}");
    }
    // The registry: newest first, v2 trained from v1, deployed, its training data and the
    // key that signed what the device received.
    let reg = of_exo_c("model-registry");
    let col_u64 = |name: &str| -> Vec<Option<u64>> {
        let c = reg
            .column(name)
            .unwrap()
            .cast(&polars::prelude::DataType::UInt64)
            .unwrap();
        let c = c.u64().unwrap();
        (0..c.len()).map(|i| c.get(i)).collect()
    };
    assert_eq!(col_u64("version").first(), Some(&Some(2)), "{reg}");
    assert_eq!(col_u64("parent_version").first(), Some(&Some(1)), "{reg}");
    assert_eq!(
        reg.column("decision").unwrap().str().unwrap().get(0),
        Some("deployed"),
        "{reg}"
    );
    assert!(col_u64("strides")[0].is_some_and(|n| n > 0), "{reg}");
    assert!(
        fig(&reg, "train_seconds", 0).is_some_and(|s| s > 0.0),
        "{reg}"
    );
    let key = reg.column("key_id").unwrap().str().unwrap().get(0);
    assert!(key.is_some_and(|k| !k.is_empty()), "{reg}");
    assert!(exo_cloud::rollout::Registry::of(&st)
        .model_dir("clinic", "exo-c", 2)
        .join("model.onnx")
        .exists());
}
