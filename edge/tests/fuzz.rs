//! Fuzzing the spool's files (power loss leaves torn and flipped bytes): a spool folder whose
//! segment files or ack watermarks are damaged opens without a panic and recovers only
//! records it wrote. `EXO_FUZZ_ITERS` damaged folders (default 1,000; `make fuzz` 10⁶).

use exo_edge::spool::{Spool, SpoolConfig};
use std::collections::BTreeSet;
use std::path::Path;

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

fn key(p: &[u8]) -> Option<(String, u64)> {
    let s = std::str::from_utf8(p).ok()?;
    let (a, b) = s.split_once(':')?;
    Some((a.to_string(), b.parse().ok()?))
}

fn cfg(dir: &Path) -> SpoolConfig {
    SpoolConfig {
        dir: dir.to_path_buf(),
        segment_batches: 4,
        fsync_every: 1,
        ..Default::default()
    }
}

#[test]
fn fuzz_spool_files() {
    let iters: u64 = std::env::var("EXO_FUZZ_ITERS")
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(1_000);
    let src = tempfile::tempdir().unwrap();
    let written: BTreeSet<(String, u64)> = (0..10).map(|s| ("s1".to_string(), s)).collect();
    {
        let mut sp = Spool::open_with(cfg(src.path()), key).unwrap();
        for (s, q) in &written {
            sp.append(s, *q, format!("{s}:{q}:{}", "x".repeat(40)).as_bytes())
                .unwrap();
        }
        sp.ack("s1", 2).unwrap();
    }
    let files: Vec<_> = std::fs::read_dir(src.path())
        .unwrap()
        .flatten()
        .map(|e| (e.file_name(), std::fs::read(e.path()).unwrap()))
        .collect();
    assert!(
        files.len() >= 3,
        "segments and the ack file: {}",
        files.len()
    );
    let mut rng = Rng(0xfeed_beef);
    let t = std::time::Instant::now();
    for i in 0..iters {
        let d = tempfile::tempdir().unwrap();
        let victim = rng.below(files.len());
        for (k, (name, bytes)) in files.iter().enumerate() {
            let mut b = bytes.clone();
            if k == victim {
                for _ in 0..1 + rng.below(3) {
                    match rng.below(4) {
                        0 if !b.is_empty() => {
                            let j = rng.below(b.len());
                            b[j] ^= 1 << rng.below(8);
                        }
                        1 => {
                            let n = rng.below(b.len() + 1);
                            b.truncate(n);
                        }
                        2 if b.len() >= 4 => {
                            let j = rng.below(b.len() - 3);
                            b[j..j + 4].copy_from_slice(&0xffff_ffffu32.to_le_bytes());
                        }
                        _ => {
                            let j = rng.below(b.len() + 1);
                            let ins: Vec<u8> =
                                (0..1 + rng.below(16)).map(|_| rng.next() as u8).collect();
                            b.splice(j..j, ins);
                        }
                    }
                }
            }
            std::fs::write(d.path().join(name), b).unwrap();
        }
        // Opening never panics; what it recovers is records it wrote, never more.
        match Spool::open_with(cfg(d.path()), key) {
            Ok(mut sp) => {
                assert!(
                    sp.depth() <= written.len() as u64,
                    "input {i}: depth {}",
                    sp.depth()
                );
                let now = std::time::Instant::now() + std::time::Duration::from_secs(10);
                for o in sp.due(now).unwrap_or_default() {
                    assert!(
                        written.contains(&(o.session.clone(), o.seq)),
                        "input {i}: recovered a record never written ({}, {})",
                        o.session,
                        o.seq
                    );
                    assert!(o
                        .payload
                        .starts_with(format!("{}:{}:", o.session, o.seq).as_bytes()));
                }
            }
            Err(e) => {
                // A typed error naming what is wrong is fine too.
                assert!(!e.to_string().is_empty());
            }
        }
    }
    eprintln!(
        "fuzz spool: {iters} damaged folders in {:.1} s, 0 panics",
        t.elapsed().as_secs_f64()
    );
}
