//! The Transformer's linear layers at batch one: `y[.., n] = Σ_k x[.., k] W[k, n]` with a
//! constant `W` and a dozen token rows, followed in the graph by the bias, and then a ReLU or
//! the residual addition.
//!
//! tract 0.23 runs these as a packing op for the activations (`OptMatMulPack`) and a general
//! matrix kernel. With 13 rows the kernel reaches about 20 G multiply-adds/s on one core
//! here: 9.8 ms of the `paper` preset's 10.9 ms inference (51 products, 15.5 M weights read
//! every tick; `exo-edge bench --profile`). This op packs the weights once, at load, into
//! panels of 32 columns (AVX-512) or 16 (AVX2) and keeps every row of the tile in registers
//! (up to 14 rows × 32 columns): each weight is read once per inference, each activation is a
//! broadcast operand of the multiply-add, nothing is packed per tick, and the bias, ReLU and
//! residual addition that follow the product in the graph are applied to the tile before it is
//! stored. The sums run over `k` in order with fused multiply-adds, as tract's kernels do, so
//! outputs differ from tract's by rounding only.
//!
//! It is put in place of tract's `EinSum` in the decluttered model, before code generation
//! ([`replace`]); on a CPU without AVX2 and FMA (or with [`Kernels::Tract`]) nothing is
//! replaced and tract's own kernels run.

use std::sync::atomic::{AtomicU8, Ordering};
use tract_onnx::tract_core::internal::*;
use tract_onnx::tract_core::ops::binary::{BinMiniOp, TypedBinOp};
use tract_onnx::tract_core::ops::einsum::EinSum;
use tract_onnx::tract_core::ops::math::{Add, Max};

/// Which kernels the linear layers of models loaded from now on run on.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Kernels {
    /// The widest tile this CPU has (AVX-512, else AVX2 + FMA), else tract's (the default).
    Auto,
    /// The AVX2 tile even where AVX-512 exists (tract's where AVX2 is missing), to time it.
    Avx2,
    /// tract's own matrix kernels.
    Tract,
}

static KERNELS: AtomicU8 = AtomicU8::new(0);

/// Chooses the kernels for models loaded from now on (the agent keeps [`Kernels::Auto`];
/// `exo-edge bench --linear-kernels` sets the others for comparison).
pub fn set_kernels(k: Kernels) {
    let v = match k {
        Kernels::Auto => 0,
        Kernels::Avx2 => 1,
        Kernels::Tract => 2,
    };
    KERNELS.store(v, Ordering::Relaxed);
}

/// The tile this process uses for models loaded now, or `None` for tract's kernels.
fn chosen() -> Option<Isa> {
    let isa = Isa::detect()?;
    match KERNELS.load(Ordering::Relaxed) {
        0 => Some(isa),
        1 => Some(Isa::Avx2),
        _ => None,
    }
}

/// What the linear layers of models loaded now run on: `"avx512 tiles"`, `"avx2 tiles"` or
/// `"tract"`.
pub fn kernels() -> &'static str {
    match chosen() {
        Some(Isa::Avx512) => "avx512 tiles",
        Some(Isa::Avx2) => "avx2 tiles",
        None => "tract",
    }
}

/// Most rows of one tile (the AVX-512 tile keeps 14 × 2 accumulators in 28 of 32 registers).
const MAX_ROWS: usize = 14;

/// The instruction set a [`PackedLinear`] was packed for.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
#[cfg_attr(not(target_arch = "x86_64"), allow(dead_code))]
pub(crate) enum Isa {
    /// 32-column panels, tiles of up to 14 rows.
    Avx512,
    /// 16-column panels, tiles of up to 6 rows (12 accumulators of 16 registers).
    Avx2,
}

impl Isa {
    /// The best this CPU has, or `None` (tract's kernels are kept).
    pub(crate) fn detect() -> Option<Isa> {
        #[cfg(target_arch = "x86_64")]
        {
            if std::arch::is_x86_feature_detected!("avx512f") {
                return Some(Isa::Avx512);
            }
            if std::arch::is_x86_feature_detected!("avx2")
                && std::arch::is_x86_feature_detected!("fma")
            {
                return Some(Isa::Avx2);
            }
        }
        None
    }

    fn nr(self) -> usize {
        match self {
            Isa::Avx512 => 32,
            Isa::Avx2 => 16,
        }
    }

    fn max_rows(self) -> usize {
        match self {
            Isa::Avx512 => MAX_ROWS,
            Isa::Avx2 => 6,
        }
    }
}

/// What follows the product and the bias in the same op.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub(crate) enum Tail {
    /// Nothing.
    None,
    /// `max(y, 0)`.
    Relu,
    /// `y + r` with a second input `r` of the output's shape.
    Residual,
}

/// Weights packed in column panels, 64-byte aligned.
#[derive(Debug)]
struct Panels {
    data: Vec<f32>,
    offset: usize,
}

impl Panels {
    fn new(len: usize) -> Panels {
        let data = vec![0f32; len + 16];
        let offset = data.as_ptr().align_offset(64).min(15);
        Panels { data, offset }
    }

    fn as_slice(&self) -> &[f32] {
        &self.data[self.offset..]
    }

    fn as_mut_slice(&mut self) -> &mut [f32] {
        &mut self.data[self.offset..]
    }
}

/// `y = x · W + b`, then [`Tail`], for an f32 `x` of shape `[.., K]` and a constant `W`.
#[derive(Debug, Clone)]
pub(crate) struct PackedLinear {
    isa: Isa,
    k: usize,
    n: usize,
    /// `panels[(p · K + kk) · nr + j] = W[kk, p · nr + j]`, zero past `n`.
    panels: Arc<Panels>,
    /// The bias (zeros without one), padded with zeros to a whole number of panels.
    bias: Arc<Vec<f32>>,
    tail: Tail,
    /// The output's shape (the product's `[m, n]` with the graph's unit axes).
    out_shape: TVec<usize>,
}

impl PartialEq for PackedLinear {
    fn eq(&self, other: &Self) -> bool {
        self.isa == other.isa
            && self.k == other.k
            && self.n == other.n
            && self.tail == other.tail
            && self.out_shape == other.out_shape
            && Arc::ptr_eq(&self.panels, &other.panels)
            && Arc::ptr_eq(&self.bias, &other.bias)
    }
}

impl Eq for PackedLinear {}

impl PackedLinear {
    /// Packs `w` (`[k, n]` row-major, or `[n, k]` when `p.transposed`) for `isa`.
    fn new(
        isa: Isa,
        w: &[f32],
        p: &Shape2,
        bias: Option<&[f32]>,
        tail: Tail,
        out_shape: TVec<usize>,
    ) -> TractResult<PackedLinear> {
        let (k, n, transposed) = (p.k, p.n, p.transposed);
        ensure!(
            w.len() == k * n,
            "weights of {} values for {k} × {n}",
            w.len()
        );
        ensure!(k > 0 && n > 0, "empty product {k} × {n}");
        let nr = isa.nr();
        let npan = n.div_ceil(nr);
        let mut panels = Panels::new(npan * k * nr);
        let dst = panels.as_mut_slice();
        for kk in 0..k {
            for col in 0..n {
                let v = if transposed {
                    w[col * k + kk]
                } else {
                    w[kk * n + col]
                };
                let (p, j) = (col / nr, col % nr);
                dst[(p * k + kk) * nr + j] = v;
            }
        }
        let mut b = vec![0f32; npan * nr];
        if let Some(bias) = bias {
            ensure!(
                bias.len() == n,
                "bias of {} values for {n} columns",
                bias.len()
            );
            b[..n].copy_from_slice(bias);
        }
        Ok(PackedLinear {
            isa,
            k,
            n,
            panels: Arc::new(panels),
            bias: Arc::new(b),
            tail,
            out_shape,
        })
    }

    /// `out[m, n]` from `x[m, k]` (and `residual[m, n]` with [`Tail::Residual`]).
    fn compute(&self, x: &[f32], residual: &[f32], out: &mut [f32]) {
        let job = self.job(x, residual, out);
        match self.isa {
            // SAFETY: an op of this ISA is only made after `Isa::detect` found it on this CPU
            // (`replace`, and the tests check before they force one).
            #[cfg(target_arch = "x86_64")]
            Isa::Avx512 => unsafe { x86::run_avx512(job) },
            #[cfg(target_arch = "x86_64")]
            Isa::Avx2 => unsafe { x86::run_avx2(job) },
            #[cfg(not(target_arch = "x86_64"))]
            _ => job.run_portable(self.isa.nr()),
        }
    }

    fn job<'a>(&'a self, x: &'a [f32], residual: &'a [f32], out: &'a mut [f32]) -> Job<'a> {
        let m = x.len() / self.k;
        debug_assert_eq!(x.len(), m * self.k);
        debug_assert_eq!(out.len(), m * self.n);
        debug_assert!(self.tail != Tail::Residual || residual.len() == out.len());
        Job {
            x,
            residual,
            out,
            m,
            k: self.k,
            n: self.n,
            panels: self.panels.as_slice(),
            bias: &self.bias,
            tail: self.tail,
            max_rows: self.isa.max_rows(),
        }
    }
}

/// One product's buffers and sizes, handed to the ISA's driver.
struct Job<'a> {
    x: &'a [f32],
    residual: &'a [f32],
    out: &'a mut [f32],
    m: usize,
    k: usize,
    n: usize,
    panels: &'a [f32],
    bias: &'a [f32],
    tail: Tail,
    max_rows: usize,
}

impl Job<'_> {
    /// The row chunks: as few as the tile height allows, of sizes differing by at most one
    /// (13 rows: one tile of 13 with AVX-512, 5 + 4 + 4 with AVX2).
    #[inline(always)]
    fn chunks(&self) -> impl Iterator<Item = (usize, usize)> {
        let count = self.m.div_ceil(self.max_rows).max(1);
        let (base, extra) = (self.m / count, self.m % count);
        (0..count).map(move |c| {
            let rows = base + usize::from(c < extra);
            (c * base + c.min(extra), rows)
        })
    }

    /// Writes one tile's sums plus the bias and the tail to `out` (only `cols` valid columns).
    #[inline(always)]
    fn store<const NR: usize>(
        &mut self,
        acc: &[[f32; NR]; MAX_ROWS],
        row0: usize,
        rows: usize,
        col0: usize,
        cols: usize,
    ) {
        let bias = &self.bias[col0..col0 + cols];
        for (r, acc) in acc.iter().enumerate().take(rows) {
            let at = (row0 + r) * self.n + col0;
            let out = &mut self.out[at..at + cols];
            match self.tail {
                Tail::None => {
                    for ((o, a), b) in out.iter_mut().zip(acc).zip(bias) {
                        *o = a + b;
                    }
                }
                Tail::Relu => {
                    for ((o, a), b) in out.iter_mut().zip(acc).zip(bias) {
                        *o = (a + b).max(0.0);
                    }
                }
                Tail::Residual => {
                    let res = &self.residual[at..at + cols];
                    for (((o, a), b), q) in out.iter_mut().zip(acc).zip(bias).zip(res) {
                        *o = a + b + q;
                    }
                }
            }
        }
    }

    /// Plain loops in the same order (no tile kernel for this CPU; [`replace`] does not make
    /// the op there, this keeps `compute` total; the tests run it on x86_64 too).
    #[cfg_attr(all(target_arch = "x86_64", not(test)), allow(dead_code))]
    fn run_portable(mut self, nr: usize) {
        let npan = self.n.div_ceil(nr);
        let mut acc = [[0f32; 32]; MAX_ROWS];
        for p in 0..npan {
            let col0 = p * nr;
            let cols = nr.min(self.n - col0);
            for row in 0..self.m {
                for (j, a) in acc[0].iter_mut().enumerate().take(cols) {
                    *a = 0.0;
                    for kk in 0..self.k {
                        let w = self.panels[(p * self.k + kk) * nr + j];
                        *a = self.x[row * self.k + kk].mul_add(w, *a);
                    }
                }
                self.store::<32>(&acc, row, 1, col0, cols);
            }
        }
    }
}

#[cfg(target_arch = "x86_64")]
mod x86 {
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
}

impl Op for PackedLinear {
    fn name(&self) -> StaticName {
        "PackedLinear".into()
    }

    fn info(&self) -> TractResult<Vec<String>> {
        Ok(vec![format!(
            "{} × {} ({:?}, tail {:?})",
            self.k, self.n, self.isa, self.tail
        )])
    }

    fn validation(&self) -> Validation {
        Validation::Rounding
    }

    fn as_typed(&self) -> Option<&dyn TypedOp> {
        Some(self)
    }
}

impl EvalOp for PackedLinear {
    fn eval_out_of_plan(&self, inputs: TVec<TValue>) -> TractResult<Option<TVec<TValue>>> {
        Ok(Some(self.eval(&EvalContext::out_of_plan(), inputs)?))
    }

    fn eval(&self, _ctx: &EvalContext, inputs: TVec<TValue>) -> TractResult<TVec<TValue>> {
        let want = if self.tail == Tail::Residual { 2 } else { 1 };
        ensure!(
            inputs.len() == want,
            "PackedLinear takes {want} inputs, got {}",
            inputs.len()
        );
        let x = &inputs[0];
        let m = self.out_shape.iter().product::<usize>() / self.n;
        ensure!(
            x.datum_type() == f32::datum_type() && x.len() == m * self.k,
            "PackedLinear: input {:?} {:?}, expected f32 of {m} × {} values",
            x.datum_type(),
            x.shape(),
            self.k
        );
        let shape = &self.out_shape;
        let xv = x.try_as_plain_ram()?;
        let xs = xv.as_slice::<f32>()?;
        // SAFETY: every value of the output is written by `compute` (all m × n).
        let mut out = unsafe { Tensor::uninitialized::<f32>(shape)? };
        {
            let mut ov = out.try_as_plain_ram_mut()?;
            let os = ov.as_slice_mut::<f32>()?;
            if self.tail == Tail::Residual {
                let r = &inputs[1];
                ensure!(
                    r.shape() == &shape[..],
                    "PackedLinear: residual {:?}, output {:?}",
                    r.shape(),
                    shape
                );
                let rv = r.try_as_plain_ram()?;
                self.compute(xs, rv.as_slice::<f32>()?, os);
            } else {
                self.compute(xs, &[], os);
            }
        }
        Ok(tvec!(out.into_tvalue()))
    }
}

impl TypedOp for PackedLinear {
    fn as_op(&self) -> &dyn Op {
        self
    }

    fn as_op_mut(&mut self) -> &mut dyn Op {
        self
    }

    fn output_facts(&self, inputs: &[&TypedFact]) -> TractResult<TVec<TypedFact>> {
        let x = inputs
            .first()
            .ok_or_else(|| format_err!("PackedLinear without input"))?;
        ensure!(x.datum_type == f32::datum_type());
        let m = self.out_shape.iter().product::<usize>() / self.n;
        ensure!(x.shape.volume() == (m * self.k).to_dim());
        let shape: TVec<TDim> = self.out_shape.iter().map(|d| d.to_dim()).collect();
        if self.tail == Tail::Residual {
            ensure!(inputs.len() == 2 && inputs[1].shape.to_tvec() == shape);
        }
        Ok(tvec!(f32::fact(shape)))
    }
}

/// The other input of the sole successor of `outlet` when it is a binary `T` (and `outlet`
/// is not a model output): `(successor's output, other input)`.
fn sole_bin_successor<T: BinMiniOp>(
    model: &TypedModel,
    outlet: OutletId,
) -> TractResult<Option<(OutletId, OutletId)>> {
    if model.output_outlets()?.contains(&outlet) {
        return Ok(None);
    }
    let succ = model.outlet_successors(outlet);
    if succ.len() != 1 {
        return Ok(None);
    }
    let node = model.node(succ[0].node);
    let Some(bin) = node.op_as::<TypedBinOp>() else {
        return Ok(None);
    };
    if !bin.0.is::<T>() || node.inputs.len() != 2 || bin.1.is_some() {
        return Ok(None);
    }
    let other = node.inputs[1 - succ[0].slot];
    if other == outlet {
        return Ok(None);
    }
    Ok(Some((OutletId::new(node.id, 0), other)))
}

/// How an `EinSum` reads as `x[m, k] · W → y[m, n]` once its unit axes are left out: the
/// summed labels last in `x` and on one side of `W`, the kept labels of `x` then those of `W`
/// in the output, in order.
struct Shape2 {
    m: usize,
    k: usize,
    n: usize,
    /// `W` is stored `[n, k]`.
    transposed: bool,
    /// Position in the output of its first `n` axis (the bias's axes from there on).
    first_n: usize,
}

fn as_matrix_product(
    x: &[(char, usize)],
    w: &[(char, usize)],
    o: &[(char, usize)],
) -> Option<Shape2> {
    // A label of size 1 in one place and more in another is a broadcast: not a plain product.
    for (c, d) in x.iter().chain(w).chain(o) {
        let other = x.iter().chain(w).chain(o).find(|(c2, _)| c2 == c)?;
        if (*d == 1) != (other.1 == 1) {
            return None;
        }
    }
    let big = |v: &[(char, usize)]| -> Vec<(char, usize)> {
        v.iter().copied().filter(|(_, d)| *d != 1).collect()
    };
    let (x1, w1, o1) = (big(x), big(w), big(o));
    let has = |v: &[(char, usize)], c: char| v.iter().any(|(l, _)| *l == c);
    let ml: Vec<(char, usize)> = x1.iter().copied().filter(|(c, _)| !has(&w1, *c)).collect();
    let kl: Vec<(char, usize)> = x1.iter().copied().filter(|(c, _)| has(&w1, *c)).collect();
    let nl: Vec<(char, usize)> = w1.iter().copied().filter(|(c, _)| !has(&x1, *c)).collect();
    let cat = |a: &[(char, usize)], b: &[(char, usize)]| -> Vec<(char, usize)> {
        a.iter().chain(b).copied().collect()
    };
    if kl.is_empty() || nl.is_empty() || x1 != cat(&ml, &kl) || o1 != cat(&ml, &nl) {
        return None;
    }
    let transposed = if w1 == cat(&kl, &nl) {
        false
    } else if w1 == cat(&nl, &kl) {
        true
    } else {
        return None;
    };
    let prod = |v: &[(char, usize)]| v.iter().map(|(_, d)| d).product::<usize>();
    let first_n = o.iter().position(|(c, _)| *c == nl[0].0)?;
    Some(Shape2 {
        m: prod(&ml),
        k: prod(&kl),
        n: prod(&nl),
        transposed,
        first_n,
    })
}

/// The patch putting a [`PackedLinear`] in place of the `EinSum` at `id` and what follows it,
/// when it is a product of the input with a constant f32 weight ([`as_matrix_product`]).
fn candidate(model: &TypedModel, id: usize, isa: Isa) -> TractResult<Option<TypedModelPatch>> {
    let node = model.node(id);
    let Some(op) = node.op_as::<EinSum>() else {
        return Ok(None);
    };
    if op.q_params.is_some() || node.inputs.len() != 2 || op.operating_dt != f32::datum_type() {
        return Ok(None);
    }
    let Some(out_shape) = node.outputs[0].fact.shape.as_concrete().map(TVec::from) else {
        return Ok(None);
    };
    let (ins, outs) = op.axes.to_strs();
    let label = |s: &str, dims: &[usize]| -> Option<Vec<(char, usize)>> {
        (s.chars().count() == dims.len()).then(|| s.chars().zip(dims.iter().copied()).collect())
    };
    let Some(o) = label(&outs[0], &out_shape) else {
        return Ok(None);
    };
    for w_slot in 0..2 {
        let x_slot = 1 - w_slot;
        let wf = model.outlet_fact(node.inputs[w_slot])?;
        let xf = model.outlet_fact(node.inputs[x_slot])?;
        let Some(w) = wf.konst.clone() else { continue };
        if w.datum_type() != f32::datum_type()
            || xf.datum_type != f32::datum_type()
            || xf.konst.is_some()
        {
            continue;
        }
        let Some(xshape) = xf.shape.as_concrete() else {
            continue;
        };
        let (Some(x), Some(wl)) = (label(&ins[x_slot], xshape), label(&ins[w_slot], w.shape()))
        else {
            continue;
        };
        let Some(p) = as_matrix_product(&x, &wl, &o) else {
            continue;
        };
        // What follows: a bias over the output's `n` axes, then a ReLU or a residual addition.
        let same_shape = |outlet: OutletId| -> TractResult<bool> {
            Ok(model.outlet_fact(outlet)?.shape.as_concrete() == Some(&out_shape[..]))
        };
        let mut last = OutletId::new(id, 0);
        let mut bias: Option<Vec<f32>> = None;
        if let Some((next, other)) = sole_bin_successor::<Add>(model, last)? {
            if let Some(b) = &model.outlet_fact(other)?.konst {
                let s = b.shape();
                let rank = out_shape.len();
                let fits = s.len() <= rank
                    && (0..rank).all(|i| {
                        let d = if i + s.len() >= rank {
                            s[i + s.len() - rank]
                        } else {
                            1
                        };
                        if i < p.first_n {
                            d == 1
                        } else {
                            d == out_shape[i]
                        }
                    });
                if b.datum_type() == f32::datum_type() && fits && same_shape(next)? {
                    bias = Some(b.try_as_plain_ram()?.as_slice::<f32>()?.to_vec());
                    last = next;
                }
            }
        }
        let mut tail = Tail::None;
        let mut residual = None;
        if let Some((next, other)) = sole_bin_successor::<Max>(model, last)? {
            let zero = model.outlet_fact(other)?.konst.as_ref().is_some_and(|c| {
                c.datum_type() == f32::datum_type()
                    && c.try_as_plain_ram()
                        .ok()
                        .and_then(|v| {
                            v.as_slice::<f32>()
                                .ok()
                                .map(|s| s.iter().all(|&z| z == 0.0))
                        })
                        .unwrap_or(false)
            });
            if zero && same_shape(next)? {
                tail = Tail::Relu;
                last = next;
            }
        } else if let Some((next, other)) = sole_bin_successor::<Add>(model, last)? {
            let of = model.outlet_fact(other)?;
            if of.konst.is_none()
                && of.datum_type == f32::datum_type()
                && same_shape(other)?
                && same_shape(next)?
            {
                tail = Tail::Residual;
                residual = Some(other);
                last = next;
            }
        }
        let wv = w.try_as_plain_ram()?;
        let lin = PackedLinear::new(
            isa,
            wv.as_slice::<f32>()?,
            &p,
            bias.as_deref(),
            tail,
            out_shape.clone(),
        )?;
        debug_assert_eq!(p.m * p.n, out_shape.iter().product::<usize>());
        let mut patch = TypedModelPatch::default();
        let mut inputs = tvec!(patch.tap_model(model, node.inputs[x_slot])?);
        if let Some(r) = residual {
            inputs.push(patch.tap_model(model, r)?);
        }
        let name = model.node(last.node).name.clone();
        let wire = patch.wire_node(name, lin, &inputs)?[0];
        patch.shunt_outside(model, last, wire)?;
        return Ok(Some(patch));
    }
    Ok(None)
}

/// Puts a [`PackedLinear`] in place of every product of a constant 2-D f32 weight (with the
/// bias, ReLU or residual addition after it) in `model`, a decluttered model about to be
/// optimised; returns how many. Nothing is replaced on a CPU without AVX2 and FMA, or with
/// [`Kernels::Tract`].
pub(crate) fn replace(model: &mut TypedModel) -> TractResult<usize> {
    match chosen() {
        Some(isa) => replace_with(model, isa),
        None => Ok(0),
    }
}

fn replace_with(model: &mut TypedModel, isa: Isa) -> TractResult<usize> {
    let mut n = 0;
    'again: loop {
        for id in model.eval_order()? {
            if let Some(patch) = candidate(model, id, isa)? {
                patch.apply(model)?;
                n += 1;
                continue 'again;
            }
        }
        break;
    }
    model.compact()?;
    Ok(n)
}

#[cfg(test)]
mod tests {
    use super::*;
    use tract_onnx::tract_core::ops::math::{add, max};

    /// The ISAs this CPU can run (the tests force each one).
    fn isas() -> Vec<Isa> {
        let mut v = vec![];
        #[cfg(target_arch = "x86_64")]
        {
            if std::arch::is_x86_feature_detected!("avx512f") {
                v.push(Isa::Avx512);
            }
            if std::arch::is_x86_feature_detected!("avx2")
                && std::arch::is_x86_feature_detected!("fma")
            {
                v.push(Isa::Avx2);
            }
        }
        if v.is_empty() {
            eprintln!("no AVX2/AVX-512 on this CPU: the tile kernels are not used here");
        }
        v
    }

    fn values(n: usize, seed: usize) -> Vec<f32> {
        (0..n)
            .map(|i| (((i * 7919 + seed * 104_729) % 2003) as f32 / 2003.0 - 0.5) * 2.0)
            .collect()
    }

    #[test]
    fn the_tiles_equal_a_plain_product_at_every_shape_and_tail() {
        for isa in isas() {
            for &(m, k, n) in &[
                (1, 1, 1),
                (13, 96, 288),
                (13, 384, 33),
                (16, 7, 45),
                (29, 64, 17),
                (6, 1600, 96),
                (15, 5, 32),
            ] {
                for tail in [Tail::None, Tail::Relu, Tail::Residual] {
                    for transposed in [false, true] {
                        let w = values(k * n, 1);
                        let x = values(m * k, 2);
                        let b = values(n, 3);
                        let r = values(m * n, 4);
                        let p = Shape2 {
                            m,
                            k,
                            n,
                            transposed,
                            first_n: 1,
                        };
                        let op =
                            PackedLinear::new(isa, &w, &p, Some(&b), tail, tvec!(m, n)).unwrap();
                        let mut out = vec![f32::NAN; m * n];
                        op.compute(&x, &r, &mut out);
                        // The portable loops (the path of CPUs without the tiles) agree.
                        let mut plain = vec![f32::NAN; m * n];
                        op.job(&x, &r, &mut plain).run_portable(isa.nr());
                        for row in 0..m {
                            for col in 0..n {
                                let mut want = b[col] as f64;
                                let mut scale = 1.0 + want.abs();
                                for kk in 0..k {
                                    let wv = if transposed {
                                        w[col * k + kk]
                                    } else {
                                        w[kk * n + col]
                                    };
                                    want += x[row * k + kk] as f64 * wv as f64;
                                    scale += (x[row * k + kk] as f64 * wv as f64).abs();
                                }
                                match tail {
                                    Tail::None => {}
                                    Tail::Relu => want = want.max(0.0),
                                    Tail::Residual => want += r[row * n + col] as f64,
                                }
                                let got = out[row * n + col] as f64;
                                let p = plain[row * n + col] as f64;
                                assert!(
                                    (p - want).abs() <= (k + 1) as f64 * f32::EPSILON as f64 * scale,
                                    "portable {m}×{k}×{n} {tail:?} t={transposed} [{row},{col}]: {p} vs {want}"
                                );
                                assert!(
                                    // The bound of a k-term f32 sum (k · ε · Σ|terms|).
                                    (got - want).abs() <= (k + 1) as f64 * f32::EPSILON as f64 * scale,
                                    "{isa:?} {m}×{k}×{n} {tail:?} t={transposed} [{row},{col}]: {got} vs {want}"
                                );
                            }
                        }
                    }
                }
            }
        }
    }

    /// `x[1, 13, 24] · W[24, 40] + b`, then ReLU (`relu`) or a residual from a second input,
    /// then a second product with a weight stored `[n, k]` over two summed axes, as the
    /// exported graphs have them after tract's declutter.
    fn graph(relu: bool) -> TypedModel {
        let mut m = TypedModel::default();
        let x = m.add_source("x", f32::fact([1, 13, 24])).unwrap();
        let r = m.add_source("r", f32::fact([1, 13, 40])).unwrap();
        let w = m
            .add_const("w", Tensor::from_shape(&[24, 40], &values(960, 5)).unwrap())
            .unwrap();
        let b = m
            .add_const(
                "b",
                Tensor::from_shape(&[1, 1, 40], &values(40, 6)).unwrap(),
            )
            .unwrap();
        let e = m
            .wire_node(
                "mm",
                EinSum::new("amk,kn->amn".parse().unwrap(), f32::datum_type()),
                &[x, w],
            )
            .unwrap();
        let y = m.wire_node("bias", add(), &[e[0], b]).unwrap();
        let y = if relu {
            let z = m.add_const("zero", tensor3(&[[[0f32]]])).unwrap();
            m.wire_node("relu", max(), &[y[0], z]).unwrap()
        } else {
            m.wire_node("res", add(), &[r, y[0]]).unwrap()
        };
        let y = m
            .wire_node(
                "split",
                AxisOp::Reshape(2, tvec!(40.to_dim()), tvec!(8.to_dim(), 5.to_dim())),
                &y,
            )
            .unwrap();
        let w2 = m
            .add_const(
                "w2",
                Tensor::from_shape(&[6, 8, 5], &values(240, 7)).unwrap(),
            )
            .unwrap();
        let out = m
            .wire_node(
                "mm2",
                EinSum::new("cmak,nak->cmn".parse().unwrap(), f32::datum_type()),
                &[y[0], w2],
            )
            .unwrap();
        m.select_output_outlets(&out).unwrap();
        m
    }

    fn run(m: TypedModel) -> Vec<f32> {
        let x = Tensor::from_shape(&[1, 13, 24], &values(13 * 24, 8)).unwrap();
        let r = Tensor::from_shape(&[1, 13, 40], &values(13 * 40, 9)).unwrap();
        let out = m
            .into_runnable()
            .unwrap()
            .run(tvec!(x.into_tvalue(), r.into_tvalue()))
            .unwrap();
        out[0]
            .to_plain_array_view::<f32>()
            .unwrap()
            .iter()
            .copied()
            .collect()
    }

    #[test]
    fn the_replaced_graph_computes_what_tract_computes() {
        for isa in isas() {
            for relu in [true, false] {
                let mut m = graph(relu);
                m.declutter().unwrap();
                let mut ours = m.clone();
                let n = replace_with(&mut ours, isa).unwrap();
                assert_eq!(n, 2, "both products replaced ({isa:?}, relu {relu})");
                let names: Vec<String> = ours
                    .nodes()
                    .iter()
                    .map(|n| n.op.name().to_string())
                    .collect();
                assert!(!names.iter().any(|n| n == "EinSum"), "{names:?}");
                // The bias and the ReLU or residual addition went into the first product.
                assert!(!names.iter().any(|n| n == "Add" || n == "Max"), "{names:?}");
                ours.optimize().unwrap();
                m.optimize().unwrap();
                let (a, b) = (run(m), run(ours));
                assert_eq!(a.len(), 13 * 6);
                let worst = a
                    .iter()
                    .zip(&b)
                    .map(|(p, q)| (p - q).abs())
                    .fold(0.0, f32::max);
                assert!(
                    worst < 1e-4,
                    "{isa:?} relu {relu}: largest difference {worst}"
                );
            }
        }
    }

    #[test]
    fn a_product_of_two_activations_is_left_to_tract() {
        let mut m = TypedModel::default();
        let a = m.add_source("a", f32::fact([13, 24])).unwrap();
        let b = m.add_source("b", f32::fact([24, 13])).unwrap();
        let out = m
            .wire_node(
                "qk",
                EinSum::new("mk,kn->mn".parse().unwrap(), f32::datum_type()),
                &[a, b],
            )
            .unwrap();
        m.select_output_outlets(&out).unwrap();
        for isa in isas() {
            let mut c = m.clone();
            assert_eq!(replace_with(&mut c, isa).unwrap(), 0);
        }
    }
}
