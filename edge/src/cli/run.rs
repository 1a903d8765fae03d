//! `exo-edge run`: the agent from a config file.

use anyhow::{Context, Result};
use exo_edge::agent::{Agent, AgentConfig};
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
