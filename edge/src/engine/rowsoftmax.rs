//! A softmax over the last axis for tensors of many short rows: the Transformer's attention
//! weights (`[1, heads, tokens, tokens]`, rows of 13–16) and the terrain head.
//!
//! tract 0.23 has no row kernel for x86_64 and calls its reduce, exp-sum and scale kernels
//! once per row, each call costing more than the row's arithmetic: 28.8 µs per attention
//! softmax of `[1, 4, 13, 16]` in the `edge` model (116 µs of a 663 µs inference, 5 nodes,
//! `exo-edge bench --profile`). This op does the same three passes per row in plain loops
//! over the whole buffer (libm's `expf`, so no approximation is added) and is swapped in for
//! tract's `Softmax` after optimisation, where nothing else rewrites the graph.

use tract_onnx::tract_core::internal::*;
use tract_onnx::tract_core::ops::nn::{Softmax, SoftmaxKind};

/// Softmax over the last axis of a contiguous f32 tensor.
#[derive(Debug, Clone, PartialEq, Eq, Hash)]
pub(crate) struct RowSoftmax;

/// Below this, `exp` is under f32's smallest normal number (1.2e-38, e^−87.3): the term is
/// written as 0 instead (which moves no output by more than that), so the −1e9 logits of the
/// padded attention rows never reach libm's underflow handling.
const EXP_FLOOR: f32 = -87.0;

/// Every `row`-long row of `data` in place. On x86_64 with AVX2 the loops are compiled with
/// VEX-encoded instructions: between tract's AVX-512 matrix kernels, legacy-SSE scalar code
/// paid a state-transition penalty on every instruction (105 µs instead of 5 for one
/// attention softmax here, `perf annotate`).
fn softmax_rows(data: &mut [f32], row: usize) {
    #[cfg(target_arch = "x86_64")]
    if std::arch::is_x86_feature_detected!("avx2") {
        // SAFETY: the CPU has AVX2 (checked just above); the function is safe otherwise.
        unsafe { softmax_rows_avx2(data, row) };
        return;
    }
    softmax_rows_body(data, row)
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
unsafe fn softmax_rows_avx2(data: &mut [f32], row: usize) {
    softmax_rows_body(data, row)
}

#[inline(always)]
fn softmax_rows_body(data: &mut [f32], row: usize) {
    for r in data.chunks_exact_mut(row) {
        softmax_row(r);
    }
}

/// One row in place: `exp(x − max) / Σ exp(x − max)`.
#[inline(always)]
fn softmax_row(row: &mut [f32]) {
    let max = row.iter().fold(f32::NEG_INFINITY, |m, &x| m.max(x));
    let mut sum = 0.0f32;
    for x in row.iter_mut() {
        let d = *x - max;
        *x = if d < EXP_FLOOR { 0.0 } else { d.exp() };
        sum += *x;
    }
    let inv = sum.recip();
    for x in row.iter_mut() {
        *x *= inv;
    }
}

impl Op for RowSoftmax {
    fn name(&self) -> StaticName {
        "RowSoftmax".into()
    }

    fn as_typed(&self) -> Option<&dyn TypedOp> {
        Some(self)
    }
}

impl EvalOp for RowSoftmax {
    fn eval_out_of_plan(&self, inputs: TVec<TValue>) -> TractResult<Option<TVec<TValue>>> {
        Ok(Some(self.eval(&EvalContext::out_of_plan(), inputs)?))
    }

    fn eval(&self, _ctx: &EvalContext, inputs: TVec<TValue>) -> TractResult<TVec<TValue>> {
        let [input] = <[TValue; 1]>::try_from(inputs.into_vec())
            .map_err(|v| format_err!("RowSoftmax takes one input, got {}", v.len()))?;
        let mut t = input.into_tensor();
        ensure!(
            t.strides() == &*Tensor::natural_strides(t.shape()),
            "RowSoftmax needs a contiguous input"
        );
        let row = t.shape().last().copied().unwrap_or(1);
        if row > 0 {
            let mut plain = t.try_as_plain_ram_mut()?;
            softmax_rows(plain.as_slice_mut::<f32>()?, row);
        }
        Ok(tvec!(t.into_tvalue()))
    }
}

impl TypedOp for RowSoftmax {
    fn as_op(&self) -> &dyn Op {
        self
    }

    fn as_op_mut(&mut self) -> &mut dyn Op {
        self
    }

    fn output_facts(&self, inputs: &[&TypedFact]) -> TractResult<TVec<TypedFact>> {
        ensure!(inputs.len() == 1 && inputs[0].datum_type == f32::datum_type());
        Ok(tvec!(f32::fact(inputs[0].shape.clone())))
    }
}

/// Puts [`RowSoftmax`] in place of every f32 `Softmax` over the last axis of `model` (an
/// optimised model, just before it becomes a plan); returns how many were replaced.
pub(crate) fn replace(model: &mut TypedModel) -> TractResult<usize> {
    let mut n = 0;
    for id in 0..model.nodes().len() {
        let node = model.node(id);
        let Some(s) = node.op_as::<Softmax>() else {
            continue;
        };
        let fact = model.outlet_fact(node.inputs[0])?;
        if s.kind == SoftmaxKind::Softmax
            && s.quant_output_dt.is_none()
            && fact.datum_type == f32::datum_type()
            && fact.rank() >= 1
            && s.axes.as_slice() == [fact.rank() - 1]
        {
            model.node_mut(id).op = Box::new(RowSoftmax);
            n += 1;
        }
    }
    Ok(n)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A model of one softmax over `axis` of a `shape` input, optimised, with and without the
    /// replacement, run on the same values.
    fn both(shape: &[usize], axis: usize, x: &[f32]) -> (usize, Vec<f32>, Vec<f32>) {
        let mut m = TypedModel::default();
        let src = m.add_source("x", f32::fact(shape)).unwrap();
        let out = m
            .wire_node(
                "softmax",
                Softmax::new(tvec!(axis), None, SoftmaxKind::Softmax),
                &[src],
            )
            .unwrap();
        m.select_output_outlets(&out).unwrap();
        let m = m.into_optimized().unwrap();
        let input = Tensor::from_shape(shape, x).unwrap();
        let run = |m: TypedModel| -> Vec<f32> {
            let out = m
                .into_runnable()
                .unwrap()
                .run(tvec!(input.clone().into_tvalue()))
                .unwrap();
            out[0]
                .to_plain_array_view::<f32>()
                .unwrap()
                .iter()
                .copied()
                .collect()
        };
        let mut r = m.clone();
        let n = replace(&mut r).unwrap();
        (n, run(m), run(r))
    }

    fn values(n: usize) -> Vec<f32> {
        // Logits of a few units, with −1e9 padding in some places (as the edge rewrite pads
        // the attention's rows).
        (0..n)
            .map(|i| {
                if i % 16 >= 13 {
                    -1e9
                } else {
                    ((i * 37 % 101) as f32 / 101.0 - 0.5) * 8.0
                }
            })
            .collect()
    }

    #[test]
    fn the_row_softmax_equals_tracts_softmax_on_the_last_axis() {
        let shape = [1, 4, 13, 16];
        let x = values(shape.iter().product());
        let (n, a, b) = both(&shape, 3, &x);
        assert_eq!(n, 1);
        let worst = a
            .iter()
            .zip(&b)
            .map(|(p, q)| (p - q).abs())
            .fold(0.0, f32::max);
        assert!(worst < 1e-6, "largest difference {worst}");
        for row in b.chunks(16) {
            assert!((row.iter().sum::<f32>() - 1.0).abs() < 1e-5);
            assert!(row[13..].iter().all(|&p| p == 0.0), "padding gets weight 0");
        }
    }

    #[test]
    fn a_softmax_over_another_axis_is_left_to_tract() {
        let shape = [2, 5, 3];
        let x = values(30);
        let (n, a, b) = both(&shape, 1, &x);
        assert_eq!(n, 0);
        assert_eq!(a, b);
    }
}
