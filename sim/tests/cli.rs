//! The `exo-data` binary: its commands, the dataset `simulate` writes, and the errors a user
//! sees for bad arguments and files.

use exo_gait::dataset::{list_sessions, read_recording, DatasetInfo};
use std::process::Command;

fn exo_data() -> Command {
    Command::new(env!("CARGO_BIN_EXE_exo-data"))
}

#[test]
fn help_lists_the_data_tools() {
    let out = exo_data().arg("--help").output().unwrap();
    assert!(out.status.success());
    let help = String::from_utf8_lossy(&out.stdout);
    for cmd in ["simulate", "import", "sim-report"] {
        assert!(help.contains(cmd), "{cmd} missing from:\n{help}");
    }
    let out = exo_data().args(["import", "--help"]).output().unwrap();
    let help = String::from_utf8_lossy(&out.stdout);
    assert!(
        help.contains("gt-hipexo") && help.contains("mapped"),
        "{help}"
    );
}

#[test]
fn simulate_writes_a_dataset_that_reads_back_with_its_layout_and_seed() {
    let dir = tempfile::tempdir().unwrap();
    let out = exo_data()
        .args([
            "simulate",
            "--layout",
            "hipexo10",
            "--subjects",
            "2",
            "--minutes",
            "0.3",
            "--seed",
            "5",
            "--rate",
            "100",
            "--out",
        ])
        .arg(dir.path())
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let info = DatasetInfo::read(dir.path()).unwrap();
    assert_eq!(info.layout, "hipexo10");
    assert_eq!(info.rate_hz, 100.0);
    assert_eq!(info.seed, Some(5));
    assert_eq!(info.subjects.len(), 2);
    let sessions = list_sessions(dir.path()).unwrap();
    assert!(!sessions.is_empty());
    let mut seconds = 0.0;
    for (subject, session, path) in &sessions {
        let rec = read_recording(path, "hipexo10", 100.0, subject, session).unwrap();
        assert_eq!(rec.channels.len(), 10);
        seconds += rec.t_s.len() as f64 / 100.0;
    }
    // 2 subjects × 0.3 min = 36 s of samples.
    assert!((seconds - 36.0).abs() < 1.0, "{seconds} s");
}

#[test]
fn bad_arguments_and_files_fail_with_a_message_that_names_them() {
    let dir = tempfile::tempdir().unwrap();
    let out = exo_data()
        .args(["simulate", "--layout", "nope", "--subjects", "1", "--out"])
        .arg(dir.path())
        .output()
        .unwrap();
    assert!(!out.status.success());
    assert!(
        String::from_utf8_lossy(&out.stderr).contains("nope"),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let missing = dir.path().join("no-such-folder");
    let out = exo_data()
        .args(["import", "gt-hipexo", "--src"])
        .arg(&missing)
        .arg("--out")
        .arg(dir.path().join("o"))
        .output()
        .unwrap();
    assert!(!out.status.success());
    assert!(
        String::from_utf8_lossy(&out.stderr).contains("no-such-folder"),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
}
