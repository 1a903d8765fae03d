//! Fuzzing every wire decoder: random and mutated inputs grown from a committed corpus
//! (`tests/golden/` and `tests/fuzz-corpus/`), with no panic — not even one the decoder
//! catches itself —, no input slower than a second and a bounded allocation per input.
//!
//! `make test` runs a short budget (`EXO_FUZZ_ITERS`, default 20,000 inputs per decoder); the
//! long run is `make fuzz` (10⁶ per decoder; `EXO_FUZZ_ITERS=N` for another count,
//! `EXO_FUZZ_SEED` for another sequence). An input that fails is written to
//! `target/fuzz-failures/` and named in the failure; add it to `tests/fuzz-corpus/` as the
//! regression test.

use exo_schemas::messages::JsonMessage;
use exo_schemas::{
    Ack, DeviceStatus, GaitEvent, ImuBatch, JointTarget, ModelManifest, ModelUpdate, PhaseEstimate,
    TrajectoryTemplate,
};
use std::alloc::{GlobalAlloc, Layout, System};
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicU64, AtomicUsize, Ordering};
use std::time::{Duration, Instant};

/// Counts the bytes allocated and the peak in use (reset before each input).
struct Counting;
static IN_USE: AtomicUsize = AtomicUsize::new(0);
static PEAK: AtomicUsize = AtomicUsize::new(0);

// SAFETY: forwards to the system allocator; only counts.
unsafe impl GlobalAlloc for Counting {
    unsafe fn alloc(&self, l: Layout) -> *mut u8 {
        let p = unsafe { System.alloc(l) };
        if !p.is_null() {
            let now = IN_USE.fetch_add(l.size(), Ordering::Relaxed) + l.size();
            PEAK.fetch_max(now, Ordering::Relaxed);
        }
        p
    }
    unsafe fn dealloc(&self, p: *mut u8, l: Layout) {
        unsafe { System.dealloc(p, l) };
        IN_USE.fetch_sub(l.size(), Ordering::Relaxed);
    }
}

#[global_allocator]
static ALLOC: Counting = Counting;

/// Panics seen anywhere, caught or not.
static PANICS: AtomicU64 = AtomicU64::new(0);

/// Most bytes one decode may have in use beyond what it started with: the largest payload cap
/// (a model update, 128 MiB) is never reached by the corpus' inputs, so a decode that allocates
/// more than this for an input of a few kilobytes is a bug.
const MAX_ALLOC: usize = 64 << 20;
const MAX_TIME: Duration = Duration::from_secs(1);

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

/// One mutation of `x` (sometimes spliced with `other`).
fn mutate(rng: &mut Rng, x: &mut Vec<u8>, other: &[u8]) {
    const INTERESTING: [u8; 8] = [0, 1, 0x7f, 0x80, 0xff, b'9', b'[', b'"'];
    match rng.below(10) {
        0 | 1 => {
            // Bit flips.
            for _ in 0..1 + rng.below(4) {
                if !x.is_empty() {
                    let i = rng.below(x.len());
                    x[i] ^= 1 << rng.below(8);
                }
            }
        }
        2 => {
            if !x.is_empty() {
                let i = rng.below(x.len());
                x[i] = INTERESTING[rng.below(INTERESTING.len())];
            }
        }
        3 => {
            // A little-endian u32 (IPC lengths, offsets) set to an extreme.
            if x.len() >= 4 {
                let i = rng.below(x.len() - 3) & !3;
                let v: u32 = [0, 1, 0x7fff_ffff, 0xffff_ffff, 0x8000_0000, 8][rng.below(6)];
                x[i..i + 4].copy_from_slice(&v.to_le_bytes());
            }
        }
        4 => {
            let i = rng.below(x.len() + 1);
            let n = 1 + rng.below(16);
            let ins: Vec<u8> = (0..n).map(|_| rng.next() as u8).collect();
            x.splice(i..i, ins);
        }
        5 => {
            if !x.is_empty() {
                let i = rng.below(x.len());
                let n = 1 + rng.below((x.len() - i).min(64));
                x.drain(i..i + n);
            }
        }
        6 => {
            // Duplicate a chunk.
            if !x.is_empty() {
                let i = rng.below(x.len());
                let n = 1 + rng.below((x.len() - i).min(64));
                let chunk = x[i..i + n].to_vec();
                let j = rng.below(x.len() + 1);
                x.splice(j..j, chunk);
            }
        }
        7 => {
            // Splice: a head of this input, a tail of another.
            if !other.is_empty() {
                let i = rng.below(x.len() + 1);
                let j = rng.below(other.len());
                x.truncate(i);
                x.extend_from_slice(&other[j..]);
            }
        }
        8 => {
            let n = rng.below(x.len() + 1);
            x.truncate(n);
        }
        _ => {
            // JSON-aware: a number made huge or negative, or a value nested deep.
            if let Some(i) = (0..8)
                .map(|_| rng.below(x.len().max(1)))
                .find(|&i| x.get(i).is_some_and(u8::is_ascii_digit))
            {
                let rep: &[u8] = [
                    &b"18446744073709551616"[..],
                    b"-1",
                    b"1e999",
                    b"0.0000001",
                    b"+5",
                ][rng.below(5)];
                x.splice(i..i + 1, rep.iter().copied());
            } else if let Some(i) = x.iter().position(|&b| b == b':') {
                let d = 1 + rng.below(200);
                let v = [vec![b'['; d], b"1".to_vec(), vec![b']'; d]].concat();
                x.splice(i + 1..i + 1, v);
            }
        }
    }
}

/// A decoder under test: decodes, and for what it accepts checks that it re-encodes and decodes
/// to the same value; true when it accepted the input.
type Decoder = fn(&[u8]) -> bool;

fn json<T: JsonMessage + PartialEq + std::fmt::Debug>(b: &[u8]) -> bool {
    let Ok(m) = T::decode(b) else { return false };
    let again =
        T::decode(&m.encode().expect("an accepted message re-encodes")).expect("and decodes");
    assert_eq!(again, m, "round trip of an accepted {}", T::KIND);
    true
}

fn imu(b: &[u8]) -> bool {
    let Ok(m) = ImuBatch::decode(b) else {
        return false;
    };
    m.validate().expect("an accepted batch validates");
    let again = ImuBatch::decode(&m.encode().expect("re-encodes")).expect("and decodes");
    assert_eq!(again.seq, m.seq);
    assert_eq!(again.t_s, m.t_s);
    true
}

fn model_update(b: &[u8]) -> bool {
    let Ok(u) = ModelUpdate::decode(b) else {
        return false;
    };
    assert_eq!(
        exo_schemas::signing::sha256_hex(&u.onnx),
        u.manifest.onnx_sha256
    );
    true
}

/// The seeds of one decoder: files of `dir` (or of the corpus roots) ending in one of `ext`.
fn corpus(dir: &str, ext: &[&str]) -> Vec<Vec<u8>> {
    let root = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("tests");
    let mut out = Vec::new();
    for d in ["golden", "fuzz-corpus"] {
        let p = root.join(d).join(dir);
        let p = if p.is_dir() { p } else { root.join(d) };
        let Ok(rd) = std::fs::read_dir(&p) else {
            continue;
        };
        let mut files: Vec<PathBuf> = rd
            .flatten()
            .map(|e| e.path())
            .filter(|f| f.is_file())
            .collect();
        files.sort();
        for f in files {
            let name = f.file_name().unwrap().to_string_lossy().to_string();
            if ext.iter().any(|e| name.ends_with(e)) {
                out.push(std::fs::read(&f).unwrap());
            }
        }
    }
    out
}

fn iterations() -> u64 {
    std::env::var("EXO_FUZZ_ITERS")
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(20_000)
}

/// Fuzzes one decoder; returns (inputs, accepted, slowest, most bytes allocated).
fn fuzz(name: &str, dec: Decoder, seeds: &[Vec<u8>]) -> (u64, u64, Duration, usize) {
    assert!(!seeds.is_empty(), "{name}: no corpus");
    let seed = std::env::var("EXO_FUZZ_SEED")
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(0x5eed_u64);
    let mut rng = Rng(seed
        ^ name.bytes().fold(0xcbf2_9ce4_8422_2325u64, |h, b| {
            (h ^ b as u64).wrapping_mul(0x100_0000_01b3)
        }));
    let n = iterations();
    let (mut slowest, mut most, mut accepted) = (Duration::ZERO, 0usize, 0u64);
    let mut pool: Vec<Vec<u8>> = seeds.to_vec();
    for i in 0..n {
        let mut x = if i % 16 == 15 {
            // Now and then pure noise.
            (0..rng.below(512)).map(|_| rng.next() as u8).collect()
        } else {
            pool[rng.below(pool.len())].clone()
        };
        let other = pool[rng.below(pool.len())].clone();
        for _ in 0..1 + rng.below(3) {
            mutate(&mut rng, &mut x, &other);
        }
        let before = IN_USE.load(Ordering::Relaxed);
        PEAK.store(before, Ordering::Relaxed);
        let panics = PANICS.load(Ordering::Relaxed);
        let t = Instant::now();
        let r = std::panic::catch_unwind(|| dec(&x));
        let took = t.elapsed();
        let used = PEAK.load(Ordering::Relaxed).saturating_sub(before);
        accepted += u64::from(r.as_ref().is_ok_and(|a| *a));
        let failed = if r.is_err() || PANICS.load(Ordering::Relaxed) != panics {
            Some("a panic")
        } else if took > MAX_TIME {
            Some("slower than a second")
        } else if used > MAX_ALLOC {
            Some("allocated more than 64 MiB")
        } else {
            None
        };
        if let Some(why) = failed {
            let dir = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../target/fuzz-failures");
            std::fs::create_dir_all(&dir).unwrap();
            let p = dir.join(format!("{name}-{seed}-{i}.bin"));
            std::fs::write(&p, &x).unwrap();
            panic!(
                "{name}: input {i} ({} bytes): {why}; saved as {}",
                x.len(),
                p.display()
            );
        }
        slowest = slowest.max(took);
        most = most.max(used);
        // Keep a few mutants as seeds for later ones (the pool stays small).
        if rng.below(64) == 0 && pool.len() < 256 {
            pool.push(x);
        }
    }
    (n, accepted, slowest, most)
}

fn run(name: &str, dec: Decoder, seeds: Vec<Vec<u8>>) {
    std::panic::set_hook(Box::new(|_| {
        PANICS.fetch_add(1, Ordering::Relaxed);
    }));
    let t = Instant::now();
    let (n, accepted, slowest, most) = fuzz(name, dec, &seeds);
    eprintln!(
        "fuzz {name}: {n} inputs ({accepted} accepted) in {:.1} s, 0 panics, slowest {:.2} ms, most allocated {} KiB",
        t.elapsed().as_secs_f64(),
        slowest.as_secs_f64() * 1e3,
        most / 1024
    );
}

/// The seeds of one JSON message kind (its golden file and corpus files), plus the other
/// kinds' for splicing now and then.
fn jsons(kind: &str) -> Vec<Vec<u8>> {
    let mine = corpus("json", &[&format!("{kind}.json")]);
    let mut all = mine.clone();
    all.extend(mine.iter().cycle().take(8 * mine.len()).cloned());
    all.extend(corpus("json", &[".json"]));
    all
}

#[test]
fn fuzz_imu_batch() {
    run("imu_batch", imu, corpus("imu", &[".arrows"]));
}

#[test]
fn fuzz_json_messages() {
    run(
        "phase_estimate",
        json::<PhaseEstimate>,
        jsons("phase_estimate"),
    );
    run("gait_event", json::<GaitEvent>, jsons("gait_event"));
    run("joint_target", json::<JointTarget>, jsons("joint_target"));
    run("ack", json::<Ack>, jsons("ack"));
    run(
        "device_status",
        json::<DeviceStatus>,
        jsons("device_status"),
    );
}

#[test]
fn fuzz_manifest_template_and_model_update() {
    run(
        "model_manifest",
        json::<ModelManifest>,
        jsons("model_manifest"),
    );
    run(
        "trajectory_template",
        json::<TrajectoryTemplate>,
        jsons("trajectory_template"),
    );
    run("model_update", model_update, corpus("update", &[".bin"]));
}

/// The committed regression inputs (the findings of the black-box run among them) are refused.
#[test]
fn the_corpus_regressions_are_refused() {
    let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fuzz-corpus/regressions");
    let mut n = 0;
    for e in std::fs::read_dir(&dir).unwrap().flatten() {
        let b = std::fs::read(e.path()).unwrap();
        let name = e.file_name().to_string_lossy().to_string();
        let refused = if name.ends_with(".arrows") {
            ImuBatch::decode(&b).is_err()
        } else {
            PhaseEstimate::decode(&b).is_err()
                && DeviceStatus::decode(&b).is_err()
                && Ack::decode(&b).is_err()
        };
        assert!(refused, "{name} was accepted");
        n += 1;
    }
    assert!(n >= 3, "{n} regression inputs");
    // The same batch as pyarrow writes it, canonical, decodes (Python clients stay welcome).
    let ok = std::fs::read(
        Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fuzz-corpus/imu/hipexo10_seq5.arrows"),
    )
    .unwrap();
    let b = ImuBatch::decode(&ok).unwrap();
    assert_eq!(
        (b.seq, b.n_samples(), b.layout.as_str()),
        (5, 10, "hipexo10")
    );
    for name in ["device_status.json", "joint_target.json"] {
        let t = std::fs::read(
            Path::new(env!("CARGO_MANIFEST_DIR"))
                .join("tests/fuzz-corpus/json")
                .join(name),
        )
        .unwrap();
        let ok = DeviceStatus::decode(&t).is_ok() || JointTarget::decode(&t).is_ok();
        assert!(ok, "{name} is a valid message");
    }
}
