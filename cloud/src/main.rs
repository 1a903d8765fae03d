//! `exo-cloud`: the fleet service.

use anyhow::{Context, Result};
use clap::{Parser, Subcommand};
use exo_cloud::analytics::{self, Format, QueryParams, Tables};
use exo_cloud::service::{CloudConfig, Service};
use exo_cloud::store::Store;
use std::path::PathBuf;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::Duration;

#[derive(Parser)]
#[command(name = "exo-cloud", version, about = "The fleet service of exo")]
struct Cli {
    #[command(subcommand)]
    cmd: Cmd,
}

#[derive(Subcommand)]
enum Cmd {
    /// Ingest the devices' streams into the store (WAL, acks, Parquet) and answer queries
    /// on exo/cloud/query/**, until Ctrl-C or SIGTERM.
    Serve {
        /// Config file (JSON5; see cloud/config/example.json5).
        #[arg(long)]
        config: Option<PathBuf>,
        /// Store folder (overrides the config).
        #[arg(long)]
        store: Option<PathBuf>,
        /// Zenoh endpoint to connect to (repeatable; overrides the config).
        #[arg(long)]
        connect: Vec<String>,
        /// Zenoh endpoint to listen on (repeatable; overrides the config).
        #[arg(long)]
        listen: Vec<String>,
        /// Device key prefix to ingest, exo/<fleet>/<device> (repeatable; overrides the config).
        #[arg(long)]
        subscribe: Vec<String>,
        /// Stop after this many seconds.
        #[arg(long)]
        seconds: Option<f64>,
        /// Serve the fleet console (overview page, JSON API, Prometheus `/metrics`) on this
        /// loopback address, e.g. 127.0.0.1:8470 (overrides the config's `console`).
        #[arg(long)]
        http: Option<std::net::SocketAddr>,
    },
    /// Load a recorded dataset folder (docs/datasets.md) into the store as sessions.
    Import {
        /// The dataset folder.
        #[arg(long)]
        data: PathBuf,
        /// The store folder.
        #[arg(long)]
        store: PathBuf,
        /// Fleet the dataset's subjects (devices) belong to.
        #[arg(long, default_value = "lab")]
        fleet: String,
        /// The `date` partition of the sessions (YYYY-MM-DD; default today, UTC).
        #[arg(long)]
        date: Option<String>,
    },
    /// Check every Parquet file of the store (checksum, footer, every row group, columns) and
    /// report the damaged ones; exit status 1 while damage is left in the tables.
    Fsck {
        /// The store folder.
        #[arg(long)]
        store: PathBuf,
        /// Move the damaged files to STORE/quarantine/tables (with a .why note each), rebuild
        /// the sessions, models and templates tables from the store's state, remove stale
        /// temporary files. Takes the writer lock: stop `exo-cloud serve` first.
        #[arg(long)]
        quarantine: bool,
        /// Print the report as JSON.
        #[arg(long)]
        json: bool,
    },
    /// Run a built-in query or SQL over the store.
    Query {
        /// Built-in query name (omit with --sql; `list` lists them).
        name: Option<String>,
        /// SQL over the tables (samples, estimates, events, status, sessions, …).
        #[arg(long)]
        sql: Option<String>,
        /// The store folder (repeatable: the union of several shards' stores).
        #[arg(long = "data", alias = "store", required = true)]
        data: Vec<PathBuf>,
        /// Output format.
        #[arg(long, value_enum, default_value = "table")]
        format: Format,
        /// Only this fleet.
        #[arg(long)]
        fleet: Option<String>,
        /// Only this device.
        #[arg(long)]
        device: Option<String>,
        /// Only this session.
        #[arg(long)]
        session: Option<String>,
        /// Print to stderr how long opening the store and running the query took (without
        /// the process start and the output).
        #[arg(long)]
        timing: bool,
    },
    /// Retrospective labels: fit the offline heel-strike detector and terrain classifier on
    /// labelled recordings, and measure label quality against reference labels.
    Labels {
        #[command(subcommand)]
        cmd: LabelsCmd,
    },
    /// The fleet signing key: `fleet.key` (mode 0600) and `fleet.pub` (what devices pin).
    Keys {
        #[command(subcommand)]
        cmd: KeysCmd,
    },
    /// Benchmarks (not tests): timings on this machine, as JSON.
    Bench {
        #[command(subcommand)]
        cmd: BenchCmd,
    },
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

#[derive(Subcommand)]
enum KeysCmd {
    /// Generate a new fleet key pair in DIR.
    Gen {
        /// Folder for fleet.key and fleet.pub.
        #[arg(long)]
        dir: PathBuf,
    },
    /// Retire the current key (kept as fleet-<id>.key/.pub) and generate a new one.
    Rotate {
        /// The key folder.
        #[arg(long)]
        dir: PathBuf,
    },
    /// Print the key id and public key.
    Show {
        /// The key folder.
        #[arg(long)]
        dir: PathBuf,
    },
    /// Sign a model folder's manifest with the fleet key; writes manifest.json, model.onnx and
    /// the update frame update.bin (what the cloud pushes) into --out.
    SignModel {
        /// The fleet's secret key file (fleet.key).
        #[arg(long)]
        key: PathBuf,
        /// Model folder (manifest.json + model.onnx).
        #[arg(long)]
        model: PathBuf,
        /// New version number.
        #[arg(long)]
        version: Option<u64>,
        /// Output folder.
        #[arg(long)]
        out: PathBuf,
    },
    /// Sign a trajectory template (JSON) with the fleet key.
    SignTemplate {
        /// The fleet's secret key file (fleet.key).
        #[arg(long)]
        key: PathBuf,
        /// Template file.
        #[arg(long)]
        template: PathBuf,
        /// Output file.
        #[arg(long)]
        out: PathBuf,
    },
}

#[derive(Subcommand)]
enum BenchCmd {
    /// Ingest: simulated paper21 devices at 100 Hz into the service, against plain Zenoh.
    Ingest {
        /// Device counts to try, in order.
        #[arg(long, value_delimiter = ',', default_values_t = [250usize, 500, 1000, 2000])]
        devices: Vec<usize>,
        /// Seconds per trial.
        #[arg(long, default_value_t = 10.0)]
        seconds: f64,
        /// Folder for the trial stores (deleted and recreated).
        #[arg(long, default_value = "runs/bench-ingest")]
        store: PathBuf,
        /// A Zenoh router to go through (e.g. `exo-router serve` on tcp/127.0.0.1:7447):
        /// publisher and service are its clients, as deployed. Default: direct peers.
        #[arg(long)]
        router: Option<String>,
    },
    /// The console's live view: one device walking at 100 Hz, VIEWS pages reading its live
    /// view at once, HEARTBEATS more devices heartbeating: frames per second per page and the
    /// latency from a sample's publication to the page.
    Live {
        /// Live views open at once.
        #[arg(long, default_value_t = 50)]
        views: usize,
        /// Devices sending a heartbeat a second beside the walking one.
        #[arg(long, default_value_t = 1000)]
        heartbeats: usize,
        /// Seconds measured.
        #[arg(long, default_value_t = 10.0)]
        seconds: f64,
    },
    /// Template refit: Clarabel solve time per template over simulated wearers.
    Refit {
        /// Templates to fit.
        #[arg(long, default_value_t = 50)]
        n: usize,
    },
    /// Planned vs measured joint angle (the paper's Section IV-E metric) on a labelled dataset,
    /// leave-one-subject-out: the fleet template from the other subjects, the wearer's refit
    /// from the first 75 % of their level-walking strides, both scored on the last 25 %.
    Trajectory {
        /// Labelled dataset folder (e.g. the imported gt-hipexo).
        #[arg(long)]
        data: PathBuf,
    },
}

#[derive(Subcommand)]
enum LabelsCmd {
    /// Fit a calibration on labelled dataset folders (lab recordings of the device type, or
    /// simulated data) and write it as JSON.
    Calibrate {
        /// Labelled dataset folders.
        #[arg(long, num_args = 1.., required = true)]
        data: Vec<PathBuf>,
        /// Only these subjects.
        #[arg(long, num_args = 1..)]
        subjects: Vec<String>,
        /// Output file.
        #[arg(long)]
        out: PathBuf,
    },
    /// Label labelled datasets again and compare: heel-strike timing, missed + extra, phase
    /// RMSE, terrain accuracy (JSON).
    Evaluate {
        /// Labelled dataset folder.
        #[arg(long)]
        data: PathBuf,
        /// Only these subjects.
        #[arg(long, num_args = 1..)]
        subjects: Vec<String>,
        /// A calibration file; without it, a calibration fitted on simulated data of the
        /// dataset's layout (seed 424242, 6 subjects × 10 min, never the evaluated data).
        #[arg(long)]
        calibration: Option<PathBuf>,
    },
    /// Write a dataset folder whose labels are the retrospective ones (channels unchanged):
    /// what the cloud would fine-tune on, for studies against the reference labels.
    Write {
        /// Labelled or unlabelled dataset folder.
        #[arg(long)]
        data: PathBuf,
        /// Only these subjects.
        #[arg(long, num_args = 1..)]
        subjects: Vec<String>,
        /// A calibration file; without it, one fitted on simulated data of the dataset's layout.
        #[arg(long)]
        calibration: Option<PathBuf>,
        /// The new dataset folder (must not exist yet).
        #[arg(long)]
        out: PathBuf,
    },
    /// Label the stored sessions that have no labels yet (not while `serve` runs on the store).
    Apply {
        /// The store folder.
        #[arg(long)]
        store: PathBuf,
        /// A calibration file (default: fitted on simulated data of each session's layout).
        #[arg(long)]
        calibration: Option<PathBuf>,
        /// Label every session again.
        #[arg(long)]
        relabel: bool,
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
        Cmd::Serve {
            config,
            store,
            connect,
            listen,
            subscribe,
            seconds,
            http,
        } => {
            let mut cfg = match &config {
                Some(p) => CloudConfig::from_file(p)?,
                None => CloudConfig::default(),
            };
            if let Some(s) = store {
                cfg.store = s;
            }
            if !connect.is_empty() {
                cfg.zenoh.connect = connect;
            }
            if !listen.is_empty() {
                cfg.zenoh.listen = listen;
            }
            if !subscribe.is_empty() {
                cfg.subscribe = subscribe;
            }
            if let Some(a) = http {
                cfg.console.enabled = true;
                cfg.console.listen = a;
            }
            serve(cfg, seconds)
        }
        Cmd::Import {
            data,
            store,
            fleet,
            date,
        } => {
            let st = Store::open(&store).with_context(|| format!("store {}", store.display()))?;
            let bar = indicatif::ProgressBar::new(0);
            bar.set_style(
                indicatif::ProgressStyle::with_template(
                    "{bar:30} {pos}/{len} sessions {msg} [{elapsed_precise}, ETA {eta}]",
                )
                .expect("template"),
            );
            let report = exo_cloud::import::import_dataset(
                &st,
                &data,
                &fleet,
                date.as_deref(),
                |i, n, what| {
                    bar.set_length(n as u64);
                    bar.set_position(i as u64);
                    bar.set_message(what.to_string());
                },
            )
            .with_context(|| format!("import {} into {}", data.display(), store.display()))?;
            bar.finish_and_clear();
            println!("{}", serde_json::to_string_pretty(&report)?);
            Ok(())
        }
        Cmd::Fsck {
            store,
            quarantine,
            json,
        } => fsck(&store, quarantine, json),
        Cmd::Query {
            name,
            sql,
            data,
            format,
            fleet,
            device,
            session,
            timing,
        } => {
            std::env::set_var("POLARS_FMT_MAX_ROWS", "200");
            std::env::set_var("POLARS_FMT_MAX_COLS", "40");
            if std::env::var_os("POLARS_TABLE_WIDTH").is_none() {
                std::env::set_var("POLARS_TABLE_WIDTH", "400");
            }
            if name.as_deref() == Some("list") {
                for (n, what) in analytics::BUILTIN {
                    println!("{n:18} {what}");
                }
                return Ok(());
            }
            let t0 = std::time::Instant::now();
            let tables = Tables::open_many(&data)?;
            let t_open = t0.elapsed().as_secs_f64();
            let df = match (&name, &sql) {
                (_, Some(q)) => tables.sql(q)?,
                (Some(n), None) => tables.builtin(
                    n,
                    &QueryParams {
                        fleet,
                        device,
                        session,
                    },
                )?,
                (None, None) => anyhow::bail!(
                    "give a query name ({}) or --sql",
                    analytics::BUILTIN.map(|b| b.0).join(", ")
                ),
            };
            if timing {
                let total = t0.elapsed().as_secs_f64();
                eprintln!(
                    "query_s {total:.6} (open {t_open:.6}, run {:.6}), {} rows",
                    total - t_open,
                    df.height()
                );
            }
            println!("{}", analytics::render(&df, format));
            Ok(())
        }
        Cmd::Labels { cmd } => labels(cmd),
        Cmd::Keys { cmd } => keys(cmd),
        Cmd::Bench {
            cmd: BenchCmd::Refit { n },
        } => bench_refit(n),
        Cmd::Bench {
            cmd:
                BenchCmd::Live {
                    views,
                    heartbeats,
                    seconds,
                },
        } => {
            if views == 0 || !(seconds.is_finite() && seconds > 0.0) {
                anyhow::bail!("--views and --seconds must be positive");
            }
            let r = exo_cloud::bench::live(views, heartbeats, seconds)?;
            println!("{}", serde_json::to_string_pretty(&r)?);
            Ok(())
        }
        Cmd::Bench {
            cmd: BenchCmd::Trajectory { data },
        } => bench_trajectory(&data),
        Cmd::Bench {
            cmd:
                BenchCmd::Ingest {
                    devices,
                    seconds,
                    store,
                    router,
                },
        } => {
            let r = exo_cloud::bench::run(&devices, seconds, &store, router.as_deref())?;
            println!("{}", serde_json::to_string_pretty(&r)?);
            Ok(())
        }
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

fn keys(cmd: KeysCmd) -> Result<()> {
    use exo_schemas::signing::{self, files};
    let show = |k: &ed25519_dalek::SigningKey, dir: &std::path::Path| {
        println!(
            "fleet key {} in {} (public key {})",
            signing::key_id(&k.verifying_key()),
            dir.display(),
            hex::encode(k.verifying_key().as_bytes())
        );
    };
    match cmd {
        KeysCmd::Gen { dir } => {
            let k = files::generate(&dir).with_context(|| format!("keys in {}", dir.display()))?;
            show(&k, &dir);
        }
        KeysCmd::Rotate { dir } => {
            let (old, k) =
                files::rotate(&dir).with_context(|| format!("keys in {}", dir.display()))?;
            println!("retired key {old} (kept as fleet-{old}.key/.pub)");
            show(&k, &dir);
        }
        KeysCmd::Show { dir } => {
            let k = files::read(&dir.join("fleet.key"))
                .with_context(|| format!("keys in {}", dir.display()))?;
            show(&k, &dir);
        }
        KeysCmd::SignModel {
            key,
            model,
            version,
            out,
        } => sign_model(&key, &model, version, &out)?,
        KeysCmd::SignTemplate { key, template, out } => sign_template(&key, &template, &out)?,
    }
    Ok(())
}

fn read_signing_key(path: &std::path::Path) -> Result<ed25519_dalek::SigningKey> {
    exo_schemas::signing::files::read(path).with_context(|| format!("fleet key {}", path.display()))
}

/// Signs a model folder's manifest (optionally with a new version) into `out`, and writes the
/// `ModelUpdate` frame `out/update.bin` the cloud would push.
fn sign_model(
    key: &std::path::Path,
    model: &std::path::Path,
    version: Option<u64>,
    out: &std::path::Path,
) -> Result<()> {
    use exo_schemas::messages::JsonMessage;
    use exo_schemas::{signing, ModelManifest, ModelUpdate};
    let key = read_signing_key(key)?;
    let man = std::fs::read(model.join("manifest.json"))
        .with_context(|| format!("reading {}/manifest.json", model.display()))?;
    let mut man = ModelManifest::decode(&man).context("manifest.json")?;
    let onnx = std::fs::read(model.join("model.onnx"))
        .with_context(|| format!("reading {}/model.onnx", model.display()))?;
    if signing::sha256_hex(&onnx) != man.onnx_sha256 {
        anyhow::bail!("model.onnx does not match the manifest's sha256");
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
fn sign_template(
    key: &std::path::Path,
    template: &std::path::Path,
    out: &std::path::Path,
) -> Result<()> {
    use exo_schemas::messages::JsonMessage;
    use exo_schemas::{signing, TrajectoryTemplate};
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

fn bench_refit(n: usize) -> Result<()> {
    use exo_cloud::refit::{solve, RefitConfig, RefitProblem};
    use exo_schemas::Terrain;
    let fleet = exo_sim::simulate_sessions("hipexo10", 100.0, 9000, 20..26, 4.0)?;
    let prior = exo_gait::templates::templates_from_recordings(&fleet, 0, false, "hip_l", "fleet")
        .remove(&Terrain::LW)
        .context("no level-walking fleet template")?;
    let users = exo_sim::simulate_sessions("hipexo10", 100.0, 31, 0..n.clamp(1, 10), 2.0)?;
    let cfg = RefitConfig::default();
    let mut ms = Vec::new();
    for k in 0..n {
        let r = &users[k % users.len()];
        let l = &r.labels;
        let (mut phase, mut angle_deg, mut strides) = (vec![], vec![], 0);
        for i in 0..r.len() {
            if l.terrain[i] == Terrain::LW && !l.transition[i] && l.phase_rate[i] > 0.0 {
                phase.push(l.phase[i] as f64);
                angle_deg.push((r.channels[0][i] as f64).to_degrees());
                strides += usize::from(l.heel_strike[i]);
            }
        }
        let p = RefitProblem {
            phase,
            angle_deg,
            strides,
            prior: prior.clone(),
            bounds: exo_schemas::messages::template::TemplateBounds {
                min_deg: -60.0,
                max_deg: 60.0,
                max_vel_deg_s: 400.0,
                nominal_stride_s: 1.15,
            },
        };
        let t0 = std::time::Instant::now();
        let s = solve(&p, &cfg)?;
        ms.push((t0.elapsed().as_secs_f64() * 1e3, s.solve_ms, p.phase.len()));
    }
    let mut total: Vec<f64> = ms.iter().map(|m| m.0).collect();
    let mut solver: Vec<f64> = ms.iter().map(|m| m.1).collect();
    let pct = |v: &mut Vec<f64>, p: f64| exo_gait::metrics::percentile(v, p);
    println!(
        "{}",
        serde_json::to_string_pretty(&serde_json::json!({
            "templates": n,
            "samples_per_template_median": ms[ms.len() / 2].2,
            "harmonics": cfg.harmonics, "grid": cfg.grid, "constraints": 4 * cfg.grid,
            "per_template_ms": {"p50": pct(&mut total, 50.0), "p99": pct(&mut total, 99.0), "max": pct(&mut total, 100.0)},
            "clarabel_solve_ms": {"p50": pct(&mut solver, 50.0), "p99": pct(&mut solver, 99.0)},
        }))?
    );
    Ok(())
}

fn bench_trajectory(data: &std::path::Path) -> Result<()> {
    use exo_cloud::refit::{solve, RefitConfig, RefitProblem};
    use exo_schemas::Terrain;
    let recs = exo_cloud::labels::evaluate::read_dataset(data, &[])?;
    let l = exo_schemas::layout(recs[0].layout)?;
    let ch = l
        .index_of("hip_l_pos_rad")
        .or_else(|| l.index_of("thigh_l_pitch"))
        .context("no left hip or thigh angle")?;
    let joint = if l.id == "hipexo10" {
        "hip_l"
    } else {
        "thigh_l"
    };
    let mut subjects: Vec<String> = recs.iter().map(|r| r.subject.clone()).collect();
    subjects.sort();
    subjects.dedup();
    // Stable level-walking samples of a recording: (phase, angle°).
    let lw = |r: &exo_gait::recording::Recording| -> Vec<(f64, f64)> {
        let lab = &r.labels;
        (0..r.len())
            .filter(|&i| {
                lab.terrain[i] == Terrain::LW
                    && !lab.transition[i]
                    && lab.phase_rate[i] > 0.0
                    && lab.phase[i].is_finite()
                    && r.channels[ch][i].is_finite()
            })
            .map(|i| (lab.phase[i] as f64, (r.channels[ch][i] as f64).to_degrees()))
            .collect()
    };
    let score = |t: &exo_schemas::TrajectoryTemplate, s: &[(f64, f64)]| -> (f64, f64) {
        let p: Vec<f64> = s.iter().map(|(ph, _)| t.angle_at(*ph)).collect();
        let m: Vec<f64> = s.iter().map(|x| x.1).collect();
        let se: f64 = p.iter().zip(&m).map(|(a, b)| (a - b).powi(2)).sum();
        (
            (se / m.len().max(1) as f64).sqrt(),
            exo_gait::metrics::pearson(&p, &m),
        )
    };
    let mut rows = Vec::new();
    for subj in &subjects {
        let others: Vec<_> = recs
            .iter()
            .filter(|r| &r.subject != subj)
            .cloned()
            .collect();
        let Some(prior) =
            exo_gait::templates::templates_from_recordings(&others, ch, false, joint, "fleet")
                .remove(&Terrain::LW)
        else {
            continue;
        };
        let mine: Vec<(f64, f64)> = recs
            .iter()
            .filter(|r| &r.subject == subj)
            .flat_map(lw)
            .collect();
        if mine.len() < 1000 {
            continue;
        }
        let cut = mine.len() * 3 / 4;
        let (fit, test) = mine.split_at(cut);
        let wraps = fit.windows(2).filter(|w| w[1].0 < w[0].0 - 0.5).count();
        let (lo, hi) = fit
            .iter()
            .fold((f64::MAX, f64::MIN), |(a, b), x| (a.min(x.1), b.max(x.1)));
        let p = RefitProblem {
            phase: fit.iter().map(|x| x.0).collect(),
            angle_deg: fit.iter().map(|x| x.1).collect(),
            strides: wraps,
            prior: prior.clone(),
            bounds: exo_schemas::messages::template::TemplateBounds {
                min_deg: (lo - 15.0).max(-60.0),
                max_deg: (hi + 15.0).min(110.0),
                max_vel_deg_s: 400.0,
                nominal_stride_s: prior.bounds.nominal_stride_s,
            },
        };
        let sol = solve(&p, &RefitConfig::default())?;
        let refit = exo_cloud::refit::template(&p, &sol, subj, 2, &RefitConfig::default());
        let (fr, fp) = score(&prior, test);
        let (rr, rp) = score(&refit, test);
        // What the service pushes: the refit chosen on the newest quarter of the fitting
        // strides, or the fleet template when no refit beats it there (never the test part).
        let (chosen, choice) = exo_cloud::refit::guarded_refit(&p, &RefitConfig::default())?;
        let guarded = match &chosen {
            Some((s_, c_)) => exo_cloud::refit::template(&p, s_, subj, 2, c_),
            None => prior.clone(),
        };
        let (gr, gp) = score(&guarded, test);
        rows.push(
            serde_json::json!({"subject": subj, "fit_strides": wraps, "test_samples": test.len(),
            "fleet_rmse_deg": fr, "fleet_r": fp, "refit_rmse_deg": rr, "refit_r": rp,
            "guarded_rmse_deg": gr, "guarded_r": gp, "guard": choice}),
        );
    }
    let mean =
        |k: &str| rows.iter().filter_map(|r| r[k].as_f64()).sum::<f64>() / rows.len().max(1) as f64;
    println!(
        "{}",
        serde_json::to_string_pretty(&serde_json::json!({
            "data": data.display().to_string(), "joint": joint, "terrain": "LW",
            "mean_fleet_rmse_deg": mean("fleet_rmse_deg"), "mean_refit_rmse_deg": mean("refit_rmse_deg"),
            "mean_fleet_r": mean("fleet_r"), "mean_refit_r": mean("refit_r"),
            "mean_guarded_rmse_deg": mean("guarded_rmse_deg"), "mean_guarded_r": mean("guarded_r"),
            "subjects": rows,
        }))?
    );
    Ok(())
}

/// The recordings of `data` (only `subjects`, when given) and the calibration to label them
/// with: the file, or one fitted on simulated data of their layout (seed 424242, 6 subjects ×
/// 10 min, never the data at hand).
fn dataset_and_calibration(
    data: &std::path::Path,
    subjects: &[String],
    calibration: Option<&std::path::Path>,
) -> Result<(
    Vec<exo_gait::recording::Recording>,
    exo_cloud::labels::calibration::Calibration,
)> {
    use exo_cloud::labels::{calibration::Calibration, evaluate::read_dataset};
    let recs = read_dataset(data, subjects).with_context(|| format!("{}", data.display()))?;
    let cal = match calibration {
        Some(p) => Calibration::read(p)?,
        None => Calibration::shipped(recs[0].layout, recs[0].rate_hz)?,
    };
    Ok((recs, cal))
}

fn labels(cmd: LabelsCmd) -> Result<()> {
    use exo_cloud::labels::{
        calibration::Calibration,
        evaluate::{evaluate, read_dataset},
    };
    match cmd {
        LabelsCmd::Calibrate {
            data,
            subjects,
            out,
        } => {
            let mut recs = Vec::new();
            for d in &data {
                recs.extend(
                    read_dataset(d, &subjects).with_context(|| format!("{}", d.display()))?,
                );
            }
            let what = format!(
                "{} ({} sessions{})",
                data.iter()
                    .map(|d| d.display().to_string())
                    .collect::<Vec<_>>()
                    .join(", "),
                recs.len(),
                if subjects.is_empty() {
                    String::new()
                } else {
                    format!(", subjects {}", subjects.join(" "))
                }
            );
            let cal = Calibration::fit(&recs, &what)?;
            std::fs::write(&out, serde_json::to_string_pretty(&cal)? + "\n")
                .with_context(|| format!("write {}", out.display()))?;
            eprintln!(
                "calibration: anchor sign {:+}, offset {:.1} % of the stride, snap {}, fit median |error| {:.1} ms → {}",
                cal.anchor_sign,
                cal.anchor_offset_frac * 100.0,
                cal.snap.as_ref().map(|s| s.channel.as_str()).unwrap_or("none"),
                cal.fit_median_abs_ms,
                out.display()
            );
            Ok(())
        }
        LabelsCmd::Evaluate {
            data,
            subjects,
            calibration,
        } => {
            let (recs, cal) = dataset_and_calibration(&data, &subjects, calibration.as_deref())?;
            let q = evaluate(&cal, &recs, &data.display().to_string())?;
            println!(
                "{}",
                serde_json::to_string_pretty(&serde_json::json!({
                    "quality": q,
                    "calibration": cal.fitted_on,
                }))?
            );
            Ok(())
        }
        LabelsCmd::Write {
            data,
            subjects,
            calibration,
            out,
        } => {
            anyhow::ensure!(
                !out.exists(),
                "{} exists: give a new folder for the relabelled dataset",
                out.display()
            );
            let info = exo_gait::dataset::DatasetInfo::read(&data)
                .with_context(|| format!("{}", data.display()))?;
            let (recs, cal) = dataset_and_calibration(&data, &subjects, calibration.as_deref())?;
            let bar = indicatif::ProgressBar::new(recs.len() as u64);
            let (mut labelled, mut total) = (0usize, 0usize);
            for r in &recs {
                bar.set_message(format!("{} {}", r.subject, r.session));
                let re = exo_cloud::labels::evaluate::relabelled(&cal, r)
                    .with_context(|| format!("label {} {}", r.subject, r.session))?;
                labelled += re.labels.phase.iter().filter(|p| p.is_finite()).count();
                total += re.len();
                exo_gait::dataset::write_recording(&out, &re, false)?;
                bar.inc(1);
            }
            bar.finish_and_clear();
            let mut subjects: Vec<String> = recs.iter().map(|r| r.subject.clone()).collect();
            subjects.dedup();
            let mut notes = info.notes.clone();
            if let Some(o) = notes.as_object_mut() {
                o.insert(
                    "labels".into(),
                    serde_json::json!(format!(
                        "retrospective (exo-cloud labels write), calibration: {}; channels from {}",
                        cal.fitted_on.join("; "),
                        data.display()
                    )),
                );
                o.insert("toe_off".into(), serde_json::json!("not labelled (null)"));
                o.remove("phase"); // how the source's own phase was derived: replaced
            }
            exo_gait::dataset::DatasetInfo {
                source: format!("{} relabelled", info.source),
                generator: format!("exo-cloud {} labels write", env!("CARGO_PKG_VERSION")),
                subjects,
                notes,
                ..info
            }
            .write(&out)?;
            eprintln!(
                "{} sessions, {labelled} of {total} samples labelled → {}",
                recs.len(),
                out.display()
            );
            Ok(())
        }
        LabelsCmd::Apply {
            store,
            calibration,
            relabel,
        } => {
            let st = Store::open_existing(&store)?;
            let fixed = calibration.as_deref().map(Calibration::read).transpose()?;
            let mut cache: std::collections::BTreeMap<String, Calibration> = Default::default();
            let bar = indicatif::ProgressBar::new(0);
            let report = exo_cloud::labels::relabel::label_store(
                &st,
                |layout, rate| {
                    if let Some(c) = &fixed {
                        return Ok(c.clone());
                    }
                    let key = format!("{layout}@{rate}");
                    if let Some(c) = cache.get(&key) {
                        return Ok(c.clone());
                    }
                    let c = Calibration::shipped(layout, rate)?;
                    cache.insert(key, c.clone());
                    Ok(c)
                },
                relabel,
                |i, n, what| {
                    bar.set_length(n as u64);
                    bar.set_position(i as u64);
                    bar.set_message(what.to_string());
                },
            )
            .with_context(|| format!("label {}", store.display()))?;
            bar.finish_and_clear();
            println!("{}", serde_json::to_string_pretty(&report)?);
            Ok(())
        }
    }
}

fn serve(cfg: CloudConfig, seconds: Option<f64>) -> Result<()> {
    let store = cfg.store.clone();
    let svc = Service::start(cfg).with_context(|| format!("serve {}", store.display()))?;
    let stop = Arc::new(AtomicBool::new(false));
    watch_signals(stop.clone())?;
    eprintln!("exo-cloud serving store {}", store.display());
    if let Some(a) = svc.console_addr() {
        eprintln!("exo-cloud console on http://{a}/ (Prometheus metrics at http://{a}/metrics)");
    }
    let start = std::time::Instant::now();
    while !stop.load(Ordering::SeqCst) && svc.is_running() {
        std::thread::sleep(Duration::from_millis(100));
        if seconds.is_some_and(|s| start.elapsed().as_secs_f64() >= s) {
            break;
        }
    }
    let counters = svc.counters().snapshot();
    svc.stop().context("stop")?;
    println!("{}", serde_json::to_string_pretty(&counters)?);
    Ok(())
}

/// Sets `flag` on SIGINT or SIGTERM (a small thread waits for them); a second one exits.
fn watch_signals(flag: Arc<AtomicBool>) -> Result<()> {
    std::thread::Builder::new()
        .name("signals".into())
        .spawn(move || {
            let Ok(rt) = tokio::runtime::Builder::new_current_thread()
                .enable_all()
                .build()
            else {
                return;
            };
            rt.block_on(async {
                use tokio::signal::unix::{signal, SignalKind};
                let (Ok(mut int), Ok(mut term)) = (
                    signal(SignalKind::interrupt()),
                    signal(SignalKind::terminate()),
                ) else {
                    return;
                };
                tokio::select! {
                    _ = int.recv() => {}
                    _ = term.recv() => {}
                }
                flag.store(true, Ordering::SeqCst);
                // A second signal while stopping ends the process at once: everything
                // acknowledged is in the WAL, which the next start replays.
                tokio::select! {
                    _ = int.recv() => {}
                    _ = term.recv() => {}
                }
                eprintln!("exo-cloud: second signal, exiting without compaction");
                std::process::exit(130);
            });
        })?;
    Ok(())
}

/// `exo-cloud fsck`.
fn fsck(store: &std::path::Path, quarantine: bool, json: bool) -> Result<()> {
    let st = Store::open_existing(store).with_context(|| format!("store {}", store.display()))?;
    let bar = indicatif::ProgressBar::new(0);
    bar.set_style(
        indicatif::ProgressStyle::with_template(
            "{bar:30} {pos}/{len} files [{elapsed_precise}, ETA {eta}]",
        )
        .expect("template"),
    );
    let report = exo_cloud::fsck::check_store(&st, quarantine, |i, n| {
        bar.set_length(n);
        bar.set_position(i);
    })
    .with_context(|| {
        format!(
            "fsck {}{}",
            store.display(),
            if quarantine { " --quarantine" } else { "" }
        )
    })?;
    bar.finish_and_clear();
    if json {
        println!("{}", serde_json::to_string_pretty(&report)?);
    } else {
        println!(
            "{} Parquet files ({:.1} MB, {} rows intact): {} verified by checksum, {} without one",
            report.files,
            report.bytes as f64 / 1e6,
            report.rows,
            report.verified,
            report.unverified
        );
        for d in &report.damaged {
            println!(
                "DAMAGED tables/{} (table {}{}{}): {}",
                d.file.display(),
                d.table,
                d.partition
                    .as_ref()
                    .map(|p| format!(", session {p}"))
                    .unwrap_or_default(),
                d.rows.map(|n| format!(", {n} rows")).unwrap_or_default(),
                d.damage
            );
        }
        for f in &report.stale_temporaries {
            println!("stale temporary file tables/{}", f.display());
        }
        for f in &report.orphan_checksums {
            println!(
                "checksum file without its Parquet file tables/{}",
                f.display()
            );
        }
        for f in &report.quarantined {
            println!("quarantined -> {}", f.display());
        }
        for t in &report.rebuilt {
            println!("rebuilt table {t} from the store's state");
        }
        if report.damaged.is_empty() {
            println!("no damage");
        } else if !quarantine {
            println!(
                "{} damaged file(s); `exo-cloud fsck --store {} --quarantine` sets them aside",
                report.damaged.len(),
                store.display()
            );
        }
    }
    if report.damage_left() > 0 {
        std::process::exit(1);
    }
    Ok(())
}
