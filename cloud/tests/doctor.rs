//! The service's dependencies work for real in this build: Polars, Clarabel, Zenoh on
//! loopback, and (with the trainer feature) the embedded Python with the training package.

#[test]
fn polars_and_clarabel_answer() {
    let p = exo_cloud::doctor::polars_check().unwrap();
    assert!(p.contains("1.15"), "{p}");
    let c = exo_cloud::doctor::clarabel_check().unwrap();
    assert!(c.contains("0.5000"), "{c}");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn zenoh_session_opens_on_loopback() {
    let z = exo_cloud::doctor::zenoh_check().await.unwrap();
    assert!(z.contains("opened and closed"), "{z}");
}

#[cfg(feature = "trainer")]
#[test]
fn embedded_python_imports_the_training_package() {
    let venv = std::env::var_os("EXO_VENV")
        .map(std::path::PathBuf::from)
        .unwrap_or_else(|| std::path::PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../.venv"));
    if !venv.join("bin/python").exists() {
        eprintln!(
            "skipping: no venv at {} (make venv creates it)",
            venv.display()
        );
        return;
    }
    let p = exo_cloud::doctor::python_check(Some(&venv)).unwrap();
    assert!(p.contains("torch") && p.contains("exo_train"), "{p}");
}

/// The fleet key's signing commands live in `exo-cloud` (the device only verifies): a model
/// signed by `exo-cloud keys sign-model` verifies with the key's public half, and its update
/// frame decodes to the same manifest.
#[test]
fn exo_cloud_signs_a_model_the_device_key_verifies() {
    use exo_schemas::messages::JsonMessage;
    use exo_schemas::{signing, ModelManifest, ModelUpdate};
    let dir = tempfile::tempdir().unwrap();
    let bin = env!("CARGO_BIN_EXE_exo-cloud");
    let keys = dir.path().join("keys");
    let run = |args: &[&str]| {
        let out = std::process::Command::new(bin).args(args).output().unwrap();
        assert!(
            out.status.success(),
            "{args:?}: {}",
            String::from_utf8_lossy(&out.stderr)
        );
    };
    run(&["keys", "gen", "--dir", keys.to_str().unwrap()]);
    let model =
        std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../edge/models/base-hipexo10");
    let out = dir.path().join("signed");
    run(&[
        "keys",
        "sign-model",
        "--key",
        keys.join("fleet.key").to_str().unwrap(),
        "--model",
        model.to_str().unwrap(),
        "--version",
        "7",
        "--out",
        out.to_str().unwrap(),
    ]);
    let man = ModelManifest::decode(&std::fs::read(out.join("manifest.json")).unwrap()).unwrap();
    assert_eq!(man.version, 7);
    let key = signing::files::read(&keys.join("fleet.key")).unwrap();
    signing::verify_manifest(&key.verifying_key(), &man).unwrap();
    let frame = ModelUpdate::decode(&std::fs::read(out.join("update.bin")).unwrap()).unwrap();
    assert_eq!(frame.manifest, man);
}
