//! Simulator → wire batches → decode → edge loop with the committed test model: every sample
//! arrives, the loop runs the model, detects heel strikes near the true ones, and a NaN burst
//! puts it in time-based fallback from which it recovers.

use exo_edge::core::{CoreConfig, LoopCore, TemplateSet};
use exo_edge::engine::model::PhaseModel;
use exo_gait::metrics::match_events;
use exo_schemas::messages::JsonMessage;
use exo_schemas::{ImuBatch, ModelManifest, PhaseFlags};
use exo_sim::{simulate_subject, SimConfig};
use std::path::PathBuf;

fn model() -> PhaseModel {
    let dir =
        PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../edge/tests/fixtures/tiny-hipexo10");
    let man = ModelManifest::decode(&std::fs::read(dir.join("manifest.json")).unwrap()).unwrap();
    PhaseModel::load(&man, &std::fs::read(dir.join("model.onnx")).unwrap()).unwrap()
}

fn walk(minutes: f64, seed: u64) -> exo_gait::recording::Recording {
    let cfg = SimConfig {
        layout: "hipexo10".into(),
        subjects: 1,
        minutes,
        seed,
        rate_hz: Some(100.0),
        session_minutes: minutes,
        ..Default::default()
    };
    let mut out = None;
    simulate_subject(&cfg, 0, |r| {
        out = Some(r);
        Ok(())
    })
    .unwrap();
    out.unwrap()
}

#[test]
fn streamed_walk_runs_through_the_loop() {
    let rec = walk(1.0, 5);
    let wire: Vec<Vec<u8>> = exo_tests::batches(&rec, "exo-001", 10)
        .iter()
        .map(|b| b.encode().unwrap())
        .collect();
    let layout = exo_schemas::layout("hipexo10").unwrap();
    let mut core = LoopCore::new(
        layout,
        100.0,
        50,
        CoreConfig::default(),
        Some(model()),
        TemplateSet::default(),
    );
    let (mut n, mut events) = (0usize, Vec::new());
    for bytes in &wire {
        let b = ImuBatch::decode(bytes).unwrap();
        for i in 0..b.n_samples() {
            let tick = core.tick(b.t_s[i], b.sample(i));
            n += 1;
            assert!(tick.phase.is_finite() && (0.0..1.0).contains(&tick.phase));
            if tick.heel_strike {
                events.push(tick.t_s);
            }
        }
    }
    assert_eq!(n, rec.len(), "every streamed sample reaches the loop");
    // After the 50-sample warm-up the model runs on every tick (its output may still be
    // refused by the output checks, which sends that tick to the fallback).
    let c = core.counters();
    assert_eq!(c.model_ticks + c.output_invalid, n as u64 - 49, "{c:?}");
    let truth: Vec<f64> = (0..rec.len())
        .filter(|&i| rec.labels.heel_strike[i])
        .map(|i| rec.t_s[i])
        .collect();
    let m = match_events(&truth, &events, 0.15);
    eprintln!("heel strikes: {m:?}");
    assert!(m.truth > 20 && m.detected > 0);
}

#[test]
fn nan_burst_and_stuck_channel_fall_back_and_recover() {
    let mut rec = walk(0.5, 6);
    for i in 1000..1010 {
        rec.channels[4][i] = f32::NAN; // pelvis gyro x
    }
    for i in 2000..2100 {
        rec.channels[7][i] = rec.channels[7][2000]; // pelvis acc x stuck for 1 s
    }
    let layout = exo_schemas::layout("hipexo10").unwrap();
    let mut core = LoopCore::new(
        layout,
        100.0,
        50,
        CoreConfig::default(),
        Some(model()),
        TemplateSet::default(),
    );
    let mut flags = Vec::new();
    let mut sample = vec![0f32; 10];
    for i in 0..rec.len() {
        for (j, ch) in rec.channels.iter().enumerate() {
            sample[j] = ch[i];
        }
        let t = core.tick(rec.t_s[i], &sample);
        assert!(t.phase.is_finite());
        flags.push(t.flags);
    }
    let fb =
        |i: usize| flags[i].has(PhaseFlags::FALLBACK) && flags[i].has(PhaseFlags::INPUT_INVALID);
    assert!(
        fb(1005) && fb(1040),
        "NaN burst and the window after it are flagged"
    );
    assert!(
        !flags[1200].has(PhaseFlags::INPUT_INVALID),
        "recovered once the window is clean"
    );
    assert!(fb(2050), "stuck channel flagged");
    assert!(
        !flags[2300].has(PhaseFlags::INPUT_INVALID),
        "recovered after the stuck episode"
    );
    let c = core.counters();
    assert_eq!(c.sample_non_finite, 10);
    assert!(c.sample_stuck > 50);
}
