//! `exo-cloud`: the fleet service.

use anyhow::Result;
use clap::{Parser, Subcommand};
use std::path::PathBuf;

#[derive(Parser)]
#[command(name = "exo-cloud", version, about = "The fleet service of exo")]
struct Cli {
    #[command(subcommand)]
    cmd: Cmd,
}

#[derive(Subcommand)]
enum Cmd {
    /// Check the environment: Zenoh on loopback, Polars, Clarabel, embedded Python + torch.
    Doctor {
        /// The venv with the training package (default: $EXO_VENV, else ./.venv).
        #[arg(long)]
        venv: Option<PathBuf>,
        /// Print JSON.
        #[arg(long)]
        json: bool,
    },
}

fn main() -> Result<()> {
    tracing_subscriber::fmt()
        .with_env_filter(
            tracing_subscriber::EnvFilter::try_from_default_env()
                .unwrap_or_else(|_| tracing_subscriber::EnvFilter::new("warn")),
        )
        .with_writer(std::io::stderr)
        .init();
    match Cli::parse().cmd {
        Cmd::Doctor { venv, json } => {
            let venv = venv
                .or_else(|| std::env::var_os("EXO_VENV").map(PathBuf::from))
                .or_else(|| Some(PathBuf::from(".venv")).filter(|p| p.is_dir()));
            let rt = tokio::runtime::Builder::new_multi_thread()
                .worker_threads(2)
                .enable_all()
                .build()?;
            let checks = rt.block_on(exo_cloud::doctor::run_all(venv));
            if json {
                println!("{}", serde_json::to_string_pretty(&checks)?);
            } else {
                for c in &checks {
                    println!(
                        "{:9} {:4} {:8.1} ms  {}",
                        c.name,
                        if c.ok { "ok" } else { "FAIL" },
                        c.ms,
                        c.detail
                    );
                }
            }
            if checks.iter().any(|c| !c.ok) {
                anyhow::bail!("some checks failed");
            }
            Ok(())
        }
    }
}
