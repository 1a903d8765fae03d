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
