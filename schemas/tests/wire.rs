//! Wire-format tests: round trips, golden bytes, and untrusted-bytes robustness.
//!
//! Golden files live in `tests/golden/`; regenerate them deliberately with
//! `EXO_UPDATE_GOLDEN=1 cargo test -p exo-schemas --test wire` after a format change (and bump
//! the message's schema version).

use ed25519_dalek::SigningKey;
use exo_schemas::messages::manifest::{Normalisation, TensorSpec};
use exo_schemas::messages::status::UpdateOutcome;
use exo_schemas::messages::template::TemplateBounds;
use exo_schemas::messages::JsonMessage;
use exo_schemas::signing::{self, sha256_hex};
use exo_schemas::*;
use proptest::prelude::*;
use proptest::strategy::ValueTree;
use std::collections::BTreeMap;
use std::path::PathBuf;

fn ids() -> impl Strategy<Value = String> {
    "[A-Za-z0-9_.-]{1,20}".prop_filter("reserved", |s| s != "." && s != ".." && s != "cloud")
}

fn imu_batch() -> impl Strategy<Value = ImuBatch> {
    (
        ids(),
        ids(),
        ids(),
        0..=exo_schemas::messages::imu::MAX_SEQ,
        prop_oneof![Just("paper21"), Just("hipexo10")],
        1usize..40,
        0.0f64..1e5,
    )
        .prop_flat_map(|(fleet, device, session, seq, lay, n, t0)| {
            let c = layout(lay).unwrap().n_channels();
            let rate = layout(lay).unwrap().sample_rate_hz;
            prop::collection::vec(
                prop_oneof![9 => -1000.0f32..1000.0, 1 => Just(f32::NAN)],
                n * c,
            )
            .prop_map(move |samples| ImuBatch {
                fleet: fleet.clone(),
                device: device.clone(),
                session: session.clone(),
                seq,
                sample_rate_hz: rate,
                layout: lay.to_string(),
                t_s: (0..n).map(|i| t0 + i as f64 / rate as f64).collect(),
                samples,
            })
        })
}

/// NaN-aware equality of two batches.
fn same_batch(a: &ImuBatch, b: &ImuBatch) -> bool {
    a.fleet == b.fleet
        && a.device == b.device
        && a.session == b.session
        && a.seq == b.seq
        && a.sample_rate_hz == b.sample_rate_hz
        && a.layout == b.layout
        && a.t_s == b.t_s
        && a.samples.len() == b.samples.len()
        && a.samples
            .iter()
            .zip(&b.samples)
            .all(|(x, y)| x.to_bits() == y.to_bits())
}

fn phase_estimate() -> impl Strategy<Value = PhaseEstimate> {
    (
        ids(),
        ids(),
        0.0f64..1e6,
        0.0f32..0.999,
        0.0f32..3.0,
        prop::option::of(prop::sample::select(Terrain::ALL.to_vec())),
        any::<u64>(),
        0u32..32,
    )
        .prop_map(
            |(device, session, t_s, phase, rate, terrain, mv, flags)| PhaseEstimate {
                fleet: "f1".into(),
                device,
                session,
                t_s,
                phase,
                phase_rate_hz: rate,
                phase_rate_pct_per_sample: rate,
                g: [phase.cos(), phase.sin(), rate],
                phase_other: (phase + 0.5) % 1.0,
                terrain,
                terrain_confidence: 0.5,
                model_version: mv,
                flags: PhaseFlags(flags),
            },
        )
}

fn gait_event() -> impl Strategy<Value = GaitEvent> {
    (
        ids(),
        0.0f64..1e6,
        any::<bool>(),
        any::<bool>(),
        0.0f32..5.0,
    )
        .prop_map(|(device, t_s, left, hs, stride_s)| GaitEvent {
            fleet: "f1".into(),
            device,
            session: "s1".into(),
            t_s,
            leg: if left { Leg::Left } else { Leg::Right },
            event: if hs {
                GaitEventKind::HeelStrike
            } else {
                GaitEventKind::ToeOff
            },
            stride_s,
            terrain: Some(Terrain::SD),
            model_version: 3,
        })
}

fn ack() -> impl Strategy<Value = Ack> {
    (ids(), ids(), ids(), any::<u64>()).prop_map(|(fleet, device, session, seq)| Ack {
        fleet,
        device,
        session,
        seq,
    })
}

fn status() -> impl Strategy<Value = DeviceStatus> {
    (ids(), 0.0f32..1e4, any::<u64>(), any::<bool>()).prop_map(|(device, p, misses, fb)| {
        DeviceStatus {
            fleet: "f1".into(),
            device,
            session: "s1".into(),
            t_s: 12.5,
            model_version: 7,
            template_versions: BTreeMap::from([("LW".into(), 2)]),
            tick_p50_us: p / 2.0,
            tick_p99_us: p,
            tick_max_us: p * 2.0,
            deadline_misses: misses,
            ticks: 1000,
            spool_depth: 3,
            spool_bytes: 4096,
            fallback: fb,
            fallback_s: 0.25,
            counters: BTreeMap::from([("invalid_samples".into(), 4)]),
            last_update: Some(UpdateOutcome {
                what: "model".into(),
                version: 7,
                accepted: true,
                reason: "ok".into(),
            }),
            planned_vs_measured: BTreeMap::new(),
        }
    })
}

fn manifest(onnx: &[u8]) -> ModelManifest {
    ModelManifest {
        id: "base-paper21".into(),
        version: 3,
        parent_version: Some(2),
        architecture: "tctst/edge".into(),
        layout: "paper21".into(),
        sample_rate_hz: 100.0,
        window: 200,
        inputs: vec![TensorSpec {
            name: "imu".into(),
            shape: vec![1, 21, 200],
            dtype: "float32".into(),
        }],
        outputs: vec![
            TensorSpec {
                name: "g".into(),
                shape: vec![1, 3],
                dtype: "float32".into(),
            },
            TensorSpec {
                name: "terrain".into(),
                shape: vec![1, 6],
                dtype: "float32".into(),
            },
        ],
        phase_rate_unit: "pct_per_sample".into(),
        terrain_classes: Terrain::ALL.to_vec(),
        normalisation: Normalisation {
            mode: "baked".into(),
            fitted_on: vec!["S01".into(), "S02".into()],
            mean: vec![0.25; 21],
            std: vec![1.5; 21],
        },
        onnx_sha256: sha256_hex(onnx),
        training_data: BTreeMap::from([("windows".into(), serde_json::json!(12345))]),
        metrics: BTreeMap::from([("val_phase_rmse_pct".into(), 3.125)]),
        created_at: "2026-12-12T00:00:00Z".into(),
        key_id: String::new(),
        signature: None,
    }
}

fn template() -> TrajectoryTemplate {
    let n = 100;
    let angles: Vec<f64> = (0..n)
        .map(|k| 20.0 * (2.0 * std::f64::consts::PI * k as f64 / n as f64).cos() + 5.0)
        .collect();
    TrajectoryTemplate {
        id: "tpl-exo-001-LW-thigh_l".into(),
        version: 4,
        user: "exo-001".into(),
        terrain: Terrain::LW,
        joint: "thigh_l".into(),
        angles_deg: angles,
        basis: "fourier".into(),
        coefficients: vec![5.0, 20.0, 0.0],
        bounds: TemplateBounds {
            min_deg: -30.0,
            max_deg: 60.0,
            max_vel_deg_s: 400.0,
            nominal_stride_s: 1.1,
        },
        provenance: BTreeMap::from([("strides".into(), serde_json::json!(120))]),
        key_id: String::new(),
        signature: None,
    }
}

fn key() -> SigningKey {
    SigningKey::from_bytes(&[7u8; 32])
}

/// Compares `bytes` with a committed golden file (or rewrites it on request).
fn check_golden(name: &str, bytes: &[u8]) {
    let path = PathBuf::from(env!("CARGO_MANIFEST_DIR"))
        .join("tests/golden")
        .join(name);
    if std::env::var_os("EXO_UPDATE_GOLDEN").is_some() {
        std::fs::write(&path, bytes).unwrap();
        return;
    }
    let want = std::fs::read(&path).unwrap_or_else(|e| {
        panic!(
            "{}: {e}; run with EXO_UPDATE_GOLDEN=1 to create it",
            path.display()
        )
    });
    assert!(
        want == bytes,
        "{name}: encoding changed ({} bytes now, {} golden). If deliberate, bump the schema \
         version and regenerate with EXO_UPDATE_GOLDEN=1",
        bytes.len(),
        want.len()
    );
}

fn golden_batch() -> ImuBatch {
    let c = 21;
    ImuBatch {
        fleet: "clinic-a".into(),
        device: "exo-001".into(),
        session: "2026-12-12T10-00-00".into(),
        seq: 42,
        sample_rate_hz: 100.0,
        layout: "paper21".into(),
        t_s: (0..10).map(|i| 4.2 + i as f64 * 0.01).collect(),
        samples: (0..10 * c).map(|k| k as f32 * 0.5 - 50.0).collect(),
    }
}

#[test]
fn golden_bytes() {
    check_golden("imu_batch.arrows", &golden_batch().encode().unwrap());
    let pe = PhaseEstimate {
        fleet: "clinic-a".into(),
        device: "exo-001".into(),
        session: "s1".into(),
        t_s: 4.25,
        phase: 0.375,
        phase_rate_hz: 0.9,
        phase_rate_pct_per_sample: 0.9,
        g: [-0.70710677, 0.70710677, 0.9],
        phase_other: 0.875,
        terrain: Some(Terrain::SLA),
        terrain_confidence: 0.75,
        model_version: 3,
        flags: PhaseFlags(PhaseFlags::FALLBACK),
    };
    check_golden("phase_estimate.json", &pe.encode().unwrap());
    let ev = GaitEvent {
        fleet: "clinic-a".into(),
        device: "exo-001".into(),
        session: "s1".into(),
        t_s: 5.0,
        leg: Leg::Left,
        event: GaitEventKind::HeelStrike,
        stride_s: 1.125,
        terrain: Some(Terrain::LW),
        model_version: 3,
    };
    check_golden("gait_event.json", &ev.encode().unwrap());
    let a = Ack {
        fleet: "clinic-a".into(),
        device: "exo-001".into(),
        session: "s1".into(),
        seq: 41,
    };
    check_golden("ack.json", &a.encode().unwrap());
    let onnx = b"not really onnx, only hashed".to_vec();
    let mut m = manifest(&onnx);
    signing::sign_manifest(&key(), &mut m).unwrap();
    check_golden("model_manifest.json", &m.encode().unwrap());
    check_golden(
        "model_update.bin",
        &ModelUpdate { manifest: m, onnx }.encode().unwrap(),
    );
    let mut t = template();
    signing::sign_template(&key(), &mut t).unwrap();
    check_golden("trajectory_template.json", &t.encode().unwrap());
    let jt = JointTarget {
        fleet: "clinic-a".into(),
        device: "exo-001".into(),
        session: "s1".into(),
        t_s: 4.26,
        phase_next: 0.385,
        joints: ["hip_l".into(), "hip_r".into()],
        target_deg: [Some(21.5), None],
        terrain: Some(Terrain::LW),
        template_versions: [2, 0],
        stride_predictor_version: 0,
        flags: PhaseFlags(0),
    };
    check_golden("joint_target.json", &jt.encode().unwrap());
    let ds = DeviceStatus {
        fleet: "clinic-a".into(),
        device: "exo-001".into(),
        session: "s1".into(),
        t_s: 600.5,
        model_version: 5,
        template_versions: BTreeMap::from([
            ("LW/hip_l".to_string(), 2),
            ("LW/hip_r".to_string(), 1),
        ]),
        tick_p50_us: 412.5,
        tick_p99_us: 655.0,
        tick_max_us: 1210.25,
        deadline_misses: 0,
        ticks: 60_050,
        spool_depth: 3,
        spool_bytes: 12_288,
        fallback: false,
        fallback_s: 2.0,
        counters: BTreeMap::from([
            ("invalid_samples".to_string(), 4),
            ("updates_rejected".to_string(), 1),
        ]),
        last_update: Some(UpdateOutcome {
            what: "model".into(),
            version: 5,
            accepted: true,
            reason: "ok".into(),
        }),
        planned_vs_measured: BTreeMap::new(),
    };
    check_golden("device_status.json", &ds.encode().unwrap());
}

fn roundtrip_json<T: JsonMessage + PartialEq + std::fmt::Debug>(m: &T) {
    let bytes = m.encode().unwrap();
    let back = T::decode(&bytes).unwrap();
    assert_eq!(&back, m);
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 64, .. ProptestConfig::default() })]

    #[test]
    fn imu_batch_roundtrip(b in imu_batch()) {
        let bytes = b.encode().unwrap();
        let back = ImuBatch::decode(&bytes).unwrap();
        prop_assert!(same_batch(&b, &back));
    }

    #[test]
    fn phase_estimate_roundtrip(m in phase_estimate()) { roundtrip_json(&m) }

    #[test]
    fn gait_event_roundtrip(m in gait_event()) { roundtrip_json(&m) }

    #[test]
    fn ack_roundtrip(m in ack()) { roundtrip_json(&m) }

    #[test]
    fn status_roundtrip(m in status()) { roundtrip_json(&m) }

    #[test]
    fn manifest_and_update_roundtrip(onnx in prop::collection::vec(any::<u8>(), 1..512), v in any::<u64>()) {
        let mut m = manifest(&onnx);
        m.version = v;
        signing::sign_manifest(&key(), &mut m).unwrap();
        roundtrip_json(&m);
        let u = ModelUpdate { manifest: m, onnx };
        let back = ModelUpdate::decode(&u.encode().unwrap()).unwrap();
        signing::verify_manifest(&key().verifying_key(), &back.manifest).unwrap();
        prop_assert_eq!(back, u);
    }

    #[test]
    fn template_roundtrip(shift in -5.0f64..5.0, v in any::<u64>()) {
        let mut t = template();
        t.version = v;
        for a in &mut t.angles_deg { *a += shift; }
        signing::sign_template(&key(), &mut t).unwrap();
        roundtrip_json(&t);
    }

    /// Random bytes never panic any decoder and are always refused.
    #[test]
    fn random_bytes_are_refused(bytes in prop::collection::vec(any::<u8>(), 0..2048)) {
        decode_all_refuse(&bytes);
    }

    /// Valid encodings with bytes flipped, inserted, removed or cut never panic a decoder.
    #[test]
    fn mutated_encodings_never_panic(
        which in 0usize..6,
        muts in prop::collection::vec((any::<prop::sample::Index>(), any::<u8>(), 0u8..4), 1..8),
    ) {
        let onnx = b"onnx".to_vec();
        let mut m = manifest(&onnx);
        signing::sign_manifest(&key(), &mut m).unwrap();
        let mut bytes = match which {
            0 => golden_batch().encode().unwrap(),
            1 => ModelUpdate { manifest: m, onnx }.encode().unwrap(),
            2 => template().encode().unwrap(),
            3 => Ack { fleet: "f".into(), device: "d".into(), session: "s".into(), seq: 1 }.encode().unwrap(),
            4 => golden_batch().encode().unwrap()[..300].to_vec(),
            _ => status().new_tree(&mut proptest::test_runner::TestRunner::deterministic()).unwrap().current().encode().unwrap(),
        };
        for (idx, byte, op) in muts {
            if bytes.is_empty() { break; }
            let i = idx.index(bytes.len());
            match op {
                0 => bytes[i] ^= byte | 1,
                1 => bytes.insert(i, byte),
                2 => { bytes.remove(i); }
                _ => bytes.truncate(i),
            }
        }
        // Must not panic; whatever decodes must also re-validate.
        decode_all_any(&bytes);
    }
}

fn decode_all_any(bytes: &[u8]) {
    if let Ok(b) = ImuBatch::decode(bytes) {
        b.validate().unwrap();
    }
    let _ = PhaseEstimate::decode(bytes);
    let _ = GaitEvent::decode(bytes);
    let _ = Ack::decode(bytes);
    let _ = DeviceStatus::decode(bytes);
    let _ = ModelManifest::decode(bytes);
    let _ = TrajectoryTemplate::decode(bytes);
    if let Ok(u) = ModelUpdate::decode(bytes) {
        assert_eq!(sha256_hex(&u.onnx), u.manifest.onnx_sha256);
    }
}

fn decode_all_refuse(bytes: &[u8]) {
    assert!(ImuBatch::decode(bytes).is_err());
    assert!(PhaseEstimate::decode(bytes).is_err());
    assert!(GaitEvent::decode(bytes).is_err());
    assert!(Ack::decode(bytes).is_err());
    assert!(DeviceStatus::decode(bytes).is_err());
    assert!(ModelManifest::decode(bytes).is_err());
    assert!(TrajectoryTemplate::decode(bytes).is_err());
    assert!(ModelUpdate::decode(bytes).is_err());
}

// ---- typed errors on specific faults -------------------------------------------------------

#[test]
fn imu_batch_faults_are_typed() {
    let ok = golden_batch();
    let mut b = ok.clone();
    b.samples.pop();
    assert!(matches!(
        b.encode(),
        Err(SchemaError::ChannelMismatch { .. })
    ));
    let mut b = ok.clone();
    b.t_s[3] = b.t_s[2];
    assert!(matches!(
        b.encode(),
        Err(SchemaError::NonMonotonic { index: 3, .. })
    ));
    let mut b = ok.clone();
    b.t_s[1] = f64::NAN;
    assert!(matches!(
        b.encode(),
        Err(SchemaError::NonFinite { field: "t_s", .. })
    ));
    let mut b = ok.clone();
    b.samples[5] = f32::INFINITY;
    assert!(matches!(
        b.encode(),
        Err(SchemaError::NonFinite {
            field: "samples",
            index: 5
        })
    ));
    let mut b = ok.clone();
    b.layout = "paper99".into();
    assert!(matches!(b.encode(), Err(SchemaError::UnknownLayout(_))));
    let mut b = ok.clone();
    b.device = "exo/*".into();
    assert!(matches!(b.encode(), Err(SchemaError::BadId { .. })));
    let big = vec![0u8; messages::imu::MAX_IMU_BATCH_BYTES + 1];
    assert!(matches!(
        ImuBatch::decode(&big),
        Err(SchemaError::Oversized { .. })
    ));
    let bytes = ok.encode().unwrap();
    assert!(ImuBatch::decode(&bytes[..bytes.len() / 2]).is_err());
}

/// An Arrow stream whose columns do not match the layout is refused with the channel named.
#[test]
fn imu_batch_with_foreign_columns_is_refused() {
    use arrow_array::{ArrayRef, Float32Array, Float64Array, RecordBatch};
    use arrow_schema::{DataType, Field, Schema};
    use std::sync::Arc;
    let meta: std::collections::HashMap<String, String> = [
        ("exo.kind", "ImuBatch"),
        ("exo.v", "1"),
        ("exo.fleet", "f"),
        ("exo.device", "d"),
        ("exo.session", "s"),
        ("exo.seq", "0"),
        ("exo.sample_rate_hz", "200"),
        ("exo.layout", "hipexo10"),
    ]
    .into_iter()
    .map(|(k, v)| (k.to_string(), v.to_string()))
    .collect();
    let mut fields = vec![Field::new("t_s", DataType::Float64, false)];
    let mut cols: Vec<ArrayRef> = vec![Arc::new(Float64Array::from(vec![0.0]))];
    for name in layout("hipexo10").unwrap().names() {
        let name = if name == "pelvis_acc_y" {
            "pelvis_acc_Y"
        } else {
            name
        };
        fields.push(Field::new(name, DataType::Float32, false));
        cols.push(Arc::new(Float32Array::from(vec![1.0])));
    }
    let schema = Arc::new(Schema::new_with_metadata(fields, meta));
    let batch = RecordBatch::try_new(schema.clone(), cols).unwrap();
    let mut out = Vec::new();
    let mut w = arrow_ipc::writer::StreamWriter::try_new(&mut out, &schema).unwrap();
    w.write(&batch).unwrap();
    w.finish().unwrap();
    drop(w);
    match ImuBatch::decode(&out) {
        Err(SchemaError::ChannelName {
            index: 9, found, ..
        }) => assert_eq!(found, "pelvis_acc_Y"),
        other => panic!("expected ChannelName, got {other:?}"),
    }
}

#[test]
fn json_faults_are_typed() {
    let a = Ack {
        fleet: "f".into(),
        device: "d".into(),
        session: "s".into(),
        seq: 1,
    };
    let text = String::from_utf8(a.encode().unwrap()).unwrap();
    let v2 = text.replace("\"v\":1", "\"v\":2");
    assert!(matches!(
        Ack::decode(v2.as_bytes()),
        Err(SchemaError::UnknownVersion { found: 2, .. })
    ));
    assert!(matches!(
        GaitEvent::decode(text.as_bytes()),
        Err(SchemaError::WrongKind { .. })
    ));
    assert!(matches!(
        Ack::decode(&text.as_bytes()[..10]),
        Err(SchemaError::Json(_))
    ));
    let huge = format!(
        "{{\"kind\":\"Ack\",\"v\":1,\"pad\":\"{}\"}}",
        "x".repeat(2000)
    );
    assert!(matches!(
        Ack::decode(huge.as_bytes()),
        Err(SchemaError::Oversized { .. })
    ));
    let nan_phase = r#"{"kind":"PhaseEstimate","v":1,"fleet":"f","device":"d","session":"s","t_s":1.0,"phase":1.5,"phase_rate_hz":1.0,"phase_rate_pct_per_sample":1.0,"g":[1,0,1],"phase_other":0.5,"terrain":null,"terrain_confidence":0.0,"model_version":1,"flags":0}"#;
    assert!(matches!(
        PhaseEstimate::decode(nan_phase.as_bytes()),
        Err(SchemaError::Invalid { field: "phase", .. })
    ));
}

/// The JSON envelope is strict: unknown fields, deep nesting and repeated fields are refused,
/// whatever the struct would have skipped.
#[test]
fn json_decoding_is_strict() {
    let a = Ack {
        fleet: "f".into(),
        device: "d".into(),
        session: "s".into(),
        seq: 1,
    };
    let text = String::from_utf8(a.encode().unwrap()).unwrap();
    assert_eq!(Ack::decode(text.as_bytes()).unwrap(), a);
    let with = |extra: &str| text.replacen('{', &format!("{{{extra},"), 1);
    for (what, bytes) in [
        ("an unknown field", with(r#""x":1"#)),
        ("a repeated field", with(r#""seq":2"#)),
        (
            "a nested unknown field",
            with(&format!("\"x\":{}1{}", "[".repeat(20), "]".repeat(20))),
        ),
    ] {
        match Ack::decode(bytes.as_bytes()) {
            Err(SchemaError::Invalid { .. }) | Err(SchemaError::Json(_)) => {}
            other => panic!("{what}: expected a refusal, got {other:?}"),
        }
    }
    // 20,000 levels under an unknown field, inside the size cap of a heartbeat.
    let st = status()
        .new_tree(&mut proptest::test_runner::TestRunner::deterministic())
        .unwrap()
        .current();
    let t = String::from_utf8(st.encode().unwrap()).unwrap();
    let deep = t.replacen(
        '{',
        &format!("{{\"pad\":{}{},", "[".repeat(20_000), "]".repeat(20_000)),
        1,
    );
    assert!(deep.len() <= DeviceStatus::MAX_BYTES);
    assert!(DeviceStatus::decode(deep.as_bytes()).is_err());
    // Nested within the recursion limit but past MAX_JSON_DEPTH, in a known free-form field.
    let m = manifest(b"onnx");
    let mt = String::from_utf8(m.encode().unwrap()).unwrap();
    let nested = mt.replacen(
        "\"training_data\":{",
        &format!(
            "\"training_data\":{{\"deep\":{}1{},",
            "[".repeat(40),
            "]".repeat(40)
        ),
        1,
    );
    assert_ne!(nested, mt);
    match ModelManifest::decode(nested.as_bytes()) {
        Err(SchemaError::Invalid { reason, .. }) => assert!(reason.contains("nested"), "{reason}"),
        other => panic!("expected a nesting refusal, got {other:?}"),
    }
    // An unknown field inside a nested struct of a heartbeat.
    let mut st2 = st.clone();
    st2.last_update = Some(exo_schemas::messages::status::UpdateOutcome {
        what: "model".into(),
        version: 2,
        accepted: true,
        reason: "ok".into(),
    });
    let t2 = String::from_utf8(st2.encode().unwrap()).unwrap();
    assert!(DeviceStatus::decode(t2.as_bytes()).is_ok());
    let t2x = t2.replace("\"what\":\"model\"", "\"what\":\"model\",\"evil\":true");
    assert_ne!(t2x, t2);
    assert!(DeviceStatus::decode(t2x.as_bytes()).is_err());
}

/// The Arrow header fields are canonical, and the IPC framing is checked before decoding:
/// metadata version 5, one schema, one record batch, the end-of-stream marker, nothing else.
#[test]
fn imu_batch_decoding_is_strict() {
    use arrow_ipc::writer::{IpcWriteOptions, StreamWriter};
    let b = golden_batch();
    let good = b.encode().unwrap();
    assert!(ImuBatch::decode(&good).is_ok());
    // The same batch through a writer with other options or metadata.
    let write = |opts: IpcWriteOptions, meta: &[(&str, &str)]| {
        let mut bytes = Vec::new();
        let mut fields = vec![arrow_schema::Field::new(
            "t_s",
            arrow_schema::DataType::Float64,
            false,
        )];
        let l = layout(&b.layout).unwrap();
        let mut cols: Vec<arrow_array::ArrayRef> = vec![std::sync::Arc::new(
            arrow_array::Float64Array::from(b.t_s.clone()),
        )];
        let c = l.n_channels();
        for (j, ch) in l.channels.iter().enumerate() {
            fields.push(arrow_schema::Field::new(
                &ch.name,
                arrow_schema::DataType::Float32,
                false,
            ));
            let col: Vec<f32> = (0..b.n_samples()).map(|i| b.samples[i * c + j]).collect();
            cols.push(std::sync::Arc::new(arrow_array::Float32Array::from(col)));
        }
        let mut md: std::collections::HashMap<String, String> = [
            ("exo.kind", "ImuBatch".to_string()),
            ("exo.v", "1".into()),
            ("exo.fleet", b.fleet.clone()),
            ("exo.device", b.device.clone()),
            ("exo.session", b.session.clone()),
            ("exo.seq", b.seq.to_string()),
            ("exo.sample_rate_hz", b.sample_rate_hz.to_string()),
            ("exo.layout", b.layout.clone()),
        ]
        .into_iter()
        .map(|(k, v)| (k.to_string(), v))
        .collect();
        for (k, v) in meta {
            md.insert(k.to_string(), v.to_string());
        }
        let schema = std::sync::Arc::new(arrow_schema::Schema::new_with_metadata(fields, md));
        let batch = arrow_array::RecordBatch::try_new(schema.clone(), cols).unwrap();
        let mut w = StreamWriter::try_new_with_options(&mut bytes, &schema, opts).unwrap();
        w.write(&batch).unwrap();
        w.finish().unwrap();
        drop(w);
        bytes
    };
    let v5 = IpcWriteOptions::default();
    assert_eq!(ImuBatch::decode(&write(v5.clone(), &[])).unwrap(), b);
    for (field, value) in [
        ("exo.seq", "+41"),
        ("exo.seq", "041"),
        ("exo.seq", " 41"),
        ("exo.seq", "9007199254740992"),
        ("exo.v", "+1"),
        ("exo.v", "01"),
        ("exo.sample_rate_hz", "+100"),
        ("exo.sample_rate_hz", "1e2"),
        ("exo.sample_rate_hz", "inf"),
    ] {
        let r = ImuBatch::decode(&write(v5.clone(), &[(field, value)]));
        assert!(r.is_err(), "{field} = {value:?} was accepted");
    }
    let v4 = IpcWriteOptions::try_new(8, false, arrow_ipc::MetadataVersion::V4).unwrap();
    match ImuBatch::decode(&write(v4, &[])) {
        Err(SchemaError::Arrow(r)) => assert!(r.contains("metadata version"), "{r}"),
        other => panic!("a V4 stream: {other:?}"),
    }
    let legacy = IpcWriteOptions::try_new(8, true, arrow_ipc::MetadataVersion::V4).unwrap();
    assert!(
        ImuBatch::decode(&write(legacy, &[])).is_err(),
        "legacy framing"
    );
    // A message of header type NONE between the schema and the batch.
    let mut fb = flatbuffers::FlatBufferBuilder::new();
    let mut mb = arrow_ipc::MessageBuilder::new(&mut fb);
    mb.add_version(arrow_ipc::MetadataVersion::V5);
    mb.add_header_type(arrow_ipc::MessageHeader::NONE);
    mb.add_bodyLength(0);
    let root = mb.finish();
    fb.finish(root, None);
    let mut none_msg = fb.finished_data().to_vec();
    while !none_msg.len().is_multiple_of(8) {
        none_msg.push(0);
    }
    let schema_len = 8 + u32::from_le_bytes(good[4..8].try_into().unwrap()) as usize;
    let mut spliced = good[..schema_len].to_vec();
    spliced.extend_from_slice(&0xFFFF_FFFFu32.to_le_bytes());
    spliced.extend_from_slice(&(none_msg.len() as u32).to_le_bytes());
    spliced.extend_from_slice(&none_msg);
    spliced.extend_from_slice(&good[schema_len..]);
    match ImuBatch::decode(&spliced) {
        Err(SchemaError::Arrow(r)) => assert!(r.contains("header type"), "{r}"),
        other => panic!("a NONE message: {other:?}"),
    }
    // Bytes after the end-of-stream marker.
    let mut trailing = good.clone();
    trailing.extend_from_slice(&[0u8; 8]);
    assert!(ImuBatch::decode(&trailing).is_err());
    // A seq past MAX_SEQ does not encode either.
    let mut far = b.clone();
    far.seq = exo_schemas::messages::imu::MAX_SEQ + 1;
    assert!(far.encode().is_err());
}

#[test]
fn forged_and_tampered_signatures_are_refused() {
    let onnx = b"model bytes".to_vec();
    let mut m = manifest(&onnx);
    signing::sign_manifest(&key(), &mut m).unwrap();
    let pinned = key().verifying_key();
    signing::verify_manifest(&pinned, &m).unwrap();
    // Another key.
    let mut forged = m.clone();
    signing::sign_manifest(&SigningKey::from_bytes(&[9u8; 32]), &mut forged).unwrap();
    assert!(matches!(
        signing::verify_manifest(&pinned, &forged),
        Err(SchemaError::BadSignature(_))
    ));
    // Tampered field after signing.
    let mut tampered = m.clone();
    tampered.window = 100;
    assert!(signing::verify_manifest(&pinned, &tampered).is_err());
    // Unsigned.
    let mut unsigned = m.clone();
    unsigned.signature = None;
    assert!(signing::verify_manifest(&pinned, &unsigned).is_err());
    // ONNX bytes swapped under a valid manifest.
    let mut frame = ModelUpdate { manifest: m, onnx }.encode().unwrap();
    *frame.last_mut().unwrap() ^= 1;
    assert!(matches!(
        ModelUpdate::decode(&frame),
        Err(SchemaError::DigestMismatch { .. })
    ));
    // Templates.
    let mut t = template();
    signing::sign_template(&key(), &mut t).unwrap();
    signing::verify_template(&pinned, &t).unwrap();
    t.angles_deg[0] += 1.0;
    assert!(signing::verify_template(&pinned, &t).is_err());
}

#[test]
fn template_bounds_are_enforced() {
    let mut t = template();
    t.angles_deg[10] = 70.0;
    assert!(matches!(
        t.encode(),
        Err(SchemaError::Invalid {
            field: "angles_deg",
            ..
        })
    ));
    let mut t = template();
    t.bounds.max_vel_deg_s = 10.0;
    assert!(t.encode().is_err());
    let t = template();
    assert!((t.angle_at(0.0) - 25.0).abs() < 1e-9);
    assert!((t.angle_at(1.0) - 25.0).abs() < 1e-9);
}

#[test]
fn manifest_contract_is_checked() {
    let mut m = manifest(b"x");
    m.inputs[0].shape = vec![1, 10, 200];
    assert!(matches!(
        m.encode(),
        Err(SchemaError::Invalid {
            field: "inputs",
            ..
        })
    ));
    let mut m = manifest(b"x");
    m.layout = "weird".into();
    assert!(matches!(m.encode(), Err(SchemaError::UnknownLayout(_))));
    let mut m = manifest(b"x");
    m.normalisation.std.pop();
    assert!(matches!(
        m.encode(),
        Err(SchemaError::ChannelMismatch { .. })
    ));
    let mut m = manifest(b"x");
    m.metrics.insert("x".into(), f64::NAN);
    assert!(m.encode().is_err());
}

/// Writes a batch for the Python decoding test when asked (`EXO_WRITE_IMU_SAMPLE=path`).
#[test]
fn write_sample_for_python() {
    if let Some(p) = std::env::var_os("EXO_WRITE_IMU_SAMPLE") {
        std::fs::write(p, golden_batch().encode().unwrap()).unwrap();
    }
}
