//! The committed test models (made by `edge/tests/fixtures/make-model.sh` and
//! `make-ensemble-model.sh` with the project's own export commands) load in tract, reproduce
//! torch's outputs from `parity.json` to the export tolerance, and tampered bytes are refused.

use exo_edge::core::{CoreConfig, LoopCore, TemplateSet};
use exo_edge::engine::model::{ModelError, PhaseModel};
use exo_edge::rtalloc;
use exo_edge::window::RingWindow;
use exo_schemas::messages::JsonMessage;
use exo_schemas::ModelManifest;
use std::path::PathBuf;

/// The agent binary's allocator, so that the loop-mode test sees what the agent's loop thread
/// does (every other test here runs on it too).
#[global_allocator]
static ALLOC: rtalloc::RtAlloc = rtalloc::RtAlloc;

fn fixture() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/tiny-hipexo10")
}

fn load() -> (ModelManifest, Vec<u8>) {
    let dir = fixture();
    let man = ModelManifest::decode(&std::fs::read(dir.join("manifest.json")).unwrap()).unwrap();
    (man, std::fs::read(dir.join("model.onnx")).unwrap())
}

#[test]
fn fixture_manifest_decodes_with_the_schemas_crate() {
    let (man, _) = load();
    assert_eq!(man.layout, "hipexo10");
    assert_eq!(man.window, 50);
    assert_eq!(man.inputs[0].shape, vec![1, 10, 50]);
    assert_eq!(man.outputs.len(), 2);
    assert_eq!(man.phase_rate_unit, "pct_per_sample");
}

/// Runs the window of every `parity.json` input through tract, sample by sample, and compares
/// with torch's outputs at the export tolerance.
fn check_parity(dir: &std::path::Path) {
    let man = ModelManifest::decode(&std::fs::read(dir.join("manifest.json")).unwrap()).unwrap();
    let onnx = std::fs::read(dir.join("model.onnx")).unwrap();
    let mut m = PhaseModel::load(&man, &onnx).unwrap();
    let parity: serde_json::Value =
        serde_json::from_slice(&std::fs::read(dir.join("parity.json")).unwrap()).unwrap();
    let tol = parity["tolerance"].as_f64().unwrap();
    let (c, l) = (m.channels(), m.window());
    let inputs = parity["inputs"].as_array().unwrap();
    assert!(!inputs.is_empty(), "{}: no parity windows", dir.display());
    for (k, x) in inputs.iter().enumerate() {
        let x: Vec<f32> = x
            .as_array()
            .unwrap()
            .iter()
            .map(|v| v.as_f64().unwrap() as f32)
            .collect();
        // The window receives samples one at a time, oldest first; x is [C, L] channel-major.
        let mut w = RingWindow::new(c, l);
        let mut sample = vec![0f32; c];
        for i in 0..l {
            for (j, s) in sample.iter_mut().enumerate() {
                *s = x[j * l + i];
            }
            w.push(&sample);
        }
        let out = m.infer(&w).unwrap();
        let want = &parity["outputs"][k];
        for j in 0..3 {
            let g = want[0][j].as_f64().unwrap();
            assert!(
                (out.g[j] as f64 - g).abs() <= tol,
                "{} window {k} g[{j}]: tract {} torch {g}",
                dir.display(),
                out.g[j]
            );
        }
        match (want.get(1).and_then(|p| p.as_array()), out.terrain) {
            (Some(probs), Some((terrain, p))) => {
                let best = probs
                    .iter()
                    .enumerate()
                    .max_by(|a, b| a.1.as_f64().partial_cmp(&b.1.as_f64()).unwrap())
                    .unwrap();
                assert_eq!(terrain.index(), best.0);
                assert!((p as f64 - best.1.as_f64().unwrap()).abs() <= tol);
            }
            (None, None) => {}
            (want, got) => panic!(
                "{}: terrain output in torch {} / tract {}",
                dir.display(),
                want.is_some(),
                got.is_some()
            ),
        }
    }
}

#[test]
fn tract_reproduces_torch_outputs() {
    check_parity(&fixture());
    check_parity(&tcn_fixture());
}

/// The TCN baseline (`make-tcn-model.sh`): the shipped model's architecture, tiny.
fn tcn_fixture() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/tiny-tcn-hipexo10")
}

fn ensemble_fixture() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/tiny-ensemble-hipexo10")
}

/// An ensemble (`exo-train ensemble`, made by `edge/tests/fixtures/make-ensemble-model.sh`: a
/// TCTST at look-back 48 and a TCN reading the last 24 samples of the window, G averaged) is one
/// model to the edge: it reproduces torch's outputs, and its TCTST member's embedding streams
/// while the TCN member reads the window in the graph's remainder.
#[test]
fn an_ensemble_streams_its_tctst_member_and_reproduces_torch() {
    let dir = ensemble_fixture();
    check_parity(&dir);
    let man = ModelManifest::decode(&std::fs::read(dir.join("manifest.json")).unwrap()).unwrap();
    assert!(
        man.architecture.starts_with("ensemble["),
        "{}",
        man.architecture
    );
    let onnx = std::fs::read(dir.join("model.onnx")).unwrap();
    let mut m = PhaseModel::load(&man, &onnx).unwrap();
    assert!(m.streaming(), "{}", m.streaming_note());
    assert_eq!(m.window(), 48);
    // The profile runs the streamed remainder with both its inputs (the front's features and
    // the window the TCN member reads), and the model infers as before after it.
    let c = m.channels();
    let mut w = RingWindow::new(c, 48);
    for n in 0..60 {
        let x: Vec<f32> = (0..c).map(|j| signal(&man, n, j, 0.0)).collect();
        w.push(&x);
        m.observe(&w);
    }
    let before = m.infer(&w).unwrap();
    let nodes = m.profile(3).unwrap();
    assert!(
        nodes.iter().any(|n| n.op == "StreamFront"),
        "{:?}",
        nodes.iter().map(|n| &n.op).collect::<Vec<_>>()
    );
    let after = m.infer(&w).unwrap();
    assert_eq!(before.g, after.g);
}

/// The models a user gets out of the box: the edge's default and the real-data `hipexo10`
/// model of the benchmark (`models/README.md`).
#[test]
fn shipped_models_reproduce_torch_outputs_in_tract() {
    let root = PathBuf::from(env!("CARGO_MANIFEST_DIR"));
    for dir in [
        root.join("models/base-hipexo10"),
        root.join("../models/hipexo10"),
    ] {
        assert!(
            dir.join("model.onnx").exists(),
            "{}: shipped model missing",
            dir.display()
        );
        check_parity(&dir);
    }
}

#[test]
fn tampered_bytes_are_refused_by_digest() {
    let (man, mut onnx) = load();
    let n = onnx.len();
    onnx[n / 2] ^= 0x40;
    assert!(matches!(
        PhaseModel::load(&man, &onnx),
        Err(ModelError::Digest { .. })
    ));
    assert!(matches!(
        PhaseModel::load(&man, &onnx[..n / 3]),
        Err(ModelError::Digest { .. })
    ));
}

#[test]
fn garbage_with_a_matching_digest_is_a_typed_error() {
    let (mut man, _) = load();
    let junk = b"definitely not a protobuf".to_vec();
    man.onnx_sha256 = exo_schemas::signing::sha256_hex(&junk);
    assert!(matches!(
        PhaseModel::load(&man, &junk),
        Err(ModelError::Tract(_))
    ));
}

#[test]
fn the_profile_times_every_node_and_leaves_the_model_usable() {
    let (man, onnx) = load();
    let mut m = PhaseModel::load(&man, &onnx).unwrap();
    let nodes = m.profile(5).unwrap();
    assert!(nodes.len() > 10, "{} nodes", nodes.len());
    assert!(nodes
        .iter()
        .all(|n| n.micros.is_finite() && n.micros >= 0.0 && !n.op.is_empty()));
    assert!(
        nodes.windows(2).all(|w| w[0].micros >= w[1].micros),
        "slowest first"
    );
    assert!(nodes.iter().map(|n| n.micros).sum::<f64>() > 0.0);
    // The embedding's convolutions are in the graph (as matrix products).
    assert!(
        nodes.iter().any(|n| n.op.contains("MatMul")),
        "{:?}",
        nodes.iter().map(|n| &n.op).collect::<Vec<_>>()
    );
    // The state still runs ordinary inferences after profiling, with the same output.
    let mut w = RingWindow::new(man.inputs[0].shape[1], man.window);
    let x = vec![0.1f32; man.inputs[0].shape[1]];
    for _ in 0..man.window {
        w.push(&x);
    }
    let a = m.infer(&w).unwrap();
    m.profile(2).unwrap();
    let b = m.infer(&w).unwrap();
    assert_eq!(a.phase, b.phase);
}

/// Runs `exo-edge bench --json ARGS --model <fixture>` and returns its JSON.
fn bench_json(args: &[&std::ffi::OsStr]) -> serde_json::Value {
    let out = std::process::Command::new(env!("CARGO_BIN_EXE_exo-edge"))
        .args(["bench", "--json", "--warmup", "5"])
        .args(args)
        .arg("--model")
        .arg(fixture())
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    serde_json::from_slice(&out.stdout).unwrap()
}

#[test]
fn bench_prints_the_tick_percentiles_and_the_profile_as_json() {
    let j = bench_json(&["--iters", "50", "--profile", "5"].map(std::ffi::OsStr::new));
    for k in ["p50_us", "p99_us", "max_us"] {
        assert!(j[k].as_f64().unwrap() > 0.0, "{k}");
    }
    assert!(j["engine"].as_str().unwrap().starts_with("tract"));
    let p = &j["profile"];
    assert_eq!(p["slowest"].as_array().unwrap().len(), 5);
    assert!(p["sum_us"].as_f64().unwrap() > 0.0);
    let by_op = p["by_op"].as_array().unwrap();
    let nodes: u64 = by_op.iter().map(|o| o["nodes"].as_u64().unwrap()).sum();
    assert_eq!(nodes, p["nodes_total"].as_u64().unwrap());
    // The fixture's embedding streams; the profile has the front's own entry.
    assert_eq!(j["streaming_embedding"], serde_json::json!(true));
    assert!(by_op.iter().any(|o| o["op"] == "StreamFront"));
    assert!(j["p90_us"].as_f64().unwrap() <= j["p99_us"].as_f64().unwrap());
    assert!(j["load_ms"].as_f64().unwrap() > 0.0);
    assert!(j["fresh_window_inference_us"].as_f64().unwrap() > 0.0);

    // The whole graph every tick, and every tick's time written out.
    let dir = tempfile::tempdir().unwrap();
    let times = dir.path().join("ticks.txt");
    let j = bench_json(&[
        "--iters".as_ref(),
        "40".as_ref(),
        "--full-graph".as_ref(),
        "--times".as_ref(),
        times.as_os_str(),
    ]);
    assert_eq!(j["streaming_embedding"], serde_json::json!(false));
    let t: Vec<f64> = std::fs::read_to_string(&times)
        .unwrap()
        .lines()
        .map(|l| l.parse().unwrap())
        .collect();
    assert_eq!(t.len(), 40);
    assert!(t.iter().all(|v| *v > 0.0));
}

/// A walking-like signal on the model's scale: channel `j` at sample `n` (`v` varies the shape).
fn signal(man: &ModelManifest, n: usize, j: usize, v: f64) -> f32 {
    let t = n as f64 * 0.01;
    let (m, s) = (
        man.normalisation.mean.get(j).copied().unwrap_or(0.0),
        man.normalisation.std.get(j).copied().unwrap_or(1.0),
    );
    let u = (std::f64::consts::TAU * (1.05 * t + 0.11 * j as f64 + v)).sin()
        + 0.3 * (std::f64::consts::TAU * (3.1 * t + 0.7 * j as f64)).sin()
        + 0.05 * ((n * 7919 + j * 104729) % 997) as f64 / 997.0;
    (m + s * u) as f32
}

/// The streaming embedding (the TCN embedding's or the TCN baseline's convolutions one new
/// column per sample, the rest of the graph in tract) is used for every shipped model and test
/// fixture, and gives the full graph's outputs tick by tick: through warm-up, stretches where
/// the model is not told of new samples (it catches up), a cleared window, and two windows read
/// in turn. Only a single model that reads channels derived from its own window (peak
/// channels, which depend on where the window starts) runs its whole graph, and says why.
#[test]
fn streamed_embedding_follows_the_full_graph_tick_by_tick() {
    let root = PathBuf::from(env!("CARGO_MANIFEST_DIR"));
    let mut streamed = 0;
    for dir in [
        root.join("models/base-hipexo10"),
        root.join("../models/hipexo10"),
        fixture(),
        ensemble_fixture(),
        tcn_fixture(),
    ] {
        let man =
            ModelManifest::decode(&std::fs::read(dir.join("manifest.json")).unwrap()).unwrap();
        let onnx = std::fs::read(dir.join("model.onnx")).unwrap();
        let mut s = PhaseModel::load(&man, &onnx).unwrap();
        let a = &man.architecture;
        if !a.starts_with("ensemble") && a.contains("peak") {
            assert!(!s.streaming(), "{}: {}", dir.display(), s.streaming_note());
            assert!(!s.streaming_note().is_empty(), "{}", dir.display());
            eprintln!(
                "{} ({a}): whole graph per tick: {}",
                dir.display(),
                s.streaming_note()
            );
            continue;
        }
        streamed += 1;
        assert!(s.streaming(), "{}: {}", dir.display(), s.streaming_note());
        assert!(s.streaming_note().contains("largest difference"));
        let mut f = PhaseModel::load(&man, &onnx).unwrap();
        assert!(!f.set_streaming(false));
        let (c, l) = (s.channels(), s.window());
        let mut w = RingWindow::new(c, l);
        let mut w2 = RingWindow::new(c, l);
        let (mut x, mut x2) = (vec![0f32; c], vec![0f32; c]);
        let (mut compared, mut worst) = (0usize, 0f64);
        for n in 0..3 * l + 60 {
            if n == 2 * l {
                w.clear();
            }
            for j in 0..c {
                x[j] = signal(&man, n, j, 0.0);
                x2[j] = signal(&man, n, j, 0.37);
            }
            w.push(&x);
            w2.push(&x2);
            if n % 11 != 5 {
                s.observe(&w);
            }
            if !w.is_full() || n % 5 == 2 {
                continue;
            }
            let mut pairs = vec![(s.infer(&w).unwrap(), f.infer(&w).unwrap())];
            if n % 4 == 0 {
                pairs.push((s.infer(&w2).unwrap(), f.infer(&w2).unwrap()));
            }
            for (a, b) in pairs {
                for k in 0..3 {
                    let d = (a.g[k] as f64 - b.g[k] as f64).abs();
                    worst = worst.max(d);
                    assert!(
                        d <= 1e-4,
                        "{} sample {n} g[{k}]: streamed {} full {}",
                        dir.display(),
                        a.g[k],
                        b.g[k]
                    );
                }
                assert_eq!(a.terrain.map(|t| t.0), b.terrain.map(|t| t.0));
                compared += 1;
            }
        }
        assert!(compared > l, "{compared} windows compared");
        eprintln!(
            "{}: {compared} windows, largest |Δg| {worst:.2e}",
            dir.display()
        );
    }
    assert!(
        streamed >= 4,
        "the edge default and the three fixtures stream"
    );
}

/// As the agent's loop thread runs them (loop mode of [`rtalloc`]), ticks with a model make no
/// call into the system allocator once the first ticks have run — tract's tensors come from the
/// thread's own free lists — through a NaN sample (the fallback) and back, and on the first
/// ticks of a second instance of the model swapped in. (The shipped models: the test fixture's
/// outputs fail the output checks, so its ticks are fallback ticks.)
#[test]
fn ticks_after_warm_up_make_no_system_allocation() {
    let root = PathBuf::from(env!("CARGO_MANIFEST_DIR"));
    for dir in [
        root.join("models/base-hipexo10"),
        root.join("../models/hipexo10"),
    ] {
        let man =
            ModelManifest::decode(&std::fs::read(dir.join("manifest.json")).unwrap()).unwrap();
        let onnx = std::fs::read(dir.join("model.onnx")).unwrap();
        let layout = exo_schemas::layout(&man.layout).unwrap();
        let model = PhaseModel::load(&man, &onnx).unwrap();
        let second = Box::new(PhaseModel::load(&man, &onnx).unwrap());
        let l = model.window();
        let mut core = LoopCore::new(
            layout,
            100.0,
            l,
            CoreConfig::default(),
            Some(model),
            TemplateSet::default(),
        );
        let guard = rtalloc::enter_loop_thread();
        let mut x = vec![0f32; layout.n_channels()];
        let mut run = |core: &mut LoopCore, span: std::ops::Range<usize>| {
            for n in span {
                for (j, v) in x.iter_mut().enumerate() {
                    *v = signal(&man, n, j, 0.0);
                }
                if n == 3 * l {
                    x[0] = f32::NAN;
                }
                core.tick(n as f64 * 0.01, &x);
            }
        };
        run(&mut core, 0..l + 20);
        let (s0, c0) = (rtalloc::stats(), core.counters());
        run(&mut core, l + 20..4 * l + 100);
        let (s1, c1) = (rtalloc::stats(), core.counters());
        let name = dir.display();
        assert!(
            c1.model_ticks - c0.model_ticks > 3 * l as u64 / 2,
            "{name}: {c1:?}"
        );
        assert!(c1.sample_non_finite == 1 && c1.fallback_ticks > c0.fallback_ticks);
        assert_eq!(
            s1.system, s0.system,
            "{name}: system allocations after warm-up"
        );
        assert!(
            s1.recycled - s0.recycled >= c1.model_ticks - c0.model_ticks,
            "{name}: tract's tensors recycled: {s0:?} -> {s1:?}"
        );
        // A second instance of the same model swapped in between two ticks: its tensors are
        // the same sizes, so they come from the same free lists from its first tick on.
        let old = core.swap_model(second).unwrap();
        run(&mut core, 4 * l + 100..4 * l + 200);
        assert_eq!(rtalloc::stats().system, s1.system, "{name}: after the swap");
        drop(old);
        drop(guard);
        assert_eq!(rtalloc::stats().cached_bytes, 0);
    }
}

/// An update to a model of another look-back (the fixture's 50 samples to the edge default's
/// 100, and back, as a rollback would) swapped in between two ticks: the loop's window keeps
/// `core.max_window` samples, so the new model reads its full window on the very next tick —
/// no warm-up, no fallback tick — with the outputs of a loop that ran it from the start; a
/// model longer than the window's capacity is handed back.
#[test]
fn a_model_of_another_look_back_runs_from_the_next_tick() {
    let (tman, tonnx) = load();
    let dir = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("models/base-hipexo10");
    let man = ModelManifest::decode(&std::fs::read(dir.join("manifest.json")).unwrap()).unwrap();
    let onnx = std::fs::read(dir.join("model.onnx")).unwrap();
    let layout = exo_schemas::layout(&man.layout).unwrap();
    let tiny = PhaseModel::load(&tman, &tonnx).unwrap();
    let base = Box::new(PhaseModel::load(&man, &onnx).unwrap());
    assert_eq!((tiny.window(), base.window()), (50, 100));
    let core = |m: PhaseModel, cfg: CoreConfig| {
        LoopCore::new(layout, 100.0, 0, cfg, Some(m), TemplateSet::default())
    };
    let mut swapped = core(tiny, CoreConfig::default());
    let mut reference = core(
        PhaseModel::load(&man, &onnx).unwrap(),
        CoreConfig::default(),
    );
    let mut x = vec![0f32; layout.n_channels()];
    let mut tick = |c: &mut LoopCore, n: usize| {
        for (j, v) in x.iter_mut().enumerate() {
            *v = signal(&man, n, j, 0.0);
        }
        c.tick(n as f64 * 0.01, &x)
    };
    for n in 0..150 {
        tick(&mut swapped, n);
        tick(&mut reference, n);
    }
    assert_eq!(swapped.window().len(), 50);
    let tiny = swapped.swap_model(base).unwrap().unwrap();
    assert_eq!(swapped.window().len(), 100);
    let (c0, r0) = (swapped.counters(), reference.counters());
    for n in 150..250 {
        let (a, b) = (tick(&mut swapped, n), tick(&mut reference, n));
        assert_eq!(a.flags, b.flags, "tick {n}");
        let d = (0..3).map(|k| (a.g[k] - b.g[k]).abs()).fold(0.0, f32::max);
        assert!(d < 1e-4, "tick {n}: G {:?} vs {:?}", a.g, b.g);
    }
    let (c1, r1) = (swapped.counters(), reference.counters());
    // Every tick after the swap is the model's where the reference's is (a few outputs of
    // this synthetic signal fail the output checks in both), none is warm-up.
    let ran = c1.model_ticks - c0.model_ticks;
    assert_eq!(ran, r1.model_ticks - r0.model_ticks, "{c1:?} {r1:?}");
    assert!(ran > 80, "{c1:?}");
    assert_eq!(c1.model_errors, 0, "{c1:?}");
    // Back to the 50-sample model: it reads the last 50 of the samples kept.
    let base = swapped.swap_model(tiny).unwrap().unwrap();
    assert_eq!(swapped.window().len(), 50);
    tick(&mut swapped, 250);
    assert_eq!(swapped.counters().model_errors, 0);
    // A window longer than the capacity is refused; the running model stays.
    let mut short = core(
        PhaseModel::load(&tman, &tonnx).unwrap(),
        CoreConfig {
            max_window: 60,
            ..Default::default()
        },
    );
    assert_eq!(short.window().capacity(), 60);
    let back = short.swap_model(base).unwrap_err();
    assert_eq!(back.window(), 100);
    assert_eq!(short.window().len(), 50);
}

/// The device never signs: `exo-edge` has no key commands (the fleet's secret key and the
/// signing commands are `exo-cloud keys`); nor does it carry the data tools (`exo-data`).
#[test]
fn the_edge_binary_has_no_signing_commands_and_no_data_tools() {
    let help = std::process::Command::new(env!("CARGO_BIN_EXE_exo-edge"))
        .arg("--help")
        .output()
        .unwrap();
    let text = String::from_utf8_lossy(&help.stdout);
    assert!(help.status.success() && text.contains("run"), "{text}");
    assert!(!text.contains("keys"), "{text}");
    let commands: Vec<&str> = text
        .lines()
        .filter_map(|l| l.strip_prefix("  ")?.split_whitespace().next())
        .collect();
    assert!(commands.contains(&"bench"), "{commands:?}");
    for tool in ["simulate", "import", "sim-report"] {
        assert!(!commands.contains(&tool), "{tool} in {commands:?}");
    }
    let sign = std::process::Command::new(env!("CARGO_BIN_EXE_exo-edge"))
        .args(["keys", "sign-model"])
        .output()
        .unwrap();
    assert!(!sign.status.success());
}

fn peak_fixture() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/tiny-peak-tcn-hipexo10")
}

/// A TCN with peak channels of the hip angle (made by
/// `edge/tests/fixtures/make-peak-tcn-model.sh`): its sliding maximum runs as one op in place
/// of the export's gather (checked against the graph as exported at load), its convolutions do
/// not stream (the peak channels of a window's first samples depend on where it starts), and
/// tract still reproduces torch's outputs.
#[test]
fn a_peak_channel_model_runs_its_sliding_maximum_as_one_op_and_reproduces_torch() {
    let dir = peak_fixture();
    let man = ModelManifest::decode(&std::fs::read(dir.join("manifest.json")).unwrap()).unwrap();
    let onnx = std::fs::read(dir.join("model.onnx")).unwrap();
    let m = PhaseModel::load(&man, &onnx).unwrap();
    assert_eq!(m.sliding_max_ops(), 1, "{}", m.rewrite_note());
    assert!(
        m.rewrite_note().contains("largest difference"),
        "{}",
        m.rewrite_note()
    );
    assert!(!m.streaming(), "{}", m.streaming_note());
    check_parity(&dir);
    // Models without peak channels are loaded as exported.
    let (man, onnx) = load();
    let plain = PhaseModel::load(&man, &onnx).unwrap();
    assert_eq!(plain.sliding_max_ops(), 0);
    assert!(plain.rewrite_note().is_empty());
}
