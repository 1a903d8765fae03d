//! Simulator and dataset tests: determinism, label consistency, physics sanity, importer.

use exo_gait::dataset::{list_sessions, read_recording, write_recording};
use exo_gait::recording::Recording;
use exo_schemas::{layout, Terrain};
use exo_sim::sim::Faults;
use exo_sim::{import, simulate_subject, SimConfig};
use std::path::Path;

fn sim(layout: &str, minutes: f64, seed: u64) -> Vec<Recording> {
    let cfg = SimConfig {
        layout: layout.into(),
        subjects: 1,
        minutes,
        seed,
        ..Default::default()
    };
    let mut out = vec![];
    simulate_subject(&cfg, 0, |r| {
        out.push(r);
        Ok(())
    })
    .unwrap();
    out
}

fn tree_bytes(dir: &Path) -> Vec<(String, Vec<u8>)> {
    let mut v = vec![];
    for (s, sess, p) in list_sessions(dir).unwrap() {
        v.push((format!("{s}/{sess}"), std::fs::read(p).unwrap()));
    }
    v
}

#[test]
fn same_seed_gives_identical_bytes_and_other_seeds_differ() {
    let (a, b, c) = (
        tempfile::tempdir().unwrap(),
        tempfile::tempdir().unwrap(),
        tempfile::tempdir().unwrap(),
    );
    for r in sim("paper21", 1.0, 7) {
        write_recording(a.path(), &r, true).unwrap();
    }
    for r in sim("paper21", 1.0, 7) {
        write_recording(b.path(), &r, true).unwrap();
    }
    for r in sim("paper21", 1.0, 8) {
        write_recording(c.path(), &r, true).unwrap();
    }
    let (ta, tb, tc) = (
        tree_bytes(a.path()),
        tree_bytes(b.path()),
        tree_bytes(c.path()),
    );
    assert!(!ta.is_empty());
    assert_eq!(ta, tb);
    assert_ne!(ta, tc);
}

#[test]
fn dataset_roundtrips_through_parquet() {
    let dir = tempfile::tempdir().unwrap();
    let r = sim("hipexo10", 0.5, 3).remove(0);
    let p = write_recording(dir.path(), &r, true).unwrap();
    let back = read_recording(&p, "hipexo10", 200.0, &r.subject, &r.session).unwrap();
    assert_eq!(back.t_s, r.t_s);
    assert_eq!(back.channels, r.channels);
    assert_eq!(back.labels.phase, r.labels.phase);
    assert_eq!(back.labels.terrain, r.labels.terrain);
    assert_eq!(back.labels.heel_strike, r.labels.heel_strike);
}

#[test]
fn labels_are_consistent() {
    for r in sim("paper21", 3.0, 11) {
        let l = &r.labels;
        let n = r.len();
        let hs: Vec<usize> = (0..n).filter(|&i| l.heel_strike[i]).collect();
        assert!(hs.len() > 50, "too few strides: {}", hs.len());
        for i in 1..n {
            let walking = l.terrain[i] != Terrain::ST && l.terrain[i - 1] != Terrain::ST;
            if walking && !l.heel_strike[i] {
                // φ increases inside a stride, by exactly the rate.
                let d = l.phase[i] - l.phase[i - 1];
                if d < -0.5 {
                    panic!("phase wrapped at sample {i} without a heel strike");
                }
                if l.phase[i - 1] > 0.0 {
                    assert!(d > 0.0, "phase not increasing at {i}");
                    assert!((d - l.phase_rate[i]).abs() < 0.2 * l.phase_rate[i] + 1e-4);
                }
            }
            if l.heel_strike[i] && l.terrain[i] != Terrain::ST {
                // Wraps exactly at the heel strike.
                assert!(
                    l.phase[i] < 0.03 && l.phase[i - 1] > 0.9,
                    "at {i}: {} -> {}",
                    l.phase[i - 1],
                    l.phase[i]
                );
            }
        }
        // rate × stride length = 1 for every complete stride.
        for w in hs.windows(2) {
            let (a, b) = (w[0], w[1]);
            if l.terrain[a..b].iter().all(|t| *t != Terrain::ST) {
                let len = (b - a) as f32;
                assert!(
                    (l.phase_rate[a] * len - 1.0).abs() < 0.02,
                    "stride {a}..{b}: rate {} len {len}",
                    l.phase_rate[a]
                );
            }
        }
        // Every terrain appears, with transitions around the changes.
        assert!(l.transition.iter().any(|x| *x));
        assert!(l.toe_off.iter().filter(|x| **x).count() > hs.len() / 2);
    }
}

#[test]
fn standing_reads_gravity_and_no_rotation() {
    let r = sim("paper21", 1.0, 5).remove(0);
    let lay = layout("paper21").unwrap();
    let st: Vec<usize> = (0..r.len())
        .filter(|&i| r.labels.terrain[i] == Terrain::ST)
        .filter(|&i| i > 100 && r.labels.terrain[i - 100] == Terrain::ST)
        .collect();
    assert!(st.len() > 100);
    for seg in ["thigh_l", "thigh_r", "pelvis"] {
        let ix = |q: &str| lay.index_of(&format!("{seg}_{q}")).unwrap();
        let mut acc_norm = 0.0;
        let mut gyro = 0.0f64;
        for &i in &st {
            let a: f64 = ["acc_x", "acc_y", "acc_z"]
                .iter()
                .map(|q| (r.channels[ix(q)][i] as f64).powi(2))
                .sum::<f64>()
                .sqrt();
            acc_norm += a;
            for q in ["gyro_x", "gyro_y", "gyro_z"] {
                gyro = gyro.max((r.channels[ix(q)][i] as f64).abs());
            }
        }
        let acc_norm = acc_norm / st.len() as f64;
        assert!((acc_norm - 9.81).abs() < 0.25, "{seg}: |acc| = {acc_norm}");
        assert!(gyro < 0.08, "{seg}: |gyro| up to {gyro}");
    }
}

#[test]
fn gyro_integrates_to_the_change_of_pitch() {
    let r = sim("paper21", 1.0, 9).remove(0);
    let lay = layout("paper21").unwrap();
    let (g, p) = (
        lay.index_of("thigh_l_gyro_y").unwrap(),
        lay.index_of("thigh_l_pitch").unwrap(),
    );
    let dt = 1.0 / r.rate_hz;
    // Over windows of 0.3 s of walking: ∫ gyro dt vs Δpitch (the onboard filter lags a few
    // tens of ms, so compare over the window with the lag shift allowed for).
    let mut errs = vec![];
    let mut swings = vec![];
    let w = 30;
    let mut i = 200;
    while i + w + 10 < r.len() {
        if r.labels.terrain[i..i + w + 10]
            .iter()
            .all(|t| *t == Terrain::LW)
        {
            let integral: f64 = (i..i + w).map(|k| r.channels[g][k] as f64 * dt).sum();
            let best = (0..6)
                .map(|lag| {
                    let d = (r.channels[p][i + w + lag] - r.channels[p][i + lag]) as f64;
                    (d - integral).abs()
                })
                .fold(f64::MAX, f64::min);
            errs.push(best);
            swings.push(integral.abs());
        }
        i += w;
    }
    assert!(errs.len() > 20);
    let mean_err = errs.iter().sum::<f64>() / errs.len() as f64;
    let mean_swing = swings.iter().sum::<f64>() / swings.len() as f64;
    assert!(
        mean_err < 0.15 * mean_swing,
        "error {mean_err} rad vs swing {mean_swing} rad"
    );
}

#[test]
fn faults_are_injected() {
    let cfg = SimConfig {
        layout: "paper21".into(),
        minutes: 2.0,
        seed: 4,
        faults: Faults {
            drop_p: 0.01,
            jitter_s: 0.001,
            nan_bursts_per_min: 5.0,
            stuck_per_min: 2.0,
            acc_full_scale: 15.0,
        },
        ..Default::default()
    };
    let mut recs = vec![];
    simulate_subject(&cfg, 0, |r| {
        recs.push(r);
        Ok(())
    })
    .unwrap();
    let r = &recs[0];
    assert!(
        r.len() < 12_000 && r.len() > 11_500,
        "dropped rows: {}",
        r.len()
    );
    assert!(r.channels.iter().any(|c| c.iter().any(|v| v.is_nan())));
    let max_acc = r.channels[0]
        .iter()
        .filter(|v| !v.is_nan())
        .fold(0f32, |m, v| m.max(v.abs()));
    assert!(max_acc <= 15.0);
    assert!(r.t_s.windows(2).all(|w| w[1] > w[0]));
}

/// Skips (with a message) when the shared real data are absent.
fn gt_hipexo() -> Option<std::path::PathBuf> {
    let p = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../../shared/data/gt-hipexo");
    if p.join("AB01.parquet").exists() {
        Some(p)
    } else {
        eprintln!("skipping: ../shared/data/gt-hipexo is absent");
        None
    }
}

#[test]
fn importer_reads_and_resamples_real_data() {
    let Some(src) = gt_hipexo() else { return };
    let recs = import::read_gt_hipexo_subject(&src.join("AB01.parquet")).unwrap();
    assert!(recs.len() > 10);
    let r = &recs[0];
    assert_eq!(r.rate_hz, 200.0);
    assert!(r.labels.heel_strike.iter().filter(|x| **x).count() > 10);
    // Phase from the cos/sin labels agrees with the published fraction.
    let d = import::decimate(r, 100.0).unwrap();
    assert_eq!(d.len(), r.len().div_ceil(2));
    assert!((d.labels.phase[10] - r.labels.phase[20]).abs() < 1e-6);
    // Anti-aliasing keeps the slow hip angle and removes content above the new Nyquist.
    let hip = 0;
    for i in (50..d.len() - 50).step_by(97) {
        assert!((d.channels[hip][i] - r.channels[hip][2 * i]).abs() < 0.02);
    }
    let dir = tempfile::tempdir().unwrap();
    write_recording(dir.path(), &d, false).unwrap();
    let sessions = list_sessions(dir.path()).unwrap();
    assert_eq!(sessions.len(), 1);
    assert!(import::decimate(r, 150.0).is_err());
}

/// Writes a CSV of a simulated hipexo10 session in a lab's units (degrees, deg/s, g, ms).
fn lab_csv(dir: &Path, rec: &Recording, acc_scale: f64) -> std::path::PathBuf {
    let p = dir.join("trial.csv");
    let mut s = String::from("time_ms;hipL;hipR;hipLv;hipRv;gx;gy;gz;ax;ay;az;gait_phase_pct\n");
    for i in 0..rec.len() {
        let c = |j: usize| rec.channels[j][i] as f64;
        s += &format!(
            "{:.3};{:.5};{:.5};{:.5};{:.5};{:.6};{:.6};{:.6};{:.6};{:.6};{:.6};{:.4}\n",
            rec.t_s[i] * 1000.0,
            c(0).to_degrees(),
            c(1).to_degrees(),
            c(2).to_degrees(),
            c(3).to_degrees(),
            c(4),
            c(5),
            c(6),
            c(7) / acc_scale,
            c(8) / acc_scale,
            c(9) / acc_scale,
            100.0 * rec.labels.phase[i] as f64,
        );
    }
    std::fs::write(&p, s).unwrap();
    p
}

const MAPPING: &str = r#"{
  layout: "hipexo10", rate_hz: 200,
  time: { column: "time_ms", scale: 0.001 },
  channels: {
    hip_l_pos_rad: { column: "hipL", scale: 0.017453292519943295 },
    hip_r_pos_rad: { column: "hipR", scale: 0.017453292519943295 },
    hip_l_vel_rad_s: { column: "hipLv", scale: 0.017453292519943295 },
    hip_r_vel_rad_s: { column: "hipRv", scale: 0.017453292519943295 },
    pelvis_gyro_x: { column: "gx" }, pelvis_gyro_y: { column: "gy" }, pelvis_gyro_z: { column: "gz" },
    pelvis_acc_x: { column: "ax", scale: 9.80665 },
    pelvis_acc_y: { column: "ay", scale: 9.80665 },
    pelvis_acc_z: { column: "az", scale: 9.80665 },
  },
  labels: { phase: { column: "gait_phase_pct", scale: 0.01 } },
}"#;

#[test]
fn mapped_csv_import_converts_units_and_keeps_labels() {
    let rec = sim("hipexo10", 0.5, 3).remove(0);
    let tmp = tempfile::tempdir().unwrap();
    let csv = lab_csv(tmp.path(), &rec, 9.80665);
    let map = tmp.path().join("map.json5");
    std::fs::write(&map, MAPPING).unwrap();
    let out = tmp.path().join("ds");
    let info = exo_sim::generic::import_mapped(&[csv], &map, "P01", &out, |_| {}).unwrap();
    assert_eq!(info.layout, "hipexo10");
    let back = exo_gait::dataset::read_recording(
        &exo_gait::dataset::session_path(&out, "P01", "S01"),
        "hipexo10",
        200.0,
        "P01",
        "S01",
    )
    .unwrap();
    assert_eq!(back.len(), rec.len());
    for j in 0..10 {
        for i in (0..rec.len()).step_by(97) {
            let (a, b) = (back.channels[j][i], rec.channels[j][i]);
            assert!(
                (a - b).abs() < 1e-3 * (1.0 + b.abs()),
                "channel {j} row {i}: {a} vs {b}"
            );
        }
    }
    // Heel strikes come from the phase wraps of the mapped phase column.
    let hs = |r: &Recording| r.labels.heel_strike.iter().filter(|x| **x).count();
    assert!(hs(&back) + 1 >= hs(&rec) && hs(&back) <= hs(&rec) + 1);
}

#[test]
fn mapped_import_names_the_mis_scaled_channel() {
    let rec = sim("hipexo10", 0.2, 3).remove(0);
    let tmp = tempfile::tempdir().unwrap();
    // Accelerations left in g although the mapping says scale 1.
    let csv = lab_csv(tmp.path(), &rec, 9.80665);
    let map = tmp.path().join("map.json5");
    std::fs::write(&map, MAPPING.replace("scale: 9.80665", "scale: 1")).unwrap();
    let err = exo_sim::generic::import_mapped(
        std::slice::from_ref(&csv),
        &map,
        "P01",
        &tmp.path().join("a"),
        |_| {},
    )
    .unwrap_err()
    .to_string();
    assert!(
        err.contains("accelerometer `pelvis`") && err.contains("looks like g"),
        "{err}"
    );
    // An unmapped channel is named.
    std::fs::write(
        &map,
        MAPPING.replace("pelvis_gyro_z: { column: \"gz\" },", ""),
    )
    .unwrap();
    let err = exo_sim::generic::import_mapped(
        std::slice::from_ref(&csv),
        &map,
        "P01",
        &tmp.path().join("b"),
        |_| {},
    )
    .unwrap_err()
    .to_string();
    assert!(err.contains("not mapped: pelvis_gyro_z"), "{err}");
    // A missing column is named.
    std::fs::write(&map, MAPPING.replace("\"gx\"", "\"gyro_x\"")).unwrap();
    let err = exo_sim::generic::import_mapped(&[csv], &map, "P01", &tmp.path().join("c"), |_| {})
        .unwrap_err()
        .to_string();
    assert!(err.contains("column `gyro_x` not found"), "{err}");
}

/// The causal decimation sees the past only: each kept sample is the mean of the input samples
/// since the last kept one, and changing later samples changes nothing before them.
#[test]
fn causal_decimation_depends_on_the_past_only() {
    let r = &exo_sim::simulate_sessions("hipexo10", 200.0, 5, 0..1, 0.2).unwrap()[0];
    let d = import::decimate_with(r, 100.0, import::Decimation::Causal).unwrap();
    assert_eq!(d.len(), r.len().div_ceil(2));
    for k in [1usize, 10, 100, d.len() - 1] {
        let want = (r.channels[0][2 * k - 1] as f64 + r.channels[0][2 * k] as f64) / 2.0;
        assert!((d.channels[0][k] as f64 - want).abs() < 1e-6, "sample {k}");
    }
    let mut later = r.clone();
    let cut = 2 * 50;
    for c in &mut later.channels {
        for v in &mut c[cut + 1..] {
            *v += 1.0;
        }
    }
    let d2 = import::decimate_with(&later, 100.0, import::Decimation::Causal).unwrap();
    for c in 0..d.channels.len() {
        assert_eq!(d.channels[c][..=50], d2.channels[c][..=50], "channel {c}");
    }
    // The zero-phase filter, by contrast, reads ahead.
    let z = import::decimate(r, 100.0).unwrap();
    let z2 = import::decimate(&later, 100.0).unwrap();
    assert_ne!(z.channels[0][..=50], z2.channels[0][..=50]);
}
