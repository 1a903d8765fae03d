//! Fine-tuning through the embedded CPython: a tiny model fine-tuned end to end on one
//! simulated wearer's labelled samples handed over as Arrow, and a Python exception turned into
//! a typed error while the Python thread keeps serving.

#![cfg(feature = "trainer")]

use arrow::array::{ArrayRef, BooleanArray, Float32Array, Float64Array, RecordBatch, StringArray};
use arrow::datatypes::{DataType, Field, Schema};
use exo_cloud::trainer::{FineTuneRequest, Trainer};
use exo_cloud::CloudError;
use std::path::PathBuf;
use std::sync::Arc;

mod common;

fn venv() -> Option<PathBuf> {
    let v = std::env::var_os("EXO_VENV")
        .map(PathBuf::from)
        .unwrap_or_else(|| PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../.venv"));
    if v.join("bin/python").exists() {
        Some(v)
    } else {
        eprintln!(
            "SKIPPED: no training venv at {} (run `make venv`)",
            v.display()
        );
        None
    }
}

/// One simulated wearer's labelled samples as the store hands them over.
fn wearer_batch(minutes: f64) -> RecordBatch {
    let recs = exo_sim::simulate_sessions("hipexo10", 100.0, 61, 0..1, minutes).unwrap();
    let r = &recs[0];
    let l = exo_schemas::layout("hipexo10").unwrap();
    let mut fields = vec![
        Field::new("session", DataType::Utf8, false),
        Field::new("t_s", DataType::Float64, false),
    ];
    let mut cols: Vec<ArrayRef> = vec![
        Arc::new(StringArray::from_iter_values(std::iter::repeat_n(
            "S01",
            r.len(),
        ))),
        Arc::new(Float64Array::from(r.t_s.clone())),
    ];
    for (i, ch) in l.channels.iter().enumerate() {
        fields.push(Field::new(&ch.name, DataType::Float32, false));
        cols.push(Arc::new(Float32Array::from(r.channels[i].clone())));
    }
    fields.push(Field::new("phase", DataType::Float32, false));
    cols.push(Arc::new(Float32Array::from(r.labels.phase.clone())));
    fields.push(Field::new("phase_rate", DataType::Float32, false));
    cols.push(Arc::new(Float32Array::from(r.labels.phase_rate.clone())));
    fields.push(Field::new("terrain", DataType::Utf8, false));
    cols.push(Arc::new(StringArray::from_iter_values(
        r.labels.terrain.iter().map(|t| t.code()),
    )));
    fields.push(Field::new("transition", DataType::Boolean, false));
    cols.push(Arc::new(BooleanArray::from(r.labels.transition.clone())));
    RecordBatch::try_new(Arc::new(Schema::new(fields)), cols).unwrap()
}

#[test]
fn a_fine_tune_job_runs_end_to_end_and_a_python_error_is_typed() {
    let Some(venv) = venv() else { return };
    let trainer = Trainer::start(Some(venv)).unwrap();
    let batch = wearer_batch(3.0);
    let anchor = tempfile::tempdir().unwrap();
    common::write_sim_dataset(anchor.path(), 21, 2..4, 1.0);
    let base = trainer
        .init_checkpoint(batch.clone(), "hipexo10", 100.0, "tiny", 100)
        .unwrap();
    let r = trainer
        .fine_tune(FineTuneRequest {
            base_checkpoint: base.clone(),
            samples: batch.clone(),
            layout: "hipexo10".into(),
            rate_hz: 100.0,
            seconds: 15.0,
            holdout: 0.25,
            model_id: "exo-7".into(),
            version: 2,
            parent_version: Some(1),
            threads: 1,
            adapt: "all".into(),
            label_gate: 0.0,
            wise: 1.0,
            reference_checkpoint: None,
            reference_version: None,
            anchor: Vec::new(),
        })
        .unwrap();
    assert!(r.onnx.len() > 10_000);
    assert_eq!(r.start, "init");
    assert!(r.reference.is_null() && r.anchor_before.is_null());
    assert_eq!(r.manifest.layout, "hipexo10");
    assert_eq!(
        (r.manifest.version, r.manifest.parent_version),
        (2, Some(1))
    );
    let before = r.before["phase_rmse_pct"].as_f64().unwrap();
    let after = r.after["phase_rmse_pct"].as_f64().unwrap();
    assert!(
        after < before,
        "fine-tuning did not improve: {before} → {after}"
    );
    assert!(!r.checkpoint.is_empty());

    // An input calibration only: the same export contract, the kind in the manifest's record.
    let c = trainer
        .fine_tune(FineTuneRequest {
            base_checkpoint: r.checkpoint.clone(),
            samples: batch.clone(),
            layout: "hipexo10".into(),
            rate_hz: 100.0,
            seconds: 3.0,
            holdout: 0.25,
            model_id: "exo-7".into(),
            version: 3,
            parent_version: Some(2),
            threads: 1,
            adapt: "input".into(),
            label_gate: 0.0,
            wise: 1.0,
            // The untrained start as the fleet base, and other wearers' walking as the anchor.
            reference_checkpoint: Some(base.clone()),
            reference_version: Some(1),
            anchor: vec![anchor.path().to_path_buf()],
        })
        .unwrap();
    assert_eq!(c.manifest.version, 3);
    // Whichever start won on the inner validation walking is the new model's parent.
    let parent = if c.start == "reference" { 1 } else { 2 };
    assert!(
        ["init", "reference"].contains(&c.start.as_str()),
        "{}",
        c.start
    );
    assert_eq!(c.manifest.parent_version, Some(parent));
    assert!(c.reference["phase_rmse_pct"].as_f64().unwrap().is_finite());
    for m in [&c.anchor_before, &c.anchor_after] {
        assert!(m["phase_rmse_pct"].as_f64().unwrap().is_finite(), "{m}");
        assert!(m["samples"].as_u64().unwrap() > 0, "{m}");
    }
    let record = serde_json::to_value(&c.manifest.training_data).unwrap();
    assert_eq!(record["finetune"]["adapt"], "input", "{record}");
    // An unknown kind is a typed Python error, not a crash.
    let bad = trainer.fine_tune(FineTuneRequest {
        base_checkpoint: r.checkpoint.clone(),
        samples: batch.clone(),
        layout: "hipexo10".into(),
        rate_hz: 100.0,
        seconds: 1.0,
        holdout: 0.25,
        model_id: "exo-7".into(),
        version: 4,
        parent_version: Some(3),
        threads: 1,
        adapt: "everything".into(),
        label_gate: 0.0,
        wise: 1.0,
        reference_checkpoint: None,
        reference_version: None,
        anchor: Vec::new(),
    });
    assert!(
        matches!(&bad, Err(CloudError::Python { kind, .. }) if kind == "ValueError"),
        "{bad:?}"
    );

    // Samples of another layout: the package raises; the error carries type and traceback.
    let e = trainer
        .init_checkpoint(batch.clone(), "paper21", 100.0, "tiny", 100)
        .unwrap_err();
    match &e {
        CloudError::Python {
            kind, traceback, ..
        } => {
            assert_eq!(kind, "DataError", "{e}");
            assert!(traceback.contains("exo_train"), "{traceback}");
        }
        other => panic!("expected a Python error, got {other}"),
    }
    // The Python thread is still serving.
    trainer
        .init_checkpoint(batch, "hipexo10", 100.0, "tiny", 100)
        .unwrap();
}
