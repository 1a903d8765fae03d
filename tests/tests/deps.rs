//! What each deployable links, from the workspace's own lock file (`cargo tree`): a router
//! host runs Zenoh and the wire schemas only; a device never links Python, the analytics
//! engine or the solver.

use std::collections::BTreeSet;
use std::process::Command;

/// The crates in `package`'s normal (non-dev, non-build) dependency tree.
fn tree(package: &str) -> BTreeSet<String> {
    let cargo = std::env::var("CARGO").unwrap_or_else(|_| "cargo".into());
    let manifest = concat!(env!("CARGO_MANIFEST_DIR"), "/../Cargo.toml");
    let out = Command::new(cargo)
        .args([
            "tree",
            "--locked",
            "--offline",
            "--manifest-path",
            manifest,
            "-p",
            package,
            "-e",
            "normal",
            "--prefix",
            "none",
            "--format",
            "{p}",
        ])
        .output()
        .expect("running cargo tree");
    assert!(
        out.status.success(),
        "cargo tree -p {package}: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    String::from_utf8_lossy(&out.stdout)
        .lines()
        .filter_map(|l| l.split_whitespace().next().map(str::to_string))
        .collect()
}

fn linked(deps: &BTreeSet<String>, banned: &[&str]) -> Vec<String> {
    deps.iter()
        .filter(|d| {
            banned
                .iter()
                .any(|b| d == b || d.starts_with(&format!("{b}-")))
        })
        .cloned()
        .collect()
}

#[test]
fn the_router_links_zenoh_and_the_schemas_only() {
    let deps = tree("exo-router");
    assert!(
        deps.contains("zenoh") && deps.contains("exo-schemas"),
        "{deps:?}"
    );
    let bad = linked(
        &deps,
        &[
            "pyo3",
            "polars",
            "clarabel",
            "tract",
            "parquet",
            "exo-edge",
            "exo-cloud",
            "exo-sim",
            "exo-gait",
        ],
    );
    assert!(bad.is_empty(), "exo-router links {bad:?}");
}

#[test]
fn the_edge_links_no_python_no_analytics_engine_and_no_solver() {
    let deps = tree("exo-edge");
    assert!(deps.contains("tract-onnx"), "{deps:?}");
    let bad = linked(&deps, &["pyo3", "polars", "clarabel", "exo-cloud"]);
    assert!(bad.is_empty(), "exo-edge links {bad:?}");
}

fn rust_files(dir: &std::path::Path, out: &mut Vec<std::path::PathBuf>) {
    for e in std::fs::read_dir(dir).expect("reading a source folder") {
        let p = e.expect("a directory entry").path();
        if p.is_dir() {
            rust_files(&p, out);
        } else if p.extension().is_some_and(|x| x == "rs") {
            out.push(p);
        }
    }
}

/// Every line of code (comments cut) of the Rust files under `dir` (relative to the
/// workspace) that names `needle`, except in the files `allowed` says may.
fn code_naming(dir: &str, needle: &str, allowed: impl Fn(&std::path::Path) -> bool) -> Vec<String> {
    let src = std::path::Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("..")
        .join(dir);
    let mut files = vec![];
    rust_files(&src, &mut files);
    assert!(files.len() > 10, "{files:?}");
    let mut bad = vec![];
    for f in files.iter().filter(|f| !allowed(f)) {
        let text = std::fs::read_to_string(f).expect("reading a source file");
        for (i, line) in text.lines().enumerate() {
            let code = line.split("//").next().unwrap_or("");
            if code.contains(needle) {
                bad.push(format!("{}:{}: {}", f.display(), i + 1, line.trim()));
            }
        }
    }
    bad
}

/// The cloud's library never runs the simulator (ARCHITECTURE.md, `cloud` invariant): only the
/// binary's `bench` commands (`cloud/src/main.rs`) may name `exo_sim` in code; the library
/// labels with the calibrations shipped per layout.
#[test]
fn the_cloud_library_never_runs_the_simulator() {
    let bad = code_naming("cloud/src", "exo_sim", |f| f.ends_with("main.rs"));
    assert!(
        bad.is_empty(),
        "the cloud library uses the simulator: {bad:#?}"
    );
}

/// The edge's inference engine (`edge/src/engine/`) is the only part of the agent that knows
/// tract (ARCHITECTURE.md, `edge`).
#[test]
fn only_the_edges_engine_knows_tract() {
    let bad = code_naming("edge/src", "tract_", |f| {
        f.to_string_lossy().contains("/edge/src/engine/")
    });
    assert!(bad.is_empty(), "tract outside the engine: {bad:#?}");
}
