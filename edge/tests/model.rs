//! The committed test model (made by `edge/tests/fixtures/make-model.sh` with the project's
//! own export command) loads in tract, reproduces torch's outputs from `parity.json` to the
//! export tolerance, and tampered bytes are refused.

use exo_edge::model::{ModelError, PhaseModel};
use exo_edge::window::RingWindow;
use exo_schemas::messages::JsonMessage;
use exo_schemas::ModelManifest;
use std::path::PathBuf;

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

#[test]
fn tract_reproduces_torch_outputs() {
    let (man, onnx) = load();
    let mut m = PhaseModel::load(&man, &onnx).unwrap();
    let parity: serde_json::Value =
        serde_json::from_slice(&std::fs::read(fixture().join("parity.json")).unwrap()).unwrap();
    let tol = parity["tolerance"].as_f64().unwrap();
    let (c, l) = (m.channels(), m.window());
    for (k, x) in parity["inputs"].as_array().unwrap().iter().enumerate() {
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
                "window {k} g[{j}]: tract {} torch {g}",
                out.g[j]
            );
        }
        let probs = want[1].as_array().unwrap();
        let best = probs
            .iter()
            .enumerate()
            .max_by(|a, b| a.1.as_f64().partial_cmp(&b.1.as_f64()).unwrap())
            .unwrap();
        let (terrain, p) = out.terrain.unwrap();
        assert_eq!(terrain.index(), best.0);
        assert!((p as f64 - best.1.as_f64().unwrap()).abs() <= tol);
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
