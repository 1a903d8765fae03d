//! `exo-router serve`: a Zenoh router (the same runtime and config format as `zenohd`) for a
//! site or the cloud, with the TLS, mTLS and access-control sections of its config file.

use anyhow::{Context, Result};
use std::path::Path;
use zenoh::Wait;

/// Builds the router's Zenoh config: the file (a `zenohd` config) first, then the flags.
pub fn config(file: Option<&Path>, listen: &[String], connect: &[String]) -> Result<zenoh::Config> {
    let mut c = match file {
        Some(p) => zenoh::Config::from_file(p)
            .map_err(|e| anyhow::anyhow!("{e}"))
            .with_context(|| format!("router config {}", p.display()))?,
        None => {
            let mut c = zenoh::Config::default();
            set(&mut c, "scouting/multicast/enabled", &false)?;
            c
        }
    };
    set(&mut c, "mode", &"router")?;
    if !listen.is_empty() {
        set(&mut c, "listen/endpoints", &listen)?;
    }
    if !connect.is_empty() {
        set(&mut c, "connect/endpoints", &connect)?;
    }
    Ok(c)
}

fn set(c: &mut zenoh::Config, key: &str, value: &impl serde::Serialize) -> Result<()> {
    exo_net::set(c, key, value).context("router config")
}

/// Runs the router until SIGINT or SIGTERM.
pub fn run(c: zenoh::Config) -> Result<()> {
    let listen = c
        .get_json("listen/endpoints")
        .unwrap_or_else(|_| "the default endpoints".into());
    let session = zenoh::open(c)
        .wait()
        .map_err(|e| anyhow::anyhow!("{e}"))
        .context("opening the Zenoh router")?;
    let rt = tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()?;
    // The handlers are installed before the router says it listens, so that a SIGINT or
    // SIGTERM sent once that line is out always stops it cleanly.
    use tokio::signal::unix::{signal, SignalKind};
    let (mut int, mut term) = rt.block_on(async {
        anyhow::Ok((
            signal(SignalKind::interrupt())?,
            signal(SignalKind::terminate())?,
        ))
    })?;
    eprintln!("exo-router {} listening on {listen}", session.zid());
    rt.block_on(async {
        tokio::select! {
            _ = int.recv() => {}
            _ = term.recv() => {}
        }
    });
    eprintln!("exo-router stopping");
    session.close().wait().map_err(|e| anyhow::anyhow!("{e}"))?;
    Ok(())
}
