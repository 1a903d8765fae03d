//! Damaged store files, on the real `exo-cloud` binary: a truncated part, a part with flipped
//! bytes, a truncated `sessions` table and a crash's temporary file. Queries that touch a
//! damaged file fail and name it; the others keep answering; `exo-cloud fsck` finds every
//! damaged file, and with `--quarantine` sets them aside, rebuilds what the store derives from
//! its own state and leaves a store that checks clean.

use exo_cloud::store::{checksum_path, read_checksums, write_parquet, Store};
use std::path::{Path, PathBuf};
use std::process::{Command, Output};

mod common;
use common::write_sim_dataset;

fn exo_cloud(args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_exo-cloud"))
        .args(args)
        .output()
        .expect("exo-cloud runs")
}

fn text(o: &Output) -> String {
    format!(
        "{}{}",
        String::from_utf8_lossy(&o.stdout),
        String::from_utf8_lossy(&o.stderr)
    )
}

/// A store holding three simulated wearers' imported sessions.
fn store_of_three(dir: &Path) -> Store {
    let data = dir.join("data");
    write_sim_dataset(&data, 9, 0..3, 1.0);
    let store = Store::open(&dir.join("store")).unwrap();
    let r =
        exo_cloud::import::import_dataset(&store, &data, "lab", Some("2026-12-01"), |_, _, _| {})
            .unwrap();
    assert_eq!(r.sessions, 3);
    store
}

/// The samples part of each device, by device name.
fn parts(store: &Store) -> Vec<(String, PathBuf)> {
    let mut v = Vec::new();
    let dir = store
        .tables_dir()
        .join("samples_hipexo10")
        .join("fleet=lab");
    for d in std::fs::read_dir(&dir).unwrap().flatten() {
        let device = d.file_name().to_string_lossy().replace("device=", "");
        let mut stack = vec![d.path()];
        while let Some(p) = stack.pop() {
            for e in std::fs::read_dir(&p).unwrap().flatten() {
                let q = e.path();
                if q.is_dir() {
                    stack.push(q);
                } else if q.extension().is_some_and(|x| x == "parquet") {
                    v.push((device.clone(), q));
                }
            }
        }
    }
    v.sort();
    v
}

fn fsck_json(store: &Store, extra: &[&str]) -> (i32, serde_json::Value) {
    let root = store.root().to_string_lossy().to_string();
    let mut args = vec!["fsck", "--store", root.as_str(), "--json"];
    args.extend_from_slice(extra);
    let o = exo_cloud(&args);
    let v = serde_json::from_slice(&o.stdout).unwrap_or_else(|e| panic!("{e}: {}", text(&o)));
    (o.status.code().unwrap_or(-1), v)
}

#[test]
fn damaged_parts_are_named_by_the_queries_that_touch_them_and_quarantined_by_fsck() {
    let dir = tempfile::tempdir().unwrap();
    let store = store_of_three(dir.path());
    let root = store.root().to_string_lossy().to_string();

    // Intact: every file verified by its checksum file.
    let (code, clean) = fsck_json(&store, &[]);
    assert_eq!(code, 0, "{clean}");
    let files = clean["files"].as_u64().unwrap();
    assert!(files >= 4, "three parts and the sessions table: {clean}");
    assert_eq!(clean["verified"].as_u64(), Some(files), "{clean}");
    assert!(clean["damaged"].as_array().unwrap().is_empty());

    let p = parts(&store);
    assert_eq!(p.len(), 3, "{p:?}");
    let (intact, truncated, flipped) = (&p[0], &p[1], &p[2]);
    // A part cut short (its footer gone), one with a run of bytes overwritten in the middle
    // (its footer intact), the sessions table cut short, and a crash's temporary file.
    let bytes = std::fs::read(&truncated.1).unwrap();
    std::fs::write(&truncated.1, &bytes[..bytes.len() / 2]).unwrap();
    let mut bytes = std::fs::read(&flipped.1).unwrap();
    let mid = bytes.len() / 2;
    for b in &mut bytes[mid..mid + 16] {
        *b ^= 0x5a;
    }
    std::fs::write(&flipped.1, &bytes).unwrap();
    let stale = truncated.1.with_file_name(".part-0000000009.parquet.tmp");
    std::fs::write(&stale, b"half a file").unwrap();

    // The queries that touch a damaged file fail and name it.
    let o = exo_cloud(&[
        "query",
        "session-summary",
        "--data",
        &root,
        "--format",
        "json",
    ]);
    assert!(!o.status.success(), "{}", text(&o));
    let name = |p: &Path| p.file_name().unwrap().to_string_lossy().to_string();
    assert!(
        text(&o).contains(&truncated.1.to_string_lossy().to_string()) && text(&o).contains("fsck"),
        "the error names {} and says how to set it aside: {}",
        name(&truncated.1),
        text(&o)
    );
    // The others keep answering: the intact wearer's summary.
    let o = exo_cloud(&[
        "query",
        "session-summary",
        "--data",
        &root,
        "--device",
        &intact.0,
        "--format",
        "json",
    ]);
    assert!(o.status.success(), "{}", text(&o));
    let rows: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    assert_eq!(rows.as_array().map(|a| a.len()), Some(1), "{rows}");
    // The sessions table cut short: the query of it fails and names it.
    let sessions = store.tables_dir().join("sessions").join("sessions.parquet");
    let bytes = std::fs::read(&sessions).unwrap();
    std::fs::write(&sessions, &bytes[..bytes.len() - 9]).unwrap();
    let o = exo_cloud(&["query", "sessions", "--data", &root, "--format", "json"]);
    assert!(!o.status.success(), "{}", text(&o));
    assert!(text(&o).contains("sessions.parquet"), "{}", text(&o));

    // fsck finds all three, and the temporary file; exit status 1 while damage is left.
    let (code, found) = fsck_json(&store, &[]);
    assert_eq!(code, 1, "{found}");
    let damaged: Vec<(String, String)> = found["damaged"]
        .as_array()
        .unwrap()
        .iter()
        .map(|d| {
            (
                d["file"].as_str().unwrap().to_string(),
                d["damage"]["kind"].as_str().unwrap().to_string(),
            )
        })
        .collect();
    let kind_of = |p: &Path| {
        damaged
            .iter()
            .find(|(f, _)| f.ends_with(&name(p)) && p.to_string_lossy().ends_with(f.as_str()))
            .map(|(_, k)| k.clone())
    };
    assert_eq!(damaged.len(), 3, "{found}");
    assert_eq!(
        kind_of(&truncated.1).as_deref(),
        Some("checksum"),
        "{found}"
    );
    assert_eq!(kind_of(&flipped.1).as_deref(), Some("checksum"), "{found}");
    assert_eq!(kind_of(&sessions).as_deref(), Some("checksum"), "{found}");
    assert_eq!(found["stale_temporaries"].as_array().unwrap().len(), 1);
    assert!(truncated.1.exists(), "the check alone moves nothing");
    // The human report names them too.
    let o = exo_cloud(&["fsck", "--store", &root]);
    assert_eq!(o.status.code(), Some(1));
    assert!(text(&o).contains("DAMAGED") && text(&o).contains(&name(&flipped.1)));

    // Quarantine refuses beside a writer (the service holds the lock)...
    {
        let _held = store.lock().unwrap();
        let o = exo_cloud(&["fsck", "--store", &root, "--quarantine"]);
        assert!(!o.status.success(), "{}", text(&o));
        assert!(text(&o).contains("locked"), "{}", text(&o));
        assert!(truncated.1.exists());
    }
    // ...and otherwise sets the damaged files aside with a note, rebuilds `sessions`, removes
    // the temporary file.
    let (code, fixed) = fsck_json(&store, &["--quarantine"]);
    assert_eq!(code, 0, "{fixed}");
    assert_eq!(fixed["quarantined"].as_array().unwrap().len(), 3, "{fixed}");
    assert_eq!(fixed["rebuilt"], serde_json::json!(["sessions"]), "{fixed}");
    assert_eq!(fixed["removed"].as_u64(), Some(1), "{fixed}");
    for p in [&truncated.1, &flipped.1] {
        assert!(!p.exists());
        assert!(!checksum_path(p).exists());
        let rel = p.strip_prefix(store.tables_dir()).unwrap();
        let q = store.quarantine_dir().join("tables").join(rel);
        assert!(q.exists(), "{}", q.display());
        let why: serde_json::Value =
            serde_json::from_slice(&std::fs::read(q.with_extension("why")).unwrap()).unwrap();
        assert_eq!(why["damage"]["kind"], "checksum", "{why}");
        assert!(why["partition"].as_str().unwrap().contains(
            &p.parent()
                .unwrap()
                .file_name()
                .unwrap()
                .to_string_lossy()
                .replace("session=", "")
        ));
    }
    assert!(!stale.exists());

    // The store checks clean and every query answers again, over what is left.
    let (code, after) = fsck_json(&store, &[]);
    assert_eq!(code, 0, "{after}");
    assert!(after["damaged"].as_array().unwrap().is_empty(), "{after}");
    let o = exo_cloud(&[
        "query",
        "session-summary",
        "--data",
        &root,
        "--format",
        "json",
    ]);
    assert!(o.status.success(), "{}", text(&o));
    let rows: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    assert_eq!(rows.as_array().map(|a| a.len()), Some(1), "{rows}");
    let o = exo_cloud(&["query", "sessions", "--data", &root, "--format", "json"]);
    assert!(o.status.success(), "{}", text(&o));
    let rows: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    assert_eq!(
        rows.as_array().map(|a| a.len()),
        Some(3),
        "the sessions table comes back from the state whole: {rows}"
    );
}

#[test]
fn a_rewritten_file_keeps_exactly_its_new_checksum() {
    use arrow::array::{Float64Array, RecordBatch};
    use arrow::datatypes::{DataType, Field, Schema};
    use std::sync::Arc;
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("t").join("x.parquet");
    let batch = |v: f64| {
        RecordBatch::try_new(
            Arc::new(Schema::new(vec![Field::new("v", DataType::Float64, false)])),
            vec![Arc::new(Float64Array::from(vec![v; 100]))],
        )
        .unwrap()
    };
    write_parquet(&path, &batch(1.0)).unwrap();
    let first = read_checksums(&path);
    assert_eq!(first.len(), 1);
    assert_eq!(first[0].1, std::fs::metadata(&path).unwrap().len());
    write_parquet(&path, &batch(2.0)).unwrap();
    let second = read_checksums(&path);
    assert_eq!(second.len(), 1, "the old content is no longer accepted");
    assert_ne!(first, second);
    let intact = exo_cloud::fsck::check_part(&path).unwrap().unwrap();
    assert_eq!((intact.rows, intact.verified), (100, true));
}
