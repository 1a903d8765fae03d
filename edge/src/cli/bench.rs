//! `exo-edge bench`: the full tick of [`LoopCore`] with a model, on the calling thread.

use anyhow::{Context, Result};
use exo_edge::core::{CoreConfig, LoopCore, TemplateSet};
use exo_edge::engine::model::PhaseModel;
use exo_gait::metrics::percentile;
use exo_schemas::{Channel, SensorLayout};
use std::path::Path;
use std::time::Instant;

fn load(path: &Path) -> Result<PhaseModel> {
    if path.is_dir() {
        super::demo::load_model_dir(path)
    } else {
        let bytes = std::fs::read(path).with_context(|| format!("reading {}", path.display()))?;
        PhaseModel::load_bare(&bytes).with_context(|| format!("loading {}", path.display()))
    }
}

/// What to run and print.
pub struct BenchOptions<'a> {
    /// Timed ticks.
    pub iters: usize,
    /// Untimed ticks after the window is full.
    pub warmup: usize,
    /// One JSON object instead of text.
    pub json: bool,
    /// Also tract's per-node times: the `n` slowest nodes and the sum per op kind.
    pub profile: Option<usize>,
    /// The whole graph in tract every tick (no streaming embedding).
    pub full_graph: bool,
    /// A file for every timed tick's duration.
    pub times: Option<&'a Path>,
    /// The loop thread's recycled blocks ([`exo_edge::rtalloc`]), as the agent's loop runs.
    pub recycle: bool,
}

/// Runs the benchmark and prints the result.
pub fn run(path: &Path, o: &BenchOptions) -> Result<()> {
    let BenchOptions {
        iters,
        warmup,
        json,
        profile,
        full_graph,
        times: times_out,
        recycle,
    } = *o;
    let t_load = Instant::now();
    let mut model = load(path)?;
    let load_ms = t_load.elapsed().as_secs_f64() * 1e3;
    model.set_streaming(!full_graph);
    let streaming = model.streaming();
    let streaming_note = model.streaming_note().to_string();
    let (sliding_max, rewrite_note) = (model.sliding_max_ops(), model.rewrite_note().to_string());
    let (c, l) = (model.channels(), model.window());
    let known = exo_schemas::layout(&model.manifest().layout).ok();
    // Without a known layout, a synthetic one of C generic channels (no unit checks).
    let generic;
    let layout: &SensorLayout = match known {
        Some(l) if l.n_channels() == c => l,
        _ => {
            generic = SensorLayout {
                id: "bench",
                channels: (0..c)
                    .map(|i| Channel {
                        name: format!("ch{i}"),
                        unit: "1",
                        description: String::new(),
                    })
                    .collect(),
                sample_rate_hz: 100.0,
                description: "benchmark",
                joints: ["thigh_l", "thigh_r"].map(|name| exo_schemas::Joint {
                    name,
                    channel: "ch0",
                }),
            };
            &generic
        }
    };
    let id = model.manifest().id.clone();
    let mut core = LoopCore::new(
        layout,
        100.0,
        l,
        CoreConfig::default(),
        Some(model),
        TemplateSet::default(),
    );
    // Smooth synthetic signals (walking-like 1 Hz oscillations plus offsets) so the checks pass.
    let mut x = vec![0f32; c];
    let mut times = Vec::with_capacity(iters);
    // Loop mode from the first tick, as the agent's loop thread (which loads no model itself).
    let loop_alloc = recycle.then(exo_edge::rtalloc::enter_loop_thread);
    let mut alloc0 = exo_edge::rtalloc::stats();
    for i in 0..(l + warmup + iters) {
        if i == l + warmup {
            alloc0 = exo_edge::rtalloc::stats();
        }
        let t = i as f64 * 0.01;
        for (j, v) in x.iter_mut().enumerate() {
            *v = (0.3 * (std::f64::consts::TAU * (t + j as f64 * 0.07)).sin() + 0.01 * j as f64)
                as f32;
        }
        let t0 = Instant::now();
        let tick = core.tick(t, &x);
        let dt = t0.elapsed();
        std::hint::black_box(tick);
        if i >= l + warmup {
            times.push(dt.as_secs_f64() * 1e6);
        }
    }
    let alloc1 = exo_edge::rtalloc::stats();
    drop(loop_alloc);
    // The per-node profile after the ticks, on the same model as they left it (with the
    // streaming embedding, the graph after the embedding plus the front's assembly).
    let mut model = core.take_model();
    let nodes = match (profile, model.as_mut()) {
        (Some(_), Some(model)) => Some(model.profile(PROFILE_RUNS).context("profiling the model")?),
        _ => None,
    };
    // An inference on a window the model has not followed (the first tick after a model swap
    // or a gap): with the streaming embedding, the window's columns are computed from scratch.
    let mut cold = Vec::with_capacity(COLD_RUNS);
    if let Some(model) = model.as_mut() {
        for k in 0..COLD_RUNS {
            let mut w = exo_edge::window::RingWindow::new(c, l);
            for i in 0..l {
                let t = (i + 37 * k) as f64 * 0.01;
                for (j, v) in x.iter_mut().enumerate() {
                    *v = (0.3 * (std::f64::consts::TAU * (t + j as f64 * 0.07)).sin()
                        + 0.01 * j as f64) as f32;
                }
                w.push(&x);
            }
            let t0 = Instant::now();
            std::hint::black_box(model.infer(&w).context("inference on a fresh window")?);
            cold.push(t0.elapsed().as_secs_f64() * 1e6);
        }
    }
    let cold_us = (!cold.is_empty()).then(|| percentile(&mut cold, 50.0));
    if let Some(p) = times_out {
        let text: String = times.iter().map(|t| format!("{t:.3}\n")).collect();
        std::fs::write(p, text).with_context(|| format!("writing {}", p.display()))?;
    }
    let mut sorted = times.clone();
    let p50 = percentile(&mut sorted, 50.0);
    let p90 = percentile(&mut sorted, 90.0);
    let p99 = percentile(&mut sorted, 99.0);
    let max = times.iter().cloned().fold(0.0, f64::max);
    let mean = times.iter().sum::<f64>() / times.len().max(1) as f64;
    let mut out = serde_json::json!({
        "model": path.display().to_string(),
        "model_id": id,
        "input": [1, c, l],
        "iters": iters,
        "p50_us": p50,
        "p90_us": p90,
        "p99_us": p99,
        "max_us": max,
        "mean_us": mean,
        "engine": format!("tract-onnx {}", TRACT_VERSION),
        "threads": 1,
        "streaming_embedding": streaming,
        "linear_kernels": exo_edge::engine::linear::kernels(),
        "streaming_note": streaming_note,
        "sliding_max_ops": sliding_max,
        "rewrite_note": rewrite_note,
        "load_ms": load_ms,
        "fresh_window_inference_us": cold_us,
        "allocator": if recycle { "recycled (loop thread)" } else { "system" },
        // Counted in loop mode only (null with the system allocator).
        "timed_ticks_system_allocations": recycle.then(|| alloc1.system - alloc0.system),
        "timed_ticks_recycled_allocations": recycle.then(|| alloc1.recycled - alloc0.recycled),
    });
    // Sum per op kind, slowest first.
    let by_op = nodes.as_ref().map(|nodes| {
        let mut by: Vec<(String, f64, usize)> = Vec::new();
        for n in nodes {
            match by.iter_mut().find(|(op, _, _)| *op == n.op) {
                Some(e) => {
                    e.1 += n.micros;
                    e.2 += 1;
                }
                None => by.push((n.op.clone(), n.micros, 1)),
            }
        }
        by.sort_by(|a, b| b.1.total_cmp(&a.1));
        by
    });
    if let (Some(nodes), Some(by_op), Some(top)) = (&nodes, &by_op, profile) {
        out["profile"] = serde_json::json!({
            "runs": PROFILE_RUNS,
            "nodes_total": nodes.len(),
            "sum_us": nodes.iter().map(|n| n.micros).sum::<f64>(),
            "slowest": nodes.iter().take(top).collect::<Vec<_>>(),
            "by_op": by_op.iter().map(|(op, us, k)| serde_json::json!({"op": op, "us": us, "nodes": k})).collect::<Vec<_>>(),
        });
    }
    if json {
        println!("{out}");
    } else {
        println!(
            "{}: input [1, {c}, {l}], {iters} ticks: p50 {p50:.1} µs, p99 {p99:.1} µs, max {max:.1} µs (tract {}, {}, linear layers: {})",
            path.display(),
            TRACT_VERSION,
            if streaming { "streaming embedding" } else { "full graph every tick" },
            exo_edge::engine::linear::kernels()
        );
        if !rewrite_note.is_empty() {
            println!("peak channels: {rewrite_note}");
        }
        if recycle {
            println!(
                "allocations in the {iters} timed ticks: {} recycled from the loop thread's free lists, {} from the system allocator",
                alloc1.recycled - alloc0.recycled,
                alloc1.system - alloc0.system
            );
        }
        if let Some(us) = cold_us {
            println!(
                "load and check {load_ms:.0} ms; an inference on a window not followed (after a swap or a gap) {us:.0} µs"
            );
        }
        if let (Some(nodes), Some(by_op), Some(top)) = (&nodes, &by_op, profile) {
            let sum: f64 = nodes.iter().map(|n| n.micros).sum();
            println!(
                "per node (median of {PROFILE_RUNS} inferences): {} nodes, {sum:.0} µs in all",
                nodes.len()
            );
            for n in nodes.iter().take(top) {
                println!("  {:8.1} µs  {:<24} {}", n.micros, n.op, n.name);
            }
            println!("per op kind:");
            for (op, us, k) in by_op {
                println!("  {us:8.1} µs  {op:<24} {k} nodes");
            }
        }
    }
    Ok(())
}

/// Inferences on fresh windows `fresh_window_inference_us` is the median of.
const COLD_RUNS: usize = 21;

/// Inferences the per-node profile takes each node's median over.
const PROFILE_RUNS: usize = 200;

/// The tract version this binary links (the workspace pins it).
pub const TRACT_VERSION: &str = "0.23.10";

/// `exo-edge bench-stride`: the step-wise planner's two costs — the loop thread's per-tick
/// stride bookkeeping ([`exo_edge::stepwise::StrideHistory::push`]) and the planner thread's
/// prediction at an event ([`StridePredictor::predict`]) — on a synthetic steady walk.
pub fn run_stride(dir: &Path, iters: usize, warmup: usize, json: bool) -> Result<()> {
    use exo_edge::engine::stride::StridePredictor;
    use exo_edge::stepwise::StrideHistory;
    use std::time::Instant;
    let p = StridePredictor::load_dir(dir).with_context(|| format!("{}", dir.display()))?;
    let m = p.manifest();
    let mut h = StrideHistory::new(m.history, m.event_rule);
    let hip = |ph: f64| -20.0 + 25.0 * (std::f64::consts::TAU * ph).cos();
    let mut push_ns = Vec::with_capacity(iters + warmup);
    let mut request = None;
    let n = (iters + warmup).max(100 * (m.history + 3));
    for i in 0..n {
        let t = i as f64 * 0.01;
        let ph = (t / 1.1).rem_euclid(1.0);
        let t0 = Instant::now();
        h.push(t, ph, [hip(ph), hip(ph + 0.5)]);
        push_ns.push(t0.elapsed().as_secs_f64() * 1e9);
        if let Some(r) = h.take_request() {
            request = Some(*r);
        }
    }
    let r = request.context("no stride history formed on the synthetic walk")?;
    let mut us = Vec::with_capacity(iters);
    for i in 0..iters + warmup {
        let t0 = Instant::now();
        let plan = p.predict(&r)?;
        let dt = t0.elapsed().as_secs_f64() * 1e6;
        std::hint::black_box(plan);
        if i >= warmup {
            us.push(dt);
        }
    }
    let mut push = push_ns[warmup.min(push_ns.len())..].to_vec();
    let out = serde_json::json!({
        "predictor": dir.display().to_string(), "version": m.version, "history": m.history,
        "predict_us": {"p50": percentile(&mut us, 50.0), "p99": percentile(&mut us, 99.0),
                       "max": us.iter().cloned().fold(0.0, f64::max), "runs": us.len()},
        "history_push_ns": {"p50": percentile(&mut push, 50.0), "p99": percentile(&mut push, 99.0),
                            "max": push.iter().cloned().fold(0.0, f64::max)},
    });
    if json {
        println!("{out}");
    } else {
        println!(
            "stride predictor {} v{} (K = {}): prediction at an event p50 {:.0} µs, p99 {:.0} µs, max {:.0} µs ({} runs); \
             stride bookkeeping per tick p50 {:.0} ns, p99 {:.0} ns",
            m.id, m.version, m.history, out["predict_us"]["p50"].as_f64().unwrap_or(0.0),
            out["predict_us"]["p99"].as_f64().unwrap_or(0.0), out["predict_us"]["max"].as_f64().unwrap_or(0.0),
            us.len(), out["history_push_ns"]["p50"].as_f64().unwrap_or(0.0),
            out["history_push_ns"]["p99"].as_f64().unwrap_or(0.0)
        );
    }
    Ok(())
}
