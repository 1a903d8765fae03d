//! `exo-fleet`: fleet operations — the one-command demo and the load benchmark. The router and
//! a fleet's access-control rules are `exo-router`.

use anyhow::Result;
use clap::{Parser, Subcommand};
use exo_fleet::{demo, plan};
use std::path::PathBuf;

#[derive(Parser)]
#[command(
    name = "exo-fleet",
    version,
    about = "Fleet operations: the one-command demo and the load benchmark (the router is exo-router)"
)]
struct Cli {
    #[command(subcommand)]
    cmd: Cmd,
}

#[derive(Subcommand)]
enum Cmd {
    /// The whole fleet on this machine: a router, the cloud and simulated wearers; writes
    /// out/demo/report.md, summary.json and plots.
    Demo {
        /// Output folder (emptied first).
        #[arg(long, default_value = "out/demo")]
        out: PathBuf,
        /// Simulated wearers (each its own exo-edge process and gait).
        #[arg(long, default_value_t = 4)]
        wearers: usize,
        /// Clock acceleration of the wearers (four wearers at 100 Hz plus training fill two
        /// cores at 1×).
        #[arg(long, default_value_t = 1.0)]
        speed: f64,
        /// Seconds of walking of the first walk (what the cloud learns from).
        #[arg(long, default_value_t = 120.0)]
        first_walk: f64,
        /// Seconds of walking after a wearer's updates are installed.
        #[arg(long, default_value_t = 45.0)]
        after: f64,
        /// Training budget per wearer, s.
        #[arg(long, default_value_t = 15.0)]
        finetune_seconds: f64,
        /// Stop waiting for updates after this many seconds of wall time in all.
        #[arg(long, default_value_t = 540.0)]
        max_seconds: f64,
        /// The fleet base model folder (model.onnx, manifest.json, checkpoint.pt).
        #[arg(long)]
        base_model: Option<PathBuf>,
        /// The training venv (default: $EXO_VENV, else .venv).
        #[arg(long)]
        venv: Option<PathBuf>,
        /// Simulator seed: the wearers are its subjects 1..=N.
        #[arg(long, default_value_t = 2026)]
        seed: u64,
        /// Only rebuild the report of a finished run in --out (same --wearers and --seed).
        #[arg(long)]
        report_only: bool,
    },
    /// Load benchmark: simulated devices at 100 Hz through a Zenoh router process into the
    /// cloud service; for each device count, whether every batch was stored and acknowledged in
    /// real time, and the publish-to-durable (fsynced ack) latency p50/p99. Prints JSON.
    Load {
        /// Device counts to try, in order.
        #[arg(long, value_delimiter = ',', default_values_t = [250usize, 500, 1000, 1500])]
        devices: Vec<usize>,
        /// Seconds per trial.
        #[arg(long, default_value_t = 10.0)]
        seconds: f64,
        /// Store folder for the trials (emptied per trial).
        #[arg(long, default_value = "out/load")]
        store: PathBuf,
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
        Cmd::Demo {
            out,
            wearers,
            speed,
            first_walk,
            after,
            finetune_seconds,
            max_seconds,
            base_model,
            venv,
            seed,
            report_only,
        } => {
            let repo = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../..");
            let venv = venv
                .or_else(|| std::env::var_os("EXO_VENV").map(PathBuf::from))
                .unwrap_or_else(|| repo.join(".venv"));
            let o = plan::DemoOpts {
                out,
                wearers: wearers.clamp(1, 32),
                speed,
                first_walk_s: first_walk,
                after_s: after,
                finetune_s: finetune_seconds,
                max_s: max_seconds,
                base_model: base_model.unwrap_or_else(|| repo.join("edge/models/base-hipexo10")),
                stride_predictor: Some(repo.join("models/stride-hipexo10")),
                venv,
                seed,
                report_only,
            };
            let t0 = std::time::Instant::now();
            let s = demo::run(&o, &|m| {
                eprintln!("[demo {:>5.0} s] {m}", t0.elapsed().as_secs_f64())
            })?;
            println!(
                "{}",
                std::fs::read_to_string(o.out.join("report.md")).unwrap_or_default()
            );
            eprintln!(
                "[demo] samples sent {} stored {}; report {}/report.md, summary {}/summary.json",
                s.samples_sent,
                s.samples_stored,
                o.out.display(),
                o.out.display()
            );
            Ok(())
        }
        Cmd::Load {
            devices,
            seconds,
            store,
        } => {
            let port = exo_fleet::procs::free_port()?;
            let ep = format!("tcp/127.0.0.1:{port}");
            std::fs::create_dir_all(&store)?;
            let mut r = exo_fleet::procs::spawn_router(
                &exo_fleet::procs::sibling("exo-router")?,
                port,
                &store.join("router.log"),
                &[],
            )?;
            let res = exo_cloud::bench::run(&devices, seconds, &store, Some(&ep));
            r.stop(std::time::Duration::from_secs(10))?;
            println!("{}", serde_json::to_string_pretty(&res?)?);
            Ok(())
        }
    }
}
