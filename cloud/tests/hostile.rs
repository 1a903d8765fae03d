//! Hostile and buggy input at the store: batches that pass the wire checks but not their
//! session's (another layout or rate, absurd seqs), a WAL segment that holds such a batch,
//! several layouts in one store, and the black-box run on the real `exo-cloud serve` process:
//! hostile messages of every kind with an honest device streaming beside them, then a clean
//! SIGINT stop and a restart.

use arrow::array::{ArrayRef, Float32Array, Float64Array, RecordBatch};
use arrow::datatypes::{DataType as ArrowType, Field, Schema};
use exo_cloud::analytics::Tables;
use exo_cloud::ingest::{Accepted, Counters, Incoming, IngestConfig, Ingestor};
use exo_cloud::store::Store;
use exo_cloud::wal::{self, RecordKind, SegmentWriter};
use exo_schemas::keys::{device_key, Stream};
use exo_schemas::messages::imu::MAX_SEQ;
use exo_schemas::{layout, ImuBatch};
use polars::prelude::DataType;
use std::collections::{BTreeMap, HashMap};
use std::path::Path;
use std::sync::atomic::Ordering;
use std::sync::Arc;
use std::time::{Duration, Instant};
use zenoh::Wait;

mod common;
use common::{ack_watch, free_port, peer};

const N: usize = 10;

/// A batch of `N` samples of `lay` at `rate` Hz, starting at `t0` s.
fn batch_of(lay: &str, rate: f32, device: &str, session: &str, seq: u64, t0: f64) -> ImuBatch {
    let c = layout(lay).unwrap().n_channels();
    ImuBatch {
        fleet: "f1".into(),
        device: device.into(),
        session: session.into(),
        seq,
        sample_rate_hz: rate,
        layout: lay.into(),
        t_s: (0..N).map(|i| t0 + i as f64 / rate as f64).collect(),
        samples: (0..N * c).map(|k| (k % 89) as f32 * 0.01).collect(),
    }
}

/// The honest device's batches: hipexo10 at 100 Hz, time following the seq.
fn batch(device: &str, session: &str, seq: u64) -> ImuBatch {
    batch_of("hipexo10", 100.0, device, session, seq, seq as f64 * 0.1)
}

fn incoming(b: ImuBatch) -> Incoming {
    let bytes = b.encode().unwrap();
    Incoming::Imu(Box::new(b), bytes)
}

/// (device, session, seq) → stored samples, read back from the `samples` table with SQL.
fn stored(root: &Path) -> BTreeMap<(String, String, u64), u64> {
    let df = Tables::open(root)
        .unwrap()
        .sql(
            "SELECT device, session, seq, COUNT(*) AS n FROM samples GROUP BY device, session, seq",
        )
        .unwrap();
    let d = df.column("device").unwrap().str().unwrap().clone();
    let s = df.column("session").unwrap().str().unwrap().clone();
    let q = df.column("seq").unwrap().u64().unwrap().clone();
    let n = df.column("n").unwrap().cast(&DataType::UInt64).unwrap();
    let n = n.u64().unwrap();
    (0..df.height())
        .map(|i| {
            let key = (
                d.get(i).unwrap().to_string(),
                s.get(i).unwrap().to_string(),
                q.get(i).unwrap(),
            );
            (key, n.get(i).unwrap())
        })
        .collect()
}

#[test]
fn a_batch_that_does_not_fit_its_session_or_is_absurdly_far_ahead_is_refused() {
    let dir = tempfile::tempdir().unwrap();
    let store = Store::open(dir.path()).unwrap();
    let counters = Arc::new(Counters::default());
    let mut ing = Ingestor::open(store.clone(), IngestConfig::default(), counters.clone()).unwrap();
    // The layout switch of the black-box finding: paper21 at seq 5, then hipexo10 at seq 0.
    let p21 = batch_of("paper21", 100.0, "x1", "s1", 5, 0.5);
    assert_eq!(ing.accept(incoming(p21), 1).unwrap(), Accepted::Stored);
    let h10 = batch_of("hipexo10", 100.0, "x1", "s1", 0, 0.0);
    assert_eq!(ing.accept(incoming(h10), 1).unwrap(), Accepted::Refused);
    // The other order, and a change of rate alone.
    ing.accept(incoming(batch("x2", "s1", 0)), 1).unwrap();
    let p21 = batch_of("paper21", 100.0, "x2", "s1", 1, 0.1);
    assert_eq!(ing.accept(incoming(p21), 1).unwrap(), Accepted::Refused);
    let fast = batch_of("hipexo10", 200.0, "x2", "s1", 2, 0.2);
    assert_eq!(ing.accept(incoming(fast), 1).unwrap(), Accepted::Refused);
    assert_eq!(counters.session_mismatch.load(Ordering::Relaxed), 3);
    // Absurd seqs: refused, and a new session they would have opened leaves no trace.
    for seq in [1_000_000_000_000, MAX_SEQ] {
        let far = batch_of("hipexo10", 100.0, "x3", "s1", seq, 0.0);
        assert_eq!(ing.accept(incoming(far), 1).unwrap(), Accepted::Refused);
    }
    assert_eq!(counters.seq_ahead.load(Ordering::Relaxed), 2);
    assert!(!ing
        .sessions()
        .contains_key(&("f1".into(), "x3".into(), "s1".into())));
    let acks = ing.commit().unwrap();
    let acked: Vec<(&str, u64)> = acks.iter().map(|a| (a.device.as_str(), a.seq)).collect();
    assert_eq!(acked, vec![("x2", 0)], "nothing refused is acknowledged");
    ing.close().unwrap();
    let got = stored(dir.path());
    let keys: Vec<_> = got.keys().cloned().collect();
    assert_eq!(
        keys,
        vec![
            ("x1".to_string(), "s1".to_string(), 5),
            ("x2".to_string(), "s1".to_string(), 0)
        ]
    );
    // Each layout's own table holds its channels.
    let t = Tables::open(dir.path()).unwrap();
    assert!(t.names().contains(&"samples_paper21".to_string()));
    assert!(t.names().contains(&"samples_hipexo10".to_string()));
    let df = t
        .sql("SELECT COUNT(hip_l_pos_rad) AS hip, COUNT(*) AS n FROM samples")
        .unwrap();
    let col = |c: &str| {
        df.column(c)
            .unwrap()
            .cast(&DataType::UInt64)
            .unwrap()
            .u64()
            .unwrap()
            .get(0)
            .unwrap()
    };
    assert_eq!(col("n"), 2 * N as u64);
    assert_eq!(
        col("hip"),
        N as u64,
        "a channel one layout lacks is null there"
    );
}

/// A seq near the top of its range with no limit ahead: giving the gap below it up is one
/// merge of ranges, so the writer answers at once instead of looping over 2^53 seqs.
#[test]
fn the_widest_gap_is_given_up_without_a_loop_over_its_seqs() {
    let dir = tempfile::tempdir().unwrap();
    let store = Store::open(dir.path()).unwrap();
    let counters = Arc::new(Counters::default());
    let cfg = IngestConfig {
        gap_timeout_s: 0.05,
        max_seq_ahead: u64::MAX,
        ..Default::default()
    };
    let mut ing = Ingestor::open(store, cfg, counters.clone()).unwrap();
    let far = || batch_of("hipexo10", 100.0, "x4", "s1", MAX_SEQ, 1.0);
    assert_eq!(ing.accept(incoming(far()), 1).unwrap(), Accepted::Stored);
    assert!(ing.commit().unwrap().is_empty(), "nothing from 0 yet");
    std::thread::sleep(Duration::from_millis(100));
    assert_eq!(ing.accept(incoming(far()), 2).unwrap(), Accepted::Duplicate);
    let acks = ing.commit().unwrap();
    assert_eq!(acks.len(), 1);
    assert_eq!(acks[0].seq, MAX_SEQ);
    assert_eq!(counters.gaps_skipped.load(Ordering::Relaxed), MAX_SEQ);
    // Every later ack rebuilds the covered set from ranges, not seqs.
    for _ in 0..1000 {
        ing.accept(incoming(far()), 3).unwrap();
        assert_eq!(ing.commit().unwrap()[0].seq, MAX_SEQ);
    }
    ing.close().unwrap();
}

/// A stray batch far ahead of a device that is streaming: the gap below it is being filled,
/// so it is never given up on and no ack runs ahead of what the device sent; once the device
/// stops, the gap times out as before.
#[test]
fn a_gap_that_is_being_filled_is_never_given_up() {
    let dir = tempfile::tempdir().unwrap();
    let store = Store::open(dir.path()).unwrap();
    let counters = Arc::new(Counters::default());
    let cfg = IngestConfig {
        gap_timeout_s: 0.2,
        ..Default::default()
    };
    let mut ing = Ingestor::open(store, cfg, counters.clone()).unwrap();
    ing.accept(incoming(batch("h1", "s1", 50)), 1).unwrap();
    let start = Instant::now();
    let mut seq = 0;
    while start.elapsed() < Duration::from_millis(800) {
        ing.accept(incoming(batch("h1", "s1", seq)), 1).unwrap();
        for a in ing.commit().unwrap() {
            assert!(
                a.seq <= seq,
                "ack {} ahead of the device's seq {seq}",
                a.seq
            );
        }
        seq += 1;
        std::thread::sleep(Duration::from_millis(20));
    }
    assert!(seq > 20 && seq < 50, "{seq} batches streamed");
    assert_eq!(counters.gaps_skipped.load(Ordering::Relaxed), 0);
    // The device stops; the gap stays as it is for the timeout, then is given up.
    std::thread::sleep(Duration::from_millis(300));
    ing.accept(incoming(batch("h1", "s1", seq - 1)), 2).unwrap();
    assert_eq!(ing.commit().unwrap()[0].seq, 50);
    assert_eq!(counters.gaps_skipped.load(Ordering::Relaxed), 50 - seq);
    ing.close().unwrap();
}

/// A WAL segment that holds a batch of another layout in a session (written before the check
/// at acceptance, or by a bug) is still compacted: the batch goes to `quarantine/` with its
/// bytes and the reason, everything else to Parquet, and the segment leaves the WAL.
#[test]
fn a_segment_holding_a_batch_of_another_layout_is_compacted_with_it_quarantined() {
    let dir = tempfile::tempdir().unwrap();
    let store = Store::open(dir.path()).unwrap();
    let p21 = batch_of("paper21", 100.0, "x1", "s1", 1, 0.1);
    let mut w = SegmentWriter::create(&store.wal_dir(), 0).unwrap();
    for b in [batch("x1", "s1", 0), p21.clone(), batch("x1", "s1", 2)] {
        w.append(RecordKind::Imu, 1, &b.encode().unwrap()).unwrap();
    }
    w.sync().unwrap();
    drop(w);
    let counters = Arc::new(Counters::default());
    let ing = Ingestor::open(store.clone(), IngestConfig::default(), counters.clone()).unwrap();
    let key = ("f1".to_string(), "x1".to_string(), "s1".to_string());
    let seqs = ing.sessions()[&key].seqs.clone();
    assert!(
        seqs.contains(0) && seqs.contains(2) && !seqs.contains(1),
        "{seqs:?}"
    );
    ing.close().unwrap();
    assert_eq!(counters.quarantined.load(Ordering::Relaxed), 1);
    assert_eq!(counters.compaction_errors.load(Ordering::Relaxed), 0);
    assert!(wal::list_segments(&store.wal_dir()).unwrap().is_empty());
    let q = store
        .quarantine_dir()
        .join("fleet=f1/device=x1/session=s1/seg-0000000000-seq-1");
    let kept = std::fs::read(q.with_extension("arrows")).unwrap();
    assert_eq!(
        ImuBatch::decode(&kept).unwrap(),
        p21,
        "the bytes as received"
    );
    let why = std::fs::read_to_string(q.with_extension("txt")).unwrap();
    assert!(why.contains("paper21") && why.contains("hipexo10"), "{why}");
    let got = stored(dir.path());
    let seqs: Vec<u64> = got.keys().map(|k| k.2).collect();
    assert_eq!(seqs, vec![0, 2]);
    // And it opens again cleanly.
    Ingestor::open(store, IngestConfig::default(), counters)
        .unwrap()
        .close()
        .unwrap();
}

// ---------------------------------------------------------------------------------------------
// The black-box run on the real service.

fn put(s: &zenoh::Session, key: &str, bytes: Vec<u8>) {
    s.put(key, bytes)
        .congestion_control(zenoh::qos::CongestionControl::Block)
        .wait()
        .unwrap();
}

/// An `ImuBatch` written by a plain Arrow writer with some `exo.*` metadata replaced.
fn ipc_with(b: &ImuBatch, overrides: &[(&str, &str)]) -> Vec<u8> {
    let l = layout(&b.layout).unwrap();
    let c = l.n_channels();
    let mut fields = vec![Field::new("t_s", ArrowType::Float64, false)];
    let mut cols: Vec<ArrayRef> = vec![Arc::new(Float64Array::from(b.t_s.clone()))];
    for (j, ch) in l.channels.iter().enumerate() {
        fields.push(Field::new(&ch.name, ArrowType::Float32, false));
        let col: Vec<f32> = (0..b.n_samples()).map(|i| b.samples[i * c + j]).collect();
        cols.push(Arc::new(Float32Array::from(col)));
    }
    let mut meta: HashMap<String, String> = [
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
    for (k, v) in overrides {
        meta.insert(k.to_string(), v.to_string());
    }
    let schema = Arc::new(Schema::new_with_metadata(fields, meta));
    let rb = RecordBatch::try_new(schema.clone(), cols).unwrap();
    let mut out = Vec::new();
    let mut w = arrow::ipc::writer::StreamWriter::try_new(&mut out, &schema).unwrap();
    w.write(&rb).unwrap();
    w.finish().unwrap();
    drop(w);
    out
}

/// Every kind of hostile message the black-box run sent, on the keys of devices x1…x9.
fn attack(s: &zenoh::Session) {
    let imu = |d: &str| device_key("f1", d, Stream::Imu).unwrap();
    // A layout switch inside a session: paper21 at seq 5, then hipexo10 at seq 0.
    put(
        s,
        &imu("x1"),
        batch_of("paper21", 100.0, "x1", "s1", 5, 0.5)
            .encode()
            .unwrap(),
    );
    std::thread::sleep(Duration::from_millis(200));
    put(
        s,
        &imu("x1"),
        batch_of("hipexo10", 100.0, "x1", "s1", 0, 0.0)
            .encode()
            .unwrap(),
    );
    // An absurd seq, twice, more than the gap timeout apart.
    let far = batch_of("hipexo10", 100.0, "x2", "s1", 1_000_000_000_000, 0.0);
    put(s, &imu("x2"), far.encode().unwrap());
    // Non-canonical header fields and deep JSON.
    let b = batch("x3", "s1", 0);
    put(s, &imu("x3"), ipc_with(&b, &[("exo.seq", "+5")]));
    put(s, &imu("x3"), ipc_with(&b, &[("exo.v", "01")]));
    put(
        s,
        &imu("x3"),
        ipc_with(&b, &[("exo.sample_rate_hz", "inf")]),
    );
    let phase = device_key("f1", "x4", Stream::Phase).unwrap();
    let deep = format!(
        r#"{{"kind":"PhaseEstimate","v":1,"pad":{}1{}}}"#,
        "[".repeat(1500),
        "]".repeat(1500)
    );
    put(s, &phase, deep.into_bytes());
    // Random and mutated bytes on every stream.
    let mut rng = 0x2545_F491_4F6C_DD1Du64;
    let mut next = || {
        rng ^= rng << 13;
        rng ^= rng >> 7;
        rng ^= rng << 17;
        rng
    };
    let valid = batch("x5", "s1", 0).encode().unwrap();
    for i in 0..1500 {
        let stream = [Stream::Imu, Stream::Phase, Stream::Event, Stream::Status][i % 4];
        let key = device_key("f1", "x5", stream).unwrap();
        let bytes = if i % 2 == 0 {
            (0..(next() % 300)).map(|_| next() as u8).collect()
        } else {
            let mut m = valid.clone();
            for _ in 0..1 + next() % 4 {
                let k = (next() as usize) % m.len();
                m[k] ^= 1 << (next() % 8);
            }
            m
        };
        put(s, &key, bytes);
    }
    std::thread::sleep(Duration::from_secs(3));
    put(s, &imu("x2"), far.encode().unwrap());
}

fn wait_exit(child: &mut std::process::Child, secs: u64) -> std::process::ExitStatus {
    let t = Instant::now();
    loop {
        if let Some(st) = child.try_wait().unwrap() {
            return st;
        }
        if t.elapsed() > Duration::from_secs(secs) {
            let _ = child.kill();
            panic!("exo-cloud did not stop within {secs} s of SIGINT");
        }
        std::thread::sleep(Duration::from_millis(50));
    }
}

#[test]
fn hostile_messages_beside_an_honest_device_stop_nothing_and_store_nothing_hostile() {
    let dir = tempfile::tempdir().unwrap();
    let port = free_port();
    let cfg = dir.path().join("cloud.json5");
    let store = dir.path().join("store");
    std::fs::write(
        &cfg,
        format!(
            "{{ store: {store:?}, zenoh: {{ listen: [\"tcp/127.0.0.1:{port}\"] }}, \
             ingest: {{ roll_s: 0.3, gap_timeout_s: 2, label: false }} }}"
        ),
    )
    .unwrap();
    let spawn = || {
        std::process::Command::new(env!("CARGO_BIN_EXE_exo-cloud"))
            .args(["serve", "--config"])
            .arg(&cfg)
            .stdout(std::process::Stdio::piped())
            .stderr(std::process::Stdio::null())
            .spawn()
            .unwrap()
    };
    let mut cloud = spawn();
    let dev = peer(port);
    let (acks, _sub) = ack_watch(&dev);
    let honest = device_key("f1", "h1", Stream::Imu).unwrap();
    let t = Instant::now();
    while !acks.lock().unwrap().contains_key("h1/s1") {
        assert!(
            t.elapsed() < Duration::from_secs(30),
            "the cloud never acked"
        );
        put(&dev, &honest, batch("h1", "s1", 0).encode().unwrap());
        std::thread::sleep(Duration::from_millis(100));
    }
    // A stray batch of the honest device's own shape, far ahead on its session.
    put(&dev, &honest, batch("h1", "s1", 1000).encode().unwrap());
    let attacker = {
        let s = peer(port);
        std::thread::spawn(move || attack(&s))
    };
    // The honest device: 500 batches at 100 a second, each re-sent until acknowledged.
    let total = 500u64;
    let mut unacked: BTreeMap<u64, Instant> = BTreeMap::new();
    let mut next = 1u64;
    let start = Instant::now();
    while next < total || !unacked.is_empty() {
        assert!(
            start.elapsed() < Duration::from_secs(60),
            "stalled: {unacked:?}"
        );
        if let Some(a) = acks.lock().unwrap().get("h1/s1").copied() {
            assert!(
                a < next,
                "ack {a} covers seqs the device has not sent (next {next})"
            );
            unacked.retain(|s, _| *s > a);
        }
        if next < total {
            put(&dev, &honest, batch("h1", "s1", next).encode().unwrap());
            unacked.insert(next, Instant::now());
            next += 1;
        }
        let now = Instant::now();
        let due: Vec<u64> = unacked
            .iter()
            .filter(|(_, t)| now.duration_since(**t) > Duration::from_secs(1))
            .map(|(s, _)| *s)
            .take(50)
            .collect();
        for s in due {
            put(&dev, &honest, batch("h1", "s1", s).encode().unwrap());
            unacked.insert(s, now);
        }
        std::thread::sleep(Duration::from_millis(10));
    }
    attacker.join().unwrap();
    assert!(
        start.elapsed() > Duration::from_secs(3),
        "streamed past the gap timeout"
    );
    assert_eq!(acks.lock().unwrap().get("h1/s1"), Some(&(total - 1)));
    assert!(
        !acks.lock().unwrap().contains_key("x2/s1"),
        "an absurd seq earns no ack"
    );
    // SIGINT stops it cleanly, with its WAL compacted.
    // SAFETY: signalling our own child process.
    unsafe { libc::kill(cloud.id() as i32, libc::SIGINT) };
    let status = wait_exit(&mut cloud, 30);
    let mut out = String::new();
    std::io::Read::read_to_string(&mut cloud.stdout.take().unwrap(), &mut out).unwrap();
    assert!(status.success(), "{status}: {out}");
    let counters: BTreeMap<String, u64> = serde_json::from_str(&out).unwrap();
    // At least the layout switch and the absurd seq twice (a mutated batch may be refused
    // for its session too, e.g. one whose rate digit was flipped).
    assert!(counters["session_mismatch"] >= 1, "{counters:?}");
    assert!(counters["seq_ahead"] >= 2, "{counters:?}");
    assert!(counters["malformed"] >= 750 + 4, "{counters:?}");
    assert_eq!(counters["worker_panics"], 0, "{counters:?}");
    assert_eq!(counters["compaction_errors"], 0, "{counters:?}");
    let s = Store::open_existing(&store).unwrap();
    assert!(
        wal::list_segments(&s.wal_dir()).unwrap().is_empty(),
        "no WAL left behind"
    );
    let got = stored(&store);
    for seq in 0..total {
        let k = ("h1".to_string(), "s1".to_string(), seq);
        assert_eq!(
            got.get(&k),
            Some(&(N as u64)),
            "honest batch {seq} stored exactly once"
        );
    }
    // Of the hostile devices' batches only x1's first, valid on its own, is stored (and any
    // mutation of x5's batch that is still a valid batch).
    let hostile: Vec<_> = got
        .keys()
        .filter(|k| k.0 != "h1" && k.0 != "x5")
        .cloned()
        .collect();
    assert_eq!(hostile, vec![("x1".to_string(), "s1".to_string(), 5)]);
    let h1: Vec<u64> = got.keys().filter(|k| k.0 == "h1").map(|k| k.2).collect();
    assert_eq!(
        h1.len() as u64,
        total + 1,
        "the honest batches and the stray at 1000"
    );
    // A restart on the same store opens, serves and stops cleanly again.
    let mut cloud = spawn();
    std::thread::sleep(Duration::from_secs(2));
    // SAFETY: as above.
    unsafe { libc::kill(cloud.id() as i32, libc::SIGINT) };
    assert!(wait_exit(&mut cloud, 30).success());
}
