//! The step-wise planner on the device: the exported predictor (fixture made by
//! `tests/fixtures/make-stride-model.sh` with `exo-train stride`) runs in tract as it ran in
//! torch; the loop core cuts strides, asks at events and plans from the answer; the agent runs
//! the predictor on its planner thread with the loop's no-allocation invariant intact.

use exo_edge::agent::{Agent, AgentConfig, Strategy};
use exo_edge::core::{CoreConfig, LoopCore};
use exo_edge::engine::stride::StridePredictor;
use exo_edge::source::SourceConfig;
use exo_edge::stepwise::{StepRequest, StepwiseError, MAX_HISTORY};
use exo_gait::templates::GRID;
use std::path::PathBuf;

#[global_allocator]
static ALLOC: exo_edge::rtalloc::RtAlloc = exo_edge::rtalloc::RtAlloc;

fn fixture() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/tiny-stride-hipexo10")
}

fn request(k: usize, history: &[Vec<Vec<f64>>], durations: &[f64], offset: f64) -> StepRequest {
    let mut r = StepRequest {
        t_s: 1.0,
        offset: offset as f32,
        k,
        history: [[[0.0; GRID]; 2]; MAX_HISTORY],
        durations: [0.0; MAX_HISTORY],
    };
    for (i, s) in history.iter().enumerate() {
        for (j, c) in s.iter().enumerate() {
            for (b, v) in c.iter().enumerate() {
                r.history[i][j][b] = *v as f32;
            }
        }
        r.durations[i] = durations[i] as f32;
    }
    r
}

#[test]
fn the_exported_predictor_gives_in_tract_what_it_gave_in_torch() {
    let p = StridePredictor::load_dir(&fixture()).unwrap();
    let k = p.manifest().history;
    let io: serde_json::Value =
        serde_json::from_slice(&std::fs::read(fixture().join("io.json")).unwrap()).unwrap();
    let hist: Vec<Vec<Vec<Vec<f64>>>> = serde_json::from_value(io["history"].clone()).unwrap();
    let durs: Vec<Vec<f64>> = serde_json::from_value(io["durations"].clone()).unwrap();
    let offs: Vec<f64> = serde_json::from_value(io["offset"].clone()).unwrap();
    let want: Vec<Vec<Vec<f64>>> = serde_json::from_value(io["curve"].clone()).unwrap();
    assert_eq!(hist.len(), 3);
    let mut worst = 0f64;
    for i in 0..hist.len() {
        let plan = p.predict(&request(k, &hist[i], &durs[i], offs[i])).unwrap();
        for (got, w) in plan.curve.iter().zip(&want[i]) {
            for (a, b) in got.iter().zip(w) {
                worst = worst.max((*a as f64 - b).abs());
            }
        }
        assert_eq!(plan.version, p.manifest().version);
    }
    assert!(worst < 1e-3, "tract differs from torch by {worst}°");
    // A request of another history length is refused, not misread.
    let e = p
        .predict(&request(k - 1, &hist[0][..k - 1], &durs[0], 0.0))
        .unwrap_err();
    assert!(e.to_string().contains("reads"), "{e}");
}

#[test]
fn the_shipped_predictor_loads_for_the_hipexo10_layout() {
    let d = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../models/stride-hipexo10");
    let p = StridePredictor::load_dir(&d).unwrap();
    assert_eq!(p.manifest().layout, "hipexo10");
    let layout = exo_schemas::layout("hipexo10").unwrap();
    let want: Vec<&str> = layout.joints.iter().map(|j| j.channel).collect();
    assert_eq!(p.manifest().joints, want);
}

#[test]
fn a_predictor_folder_that_does_not_hold_together_is_refused_with_the_reason() {
    let d = tempfile::tempdir().unwrap();
    let copy = |man: &str| {
        std::fs::write(d.path().join("stride.json"), man).unwrap();
        std::fs::copy(fixture().join("stride.onnx"), d.path().join("stride.onnx")).unwrap();
    };
    let man = std::fs::read_to_string(fixture().join("stride.json")).unwrap();
    let mut v: serde_json::Value = serde_json::from_str(&man).unwrap();
    v["sha256"] = serde_json::json!("00".repeat(32));
    copy(&v.to_string());
    let e = StridePredictor::load_dir(d.path()).unwrap_err();
    assert!(
        matches!(e, StepwiseError::Contract(_)) && e.to_string().contains("SHA-256"),
        "{e}"
    );
    copy("{ not json");
    let e = StridePredictor::load_dir(d.path()).unwrap_err();
    assert!(matches!(e, StepwiseError::Manifest { .. }), "{e}");
    let mut v: serde_json::Value = serde_json::from_str(&man).unwrap();
    v["grid"] = serde_json::json!(64);
    copy(&v.to_string());
    let e = StridePredictor::load_dir(d.path()).unwrap_err();
    assert!(e.to_string().contains("grid 64"), "{e}");
    std::fs::remove_file(d.path().join("stride.onnx")).unwrap();
    let e = StridePredictor::load_dir(d.path()).unwrap_err();
    assert!(
        matches!(e, StepwiseError::Io { .. }) && e.to_string().contains("stride.onnx"),
        "{e}"
    );
}

#[test]
fn the_loop_plans_from_the_predicted_stride_once_it_has_k_strides_and_from_templates_before() {
    let p = StridePredictor::load_dir(&fixture()).unwrap();
    let layout = exo_schemas::layout("hipexo10").unwrap();
    let prior = exo_edge::template::FleetPrior::simulate("hipexo10", 100.0, 0, 3, 1.0).unwrap();
    let mut core = LoopCore::new(
        layout,
        100.0,
        100,
        CoreConfig {
            fallback_event_phase: prior.event_phase,
            ..Default::default()
        },
        None,
        prior.template_set(),
    );
    core.enable_stepwise(p.manifest().history, p.manifest().event_rule);
    let rec = exo_sim::simulate_sessions("hipexo10", 100.0, 21, 0..1, 1.0).unwrap();
    let r = &rec[0];
    let (mut template_ticks, mut step_ticks, mut first_step) = (0usize, 0usize, None);
    let mut pending = None;
    let mut x = vec![0f32; layout.n_channels()];
    for i in 0..r.len() {
        // The planner's answer arrives one tick after the event (as from its thread).
        if let Some(plan) = pending.take() {
            assert!(core.install_step_plan(&plan));
        }
        for (c, v) in x.iter_mut().enumerate() {
            *v = r.channels[c][i];
        }
        let tk = core.tick(i as f64 / 100.0, &x);
        if let Some(req) = core.take_step_request() {
            assert_eq!(req.k, p.manifest().history);
            pending = Some(p.predict(req).unwrap());
        }
        if tk.stride_predictor_version > 0 {
            step_ticks += 1;
            first_step.get_or_insert(i);
            assert_eq!(tk.template_versions, [0, 0]);
            assert!(tk.target_deg.iter().all(|a| a.is_finite()), "{tk:?}");
        } else if !tk.standing && tk.target_deg[0].is_finite() {
            template_ticks += 1;
        }
    }
    let c = core.counters();
    // The time-based phase needs a stride, then each leg K more before it asks.
    let first = first_step.expect("the step-wise planner took over");
    assert!(
        first > 100 * p.manifest().history,
        "first step-wise tick {first}"
    );
    assert!(template_ticks > 0, "templates planned until then");
    assert!(
        step_ticks > r.len() / 2,
        "{step_ticks} of {} ticks",
        r.len()
    );
    assert!(c.step_requests > 50, "{c:?}");
    assert_eq!(c.step_plans, c.step_requests, "{c:?}");
    assert_eq!(c.step_stale, 0, "{c:?}");
    // An answer to an event that a newer one superseded is counted and dropped.
    let mut old = p
        .predict(&request(
            p.manifest().history,
            &vec![vec![vec![0.0; GRID]; 2]; p.manifest().history],
            &[1.0; MAX_HISTORY],
            0.0,
        ))
        .unwrap();
    old.t_s = -5.0;
    assert!(!core.install_step_plan(&old));
    assert_eq!(core.counters().step_stale, 1);
}

#[test]
fn the_agent_runs_the_predictor_on_its_planner_thread_without_allocating_on_the_loop() {
    let spool = tempfile::tempdir().unwrap();
    let mut cfg = AgentConfig {
        source: SourceConfig::Sim {
            layout: "hipexo10".into(),
            rate_hz: 100.0,
            seed: 4,
            subject: 1,
            minutes: 1.0,
            looping: false,
            walk: 0,
        },
        speed: 20.0,
        fleet_prior: true,
        duration_s: Some(50.0),
        ..Default::default()
    };
    cfg.spool.dir = spool.path().to_path_buf();
    cfg.zenoh.multicast_scouting = false;
    cfg.planner.strategy = Strategy::Stepwise;
    cfg.planner.stride_predictor = Some(fixture());
    let rep = Agent::start(cfg.clone()).unwrap().wait().unwrap();
    let rt = &rep.rt;
    assert!(rt.counters.step_requests > 40, "{rt:?}");
    assert!(
        rt.counters.step_plans + rt.counters.step_stale + rt.step_requests_dropped
            >= rt.counters.step_requests - 1,
        "every request answered or counted: {rt:?}"
    );
    assert!(rt.counters.step_plans > 30, "{rt:?}");
    // The loop thread called the system allocator on no tick (no phase model here: the
    // time-based estimate; the predictor's tensors live on the planner thread).
    assert_eq!(rt.alloc_ticks, 0, "{rt:?}");
    let s = rep.status.expect("a heartbeat");
    assert_eq!(s.counters.get("step_errors"), Some(&0), "{:?}", s.counters);
    assert!(s.counters.get("step_plans").copied().unwrap_or(0) > 0);
    // The heartbeat scores each planner against the angle measured one sample later: the
    // templates until the history formed, the step-wise predictor after.
    let pm = &s.planned_vs_measured;
    let (tpl, step) = (
        pm.get("templates").expect("templates planned first"),
        pm.get("stepwise").expect("then the predictor"),
    );
    assert!(step.samples > 2 * tpl.samples, "{pm:?}");
    for q in [tpl, step] {
        assert!(
            q.rmse_deg.is_finite() && q.rmse_deg > 0.0 && q.rmse_deg < 30.0,
            "{pm:?}"
        );
    }

    // Misconfigurations say what is wrong, before the loop starts.
    let mut bad = cfg.clone();
    bad.planner.stride_predictor = None;
    let e = Agent::start(bad).err().expect("refused").to_string();
    assert!(e.contains("planner.stride_predictor"), "{e}");
    let mut bad = cfg;
    bad.source = SourceConfig::Sim {
        layout: "paper21".into(),
        rate_hz: 100.0,
        seed: 4,
        subject: 1,
        minutes: 0.5,
        looping: false,
        walk: 0,
    };
    let e = Agent::start(bad).err().expect("refused").to_string();
    assert!(e.contains("made for layout hipexo10"), "{e}");
}
