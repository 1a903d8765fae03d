//! `exo-data`: the data tools — simulate labelled walking, import real recordings (the
//! `gt-hipexo` set or a user's own files through a channel mapping) into the dataset format,
//! and write the simulator-realism report. Neither the device agent nor the cloud service
//! links these commands; they make the datasets that training and the benchmarks read.

use anyhow::{bail, Context, Result};
use clap::{Parser, Subcommand};
use exo_gait::dataset;
use exo_sim::{generic, import, realism, simulate_subject, SimConfig};
use indicatif::{ProgressBar, ProgressStyle};
use std::path::PathBuf;

#[derive(Parser)]
#[command(
    name = "exo-data",
    version,
    about = "Labelled walking data: simulate it, import real recordings, compare the two"
)]
struct Cli {
    #[command(subcommand)]
    cmd: Cmd,
}

#[derive(Subcommand)]
enum Cmd {
    /// Simulate labelled walking and write it as a dataset (hive-partitioned Parquet).
    Simulate {
        /// Sensor layout: paper21 (3 IMUs) or hipexo10 (hip encoders + pelvis IMU).
        #[arg(long, default_value = "paper21")]
        layout: String,
        /// Number of subjects.
        #[arg(long, default_value_t = 10)]
        subjects: usize,
        /// Minutes per subject.
        #[arg(long, default_value_t = 10.0)]
        minutes: f64,
        /// Seed (same seed, same bytes).
        #[arg(long, default_value_t = 0)]
        seed: u64,
        /// Sample rate, Hz (default: the layout's).
        #[arg(long)]
        rate: Option<f64>,
        /// Longest session, minutes (a subject's minutes are split into sessions).
        #[arg(long, default_value_t = 5.0)]
        session_minutes: f64,
        /// Faults to inject, a JSON5 file with drop_p, jitter_s, nan_bursts_per_min,
        /// stuck_per_min, acc_full_scale.
        #[arg(long)]
        faults: Option<PathBuf>,
        /// Output dataset folder.
        #[arg(long)]
        out: PathBuf,
    },
    /// Import real recordings into the dataset format.
    #[command(subcommand)]
    Import(ImportCmd),
    /// Compare simulated hipexo10 walking with the real gt-hipexo recordings, per terrain.
    SimReport {
        /// The gt-hipexo folder (AB*.parquet).
        #[arg(long)]
        real: PathBuf,
        /// Markdown report to write.
        #[arg(long, default_value = "docs/simulator-realism.md")]
        out: PathBuf,
        /// Simulated minutes per subject (8 subjects, as the real set).
        #[arg(long, default_value_t = 9.0)]
        minutes: f64,
        /// Seed.
        #[arg(long, default_value_t = 1)]
        seed: u64,
        /// Exit with an error when the acceptance does not hold.
        #[arg(long)]
        check: bool,
    },
}

/// `--decimation` of `import gt-hipexo`.
#[derive(Clone, Copy, clap::ValueEnum)]
enum DecimationArg {
    ZeroPhase,
    Causal,
}

#[derive(Subcommand)]
enum ImportCmd {
    /// The gt-hipexo hip-exoskeleton recordings (layout hipexo10).
    GtHipexo {
        /// The gt-hipexo folder (AB*.parquet).
        #[arg(long)]
        src: PathBuf,
        /// Output dataset folder.
        #[arg(long)]
        out: PathBuf,
        /// Output rate: 200 (native) or lower through an anti-aliasing low-pass.
        #[arg(long, default_value_t = 200.0)]
        rate: f64,
        /// The low-pass before decimation: zero-phase (a 63-tap FIR that also sees later
        /// samples) or causal (the mean of the samples since the last kept one: the past only,
        /// as a device sees it).
        #[arg(long, value_enum, default_value_t = DecimationArg::ZeroPhase)]
        decimation: DecimationArg,
    },
    /// A user's own CSV or Parquet files (one session each) through a channel-mapping file
    /// (see `exo_sim::generic` and training/README.md).
    Mapped {
        /// The channel-mapping file (JSON5).
        #[arg(long)]
        mapping: PathBuf,
        /// Subject id the files belong to.
        #[arg(long)]
        subject: String,
        /// Output dataset folder (sessions are added to it).
        #[arg(long)]
        out: PathBuf,
        /// Input files.
        #[arg(required = true)]
        files: Vec<PathBuf>,
    },
}

fn bar(len: u64, what: &str) -> ProgressBar {
    let pb = ProgressBar::new(len);
    pb.set_style(
        ProgressStyle::with_template("{msg:24} [{bar:30}] {pos}/{len} {elapsed_precise} eta {eta}")
            .expect("valid template")
            .progress_chars("=> "),
    );
    pb.set_message(what.to_string());
    pb
}

fn simulate_cmd(cfg: SimConfig, out: PathBuf) -> Result<()> {
    let layout = exo_schemas::layout(&cfg.layout)?;
    let rate = cfg.rate_hz.unwrap_or(layout.sample_rate_hz as f64);
    let pb = bar(cfg.subjects as u64, "simulating");
    let mut subjects = Vec::new();
    for k in 0..cfg.subjects {
        simulate_subject(&cfg, k, |rec| {
            dataset::write_recording(&out, &rec, true)?;
            Ok(())
        })
        .with_context(|| format!("subject {}", exo_sim::subject_id(k)))?;
        subjects.push(exo_sim::subject_id(k));
        pb.inc(1);
    }
    pb.finish();
    let info = dataset::DatasetInfo {
        format: "exo-dataset".into(),
        version: 1,
        layout: cfg.layout.clone(),
        rate_hz: rate,
        source: "simulator".into(),
        seed: Some(cfg.seed),
        generator: format!("exo-sim {}", env!("CARGO_PKG_VERSION")),
        subjects,
        notes: serde_json::json!({
            "minutes_per_subject": cfg.minutes,
            "session_minutes": cfg.session_minutes,
            "faults": cfg.faults,
        }),
    };
    info.write(&out)?;
    println!(
        "wrote {} subjects × {} min of {} at {} Hz to {}",
        cfg.subjects,
        cfg.minutes,
        cfg.layout,
        rate,
        out.display()
    );
    Ok(())
}

fn sim_report(real: PathBuf, out: PathBuf, minutes: f64, seed: u64, check: bool) -> Result<()> {
    let files = import::gt_hipexo_files(&real)?;
    let pb = bar(files.len() as u64, "reading real data");
    let mut real_recs = Vec::new();
    for f in &files {
        real_recs.extend(import::read_gt_hipexo_subject(f)?);
        pb.inc(1);
    }
    pb.finish();
    let rs = realism::terrain_stats(&real_recs);
    drop(real_recs);
    let cfg = SimConfig {
        layout: "hipexo10".into(),
        subjects: 8,
        minutes,
        seed,
        session_minutes: 0.5,
        ..Default::default()
    };
    let pb = bar(8, "simulating");
    let mut sim = Vec::new();
    for k in 0..8 {
        simulate_subject(&cfg, k, |r| {
            sim.push(r);
            Ok(())
        })?;
        pb.inc(1);
    }
    pb.finish();
    let ss = realism::terrain_stats(&sim);
    let (figs, pass) = realism::compare(&rs, &ss);
    // The figures the gt-hipexo README publishes (left leg, 8 subjects, strides wholly on one
    // terrain): strides, stride s, stride CV within a trial, hip range °, oracle TBE RMSE %.
    const README: [(&str, [f64; 5]); 5] = [
        ("LW", [1993.0, 1.153, 0.046, 45.8, 5.13]),
        ("SLA", [258.0, 1.200, 0.027, 64.4, 4.51]),
        ("SLD", [269.0, 1.095, 0.040, 28.4, 7.39]),
        ("SA", [128.0, 1.180, 0.059, 60.8, 5.56]),
        ("SD", [122.0, 1.002, 0.209, 28.0, 15.60]),
    ];
    let mut readme_tbl = String::from(
        "| terrain | strides | stride s | stride CV | hip range ° | oracle TBE RMSE % |\n|---|---|---|---|---|---|\n",
    );
    let mut readme_ok = true;
    for (code, vals) in README {
        let t = exo_schemas::Terrain::from_code(code)?;
        let st = ss.get(&t).cloned().unwrap_or_default();
        let sims = [
            st.strides as f64,
            st.stride_s,
            st.stride_cv,
            st.hip_range_deg,
            st.oracle_tbe_rmse_pct,
        ];
        readme_tbl += &format!("| {code} |");
        for (r, v) in vals.iter().zip(sims) {
            let ratio = v / r;
            readme_ok &= (ratio - 1.0).abs() <= realism::TOLERANCE + 1e-9;
            readme_tbl += &format!(" {v:.3} / {r} ({ratio:.2}) |");
        }
        readme_tbl += "\n";
    }
    let off: Vec<String> = figs
        .iter()
        .filter(|f| !f.ok)
        .map(|f| format!("{} {} ({:.2}×)", f.terrain, f.name, f.ratio))
        .collect();
    let md = format!(
        "# Simulator realism\n\n\
Simulated `hipexo10` walking against the real `gt-hipexo` recordings, per terrain, over strides \
that lie wholly on one terrain (left-leg heel strike to heel strike). Written by\n\n\
```\nexo-data sim-report --real {real} --out {out} --minutes {minutes} --seed {seed}\n```\n\n\
Simulated cohort: 8 subjects × {minutes} min at 200 Hz, sessions of 0.5 min (trial-like circuits \
mixing standing, level walking, ramps and stairs with transitions), seed {seed}.\n\n\
Figures: stride duration mean; its coefficient of variation within a recording (median over \
recordings with ≥ 3 strides of the terrain); left hip angle range within a stride (median); \
RMSE of time-based estimation with oracle heel strikes (phase = time since the last true heel \
strike ÷ previous stride duration, clipped at 100 %, circular error), % of the gait cycle; \
pelvis vertical acceleration (`pelvis_acc_y`, per-stride mean removed) RMS and its dominant \
frequency. The acceptance: the first five figures within ±35 % of the real ones and stair \
descent the clearly worst oracle time-based error (> 1.5 × every other terrain).\n\n\
{table}\n\
**Acceptance: {verdict}.**{offs}\n\n## Against the figures the dataset README publishes\n\nThe real-data column above is computed by this command's own stride segmentation; the \
dataset's README publishes slightly different counts from its own. Simulated / published \
(ratio):\n\n{readme_tbl}\nAll within ±35 % of the published figures: {readme_verdict}.\n",
        real = real.display(),
        out = out.display(),
        table = realism::markdown_table(&figs),
        verdict = if pass { "holds" } else { "does not hold" },
        readme_verdict = if readme_ok { "yes" } else { "no" },
        offs = if off.is_empty() {
            String::from(" Every figure, gated or reported, is within ±35 %.")
        } else {
            format!(" Outside ±35 %: {}.", off.join(", "))
        },
    );
    if let Some(p) = out.parent() {
        std::fs::create_dir_all(p)?;
    }
    std::fs::write(&out, md).with_context(|| format!("writing {}", out.display()))?;
    println!("{}", realism::markdown_table(&figs));
    println!(
        "acceptance {}; report in {}",
        if pass { "holds" } else { "FAILS" },
        out.display()
    );
    if check && !pass {
        bail!("simulator realism acceptance does not hold");
    }
    Ok(())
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
        Cmd::Simulate {
            layout,
            subjects,
            minutes,
            seed,
            rate,
            session_minutes,
            faults,
            out,
        } => {
            let faults = match faults {
                Some(p) => {
                    let text = std::fs::read_to_string(&p)
                        .with_context(|| format!("reading {}", p.display()))?;
                    json5::from_str(&text).with_context(|| format!("parsing {}", p.display()))?
                }
                None => Default::default(),
            };
            simulate_cmd(
                SimConfig {
                    layout,
                    subjects,
                    minutes,
                    seed,
                    rate_hz: rate,
                    session_minutes,
                    faults,
                },
                out,
            )
        }
        Cmd::Import(ImportCmd::GtHipexo {
            src,
            out,
            rate,
            decimation,
        }) => {
            let files = import::gt_hipexo_files(&src)?;
            let pb = bar(files.len() as u64, "importing gt-hipexo");
            let how = match decimation {
                DecimationArg::ZeroPhase => import::Decimation::ZeroPhase,
                DecimationArg::Causal => import::Decimation::Causal,
            };
            let info = import::import_gt_hipexo(&src, &out, rate, how, |_| pb.inc(1))?;
            pb.finish();
            println!(
                "imported {} subjects at {} Hz into {}",
                info.subjects.len(),
                info.rate_hz,
                out.display()
            );
            Ok(())
        }
        Cmd::Import(ImportCmd::Mapped {
            mapping,
            subject,
            out,
            files,
        }) => {
            let pb = bar(files.len() as u64, "importing");
            let info = generic::import_mapped(&files, &mapping, &subject, &out, |_| pb.inc(1))?;
            pb.finish();
            println!(
                "imported {} file(s) of {} ({}) into {}",
                files.len(),
                subject,
                info.layout,
                out.display()
            );
            Ok(())
        }
        Cmd::SimReport {
            real,
            out,
            minutes,
            seed,
            check,
        } => sim_report(real, out, minutes, seed, check),
    }
}
