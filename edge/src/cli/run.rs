//! `exo-edge run`: the agent from a config file, and `exo-edge keys`: the fleet key tools
//! (key pair, signing of models and templates).

use anyhow::{bail, Context, Result};
use ed25519_dalek::SigningKey;
use exo_edge::agent::{Agent, AgentConfig};
use exo_schemas::messages::JsonMessage;
use exo_schemas::{signing, ModelManifest, ModelUpdate, TrajectoryTemplate};
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

/// Overrides of the config from the command line.
#[derive(Debug, Default)]
pub struct RunOverrides {
    /// Device id.
    pub device: Option<String>,
    /// Seconds of samples to run.
    pub duration_s: Option<f64>,
    /// Clock acceleration.
    pub speed: Option<f64>,
    /// Startup model folder.
    pub model: Option<PathBuf>,
    /// Spool folder.
    pub spool: Option<PathBuf>,
    /// Zenoh endpoints to connect to.
    pub connect: Vec<String>,
    /// Zenoh endpoints to listen on.
    pub listen: Vec<String>,
}

/// Runs the agent until the source ends, the duration is reached, or Ctrl-C.
pub fn run(config: Option<&Path>, o: RunOverrides, report: Option<&Path>) -> Result<()> {
    let mut cfg = match config {
        Some(p) => AgentConfig::read(p)?,
        None => AgentConfig::default(),
    };
    if let Some(d) = o.device {
        cfg.device = d;
    }
    if o.duration_s.is_some() {
        cfg.duration_s = o.duration_s;
    }
    if let Some(s) = o.speed {
        cfg.speed = s;
    }
    if o.model.is_some() {
        cfg.model = o.model;
    }
    if let Some(s) = o.spool {
        cfg.spool.dir = s;
    }
    if !o.connect.is_empty() {
        cfg.zenoh.connect = o.connect;
    }
    if !o.listen.is_empty() {
        cfg.zenoh.listen = o.listen;
    }
    let interrupted = Arc::new(AtomicBool::new(false));
    {
        let flag = interrupted.clone();
        std::thread::Builder::new()
            .name("signals".into())
            .spawn(move || {
                if let Ok(rt) = tokio::runtime::Builder::new_current_thread()
                    .enable_all()
                    .build()
                {
                    if rt.block_on(tokio::signal::ctrl_c()).is_ok() {
                        flag.store(true, Ordering::Relaxed);
                    }
                }
            })?;
    }
    let agent = Agent::start(cfg.clone()).context("starting the agent")?;
    eprintln!(
        "exo-edge: {}/{} session {} running (Ctrl-C stops)",
        cfg.fleet,
        cfg.device,
        agent.session()
    );
    let mut next = Instant::now() + Duration::from_secs(5);
    while !agent.finished() && !interrupted.load(Ordering::Relaxed) {
        std::thread::sleep(Duration::from_millis(50));
        if Instant::now() >= next {
            next += Duration::from_secs(5);
            if let Some(s) = agent.status() {
                eprintln!(
                    "t {:>7.1} s  model v{}  tick p50 {:.0} µs p99 {:.0} µs  misses {}  spool {}  fallback {}",
                    s.t_s, s.model_version, s.tick_p50_us, s.tick_p99_us, s.deadline_misses,
                    s.spool_depth, s.fallback
                );
            }
        }
    }
    let rep = if interrupted.load(Ordering::Relaxed) {
        agent.stop()?
    } else {
        agent.wait()?
    };
    let json = serde_json::to_string_pretty(&rep)?;
    match report {
        Some(p) => {
            std::fs::write(p, json + "\n").with_context(|| format!("writing {}", p.display()))?
        }
        None => println!("{json}"),
    }
    Ok(())
}

fn read_signing_key(path: &Path) -> Result<SigningKey> {
    signing::files::read(path).with_context(|| format!("fleet key {}", path.display()))
}

/// Writes a new fleet key pair: `DIR/fleet.key` (secret, mode 0600) and `DIR/fleet.pub`.
pub fn keygen(dir: &Path) -> Result<()> {
    let key = signing::files::generate(dir)?;
    println!(
        "fleet key {} written to {} (public key {})",
        signing::key_id(&key.verifying_key()),
        dir.display(),
        hex::encode(key.verifying_key().as_bytes())
    );
    Ok(())
}

/// Signs a model folder's manifest (optionally with a new version) into `out`, and writes the
/// `ModelUpdate` frame `out/update.bin` the cloud would push.
pub fn sign_model(key: &Path, model: &Path, version: Option<u64>, out: &Path) -> Result<()> {
    let key = read_signing_key(key)?;
    let man = std::fs::read(model.join("manifest.json"))
        .with_context(|| format!("reading {}/manifest.json", model.display()))?;
    let mut man = ModelManifest::decode(&man).context("manifest.json")?;
    let onnx = std::fs::read(model.join("model.onnx"))
        .with_context(|| format!("reading {}/model.onnx", model.display()))?;
    if signing::sha256_hex(&onnx) != man.onnx_sha256 {
        bail!("model.onnx does not match the manifest's sha256");
    }
    if let Some(v) = version {
        if v != man.version {
            man.parent_version = Some(man.version);
            man.version = v;
        }
    }
    signing::sign_manifest(&key, &mut man)?;
    std::fs::create_dir_all(out)?;
    std::fs::write(out.join("manifest.json"), man.encode()?)?;
    if out.canonicalize()? != model.canonicalize()? {
        std::fs::write(out.join("model.onnx"), &onnx)?;
    }
    let frame = ModelUpdate {
        manifest: man.clone(),
        onnx,
    }
    .encode()?;
    std::fs::write(out.join("update.bin"), frame)?;
    println!(
        "signed {} v{} with key {} into {}",
        man.id,
        man.version,
        man.key_id,
        out.display()
    );
    Ok(())
}

/// Signs a template JSON file.
pub fn sign_template(key: &Path, template: &Path, out: &Path) -> Result<()> {
    let key = read_signing_key(key)?;
    let bytes =
        std::fs::read(template).with_context(|| format!("reading {}", template.display()))?;
    let mut t = TrajectoryTemplate::decode(&bytes).context("template")?;
    signing::sign_template(&key, &mut t)?;
    std::fs::write(out, t.encode()?)?;
    println!(
        "signed template {} v{} into {}",
        t.id,
        t.version,
        out.display()
    );
    Ok(())
}
