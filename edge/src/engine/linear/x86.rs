//! The tile kernels: every row's accumulators in registers for the whole `k` loop.

use super::{Job, MAX_ROWS};

/// How far ahead of the tile the weights are prefetched, in floats (8 KiB). The weights
/// are read once per inference in one sequential stream; beyond L2 (the `paper` preset's
/// 62 MB) the hardware prefetchers alone delivered about 6 GB/s here, against 10–13 GB/s
/// of a plain read loop (`edge/bench/read_bandwidth.c`). With this, the preset's linear
/// layers went from 9.4–11.6 ms to 6.2–7.2 ms per inference (p50, one core, 1024 to 4096
/// floats alike within the noise).
const PREFETCH: usize = 2048;
use std::arch::x86_64::*;

/// `rows` (≤ 14) rows from `x` (row stride `ldx`) times one 32-column panel, summed over
/// `k` into `acc`.
#[target_feature(enable = "avx512f")]
unsafe fn tile_avx512<const MR: usize>(
    x: *const f32,
    ldx: usize,
    k: usize,
    panel: *const f32,
    acc: &mut [[f32; 32]; MAX_ROWS],
) {
    // SAFETY (whole body): the caller passes `MR` rows of `k` floats at stride `ldx` from
    // `x` and a panel of `k × 32` floats.
    unsafe {
        let mut a = [[_mm512_setzero_ps(); 2]; MR];
        let rows: [*const f32; MR] = std::array::from_fn(|r| x.add(r * ldx));
        let mut w = panel;
        for kk in 0..k {
            _mm_prefetch::<_MM_HINT_T0>(w.wrapping_add(PREFETCH) as *const i8);
            _mm_prefetch::<_MM_HINT_T0>(w.wrapping_add(PREFETCH + 16) as *const i8);
            let w0 = _mm512_loadu_ps(w);
            let w1 = _mm512_loadu_ps(w.add(16));
            for r in 0..MR {
                let xb = _mm512_set1_ps(*rows[r].add(kk));
                a[r][0] = _mm512_fmadd_ps(xb, w0, a[r][0]);
                a[r][1] = _mm512_fmadd_ps(xb, w1, a[r][1]);
            }
            w = w.add(32);
        }
        for r in 0..MR {
            _mm512_storeu_ps(acc[r].as_mut_ptr(), a[r][0]);
            _mm512_storeu_ps(acc[r].as_mut_ptr().add(16), a[r][1]);
        }
    }
}

/// As [`tile_avx512`] with 16-column panels and up to 6 rows.
#[target_feature(enable = "avx2,fma")]
unsafe fn tile_avx2<const MR: usize>(
    x: *const f32,
    ldx: usize,
    k: usize,
    panel: *const f32,
    acc: &mut [[f32; 16]; MAX_ROWS],
) {
    // SAFETY (whole body): as `tile_avx512`, with a panel of `k × 16` floats.
    unsafe {
        let mut a = [[_mm256_setzero_ps(); 2]; MR];
        let rows: [*const f32; MR] = std::array::from_fn(|r| x.add(r * ldx));
        let mut w = panel;
        for kk in 0..k {
            _mm_prefetch::<_MM_HINT_T0>(w.wrapping_add(PREFETCH) as *const i8);
            let w0 = _mm256_loadu_ps(w);
            let w1 = _mm256_loadu_ps(w.add(8));
            for r in 0..MR {
                let xb = _mm256_set1_ps(*rows[r].add(kk));
                a[r][0] = _mm256_fmadd_ps(xb, w0, a[r][0]);
                a[r][1] = _mm256_fmadd_ps(xb, w1, a[r][1]);
            }
            w = w.add(16);
        }
        for r in 0..MR {
            _mm256_storeu_ps(acc[r].as_mut_ptr(), a[r][0]);
            _mm256_storeu_ps(acc[r].as_mut_ptr().add(8), a[r][1]);
        }
    }
}

macro_rules! by_rows {
    ($tile:ident, $rows:expr, $($arg:expr),*) => {
        match $rows {
            1 => $tile::<1>($($arg),*),
            2 => $tile::<2>($($arg),*),
            3 => $tile::<3>($($arg),*),
            4 => $tile::<4>($($arg),*),
            5 => $tile::<5>($($arg),*),
            6 => $tile::<6>($($arg),*),
            7 => $tile::<7>($($arg),*),
            8 => $tile::<8>($($arg),*),
            9 => $tile::<9>($($arg),*),
            10 => $tile::<10>($($arg),*),
            11 => $tile::<11>($($arg),*),
            12 => $tile::<12>($($arg),*),
            13 => $tile::<13>($($arg),*),
            _ => $tile::<14>($($arg),*),
        }
    };
}

/// One driver per tile: every panel, every row chunk; the panel (`k × NR` floats) is read
/// from memory once and from the cache for the other chunks.
macro_rules! driver {
    ($(#[$doc:meta])* $name:ident, $feature:literal, $nr:literal, $tile:ident) => {
        $(#[$doc])*
        #[target_feature(enable = $feature)]
        pub(super) unsafe fn $name(mut job: Job<'_>) {
            const NR: usize = $nr;
            let npan = job.n.div_ceil(NR);
            let mut acc = [[0f32; NR]; MAX_ROWS];
            for p in 0..npan {
                let col0 = p * NR;
                let cols = NR.min(job.n - col0);
                for (row0, rows) in job.chunks() {
                    // SAFETY: `row0 + rows ≤ m` rows of `k` floats in `x`; panel `p`
                    // holds `k × NR` floats; `rows ≤ max_rows` of this tile.
                    unsafe {
                        let x = job.x.as_ptr().add(row0 * job.k);
                        let panel = job.panels.as_ptr().add(p * job.k * NR);
                        by_rows!($tile, rows, x, job.k, job.k, panel, &mut acc);
                    }
                    job.store::<NR>(&acc, row0, rows, col0, cols);
                }
            }
        }
    };
}

driver!(
    /// The AVX-512 driver (32-column panels, up to 14 rows per tile).
    run_avx512, "avx512f", 32, tile_avx512
);
driver!(
    /// The AVX2 driver (16-column panels, up to 6 rows per tile).
    run_avx2, "avx2,fma", 16, tile_avx2
);
