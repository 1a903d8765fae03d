//! Ingest, store and analytics: the single writer on its own (dedup, acks, gaps, crash
//! recovery), the service over real Zenoh on loopback (acks, a malformed flood, queries), a
//! `kill -9` of the real `exo-cloud serve` process mid-stream, and dataset import with the
//! built-in queries checked against SQL.

use exo_cloud::analytics::{QueryParams, Tables};
use exo_cloud::ingest::{Accepted, Counters, Incoming, IngestConfig, Ingestor};
use exo_cloud::service::{CloudConfig, Service};
use exo_cloud::store::Store;
use exo_schemas::keys::{device_key, Stream};
use exo_schemas::messages::JsonMessage;
use exo_schemas::{DeviceStatus, ImuBatch, PhaseEstimate, PhaseFlags};
use polars::prelude::*;
use std::collections::{BTreeMap, BTreeSet};
use std::path::Path;
use std::sync::atomic::Ordering;
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};
use zenoh::Wait;

mod common;
use common::{ack_watch, free_port, peer, write_sim_dataset};

const N: usize = 10;

fn batch(device: &str, session: &str, seq: u64) -> ImuBatch {
    let c = exo_schemas::layout("hipexo10").unwrap().n_channels();
    let t: Vec<f64> = (0..N)
        .map(|i| (seq as usize * N + i) as f64 * 0.01)
        .collect();
    let samples: Vec<f32> = (0..N * c)
        .map(|k| ((seq as usize * N * c + k) % 97) as f32 * 0.01)
        .collect();
    ImuBatch {
        fleet: "f1".into(),
        device: device.into(),
        session: session.into(),
        seq,
        sample_rate_hz: 100.0,
        layout: "hipexo10".into(),
        t_s: t,
        samples,
    }
}

fn incoming(b: ImuBatch) -> Incoming {
    let bytes = b.encode().unwrap();
    Incoming::Imu(Box::new(b), bytes)
}

/// (session, seq) → number of stored samples, read back from the Parquet tables with SQL.
fn stored(root: &Path) -> BTreeMap<(String, u64), u32> {
    let t = Tables::open(root).unwrap();
    let df = t
        .sql("SELECT session, seq, COUNT(*) AS n FROM samples GROUP BY session, seq")
        .unwrap();
    let s = df.column("session").unwrap().str().unwrap().clone();
    let q = df.column("seq").unwrap().u64().unwrap().clone();
    let n = df
        .column("n")
        .unwrap()
        .cast(&DataType::UInt32)
        .unwrap()
        .u32()
        .unwrap()
        .clone();
    (0..df.height())
        .map(|i| {
            (
                (s.get(i).unwrap().to_string(), q.get(i).unwrap()),
                n.get(i).unwrap(),
            )
        })
        .collect()
}

#[test]
fn the_writer_deduplicates_acks_the_contiguous_prefix_and_recovers_its_wal() {
    let dir = tempfile::tempdir().unwrap();
    let store = Store::open(dir.path()).unwrap();
    let counters = Arc::new(Counters::default());
    let mut ing = Ingestor::open(store.clone(), IngestConfig::default(), counters.clone()).unwrap();
    for seq in [0, 1, 3] {
        assert_eq!(
            ing.accept(incoming(batch("d1", "s1", seq)), 1).unwrap(),
            Accepted::Stored
        );
    }
    assert_eq!(
        ing.accept(incoming(batch("d1", "s1", 1)), 1).unwrap(),
        Accepted::Duplicate
    );
    let acks = ing.commit().unwrap();
    assert_eq!(acks.len(), 1);
    assert_eq!(
        acks[0].seq, 1,
        "seq 2 is missing: only 0..=1 may be acknowledged"
    );
    ing.accept(incoming(batch("d1", "s1", 2)), 2).unwrap();
    assert_eq!(ing.commit().unwrap()[0].seq, 3);
    // Nothing new: no ack; a duplicate: the watermark again.
    assert!(ing.commit().unwrap().is_empty());
    ing.accept(incoming(batch("d1", "s1", 0)), 3).unwrap();
    assert_eq!(ing.commit().unwrap()[0].seq, 3);
    // A crash: the writer goes away without rolling or compacting; a torn record follows.
    drop(ing);
    let seg = exo_cloud::wal::list_segments(&store.wal_dir()).unwrap();
    assert_eq!(seg.len(), 1);
    let p = exo_cloud::wal::segment_path(&store.wal_dir(), seg[0]);
    let mut bytes = std::fs::read(&p).unwrap();
    bytes.extend_from_slice(b"EXOW\x01garbage");
    std::fs::write(&p, bytes).unwrap();

    let counters = Arc::new(Counters::default());
    let mut ing = Ingestor::open(store.clone(), IngestConfig::default(), counters.clone()).unwrap();
    assert!(counters.torn_bytes.load(Ordering::Relaxed) > 0);
    assert_eq!(
        ing.accept(incoming(batch("d1", "s1", 2)), 4).unwrap(),
        Accepted::Duplicate,
        "the replayed WAL still deduplicates"
    );
    assert_eq!(ing.all_acks()[0].seq, 3);
    ing.accept(incoming(batch("d1", "s1", 4)), 5).unwrap();
    ing.close().unwrap();
    let got = stored(dir.path());
    let want: BTreeMap<(String, u64), u32> =
        (0..5).map(|s| (("s1".to_string(), s), N as u32)).collect();
    assert_eq!(got, want, "every batch exactly once");
    assert!(exo_cloud::wal::list_segments(&store.wal_dir())
        .unwrap()
        .is_empty());
    // The lock: a second writer is refused while one is open.
    let _held = store.lock().unwrap();
    assert!(matches!(
        Ingestor::open(store, IngestConfig::default(), counters),
        Err(exo_cloud::CloudError::Locked(_))
    ));
}

/// A tmpfs of `mb` MiB mounted on a fresh folder, unmounted on drop (`None` where mounting
/// is not permitted: the test then says so and skips).
struct SmallDisk(tempfile::TempDir);

impl SmallDisk {
    fn mount(mb: u32) -> Option<SmallDisk> {
        let d = tempfile::tempdir().ok()?;
        let ok = std::process::Command::new("mount")
            .args(["-t", "tmpfs", "-o", &format!("size={mb}m"), "tmpfs"])
            .arg(d.path())
            .stderr(std::process::Stdio::null())
            .status()
            .is_ok_and(|s| s.success());
        ok.then_some(SmallDisk(d))
    }

    /// Fills the disk with a file of zeros until a write fails; returns its path.
    fn fill(&self) -> std::path::PathBuf {
        use std::io::Write;
        let p = self.0.path().join("filler");
        let mut f = std::fs::File::create(&p).unwrap();
        let chunk = vec![0u8; 4096];
        while f.write_all(&chunk).and_then(|_| f.flush()).is_ok() {}
        p
    }
}

impl Drop for SmallDisk {
    fn drop(&mut self) {
        let _ = std::process::Command::new("umount")
            .arg("-l")
            .arg(self.0.path())
            .status();
    }
}

#[test]
fn a_full_store_disk_acknowledges_nothing_undurable_and_takes_the_resends_once_space_returns() {
    let Some(disk) = SmallDisk::mount(4) else {
        eprintln!("skipped: mounting a tmpfs needs CAP_SYS_ADMIN (root), which this run has not");
        return;
    };
    let root = disk.0.path().join("store");
    let store = Store::open(&root).unwrap();
    let counters = Arc::new(Counters::default());
    let cfg = IngestConfig {
        label: false,
        ..Default::default()
    };
    let mut ing = Ingestor::open(store.clone(), cfg.clone(), counters.clone()).unwrap();
    let send = |ing: &mut Ingestor, seqs: std::ops::Range<u64>| -> Vec<Accepted> {
        seqs.map(|q| ing.accept(incoming(batch("d1", "s1", q)), 1))
            .filter_map(Result::ok)
            .collect()
    };
    assert!(send(&mut ing, 0..20).iter().all(|a| *a == Accepted::Stored));
    assert_eq!(ing.commit().unwrap()[0].seq, 19);

    let filler = disk.fill();
    // The disk is full: the group is not made durable, and nothing past 19 is acknowledged.
    send(&mut ing, 20..40);
    assert!(ing.commit().is_err(), "a commit on a full disk succeeded");
    assert!(counters.wal_errors.load(Ordering::Relaxed) >= 1);
    // The devices re-send (nothing acked them): taken as new, not as duplicates of what was
    // never made durable; still full, so still not acknowledged.
    let again = send(&mut ing, 20..40);
    assert!(
        again.iter().all(|a| *a == Accepted::Stored),
        "a re-send of a batch that was never durable was taken as a duplicate: {again:?}"
    );
    match ing.commit() {
        Err(_) => {}
        Ok(acks) => assert!(acks.iter().all(|a| a.seq <= 19), "{acks:?}"),
    }
    assert!(counters.wal_rolled_back.load(Ordering::Relaxed) >= 20);
    // The given-up segment (0..=19, durable) cannot be compacted into Parquet on a full disk:
    // it stays in the WAL, and the compactor tries again.
    wait_for("a compaction failing on the full disk", 20.0, || {
        counters.compaction_errors.load(Ordering::Relaxed) >= 1
    });
    // A duplicate of an acknowledged batch is still answered with the watermark it had.
    assert_eq!(
        ing.accept(incoming(batch("d1", "s1", 5)), 1).unwrap(),
        Accepted::Duplicate
    );

    // Space returns: the next re-send is stored and acknowledged through 39.
    std::fs::remove_file(filler).unwrap();
    assert!(send(&mut ing, 20..40)
        .iter()
        .all(|a| *a == Accepted::Stored));
    assert_eq!(ing.commit().unwrap()[0].seq, 39);
    // ... and the compactor catches up by itself, without a restart.
    wait_for(
        "the compactor to catch up once space returned",
        60.0,
        || counters.compacted_segments.load(Ordering::Relaxed) >= 1,
    );
    ing.close().unwrap();
    let got = stored(&root);
    let want: BTreeMap<(String, u64), u32> =
        (0..40).map(|q| (("s1".to_string(), q), N as u32)).collect();
    assert_eq!(
        got, want,
        "every batch exactly once, nothing of the failed groups twice"
    );
    // The store reopens to the same state (the WAL replays nothing twice either).
    let mut ing = Ingestor::open(store, cfg, Arc::default()).unwrap();
    assert_eq!(ing.all_acks()[0].seq, 39);
    ing.close().unwrap();
    assert_eq!(stored(&root), want);
}

#[test]
fn a_gap_older_than_the_timeout_is_given_up_and_a_late_batch_is_still_stored() {
    let dir = tempfile::tempdir().unwrap();
    let store = Store::open(dir.path()).unwrap();
    let counters = Arc::new(Counters::default());
    let cfg = IngestConfig {
        gap_timeout_s: 0.2,
        ..Default::default()
    };
    let mut ing = Ingestor::open(store, cfg, counters.clone()).unwrap();
    ing.accept(incoming(batch("d1", "s1", 0)), 1).unwrap();
    ing.accept(incoming(batch("d1", "s1", 2)), 1).unwrap();
    assert_eq!(ing.commit().unwrap()[0].seq, 0);
    std::thread::sleep(Duration::from_millis(300));
    ing.accept(incoming(batch("d1", "s1", 3)), 2).unwrap();
    assert_eq!(ing.commit().unwrap()[0].seq, 3);
    assert_eq!(counters.gaps_skipped.load(Ordering::Relaxed), 1);
    assert_eq!(
        ing.accept(incoming(batch("d1", "s1", 1)), 3).unwrap(),
        Accepted::Stored
    );
    ing.close().unwrap();
    assert_eq!(stored(dir.path()).len(), 4);
}

#[test]
fn wall_clock_steps_neither_fire_nor_hold_the_gap_timeout() {
    // The received stamps are the wall clock as the service reads it at arrival; here it jumps
    // an hour ahead, then an hour back. The gap timeout runs on the monotonic clock: an hour
    // of wall clock gives nothing up, and half a second of real time does, whatever the stamps.
    let dir = tempfile::tempdir().unwrap();
    let store = Store::open(dir.path()).unwrap();
    let counters = Arc::new(Counters::default());
    let cfg = IngestConfig {
        gap_timeout_s: 0.5,
        ..Default::default()
    };
    let mut ing = Ingestor::open(store, cfg, counters.clone()).unwrap();
    let t0 = exo_cloud::store::now_ms();
    const HOUR: u64 = 3_600_000;
    ing.accept(incoming(batch("d1", "s1", 0)), t0).unwrap();
    ing.accept(incoming(batch("d1", "s1", 2)), t0).unwrap();
    assert_eq!(ing.commit().unwrap()[0].seq, 0);
    ing.accept(incoming(batch("d1", "s1", 3)), t0 + HOUR)
        .unwrap();
    ing.commit().unwrap();
    ing.accept(incoming(batch("d1", "s1", 4)), t0 - HOUR)
        .unwrap();
    ing.commit().unwrap();
    assert_eq!(counters.gaps_skipped.load(Ordering::Relaxed), 0);
    let watermark = |ing: &Ingestor| {
        ing.sessions()
            .values()
            .next()
            .and_then(|m| m.ack_watermark())
    };
    assert_eq!(
        watermark(&ing),
        Some(0),
        "nothing past the gap acknowledged"
    );
    std::thread::sleep(Duration::from_millis(700));
    ing.accept(incoming(batch("d1", "s1", 5)), t0 - HOUR)
        .unwrap();
    assert_eq!(
        ing.commit().unwrap()[0].seq,
        5,
        "given up after the real timeout"
    );
    assert_eq!(counters.gaps_skipped.load(Ordering::Relaxed), 1);
    // Dedup is by seq, never by time: the stepped stamps stored each batch once.
    assert_eq!(
        ing.accept(incoming(batch("d1", "s1", 3)), t0).unwrap(),
        Accepted::Duplicate
    );
    ing.close().unwrap();
    assert_eq!(stored(dir.path()).len(), 5);
}

fn service(port: u16, store: &Path) -> Service {
    let mut cfg = CloudConfig {
        store: store.to_path_buf(),
        ..Default::default()
    };
    cfg.zenoh.listen = vec![format!("tcp/127.0.0.1:{port}")];
    cfg.ingest.roll_s = 0.5;
    cfg.stats_period_s = 0.5;
    Service::start(cfg).unwrap()
}

fn wait_for(what: &str, secs: f64, mut ok: impl FnMut() -> bool) {
    let t = Instant::now();
    while !ok() {
        assert!(
            t.elapsed().as_secs_f64() < secs,
            "timed out after {secs} s waiting for {what}"
        );
        std::thread::sleep(Duration::from_millis(20));
    }
}

fn phase(device: &str, t: f64) -> PhaseEstimate {
    PhaseEstimate {
        fleet: "f1".into(),
        device: device.into(),
        session: "s1".into(),
        t_s: t,
        phase: 0.5,
        phase_rate_hz: 0.9,
        phase_rate_pct_per_sample: 0.9,
        g: [-1.0, 0.0, 0.9],
        phase_other: 0.0,
        terrain: None,
        terrain_confidence: 0.0,
        model_version: 1,
        flags: PhaseFlags(0),
    }
}

#[test]
fn a_device_flooding_far_above_its_rate_is_limited_and_the_others_keep_their_acks() {
    let dir = tempfile::tempdir().unwrap();
    let port = free_port();
    let mut cfg = CloudConfig {
        store: dir.path().to_path_buf(),
        ..Default::default()
    };
    cfg.zenoh.listen = vec![format!("tcp/127.0.0.1:{port}")];
    cfg.ingest.device_rate = 200.0;
    cfg.ingest.device_burst = 200.0;
    let svc = Service::start(cfg).unwrap();
    let honest = peer(port);
    let (acks, _sub) = ack_watch(&honest);
    let flooder = peer(port);
    std::thread::sleep(Duration::from_millis(500));
    let c = svc.counters().clone();
    // The honest device: 40 batches at 20 a second (twice the agent's rate), beside a flood
    // of valid batches as fast as the flooder's session takes them.
    let sender = std::thread::spawn(move || {
        let key = device_key("f1", "d1", Stream::Imu).unwrap();
        for seq in 0..40 {
            honest
                .put(&key, batch("d1", "s1", seq).encode().unwrap())
                .congestion_control(zenoh::qos::CongestionControl::Block)
                .wait()
                .unwrap();
            std::thread::sleep(Duration::from_millis(50));
        }
        (Instant::now(), honest)
    });
    let key = device_key("f1", "d9", Stream::Imu).unwrap();
    let t0 = Instant::now();
    let mut sent = 0u64;
    while !sender.is_finished() {
        flooder
            .put(&key, batch("d9", "s1", sent).encode().unwrap())
            .congestion_control(zenoh::qos::CongestionControl::Block)
            .wait()
            .unwrap();
        sent += 1;
    }
    let flood_s = t0.elapsed().as_secs_f64();
    let (last_put, _honest) = sender.join().unwrap();
    wait_for("the honest device's last ack", 10.0, || {
        acks.lock().unwrap().get("d1/s1") == Some(&39)
    });
    let ack_after = last_put.elapsed();
    wait_for("every flood batch stored or counted", 10.0, || {
        let s = c.snapshot();
        s["rate_limited"] + s["stored_batches"] == sent + 40
    });
    let snap = c.snapshot();
    let flooder_stored = snap["stored_batches"] - 40;
    let bound = 200.0 + 200.0 * (flood_s + 0.5);
    eprintln!(
        "flood: {sent} batches in {flood_s:.2} s ({:.0}/s), {flooder_stored} admitted and stored, {} rate-limited; the honest device's last ack {:.0} ms after its last batch",
        sent as f64 / flood_s,
        snap["rate_limited"],
        ack_after.as_secs_f64() * 1e3
    );
    assert!(
        sent as f64 > 2.0 * bound,
        "the flood outran the limit ({sent} sent)"
    );
    assert!(
        (flooder_stored as f64) <= bound,
        "the flooder got {flooder_stored} batches in, beyond its rate ({bound:.0})"
    );
    assert_eq!(snap["queue_full"], 0, "the shared queue never filled");
    assert!(svc.is_running());
    svc.stop().unwrap();
}

#[test]
fn the_service_acks_over_zenoh_survives_a_malformed_flood_and_answers_queries() {
    let dir = tempfile::tempdir().unwrap();
    let port = free_port();
    let svc = service(port, dir.path());
    let dev = peer(port);
    let (acks, _sub) = ack_watch(&dev);
    std::thread::sleep(Duration::from_millis(500));
    let imu = device_key("f1", "d1", Stream::Imu).unwrap();
    let phase_key = device_key("f1", "d1", Stream::Phase).unwrap();
    for seq in 0..50 {
        dev.put(&imu, batch("d1", "s1", seq).encode().unwrap())
            .congestion_control(zenoh::qos::CongestionControl::Block)
            .wait()
            .unwrap();
        dev.put(&phase_key, phase("d1", seq as f64 * 0.1).encode().unwrap())
            .congestion_control(zenoh::qos::CongestionControl::Block)
            .wait()
            .unwrap();
    }
    wait_for("ack of seq 49", 10.0, || {
        acks.lock().unwrap().get("d1/s1") == Some(&49)
    });
    // The flood: garbage, a truncated batch, an oversized payload, another device's batch on
    // d1's key, garbage JSON on the phase and status keys.
    let c = svc.counters().clone();
    let before = c.snapshot();
    let good = batch("d1", "s1", 50).encode().unwrap();
    for i in 0..300u32 {
        dev.put(&imu, i.to_le_bytes().repeat(i as usize % 40 + 1))
            .congestion_control(zenoh::qos::CongestionControl::Block)
            .wait()
            .unwrap();
    }
    dev.put(&imu, good[..good.len() / 2].to_vec())
        .congestion_control(zenoh::qos::CongestionControl::Block)
        .wait()
        .unwrap();
    dev.put(&imu, vec![0u8; 5 * 1024 * 1024]).wait().unwrap();
    dev.put(&imu, batch("d2", "s1", 0).encode().unwrap())
        .congestion_control(zenoh::qos::CongestionControl::Block)
        .wait()
        .unwrap();
    for _ in 0..100 {
        dev.put(
            &phase_key,
            "{\"kind\":\"PhaseEstimate\",\"v\":1,\"phase\":7}",
        )
        .congestion_control(zenoh::qos::CongestionControl::Block)
        .wait()
        .unwrap();
        dev.put(device_key("f1", "d1", Stream::Status).unwrap(), "not json")
            .congestion_control(zenoh::qos::CongestionControl::Block)
            .wait()
            .unwrap();
    }
    let counted = || {
        let s = c.snapshot();
        (
            s["malformed"] - before["malformed"],
            s["oversized"] - before["oversized"],
            s["key_mismatch"] - before["key_mismatch"],
        )
    };
    let t0 = Instant::now();
    while counted() != (300 + 1 + 200, 1, 1) {
        assert!(
            t0.elapsed() < Duration::from_secs(30),
            "flood counted as (malformed, oversized, key mismatch) = {:?}, expected (501, 1, 1)",
            counted()
        );
        std::thread::sleep(Duration::from_millis(20));
    }
    assert!(svc.is_running());
    // Still serving: the next batch is stored and acknowledged.
    dev.put(&imu, good)
        .congestion_control(zenoh::qos::CongestionControl::Block)
        .wait()
        .unwrap();
    wait_for("ack of seq 50", 10.0, || {
        acks.lock().unwrap().get("d1/s1") == Some(&50)
    });
    // Queries over Zenoh once a segment is compacted.
    wait_for("compaction", 10.0, || {
        c.snapshot()["compacted_segments"] >= 1
    });
    wait_for("sessions query", 10.0, || {
        let replies = dev
            .get("exo/cloud/query/sessions?device=d1;format=json")
            .wait()
            .unwrap();
        let Ok(Some(r)) = replies.recv_timeout(Duration::from_secs(5)) else {
            return false;
        };
        let Ok(r) = r.into_result() else {
            return false;
        };
        let v: serde_json::Value =
            serde_json::from_slice(&r.payload().to_bytes()).unwrap_or_default();
        v.as_array().is_some_and(|a| {
            a.len() == 1 && a[0]["device"] == "d1" && a[0]["batches"].as_u64() >= Some(1)
        })
    });
    // The same query as an Arrow IPC stream.
    let replies = dev
        .get("exo/cloud/query/sessions?device=d1;format=arrow")
        .wait()
        .unwrap();
    let r = replies
        .recv_timeout(Duration::from_secs(5))
        .unwrap()
        .unwrap();
    let bytes = r.into_result().unwrap().payload().to_bytes().to_vec();
    let reader =
        arrow::ipc::reader::StreamReader::try_new(std::io::Cursor::new(bytes), None).unwrap();
    let rows: usize = reader.map(|b| b.unwrap().num_rows()).sum();
    assert_eq!(rows, 1);
    let replies = dev.get("exo/cloud/query/nope").wait().unwrap();
    let r = replies
        .recv_timeout(Duration::from_secs(5))
        .unwrap()
        .unwrap();
    assert!(
        r.into_result().is_err(),
        "an unknown query is an error reply"
    );
    svc.stop().unwrap();
    let got = stored(dir.path());
    assert_eq!(got.len(), 51);
    assert!(got.values().all(|n| *n == N as u32));
    // The estimates were stored too (the malformed ones were not).
    let t = Tables::open(dir.path()).unwrap();
    let df = t.sql("SELECT COUNT(*) AS n FROM estimates").unwrap();
    assert_eq!(
        df.column("n")
            .unwrap()
            .cast(&DataType::UInt64)
            .unwrap()
            .u64()
            .unwrap()
            .get(0),
        Some(50)
    );
}

/// A device stand-in that keeps every unacknowledged batch and re-sends it after 1 s, as the
/// edge spool does (the real agent is exercised against the real cloud in `tests/`).
struct Device {
    sent: BTreeMap<u64, Instant>,
    next: u64,
}

#[test]
fn kill_9_of_the_cloud_mid_stream_loses_no_acknowledged_batch_and_stores_nothing_twice() {
    let dir = tempfile::tempdir().unwrap();
    let port = free_port();
    let bin = env!("CARGO_BIN_EXE_exo-cloud");
    let cfg = dir.path().join("cloud.json5");
    std::fs::write(
        &cfg,
        format!(
            "{{ store: {:?}, zenoh: {{ listen: [\"tcp/127.0.0.1:{port}\"] }}, ingest: {{ roll_s: 0.3 }} }}",
            dir.path().join("store")
        ),
    )
    .unwrap();
    let spawn = || {
        std::process::Command::new(bin)
            .args(["serve", "--config"])
            .arg(&cfg)
            .stdout(std::process::Stdio::null())
            .stderr(std::process::Stdio::null())
            .spawn()
            .unwrap()
    };
    let mut cloud = spawn();
    let dev = peer(port);
    let (acks, _sub) = ack_watch(&dev);
    let imu = device_key("f1", "d9", Stream::Imu).unwrap();
    let mut d = Device {
        sent: BTreeMap::new(),
        next: 0,
    };
    let total = 600u64;
    // Batch 0 until the first ack: the cloud is up and the device connected.
    wait_for("the first ack", 30.0, || {
        dev.put(&imu, batch("d9", "s1", 0).encode().unwrap())
            .congestion_control(zenoh::qos::CongestionControl::Block)
            .wait()
            .unwrap();
        std::thread::sleep(Duration::from_millis(100));
        acks.lock().unwrap().contains_key("d9/s1")
    });
    d.next = 1;
    let start = Instant::now();
    let mut killed = false;
    let mut acked_before_kill = 0;
    while d.next < total || !d.sent.is_empty() {
        assert!(
            start.elapsed() < Duration::from_secs(60),
            "stalled: {:?}",
            acks.lock().unwrap()
        );
        let acked = acks.lock().unwrap().get("d9/s1").copied();
        if let Some(a) = acked {
            d.sent.retain(|s, _| *s > a);
        }
        if !killed && d.next >= total / 2 {
            // Mid-stream: SIGKILL, then a restart on the same store.
            acked_before_kill = acked.unwrap_or(0);
            cloud.kill().unwrap();
            cloud.wait().unwrap();
            killed = true;
            std::thread::sleep(Duration::from_millis(300));
            cloud = spawn();
        }
        if d.next < total {
            for _ in 0..5.min(total - d.next) {
                dev.put(&imu, batch("d9", "s1", d.next).encode().unwrap())
                    .congestion_control(zenoh::qos::CongestionControl::Block)
                    .wait()
                    .unwrap();
                d.sent.insert(d.next, Instant::now());
                d.next += 1;
            }
        }
        let now = Instant::now();
        let due: Vec<u64> = d
            .sent
            .iter()
            .filter(|(_, t)| now.duration_since(**t) > Duration::from_secs(1))
            .map(|(s, _)| *s)
            .take(50)
            .collect();
        for s in due {
            dev.put(&imu, batch("d9", "s1", s).encode().unwrap())
                .congestion_control(zenoh::qos::CongestionControl::Block)
                .wait()
                .unwrap();
            d.sent.insert(s, now);
        }
        std::thread::sleep(Duration::from_millis(10));
    }
    assert!(
        acked_before_kill > 0,
        "some batches were acknowledged before the kill"
    );
    // SIGTERM: the service compacts what is in its WAL and exits.
    // SAFETY: signalling our own child process.
    unsafe { libc::kill(cloud.id() as i32, libc::SIGTERM) };
    assert!(cloud.wait().unwrap().success());
    let got = stored(&dir.path().join("store"));
    let seqs: BTreeSet<u64> = got.keys().map(|k| k.1).collect();
    let want: BTreeSet<u64> = (0..total).collect();
    let missing: Vec<_> = want.difference(&seqs).collect();
    let extra: Vec<_> = seqs.difference(&want).collect();
    assert!(
        missing.is_empty() && extra.is_empty(),
        "missing {missing:?}, unexpected {extra:?}"
    );
    assert!(
        got.values().all(|n| *n == N as u32),
        "no batch stored twice"
    );
}

#[test]
fn imported_datasets_answer_the_built_in_queries_as_sql_does() {
    let dir = tempfile::tempdir().unwrap();
    let data = dir.path().join("data");
    let recs = write_sim_dataset(&data, 5, 0..2, 1.5);
    let store = Store::open(&dir.path().join("store")).unwrap();
    let r =
        exo_cloud::import::import_dataset(&store, &data, "lab", Some("2026-12-01"), |_, _, _| {})
            .unwrap();
    assert_eq!(r.sessions, 2);
    let again =
        exo_cloud::import::import_dataset(&store, &data, "lab", None, |_, _, _| {}).unwrap();
    assert_eq!(
        (again.sessions, again.skipped.len()),
        (0, 2),
        "an import repeats safely"
    );

    let t = Tables::open(store.root()).unwrap();
    let summary = t
        .builtin("session-summary", &QueryParams::default())
        .unwrap();
    assert_eq!(summary.height(), 2);
    let sql = t
        .sql(
            "SELECT device, COUNT(*) AS samples, MAX(t_s) - MIN(t_s) AS duration_s, \
             SUM(CASE WHEN terrain = 'LW' THEN 1 ELSE 0 END) / 100.0 AS time_lw_s \
             FROM samples GROUP BY device ORDER BY device",
        )
        .unwrap();
    let f = |df: &DataFrame, c: &str| -> Vec<f64> {
        df.column(c)
            .unwrap()
            .cast(&DataType::Float64)
            .unwrap()
            .f64()
            .unwrap()
            .into_no_null_iter()
            .collect()
    };
    assert_eq!(f(&summary, "samples"), f(&sql, "samples"));
    assert_eq!(f(&summary, "duration_s"), f(&sql, "duration_s"));
    assert_eq!(f(&summary, "time_LW_s"), f(&sql, "time_lw_s"));
    // The per-partition plan (the default) and the single hive-scan plan agree on every
    // column, unfiltered and filtered, and so do the trends built on them.
    let generic = Tables::open(store.root())
        .unwrap()
        .without_partition_index();
    let one = QueryParams {
        device: Some(
            summary
                .column("device")
                .unwrap()
                .str()
                .unwrap()
                .get(1)
                .unwrap()
                .to_string(),
        ),
        ..Default::default()
    };
    for (q, p) in [
        ("session-summary", QueryParams::default()),
        ("session-summary", one.clone()),
        ("user-trends", QueryParams::default()),
    ] {
        let a = t.builtin(q, &p).unwrap();
        let b = generic.builtin(q, &p).unwrap();
        assert!(a.height() > 0, "{q}");
        assert!(a.equals_missing(&b), "{q} {p:?}:\n{a}\n{b}");
    }
    assert_eq!(t.builtin("session-summary", &one).unwrap().height(), 1);
    // Strides against the simulator's own strides (left heel strike to left heel strike).
    for (i, r) in recs.iter().enumerate() {
        let hs: Vec<f64> = r
            .t_s
            .iter()
            .zip(&r.labels.heel_strike)
            .filter(|(_, h)| **h)
            .map(|(t, _)| *t)
            .collect();
        let strides: Vec<f64> = hs
            .windows(2)
            .map(|w| w[1] - w[0])
            .filter(|d| (0.4..=3.0).contains(d))
            .collect();
        assert_eq!(f(&summary, "strides")[i], strides.len() as f64);
        let mean = strides.iter().sum::<f64>() / strides.len() as f64;
        assert!((f(&summary, "stride_mean_s")[i] - mean).abs() < 1e-9);
        assert!((f(&summary, "cadence_steps_min")[i] - 120.0 / mean).abs() < 1e-6);
    }
    // The other built-ins run on the same data.
    for q in ["sessions", "user-trends", "fleet-overview"] {
        let df = t.builtin(q, &QueryParams::default()).unwrap();
        assert!(df.height() >= 2, "{q}: {df}");
    }
    let e = t.builtin("estimator-quality", &QueryParams::default());
    assert!(
        e.is_err(),
        "no estimates stored: a clear error, not a panic"
    );
    // A second shard's store (another fleet): the queries over both are the union.
    let other = Store::open(&dir.path().join("store-b")).unwrap();
    exo_cloud::import::import_dataset(&other, &data, "clinic-b", None, |_, _, _| {}).unwrap();
    let both =
        Tables::open_many(&[store.root().to_path_buf(), other.root().to_path_buf()]).unwrap();
    let by_fleet = both
        .sql("SELECT fleet, COUNT(*) AS n FROM samples GROUP BY fleet ORDER BY fleet")
        .unwrap();
    let n = f(&by_fleet, "n");
    assert_eq!(n.len(), 2, "{by_fleet}");
    assert_eq!(n[0], n[1]);
    assert_eq!(n[0], f(&sql, "samples").iter().sum::<f64>());
    let s2 = both
        .builtin("session-summary", &QueryParams::default())
        .unwrap();
    assert_eq!(s2.height(), 4);
}

#[test]
fn status_messages_are_stored_for_the_fleet_overview() {
    let dir = tempfile::tempdir().unwrap();
    let store = Store::open(dir.path()).unwrap();
    let mut ing = Ingestor::open(store, IngestConfig::default(), Arc::default()).unwrap();
    ing.accept(incoming(batch("d1", "s1", 0)), 1).unwrap();
    let st = DeviceStatus {
        fleet: "f1".into(),
        device: "d1".into(),
        session: "s1".into(),
        t_s: 1.0,
        model_version: 3,
        template_versions: Default::default(),
        tick_p50_us: 900.0,
        tick_p99_us: 1500.0,
        tick_max_us: 2000.0,
        deadline_misses: 2,
        ticks: 100,
        spool_depth: 0,
        spool_bytes: 0,
        fallback: false,
        fallback_s: 0.5,
        counters: Default::default(),
        last_update: None,
        planned_vs_measured: Default::default(),
    };
    let bytes = st.encode().unwrap();
    ing.accept(Incoming::Status(Box::new(st), bytes), 2)
        .unwrap();
    ing.close().unwrap();
    let t = Tables::open(dir.path()).unwrap();
    let df = t
        .builtin("fleet-overview", &QueryParams::default())
        .unwrap();
    assert_eq!(df.height(), 1);
    let misses = df
        .column("deadline_misses")
        .unwrap()
        .cast(&DataType::UInt64)
        .unwrap();
    assert_eq!(misses.u64().unwrap().get(0), Some(2));
}

#[test]
fn the_example_config_parses_and_a_bad_one_names_the_field() {
    let p = Path::new(env!("CARGO_MANIFEST_DIR")).join("config/example.json5");
    let cfg = CloudConfig::from_file(&p).unwrap();
    cfg.validate().unwrap();
    assert_eq!(cfg.subscribe, vec!["exo/*/*".to_string()]);
    let dir = tempfile::tempdir().unwrap();
    let bad = dir.path().join("bad.json5");
    std::fs::write(&bad, "{ ingest: { roll_sec: 3 } }").unwrap();
    let e = CloudConfig::from_file(&bad).unwrap_err().to_string();
    assert!(e.contains("roll_sec"), "{e}");
    std::fs::write(&bad, "{ subscribe: [\"exo/only-two\"] }").unwrap();
    let e = CloudConfig::from_file(&bad)
        .unwrap()
        .validate()
        .unwrap_err()
        .to_string();
    assert!(e.contains("subscribe"), "{e}");
    assert_eq!(cfg.finetune.policy.label_gate, 0.0);
    assert_eq!(cfg.finetune.policy.wise, 0.5);
    for bad_policy in [
        "holdout: 0",
        "holdout: 1.5",
        "seconds: -1",
        "label_gate: 0.7",
        "label_gate: -0.1",
        "wise: 1.5",
        "wise: -0.5",
    ] {
        std::fs::write(
            &bad,
            format!("{{ finetune: {{ policy: {{ {bad_policy} }} }} }}"),
        )
        .unwrap();
        let e = CloudConfig::from_file(&bad)
            .unwrap()
            .validate()
            .unwrap_err()
            .to_string();
        let field = bad_policy.split(':').next().unwrap();
        assert!(e.contains(&format!("finetune.policy.{field}")), "{e}");
    }
}

#[test]
fn retrospective_labels_time_simulated_heel_strikes() {
    use exo_cloud::labels::{calibration::Calibration, evaluate::evaluate};
    // Fitted on one simulated population, measured on another (other seed, other subjects).
    let sim = exo_sim::simulate_sessions("hipexo10", 100.0, 77, 0..6, 5.0).unwrap();
    let cal = Calibration::fit(&sim, "simulator seed 77, 6 subjects × 5 min").unwrap();
    let recs = exo_sim::simulate_sessions("hipexo10", 100.0, 78, 3..6, 10.0).unwrap();
    let q = evaluate(&cal, &recs, "sim seed 78").unwrap();
    assert!(q.heel_strikes.truth > 500, "{q:?}");
    assert!(q.heel_strikes.median_abs_ms <= 20.0, "{q:?}");
    assert!(q.missed_plus_extra_pct <= 2.0, "{q:?}");
    assert!(q.phase_rmse_pct < 10.0, "{q:?}");
    // The labels follow the paper's definitions on every labelled sample.
    let s = exo_cloud::labels::Session::of(&recs[0]).unwrap();
    let lab = cal.label(&s).unwrap();
    for (p, r) in lab.phase.iter().zip(&lab.phase_rate) {
        if let (Some(p), Some(r)) = (p, r) {
            assert!((0.0..1.0).contains(p));
            assert!(
                *r == 0.0 || (1.0 / 300.0..=1.0 / 40.0).contains(r),
                "rate {r}"
            );
        }
    }
    // The recordings relabelled (`exo-cloud labels write`): channels untouched, the labels the
    // labeller's, so their error against the reference is the one `evaluate` measured.
    let (mut se, mut n) = (0.0, 0usize);
    for r in &recs {
        let re = exo_cloud::labels::evaluate::relabelled(&cal, r).unwrap();
        assert_eq!(re.channels, r.channels);
        assert_eq!(re.t_s, r.t_s);
        for i in 0..r.len() {
            let (p, t) = (r.labels.phase[i], r.labels.terrain[i]);
            if !p.is_finite() || t == exo_schemas::Terrain::ST || r.labels.phase_rate[i] <= 0.0 {
                continue;
            }
            if re.labels.phase[i].is_finite() {
                let d = exo_gait::metrics::circ_err(re.labels.phase[i] as f64, p as f64);
                se += d * d;
                n += 1;
            }
        }
        assert_eq!(
            re.labels.heel_strike.iter().filter(|h| **h).count()
                + re.labels.heel_strike_other.iter().filter(|h| **h).count(),
            cal.label(&exo_cloud::labels::Session::of(r).unwrap())
                .unwrap()
                .heel_strike_times
                .iter()
                .map(Vec::len)
                .sum::<usize>()
        );
    }
    let rmse = 100.0 * (se / n as f64).sqrt();
    assert!((rmse - q.phase_rmse_pct).abs() < 1e-6, "{rmse} vs {q:?}");
}

/// While an ingestor holds a store, the registry's tables are written by its compactor
/// thread (one Parquet writer per store); once it has closed, a routed write fails with an
/// error that says so, the record itself is kept, and the next writer rebuilds the table
/// with it.
#[test]
fn the_registry_tables_go_through_the_compactor_while_an_ingestor_holds_the_store() {
    use exo_cloud::rollout::{Decision, ModelRecord, Registry};
    let dir = tempfile::tempdir().unwrap();
    let store = Store::open(dir.path()).unwrap();
    let ing = Ingestor::open(
        store.clone(),
        IngestConfig::default(),
        Arc::new(Counters::default()),
    )
    .unwrap();
    let reg = Registry::routed(&store, ing.table_writer());
    let record = |version: u64| ModelRecord {
        t_ms: version,
        fleet: "f1".into(),
        device: "d1".into(),
        model_id: "d1-personal".into(),
        version,
        parent_version: Some(version - 1),
        sha256: String::new(),
        decision: if version == 2 {
            Decision::Deployed
        } else {
            Decision::Rejected
        },
        reason: "test".into(),
        details: serde_json::json!({"strides": 250}),
    };
    reg.record(&record(2)).unwrap();
    let versions = |store: &Store| -> Vec<(u64, String, bool)> {
        let df = Tables::open(store.root())
            .unwrap()
            .sql("SELECT version, decision, deployed FROM models ORDER BY version")
            .unwrap();
        let v = df.column("version").unwrap().u64().unwrap().clone();
        let d = df.column("decision").unwrap().str().unwrap().clone();
        let b = df.column("deployed").unwrap().bool().unwrap().clone();
        (0..df.height())
            .map(|i| {
                (
                    v.get(i).unwrap(),
                    d.get(i).unwrap().to_string(),
                    b.get(i).unwrap(),
                )
            })
            .collect()
    };
    assert_eq!(versions(&store), vec![(2, "deployed".into(), true)]);
    ing.close().unwrap();
    let err = reg.record(&record(3)).unwrap_err().to_string();
    assert!(err.contains("compactor has stopped"), "{err}");
    assert_eq!(Registry::of(&store).models().unwrap().len(), 2);
    Registry::of(&store).write_models_table().unwrap();
    assert_eq!(
        versions(&store),
        vec![(2, "deployed".into(), true), (3, "rejected".into(), false)]
    );
}

#[test]
fn a_device_behind_the_registry_gets_the_deployed_model_again() {
    use exo_cloud::rollout::{ModelRecord, Registry};
    use exo_schemas::{signing, ModelManifest, ModelUpdate};
    let dir = tempfile::tempdir().unwrap();
    let key = signing::files::generate(&dir.path().join("keys")).unwrap();
    let store = Store::open(&dir.path().join("store")).unwrap();
    // v2 deployed to d1 (the committed test model as its files).
    let fx = Path::new(env!("CARGO_MANIFEST_DIR")).join("../edge/tests/fixtures/tiny-hipexo10");
    let mut man = ModelManifest::decode(&std::fs::read(fx.join("manifest.json")).unwrap()).unwrap();
    man.version = 2;
    let onnx = std::fs::read(fx.join("model.onnx")).unwrap();
    let reg = Registry::of(&store);
    reg.keep_files("f1", "d1", &man, &onnx, None).unwrap();
    reg.record(&ModelRecord {
        t_ms: 1,
        fleet: "f1".into(),
        device: "d1".into(),
        model_id: man.id.clone(),
        version: 2,
        parent_version: Some(1),
        sha256: man.onnx_sha256.clone(),
        decision: exo_cloud::rollout::Decision::Deployed,
        reason: "test".into(),
        details: serde_json::json!({}),
    })
    .unwrap();
    let port = free_port();
    let mut cfg = CloudConfig {
        store: store.root().to_path_buf(),
        signing_key: Some(dir.path().join("keys/fleet.key")),
        repush_interval_s: 30.0,
        ..Default::default()
    };
    cfg.zenoh.listen = vec![format!("tcp/127.0.0.1:{port}")];
    let svc = Service::start(cfg).unwrap();
    let dev = peer(port);
    let got: Arc<Mutex<Vec<ModelUpdate>>> = Arc::default();
    let g2 = got.clone();
    let _sub = dev
        .declare_subscriber(device_key("f1", "d1", Stream::Model).unwrap())
        .callback(move |s| {
            if let Ok(u) = ModelUpdate::decode(&s.payload().to_bytes()) {
                g2.lock().unwrap().push(u);
            }
        })
        .wait()
        .unwrap();
    std::thread::sleep(Duration::from_millis(500));
    let status = |v: u64| DeviceStatus {
        fleet: "f1".into(),
        device: "d1".into(),
        session: "s1".into(),
        t_s: 1.0,
        model_version: v,
        template_versions: Default::default(),
        tick_p50_us: 1.0,
        tick_p99_us: 1.0,
        tick_max_us: 1.0,
        deadline_misses: 0,
        ticks: 1,
        spool_depth: 0,
        spool_bytes: 0,
        fallback: false,
        fallback_s: 0.0,
        counters: Default::default(),
        last_update: None,
        planned_vs_measured: Default::default(),
    };
    let key_st = device_key("f1", "d1", Stream::Status).unwrap();
    // Up to date: nothing is pushed.
    dev.put(&key_st, status(2).encode().unwrap())
        .wait()
        .unwrap();
    std::thread::sleep(Duration::from_millis(500));
    assert!(got.lock().unwrap().is_empty());
    // Behind: the deployed model, signed by the fleet key, once per interval.
    for _ in 0..5 {
        dev.put(&key_st, status(1).encode().unwrap())
            .wait()
            .unwrap();
    }
    wait_for("the re-push", 10.0, || !got.lock().unwrap().is_empty());
    std::thread::sleep(Duration::from_millis(500));
    let g = got.lock().unwrap();
    assert_eq!(g.len(), 1, "one push per interval");
    assert_eq!(g[0].manifest.version, 2);
    signing::verify_manifest(&key.verifying_key(), &g[0].manifest).unwrap();
    drop(g);
    svc.stop().unwrap();
}

#[test]
fn a_live_session_is_labelled_once_it_goes_quiet() {
    let dir = tempfile::tempdir().unwrap();
    let port = free_port();
    let mut cfg = CloudConfig {
        store: dir.path().to_path_buf(),
        ..Default::default()
    };
    cfg.zenoh.listen = vec![format!("tcp/127.0.0.1:{port}")];
    cfg.ingest.roll_s = 0.5;
    cfg.ingest.label_after_quiet_s = 1.0;
    let svc = Service::start(cfg).unwrap();
    let dev = peer(port);
    let (acks, _sub) = ack_watch(&dev);
    std::thread::sleep(Duration::from_millis(500));
    // 90 s of simulated walking as the agent would batch it.
    let rec = &exo_sim::simulate_sessions("hipexo10", 100.0, 12, 0..1, 1.5).unwrap()[0];
    let c = rec.channels.len();
    let key = device_key("f1", "walker", Stream::Imu).unwrap();
    let n_batches = rec.len() / N;
    for seq in 0..n_batches {
        let i0 = seq * N;
        let b = ImuBatch {
            fleet: "f1".into(),
            device: "walker".into(),
            session: "s1".into(),
            seq: seq as u64,
            sample_rate_hz: 100.0,
            layout: "hipexo10".into(),
            t_s: rec.t_s[i0..i0 + N].to_vec(),
            samples: (i0..i0 + N)
                .flat_map(|i| (0..c).map(move |j| (i, j)))
                .map(|(i, j)| rec.channels[j][i])
                .collect(),
        };
        dev.put(&key, b.encode().unwrap())
            .congestion_control(zenoh::qos::CongestionControl::Block)
            .wait()
            .unwrap();
    }
    wait_for("all acked", 20.0, || {
        acks.lock().unwrap().get("walker/s1") == Some(&(n_batches as u64 - 1))
    });
    let counters = svc.counters().clone();
    wait_for("the quiet session labelled", 60.0, || {
        counters.snapshot()["labelled_sessions"] >= 1
    });
    svc.stop().unwrap();
    let t = Tables::open(dir.path()).unwrap();
    let df = t
        .sql("SELECT COUNT(*) AS n, COUNT(phase) AS labelled, SUM(CASE WHEN heel_strike THEN 1 ELSE 0 END) AS hs FROM samples")
        .unwrap();
    let get = |c: &str| {
        df.column(c)
            .unwrap()
            .cast(&DataType::UInt64)
            .unwrap()
            .u64()
            .unwrap()
            .get(0)
            .unwrap()
    };
    assert_eq!(
        get("n"),
        (n_batches * N) as u64,
        "labelling kept every sample once"
    );
    assert!(get("labelled") > get("n") / 2, "{df}");
    assert!(get("hs") > 50, "{df}");
    let q = t
        .builtin("session-summary", &QueryParams::default())
        .unwrap();
    let strides = q
        .column("strides")
        .unwrap()
        .cast(&DataType::UInt64)
        .unwrap();
    assert!(strides.u64().unwrap().get(0).unwrap() > 40, "{q}");
}
