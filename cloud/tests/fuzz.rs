//! Fuzzing the cloud's file decoders: WAL segments (torn, bit-flipped, spliced) and the
//! service config. Every input is refused or read without a panic; what the WAL reader keeps
//! is a prefix of intact records. `EXO_FUZZ_ITERS` inputs each (default 2,000; `make fuzz`
//! runs 10⁶).

use exo_cloud::service::CloudConfig;
use exo_cloud::store::Decoded;
use exo_cloud::wal::{self, RecordKind, SegmentWriter};
use exo_schemas::messages::JsonMessage;
use exo_schemas::{Ack, ImuBatch};
use std::time::Instant;

struct Rng(u64);
impl Rng {
    fn next(&mut self) -> u64 {
        self.0 ^= self.0 << 13;
        self.0 ^= self.0 >> 7;
        self.0 ^= self.0 << 17;
        self.0
    }
    fn below(&mut self, n: usize) -> usize {
        (self.next() % n.max(1) as u64) as usize
    }
}

fn iterations() -> u64 {
    std::env::var("EXO_FUZZ_ITERS")
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(2_000)
}

fn mutate(rng: &mut Rng, x: &mut Vec<u8>) {
    for _ in 0..1 + rng.below(3) {
        match rng.below(5) {
            0 | 1 if !x.is_empty() => {
                let i = rng.below(x.len());
                x[i] ^= 1 << rng.below(8);
            }
            2 => {
                let n = rng.below(x.len() + 1);
                x.truncate(n);
            }
            3 if x.len() >= 4 => {
                let i = rng.below(x.len() - 3);
                let v: u32 = [0, 0xffff_ffff, 0x7fff_ffff, 1 << 24][rng.below(4)];
                x[i..i + 4].copy_from_slice(&v.to_le_bytes());
            }
            _ => {
                let i = rng.below(x.len() + 1);
                let ins: Vec<u8> = (0..1 + rng.below(32)).map(|_| rng.next() as u8).collect();
                x.splice(i..i, ins);
            }
        }
    }
}

fn batch(seq: u64) -> ImuBatch {
    let c = exo_schemas::layout("hipexo10").unwrap().n_channels();
    ImuBatch {
        fleet: "f1".into(),
        device: "d1".into(),
        session: "s1".into(),
        seq,
        sample_rate_hz: 100.0,
        layout: "hipexo10".into(),
        t_s: (0..10)
            .map(|i| seq as f64 * 0.1 + i as f64 * 0.01)
            .collect(),
        samples: (0..10 * c).map(|k| k as f32 * 0.01).collect(),
    }
}

#[test]
fn fuzz_wal_segments() {
    let dir = tempfile::tempdir().unwrap();
    let mut w = SegmentWriter::create(dir.path(), 0).unwrap();
    let ack = Ack {
        fleet: "f1".into(),
        device: "d1".into(),
        session: "s1".into(),
        seq: 3,
    };
    let mut n_records = 0;
    for seq in 0..4 {
        w.append(RecordKind::Imu, 1000 + seq, &batch(seq).encode().unwrap())
            .unwrap();
        w.append(RecordKind::Phase, 1000 + seq, &ack.encode().unwrap())
            .unwrap();
        n_records += 2;
    }
    w.sync().unwrap();
    drop(w);
    let path = wal::segment_path(dir.path(), 0);
    let good = std::fs::read(&path).unwrap();
    let all = wal::read_segment(&path).unwrap();
    assert_eq!((all.records.len(), all.torn_bytes), (n_records, 0));
    let mut rng = Rng(0x1234_5678);
    let t = Instant::now();
    let target = dir.path().join("fuzz.wal");
    for i in 0..iterations() {
        let mut x = good.clone();
        mutate(&mut rng, &mut x);
        std::fs::write(&target, &x).unwrap();
        let r = wal::read_segment(&target).unwrap();
        // What is kept is an intact prefix of the original records (a flipped bit fails its
        // CRC), and kept plus torn bytes are the file.
        assert!(r.records.len() <= n_records, "input {i}");
        for (a, b) in r.records.iter().zip(&all.records) {
            assert!(
                a.kind == b.kind && a.received_ms == b.received_ms && a.payload == b.payload,
                "input {i}: a record that is not the original's"
            );
        }
        let kept: u64 = r
            .records
            .iter()
            .map(|rec| 21 + rec.payload.len() as u64)
            .sum();
        assert_eq!(kept + r.torn_bytes, x.len() as u64, "input {i}");
        for rec in &r.records {
            // A record that passed its CRC decodes, or is refused, never panics.
            let _ = Decoded::of(rec);
        }
    }
    eprintln!(
        "fuzz wal_segment: {} inputs in {:.1} s, 0 panics",
        iterations(),
        t.elapsed().as_secs_f64()
    );
}

#[test]
fn fuzz_the_service_config() {
    let example =
        std::fs::read(concat!(env!("CARGO_MANIFEST_DIR"), "/config/example.json5")).unwrap();
    assert!(
        CloudConfig::from_file(std::path::Path::new(concat!(
            env!("CARGO_MANIFEST_DIR"),
            "/config/example.json5"
        )))
        .is_ok(),
        "the example parses"
    );
    let dir = tempfile::tempdir().unwrap();
    let p = dir.path().join("cloud.json5");
    let mut rng = Rng(0x9abc_def0);
    let (mut ok, t) = (0, Instant::now());
    for _ in 0..iterations() {
        let mut x = example.clone();
        mutate(&mut rng, &mut x);
        std::fs::write(&p, &x).unwrap();
        if let Ok(c) = CloudConfig::from_file(&p) {
            let _ = c.validate();
            ok += 1;
        }
    }
    eprintln!(
        "fuzz cloud_config: {} inputs ({ok} parsed) in {:.1} s, 0 panics",
        iterations(),
        t.elapsed().as_secs_f64()
    );
}
