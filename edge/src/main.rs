//! `exo-edge`: the agent on each exoskeleton, its benchmarks and its stand-alone demo. The
//! data tools (simulator, importers, realism report) are `exo-data` (`sim/`).

mod cli;

use anyhow::{bail, Result};
use clap::{Parser, Subcommand};
use std::path::PathBuf;

/// The loop thread's tensors are recycled on its own free lists: after warm-up a tick makes no
/// call into the system allocator (`exo_edge::rtalloc`).
#[global_allocator]
static ALLOC: exo_edge::rtalloc::RtAlloc = exo_edge::rtalloc::RtAlloc;

#[derive(Parser)]
#[command(
    name = "exo-edge",
    version,
    about = "Gait-phase estimation on the exoskeleton"
)]
struct Cli {
    #[command(subcommand)]
    cmd: Cmd,
}

#[derive(Subcommand)]
enum Cmd {
    /// Time the full tick (window update + inference + post-processing) of a model on one core.
    Bench {
        /// An ONNX file with one float input [1, C, L] and a first output of 3 values, or a
        /// folder with model.onnx + manifest.json.
        #[arg(long)]
        model: PathBuf,
        /// Timed ticks.
        #[arg(long, default_value_t = 2000)]
        iters: usize,
        /// Untimed ticks first.
        #[arg(long, default_value_t = 200)]
        warmup: usize,
        /// Print one JSON object.
        #[arg(long)]
        json: bool,
        /// Also time every node of the optimised graph (tract's per-node evaluation, median of
        /// 200 inferences) and print the N slowest nodes and the time per op kind (in the JSON:
        /// `profile`).
        #[arg(long, value_name = "N")]
        profile: Option<usize>,
        /// Run the whole graph in tract every tick, without the streaming embedding (for
        /// comparison; the agent streams whenever the model allows it).
        #[arg(long)]
        full_graph: bool,
        /// The kernels of the linear layers: `auto` (the agent's: the widest packed-weight tile
        /// the CPU has, AVX-512 or AVX2), `avx2` (the AVX2 tile even with AVX-512), `tract`
        /// (tract's own matrix kernels), for comparison.
        #[arg(long, value_enum, default_value = "auto")]
        linear_kernels: LinearKernels,
        /// Run a peak-channel model's sliding maximum as the export's gather of every window
        /// position, without the edge's one-op rewrite (for comparison; the agent rewrites).
        #[arg(long)]
        peak_as_exported: bool,
        /// Also write every timed tick's duration (µs, one per line, in order) to this file.
        #[arg(long, value_name = "FILE")]
        times: Option<PathBuf>,
        /// Allocate from the system allocator as any other thread does, instead of the loop
        /// thread's recycled blocks (for comparison; the agent's loop thread recycles).
        #[arg(long)]
        system_allocator: bool,
    },
    /// Time the step-wise planner: the prediction at a gait event (planner thread) and the
    /// stride bookkeeping on every tick (loop thread).
    BenchStride {
        /// The folder `exo-train stride` exported (stride.json + stride.onnx).
        #[arg(long)]
        predictor: PathBuf,
        /// Timed predictions.
        #[arg(long, default_value_t = 2000)]
        iters: usize,
        /// Untimed predictions first.
        #[arg(long, default_value_t = 100)]
        warmup: usize,
        /// Print one JSON object.
        #[arg(long)]
        json: bool,
    },
    /// Run the agent: the 100 Hz loop, Zenoh streaming, the outbox and updates.
    Run {
        /// Config file (JSON5; see edge/README.md). Without it, the defaults: a simulated
        /// wearer in real time, Zenoh peer, spool in ./spool.
        #[arg(long)]
        config: Option<PathBuf>,
        /// Device id (overrides the config).
        #[arg(long)]
        device: Option<String>,
        /// Stop after this many seconds of samples.
        #[arg(long)]
        duration: Option<f64>,
        /// Clock acceleration (1 = real time, 0 = as fast as possible).
        #[arg(long)]
        speed: Option<f64>,
        /// Startup model folder.
        #[arg(long)]
        model: Option<PathBuf>,
        /// Spool folder.
        #[arg(long)]
        spool: Option<PathBuf>,
        /// Zenoh endpoint to connect to (repeatable), e.g. tcp/127.0.0.1:7447.
        #[arg(long)]
        connect: Vec<String>,
        /// Zenoh endpoint to listen on (repeatable).
        #[arg(long)]
        listen: Vec<String>,
        /// Write the final report (JSON) here instead of stdout.
        #[arg(long)]
        report: Option<PathBuf>,
    },
    /// Subscribe to the devices' streams and print their rates; `--ack` acknowledges batches
    /// (a bench stand-in for the cloud's ingest that stores nothing).
    Listen {
        /// Fleet.
        #[arg(long, default_value = "lab")]
        fleet: String,
        /// Zenoh endpoint to connect to (repeatable).
        #[arg(long)]
        connect: Vec<String>,
        /// Zenoh endpoint to listen on (repeatable), e.g. tcp/127.0.0.1:7447.
        #[arg(long)]
        listen: Vec<String>,
        /// Acknowledge every batch seen in sequence.
        #[arg(long)]
        ack: bool,
        /// Stop after this many seconds and print a JSON summary.
        #[arg(long)]
        seconds: Option<f64>,
    },
    /// The demo on the embedded default: simulated wearers through the real-time loop.
    Demo {
        /// Output folder (summary.json, report.md).
        #[arg(long, default_value = "out/demo")]
        out: PathBuf,
        /// Simulated wearers.
        #[arg(long, default_value_t = 4)]
        wearers: usize,
        /// Minutes each wearer walks.
        #[arg(long, default_value_t = 2.0)]
        minutes: f64,
        /// Clock acceleration (1 = real time). Each wearer's loop paces its ticks at 100 Hz ×
        /// this factor; several wearers share this machine's cores.
        #[arg(long, default_value_t = 1.0)]
        speed: f64,
        /// Seed.
        #[arg(long, default_value_t = 42)]
        seed: u64,
        /// Model folder (manifest.json + model.onnx); default: the committed base model
        /// `edge/models/base-hipexo10` when present.
        #[arg(long)]
        model: Option<PathBuf>,
        /// Time-based estimation only, no model.
        #[arg(long, conflicts_with = "model")]
        no_model: bool,
    },
}

/// `exo-edge bench --linear-kernels`.
#[derive(Clone, Copy, clap::ValueEnum)]
enum LinearKernels {
    Auto,
    Avx2,
    Tract,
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
        Cmd::Bench {
            model,
            iters,
            warmup,
            json,
            profile,
            full_graph,
            linear_kernels,
            peak_as_exported,
            times,
            system_allocator,
        } => {
            exo_edge::engine::model::set_sliding_max_op(!peak_as_exported);
            exo_edge::engine::linear::set_kernels(match linear_kernels {
                LinearKernels::Auto => exo_edge::engine::linear::Kernels::Auto,
                LinearKernels::Avx2 => exo_edge::engine::linear::Kernels::Avx2,
                LinearKernels::Tract => exo_edge::engine::linear::Kernels::Tract,
            });
            cli::bench::run(
                &model,
                &cli::bench::BenchOptions {
                    iters,
                    warmup,
                    json,
                    profile,
                    full_graph,
                    times: times.as_deref(),
                    recycle: !system_allocator,
                },
            )
        }
        Cmd::BenchStride {
            predictor,
            iters,
            warmup,
            json,
        } => cli::bench::run_stride(&predictor, iters, warmup, json),
        Cmd::Run {
            config,
            device,
            duration,
            speed,
            model,
            spool,
            connect,
            listen,
            report,
        } => cli::run::run(
            config.as_deref(),
            cli::run::RunOverrides {
                device,
                duration_s: duration,
                speed,
                model,
                spool,
                connect,
                listen,
            },
            report.as_deref(),
        ),
        Cmd::Listen {
            fleet,
            connect,
            listen,
            ack,
            seconds,
        } => cli::listen::run(
            exo_net::ZenohConfig {
                connect,
                listen,
                ..Default::default()
            },
            &fleet,
            ack,
            seconds,
        ),
        Cmd::Demo {
            out,
            wearers,
            minutes,
            speed,
            seed,
            model,
            no_model,
        } => {
            let default_model =
                PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("models/base-hipexo10");
            let model = match (model, no_model) {
                (_, true) => None,
                (Some(m), _) => Some(m),
                (None, false) => default_model
                    .join("manifest.json")
                    .exists()
                    .then_some(default_model),
            };
            let positive = |x: f64| x.is_finite() && x > 0.0;
            if wearers == 0 || !positive(minutes) || !positive(speed) {
                bail!("--wearers, --minutes and --speed must be positive");
            }
            let cfg = cli::demo::DemoConfig {
                wearers,
                minutes,
                seed,
                speed,
                out: out.clone(),
                model,
            };
            let s = cli::demo::run_demo(&cfg, |m| eprintln!("[demo] {m}"))?;
            println!("{}", cli::demo::report_markdown(&s));
            println!("wrote {}/summary.json and report.md", out.display());
            Ok(())
        }
    }
}
