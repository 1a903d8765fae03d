//! `exo-fleet demo`: the whole fleet on one machine. A Zenoh router, the cloud service and N
//! simulated wearers (each its own `exo-edge run` process, with its own gait) walk on an
//! accelerated clock. The cloud stores and labels each wearer's first walk, fine-tunes a
//! personal model and refits their trajectory templates, signs and pushes both; each agent
//! verifies and hot-swaps them while it keeps walking its second walk. The report compares
//! before and after from the stored data.

use crate::plan::{DemoOpts, Wearer, FLEET};
use crate::procs::{free_port, sibling, spawn_router, Proc};
use crate::report::{self, DemoSummary};
use anyhow::{bail, Context, Result};
use exo_cloud::finetune::{Policy, WorkerConfig};
use exo_cloud::service::CloudConfig;
use exo_edge::agent::AgentConfig;
use exo_edge::source::SourceConfig;
use exo_schemas::messages::{status::DeviceStatus, JsonMessage};
use exo_schemas::{keys, signing, ModelManifest};
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};
use zenoh::Wait;

/// Latest heartbeat per device, from a Zenoh subscriber.
type Beats = Arc<Mutex<BTreeMap<String, DeviceStatus>>>;

struct Paths {
    root: PathBuf,
    keys: PathBuf,
    config: PathBuf,
    logs: PathBuf,
    reports: PathBuf,
    store: PathBuf,
}

impl Paths {
    fn new(root: &Path) -> Paths {
        Paths {
            root: root.to_path_buf(),
            keys: root.join("keys"),
            config: root.join("config"),
            logs: root.join("logs"),
            reports: root.join("reports"),
            store: root.join("store"),
        }
    }
}

fn write_json(path: &Path, v: &impl serde::Serialize) -> Result<()> {
    if let Some(d) = path.parent() {
        std::fs::create_dir_all(d)?;
    }
    std::fs::write(path, serde_json::to_string_pretty(v)? + "\n")
        .with_context(|| format!("writing {}", path.display()))
}

/// The base model signed by the demo's fleet key as version 1 (what every device starts with).
fn sign_base(base: &Path, key: &ed25519_dalek::SigningKey, out: &Path) -> Result<PathBuf> {
    let read = |f: &str| {
        std::fs::read(base.join(f)).with_context(|| format!("reading {}/{f}", base.display()))
    };
    let mut man = ModelManifest::decode(&read("manifest.json")?).context("base manifest")?;
    let onnx = read("model.onnx")?;
    if signing::sha256_hex(&onnx) != man.onnx_sha256 {
        bail!("{}/model.onnx does not match its manifest", base.display());
    }
    man.version = 1;
    man.parent_version = None;
    signing::sign_manifest(key, &mut man)?;
    let dir = out.join("models/base-v1");
    std::fs::create_dir_all(&dir)?;
    std::fs::write(dir.join("manifest.json"), man.encode()?)?;
    std::fs::write(dir.join("model.onnx"), onnx)?;
    Ok(dir)
}

fn cloud_config(o: &DemoOpts, p: &Paths, router: &str) -> CloudConfig {
    let mut c = CloudConfig {
        store: p.store.clone(),
        signing_key: Some(p.keys.join("fleet.key")),
        repush_interval_s: 10.0,
        stats_period_s: 5.0,
        ..Default::default()
    };
    c.zenoh.connect = vec![router.into()];
    c.subscribe = vec![format!("exo/{FLEET}/*")];
    c.ingest.roll_s = 2.0;
    // A walk is labelled once its device has been quiet this long (the agent has ended it).
    c.ingest.label_after_quiet_s = 3.0;
    c.finetune = WorkerConfig {
        enabled: true,
        period_s: 3.0,
        base_checkpoint: Some(o.base_model.join("checkpoint.pt")),
        base_version: 1,
        venv: Some(o.venv.clone()),
        anchor: Vec::new(),
        policy: Policy {
            // Most of walk 1 (about one stride per simulated second).
            min_new_strides: ((o.first_walk_s * 0.6) as u64).clamp(20, 200),
            min_improvement_pct: 2.0,
            // One round per wearer in the demo: walk 2 is what the outcome is measured on.
            min_interval_s: 3600.0,
            seconds: o.finetune_s,
            // The simulated wearers are far from the real walking the base model learned from:
            // the whole fine-tune closes that gap. The default's half (`wise` 0.5) was chosen
            // on real wearers, whose base errors are a few per cent.
            wise: 1.0,
            ..Default::default()
        },
    };
    c
}

fn agent_config(
    o: &DemoOpts,
    p: &Paths,
    w: &Wearer,
    walk: usize,
    model: &Path,
    public_key: &str,
    router: &str,
) -> AgentConfig {
    let mut c = AgentConfig {
        fleet: FLEET.into(),
        device: w.device.clone(),
        source: SourceConfig::Sim {
            layout: "hipexo10".into(),
            rate_hz: 100.0,
            seed: o.seed,
            subject: w.subject,
            minutes: 10.0,
            looping: true,
            walk,
        },
        model: Some(model.to_path_buf()),
        require_signed_model: true,
        fleet_public_key: Some(public_key.into()),
        speed: o.speed,
        duration_s: (walk == 0).then_some(o.first_walk_s),
        // SCHED_FIFO for the loop thread, as on the exoskeleton (deploy/edge/agent.json5):
        // the cloud's training on the same two cores must not delay a tick. Refused without
        // CAP_SYS_NICE: then normal priority, logged.
        rt_priority: Some(80),
        ..Default::default()
    };
    if let (Some(sp), true) = (&o.stride_predictor, w.subject % 2 == 1) {
        c.planner.strategy = exo_edge::agent::Strategy::Stepwise;
        c.planner.stride_predictor = Some(sp.clone());
    }
    c.zenoh.connect = vec![router.into()];
    c.spool.dir = p.root.join("spool").join(&w.device);
    c.spool.resend_after_s = 2.0;
    c
}

fn subscribe_status(router: &str) -> Result<(zenoh::Session, Beats)> {
    let session = exo_net::ZenohConfig::client(router)
        .open()
        .context("opening the demo's Zenoh session")?;
    let beats: Beats = Default::default();
    let b = beats.clone();
    let key = keys::fleet_devices(FLEET, keys::Stream::Status)?;
    session
        .declare_subscriber(key)
        .callback(move |s| {
            if let Ok(st) = DeviceStatus::decode(&s.payload().to_bytes()) {
                b.lock().expect("status map").insert(st.device.clone(), st);
            }
        })
        .background()
        .wait()
        .map_err(|e| anyhow::anyhow!("{e}"))?;
    Ok((session, beats))
}

fn progress_line(beats: &Beats, wearers: &[Wearer]) -> String {
    let b = beats.lock().expect("status map");
    wearers
        .iter()
        .map(|w| match b.get(&w.device) {
            Some(s) => format!(
                "{} t {:.0}s model v{} refit templates {} tick p99 {:.1} ms spool {}",
                w.device,
                s.t_s,
                s.model_version,
                s.template_versions.values().filter(|v| **v >= 1).count(),
                s.tick_p99_us / 1000.0,
                s.spool_depth
            ),
            None => format!("{} (no heartbeat yet)", w.device),
        })
        .collect::<Vec<_>>()
        .join(" | ")
}

/// The templates the cloud refits for a hipexo10 wearer on level ground.
const LW_TEMPLATES: [&str; 2] = ["LW/hip_l", "LW/hip_r"];

/// Has the wearer got everything the cloud decided for them? (a deployed model is running,
/// or the policy kept the base; the level-walking templates are installed)
fn updated(st: &DeviceStatus, decided: Option<&str>) -> bool {
    let templates = LW_TEMPLATES
        .iter()
        .all(|k| st.template_versions.get(*k).is_some_and(|v| *v >= 1));
    let model = st.model_version >= 2 || matches!(decided, Some("rejected") | Some("failed"));
    templates && model
}

/// The report of a finished run: summary.json, plots, report.md.
fn finish(
    o: &DemoOpts,
    p: &Paths,
    wearers: &[Wearer],
    done_at: &BTreeMap<String, f64>,
    wall_s: f64,
    say: &dyn Fn(&str),
) -> Result<DemoSummary> {
    say("report: querying the store and replaying walk 2 through the base and personal models");
    let mut summary = report::build(o, wearers, &p.store, &p.reports, done_at)?;
    summary.wall_s = wall_s;
    write_json(&p.root.join("summary.json"), &summary)?;
    let plots = match report::plots(o, &p.store, &summary, &p.root, wearers) {
        Ok(files) => files,
        Err(e) => {
            say(&format!("plots not drawn: {e:#}"));
            vec![]
        }
    };
    let md = report::markdown(o, &summary, &p.store, &plots, summary.wall_s)?;
    std::fs::write(p.root.join("report.md"), &md)?;
    Ok(summary)
}

fn wearers_of(o: &DemoOpts) -> Vec<Wearer> {
    (0..o.wearers)
        .map(|k| Wearer {
            device: format!("exo-{:02}", k + 1),
            subject: k,
        })
        .collect()
}

/// Runs the demo and writes `out/report.md`, `out/summary.json` and the plots.
pub fn run(o: &DemoOpts, say: &dyn Fn(&str)) -> Result<DemoSummary> {
    let t_start = Instant::now();
    if o.report_only {
        let p = Paths::new(&o.out);
        let u = p.root.join("updates.json");
        let text = std::fs::read_to_string(&u)
            .with_context(|| format!("{}: not a finished demo folder", u.display()))?;
        let done_at: BTreeMap<String, f64> = serde_json::from_str(&text)?;
        let wall: f64 = std::fs::read_to_string(p.root.join("summary.json"))
            .ok()
            .and_then(|t| serde_json::from_str::<serde_json::Value>(&t).ok())
            .and_then(|v| v["wall_s"].as_f64())
            .unwrap_or(0.0);
        return finish(o, &p, &wearers_of(o), &done_at, wall, say);
    }
    let ckpt = o.base_model.join("checkpoint.pt");
    if !ckpt.exists() {
        bail!(
            "{} is missing: the cloud fine-tunes from the base model's torch checkpoint \
             (edge/models/README.md says how it is made)",
            ckpt.display()
        );
    }
    if !o.venv.join("bin/python").exists() {
        bail!("no training venv at {} (make venv)", o.venv.display());
    }
    if o.out.exists() {
        std::fs::remove_dir_all(&o.out).with_context(|| format!("emptying {}", o.out.display()))?;
    }
    let p = Paths::new(&o.out);
    for d in [&p.keys, &p.config, &p.logs, &p.reports] {
        std::fs::create_dir_all(d)?;
    }
    let edge_bin = sibling("exo-edge")?;
    let cloud_bin = sibling("exo-cloud")?;
    let router_bin = sibling("exo-router")?;

    let key = signing::files::generate(&p.keys)?;
    let public = hex::encode(key.verifying_key().as_bytes());
    let base = sign_base(&o.base_model, &key, &o.out)?;
    say(&format!(
        "fleet key {} in {}; base model signed as v1",
        signing::key_id(&key.verifying_key()),
        p.keys.display()
    ));

    let port = free_port()?;
    let router = format!("tcp/127.0.0.1:{port}");
    let mut router_proc = spawn_router(&router_bin, port, &p.logs.join("router.log"), &[])?;
    say(&format!("Zenoh router on {router}"));

    let cloud_cfg = p.config.join("cloud.json5");
    let mut cc = cloud_config(o, &p, &router);
    // The fleet console on a free loopback port, for the length of the demo.
    cc.console.enabled = true;
    cc.console.listen = std::net::SocketAddr::from(([127, 0, 0, 1], free_port()?));
    let console = cc.console.listen;
    write_json(&cloud_cfg, &cc)?;
    let env = [
        ("RUST_LOG", "info".to_string()),
        ("EXO_VENV", o.venv.display().to_string()),
    ];
    let mut cloud = Proc::spawn(
        "cloud",
        &cloud_bin,
        &[
            "serve".into(),
            "--config".into(),
            cloud_cfg.display().to_string(),
        ],
        &p.logs.join("cloud.log"),
        &env,
    )?;
    let (zs, beats) = subscribe_status(&router)?;
    say(&format!(
        "cloud service started (store {}, log {}); fleet console at http://{console}/ while the demo runs",
        p.store.display(),
        cloud.log.display()
    ));

    let wearers = wearers_of(o);
    say(&format!(
        "live views: {}",
        wearers
            .iter()
            .map(|w| format!("http://{console}/live?fleet={FLEET}&device={}", w.device))
            .collect::<Vec<_>>()
            .join(" ")
    ));
    let start_walk = |w: &Wearer, walk: usize| -> Result<Proc> {
        let cfg = agent_config(o, &p, w, walk, &base, &public, &router);
        let file = p.config.join(format!("{}-walk{walk}.json5", w.device));
        write_json(&file, &cfg)?;
        Proc::spawn(
            &format!("{} walk {walk}", w.device),
            &edge_bin,
            &[
                "run".into(),
                "--config".into(),
                file.display().to_string(),
                "--report".into(),
                p.reports
                    .join(format!("{}-walk{walk}.json", w.device))
                    .display()
                    .to_string(),
            ],
            &p.logs.join(format!("{}-walk{walk}.log", w.device)),
            &[("RUST_LOG", "info".to_string())],
        )
    };

    // Walk 0: what the cloud learns each wearer from.
    say(&format!(
        "walk 1 of {} wearers: {:.0} s of walking each at {}× (base model v1)",
        wearers.len(),
        o.first_walk_s,
        o.speed
    ));
    let mut agents: Vec<Proc> = wearers
        .iter()
        .map(|w| start_walk(w, 0))
        .collect::<Result<_>>()?;
    let mut next_line = Instant::now() + Duration::from_secs(10);
    let walk0_limit = Duration::from_secs_f64(o.first_walk_s / o.speed.max(0.1) * 2.0 + 60.0);
    let t0 = Instant::now();
    loop {
        let mut running = 0;
        for a in agents.iter_mut() {
            if a.try_wait()?.is_none() {
                running += 1;
            }
        }
        if running == 0 {
            break;
        }
        if t0.elapsed() > walk0_limit {
            bail!("the first walk did not end within {walk0_limit:?}");
        }
        if cloud.try_wait()?.is_some() {
            bail!("the cloud service exited; see {}", cloud.log.display());
        }
        if Instant::now() >= next_line {
            next_line += Duration::from_secs(10);
            say(&progress_line(&beats, &wearers));
        }
        std::thread::sleep(Duration::from_millis(200));
    }
    for a in agents.iter_mut() {
        let s = a.wait_for(Duration::from_secs(5))?;
        if !s.success() {
            bail!("{} failed ({s}); see {}", a.name, a.log.display());
        }
    }

    // Walk 1: the same wearers on another course; the updates arrive while they walk.
    say("walk 2: the cloud labels walk 1, fine-tunes and refits each wearer, and pushes the updates");
    beats.lock().expect("status map").clear();
    let mut agents: Vec<Proc> = wearers
        .iter()
        .map(|w| start_walk(w, 1))
        .collect::<Result<_>>()?;
    let store_dir = p.store.clone();
    let decisions = || -> BTreeMap<String, String> {
        exo_cloud::store::Store::open_existing(&store_dir)
            .and_then(|s| exo_cloud::rollout::Registry::of(&s).models())
            .map(|ms| {
                ms.into_iter()
                    .filter(|m| m.fleet == FLEET)
                    .map(|m| (m.device, m.decision.to_string()))
                    .collect()
            })
            .unwrap_or_default()
    };
    let mut done_at: BTreeMap<String, f64> = BTreeMap::new();
    let mut stopped = vec![false; wearers.len()];
    let mut next_line = Instant::now() + Duration::from_secs(10);
    loop {
        let dec = decisions();
        let snapshot = beats.lock().expect("status map").clone();
        for (i, w) in wearers.iter().enumerate() {
            let Some(st) = snapshot.get(&w.device) else {
                continue;
            };
            if !done_at.contains_key(&w.device)
                && updated(st, dec.get(&w.device).map(String::as_str))
            {
                done_at.insert(w.device.clone(), st.t_s);
                say(&format!(
                    "{}: running model v{} and {} refit templates at t = {:.0} s of walk 2 ({})",
                    w.device,
                    st.model_version,
                    st.template_versions.values().filter(|v| **v >= 1).count(),
                    st.t_s,
                    dec.get(&w.device)
                        .map(|d| format!("policy: {d}"))
                        .unwrap_or_default()
                ));
            }
            if !stopped[i]
                && done_at
                    .get(&w.device)
                    .is_some_and(|t| st.t_s >= t + o.after_s)
            {
                agents[i].interrupt();
                stopped[i] = true;
            }
        }
        let over = t_start.elapsed().as_secs_f64() > o.max_s;
        if over {
            say(&format!(
                "time limit of {:.0} s reached: stopping the wearers still waiting for updates",
                o.max_s
            ));
            for (i, a) in agents.iter().enumerate() {
                if !stopped[i] {
                    a.interrupt();
                    stopped[i] = true;
                }
            }
        }
        if stopped.iter().all(|s| *s) {
            break;
        }
        if cloud.try_wait()?.is_some() {
            bail!("the cloud service exited; see {}", cloud.log.display());
        }
        for (i, a) in agents.iter_mut().enumerate() {
            if !stopped[i] && a.try_wait()?.is_some() {
                bail!("{} ended early; see {}", a.name, a.log.display());
            }
        }
        if Instant::now() >= next_line {
            next_line += Duration::from_secs(10);
            say(&progress_line(&beats, &wearers));
        }
        std::thread::sleep(Duration::from_millis(200));
    }
    for a in agents.iter_mut() {
        let s = a.wait_for(Duration::from_secs(30))?;
        if !s.success() && s.code() != Some(130) {
            bail!("{} failed ({s}); see {}", a.name, a.log.display());
        }
    }
    drop(zs);
    // The last acknowledgements are in flight for a moment; then the cloud stops, which
    // compacts what is in its write-ahead log into Parquet.
    std::thread::sleep(Duration::from_secs(2));
    say("stopping the cloud service (its write-ahead log is compacted into Parquet)");
    cloud.stop(Duration::from_secs(180))?;
    // Walk 2 ended seconds ago: the retrospective labeller runs as the batch job would.
    let labels = std::process::Command::new(&cloud_bin)
        .args(["labels", "apply", "--store"])
        .arg(&p.store)
        .output()
        .context("running exo-cloud labels apply")?;
    if !labels.status.success() {
        bail!(
            "exo-cloud labels apply failed: {}",
            String::from_utf8_lossy(&labels.stderr)
        );
    }
    router_proc.stop(Duration::from_secs(10))?;
    write_json(&p.root.join("updates.json"), &done_at)?;
    finish(
        o,
        &p,
        &wearers,
        &done_at,
        t_start.elapsed().as_secs_f64(),
        say,
    )
}
