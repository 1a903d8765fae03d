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
//! ([`rewrite::replace`]); on a CPU without AVX2 and FMA (or with [`Kernels::Tract`]) nothing
//! is replaced and tract's own kernels run.
//!
//! * this file: the kernel choice, the packed weights and the tile job;
//! * `x86.rs`: the AVX-512 and AVX2 tile kernels;
//! * `op.rs`: [`PackedLinear`] as a tract op (evaluation, shapes);
//! * `rewrite.rs`: finding the products with their bias, ReLU and residual in a decluttered
//!   graph, and putting the op in their place.

use rewrite::Shape2;
use std::sync::atomic::{AtomicU8, Ordering};
use tract_onnx::tract_core::internal::*;
use tract_onnx::tract_core::ops::binary::{BinMiniOp, TypedBinOp};
use tract_onnx::tract_core::ops::einsum::EinSum;
use tract_onnx::tract_core::ops::math::{Add, Max};

mod op;
pub(crate) mod rewrite;
#[cfg(target_arch = "x86_64")]
mod x86;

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

#[cfg(test)]
mod tests {
    use super::rewrite::replace_with;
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
