//! The peak channels' sliding maximum as one op instead of a gather of every window position.
//!
//! A model with peak channels (`PeakFeatures` in `training/exo_train/models.py`) derives, for a
//! sensor channel `s` of the window and every sample `t`, the maximum of the last `W` samples
//! and how many samples ago it was reached. Its export builds the `[L, W]` matrix of every
//! sample's last `W` values — a `Gather` of `L·W` indices from the channel padded with `W − 1`
//! samples in front — and reduces it with `ReduceMax` and `ArgMax` over the last axis. In tract
//! that costs about as much as the rest of the TCN (the peak-channel TCN's tick was 175 µs
//! against 81 µs without peak channels, release, one core), and more than onnxruntime on the
//! same file.
//!
//! [`rewrite`] finds that `Gather → Reshape [·, L, W] → ReduceMax / ArgMax` pattern in the ONNX
//! graph (with the gather's indices checked to be exactly the sliding windows) and puts one
//! `ExoSlidingMax` node in its place, which [`onnx`] registers: the same two outputs from one
//! pass of `W` comparisons per sample, no `[L, W]` matrix. Ties go to the newest sample, as
//! the export's `ArgMax` (first index, index 0 the newest) does. [`crate::engine::model::PhaseModel`]
//! checks the rewritten graph against the original on synthetic windows at load and keeps the
//! original when they differ.

use crate::engine::stream::Graph;
use std::sync::atomic::{AtomicBool, Ordering};
use tract_onnx::model::ParsingContext;
use tract_onnx::pb;
use tract_onnx::tract_hir::internal::*;

static ENABLED: AtomicBool = AtomicBool::new(true);

/// Whether models loaded from now on get the rewrite (see [`crate::engine::model::set_sliding_max_op`]).
pub(crate) fn set_enabled(on: bool) {
    ENABLED.store(on, Ordering::Relaxed);
}

/// The op type the rewrite writes into the graph (and [`onnx`] registers).
pub(crate) const OP_TYPE: &str = "ExoSlidingMax";

/// For each row of a `[B, N]` input and each `t` in `0..N − W + 1`: the maximum of
/// `x[t..t + W]` and its position counted back from the newest, `t + W − 1 − j` for the
/// latest `j` reaching it. Outputs f32 `[B, N − W + 1]` and i64 `[B, N − W + 1]`.
#[derive(Debug, Clone, PartialEq, Eq, Hash)]
pub(crate) struct SlidingMax {
    /// W, samples.
    pub(crate) window: usize,
}

/// The sliding maximum of one row into `max` and `age` (both of `x.len() − w + 1` values).
/// A NaN never counts as a maximum (the comparisons are `>`), and a window of only NaNs gives
/// `−∞` at age 0.
fn slide(x: &[f32], w: usize, max: &mut [f32], age: &mut [i64]) {
    for (t, (m, a)) in max.iter_mut().zip(age.iter_mut()).enumerate() {
        let newest = t + w - 1;
        let mut best = f32::NEG_INFINITY;
        let mut at = newest;
        // Newest first: a later sample equal to the best does not replace it.
        for j in (t..=newest).rev() {
            if x[j] > best {
                best = x[j];
                at = j;
            }
        }
        *m = best;
        *a = (newest - at) as i64;
    }
}

impl Op for SlidingMax {
    fn name(&self) -> StaticName {
        OP_TYPE.into()
    }

    fn info(&self) -> TractResult<Vec<String>> {
        Ok(vec![format!("window {}", self.window)])
    }

    fn as_typed(&self) -> Option<&dyn TypedOp> {
        Some(self)
    }
}

impl EvalOp for SlidingMax {
    fn eval_out_of_plan(&self, inputs: TVec<TValue>) -> TractResult<Option<TVec<TValue>>> {
        Ok(Some(self.eval(&EvalContext::out_of_plan(), inputs)?))
    }

    fn eval(&self, _ctx: &EvalContext, inputs: TVec<TValue>) -> TractResult<TVec<TValue>> {
        let [input] = <[TValue; 1]>::try_from(inputs.into_vec())
            .map_err(|v| format_err!("{OP_TYPE} takes one input, got {}", v.len()))?;
        let x = input.to_plain_array_view::<f32>()?;
        let [b, n] = *x.shape() else {
            bail!("{OP_TYPE} takes a [B, N] input, got {:?}", x.shape());
        };
        let w = self.window;
        ensure!(
            w >= 1 && n >= w,
            "{OP_TYPE}: a row of {n} samples is shorter than the window {w}"
        );
        let l = n - w + 1;
        let x = x
            .as_slice()
            .ok_or_else(|| format_err!("{OP_TYPE} needs a contiguous input"))?;
        let mut max = Tensor::zero::<f32>(&[b, l])?;
        let mut age = Tensor::zero::<i64>(&[b, l])?;
        {
            let mut mv = max.try_as_plain_ram_mut()?;
            let mut av = age.try_as_plain_ram_mut()?;
            let (ms, ages) = (mv.as_slice_mut::<f32>()?, av.as_slice_mut::<i64>()?);
            for r in 0..b {
                slide(
                    &x[r * n..(r + 1) * n],
                    w,
                    &mut ms[r * l..(r + 1) * l],
                    &mut ages[r * l..(r + 1) * l],
                );
            }
        }
        Ok(tvec!(max.into_tvalue(), age.into_tvalue()))
    }
}

impl TypedOp for SlidingMax {
    fn as_op(&self) -> &dyn Op {
        self
    }

    fn as_op_mut(&mut self) -> &mut dyn Op {
        self
    }

    fn output_facts(&self, inputs: &[&TypedFact]) -> TractResult<TVec<TypedFact>> {
        ensure!(inputs.len() == 1 && inputs[0].datum_type == f32::datum_type());
        ensure!(inputs[0].rank() == 2, "{OP_TYPE} takes a [B, N] input");
        let n = inputs[0].shape[1].clone();
        let l = n - (self.window as i64 - 1).to_dim();
        let shape = [inputs[0].shape[0].clone(), l];
        Ok(tvec!(f32::fact(shape.clone()), i64::fact(shape)))
    }
}

/// The inference-time form of [`SlidingMax`] (what the ONNX loader builds for the node).
#[derive(Debug, Clone, Hash, PartialEq, Eq)]
struct SlidingMaxExpansion(SlidingMax);

impl Expansion for SlidingMaxExpansion {
    fn name(&self) -> StaticName {
        OP_TYPE.into()
    }

    fn nboutputs(&self) -> TractResult<usize> {
        Ok(2)
    }

    fn rules<'r, 'p: 'r, 's: 'r>(
        &'s self,
        s: &mut Solver<'r>,
        inputs: &'p [TensorProxy],
        outputs: &'p [TensorProxy],
    ) -> InferenceResult {
        check_input_arity(inputs, 1)?;
        check_output_arity(outputs, 2)?;
        s.equals(&inputs[0].datum_type, f32::datum_type())?;
        s.equals(&outputs[0].datum_type, f32::datum_type())?;
        s.equals(&outputs[1].datum_type, i64::datum_type())?;
        s.equals(&inputs[0].rank, 2)?;
        s.equals(&outputs[0].rank, 2)?;
        s.equals(&outputs[1].rank, 2)?;
        s.equals(&outputs[0].shape[0], &inputs[0].shape[0])?;
        s.equals(&outputs[1].shape[0], &inputs[0].shape[0])?;
        let w = self.0.window as i64;
        s.given(&inputs[0].shape[1], move |s, n| {
            let l = n - (w - 1).to_dim();
            s.equals(&outputs[0].shape[1], l.clone())?;
            s.equals(&outputs[1].shape[1], l)
        })
    }

    fn wire(
        &self,
        prefix: &str,
        model: &mut TypedModel,
        inputs: &[OutletId],
    ) -> TractResult<TVec<OutletId>> {
        model.wire_node(prefix, self.0.clone(), inputs)
    }
}

fn build(
    _ctx: &ParsingContext,
    node: &pb::NodeProto,
) -> TractResult<(Box<dyn InferenceOp>, Vec<String>)> {
    let window: usize = node.get_attr("window")?;
    ensure!(window >= 1, "{OP_TYPE}: window {window}");
    Ok((expand(SlidingMaxExpansion(SlidingMax { window })), vec![]))
}

/// tract's ONNX loader with `ExoSlidingMax` registered (it loads every standard graph as
/// [`tract_onnx::onnx`] does).
pub(crate) fn onnx() -> tract_onnx::Onnx {
    let mut o = tract_onnx::onnx();
    o.op_register.insert(OP_TYPE, build);
    o
}

/// One sliding-maximum pattern found in a graph: its nodes and what replaces them.
struct Found {
    /// The Gather, the Reshape and the reductions, to be removed.
    nodes: Vec<usize>,
    input: String,
    window: usize,
    max_out: Option<String>,
    age_out: Option<String>,
}

/// The single axis a reduction node reduces over (from its `axes` input or attribute, or
/// `axis` for `ArgMax`), as a non-negative index of a rank-3 input.
fn reduced_axis(gr: &Graph, i: usize) -> Option<i64> {
    let n = &gr.g.node[i];
    let int = |a: &str| n.attribute.iter().find(|x| x.name == a);
    let axes: Vec<i64> = if n.op_type == "ArgMax" {
        vec![int("axis").map(|a| a.i).unwrap_or(0)]
    } else if let Some(name) = n.input.get(1).filter(|s| !s.is_empty()) {
        gr.consts_i64(name).ok()?.1
    } else {
        int("axes")?.ints.clone()
    };
    match axes.as_slice() {
        [a] => Some(if *a < 0 { a + 3 } else { *a }),
        _ => None,
    }
}

/// Whether gather node `i` with its reshape and reductions is the sliding-maximum pattern.
fn find(gr: &Graph, i: usize) -> Option<Found> {
    let n = &gr.g.node[i];
    let attr =
        |node: &pb::NodeProto, a: &str| node.attribute.iter().find(|x| x.name == a).map(|x| x.i);
    if n.op_type != "Gather" || n.input.len() != 2 || attr(n, "axis").unwrap_or(0) != 1 {
        return None;
    }
    let outputs: Vec<&str> = gr.g.output.iter().map(|o| o.name.as_str()).collect();
    let (ishape, idx) = gr.consts_i64(&n.input[1]).ok()?;
    if ishape.len() != 1 || outputs.contains(&n.output[0].as_str()) {
        return None;
    }
    let r = gr.only_consumer(&n.output[0], "Reshape").ok()?;
    let rn = &gr.g.node[r];
    let (_, shape) = gr.consts_i64(rn.input.get(1)?).ok()?;
    let [_, l, w] = shape.as_slice() else {
        return None;
    };
    let (l, w) = (usize::try_from(*l).ok()?, usize::try_from(*w).ok()?);
    if w == 0 || l * w != idx.len() || outputs.contains(&rn.output[0].as_str()) {
        return None;
    }
    // idx[t·W + k] = t + W − 1 − k: sample t's last W values, the newest first.
    let sliding = idx
        .iter()
        .enumerate()
        .all(|(p, v)| *v == ((p / w) + w - 1 - (p % w)) as i64);
    if !sliding {
        return None;
    }
    let mut found = Found {
        nodes: vec![i, r],
        input: n.input[0].clone(),
        window: w,
        max_out: None,
        age_out: None,
    };
    for &c in gr.consumers.get(rn.output[0].as_str())? {
        let cn = &gr.g.node[c];
        if attr(cn, "keepdims") != Some(0) || reduced_axis(gr, c) != Some(2) {
            return None;
        }
        match cn.op_type.as_str() {
            "ReduceMax" if found.max_out.is_none() => found.max_out = Some(cn.output[0].clone()),
            "ArgMax"
                if found.age_out.is_none() && attr(cn, "select_last_index").unwrap_or(0) == 0 =>
            {
                found.age_out = Some(cn.output[0].clone())
            }
            _ => return None,
        }
        found.nodes.push(c);
    }
    Some(found)
}

/// `proto` with every sliding-maximum pattern replaced by one `ExoSlidingMax` node, and how
/// many were replaced (`None` when there is none).
pub(crate) fn rewrite(proto: &pb::ModelProto) -> Option<(pb::ModelProto, usize)> {
    if !ENABLED.load(Ordering::Relaxed) {
        return None;
    }
    let g = proto.graph.as_ref()?;
    let gr = Graph::new(g);
    let found: Vec<Found> = (0..g.node.len()).filter_map(|i| find(&gr, i)).collect();
    if found.is_empty() {
        return None;
    }
    let mut removed = std::collections::HashSet::new();
    let mut at = std::collections::HashMap::new();
    for (k, f) in found.iter().enumerate() {
        removed.extend(f.nodes.iter().copied());
        // The new node takes the gather's place: its input is made before the gather, its
        // outputs are read after the reductions, which follow the gather.
        at.insert(f.nodes[0], k);
    }
    let mut nodes = Vec::with_capacity(g.node.len());
    for (i, n) in g.node.iter().enumerate() {
        if let Some(&k) = at.get(&i) {
            let f = &found[k];
            let name = |o: &Option<String>, what: &str| {
                o.clone()
                    .unwrap_or_else(|| format!("{}.exo_sliding_{what}", n.output[0]))
            };
            nodes.push(pb::NodeProto {
                name: format!("{}.exo_sliding_max", n.name),
                op_type: OP_TYPE.into(),
                domain: "ai.exo.edge".into(),
                input: vec![f.input.clone()],
                output: vec![name(&f.max_out, "max"), name(&f.age_out, "age")],
                attribute: vec![pb::AttributeProto {
                    name: "window".into(),
                    r#type: pb::attribute_proto::AttributeType::Int as i32,
                    i: f.window as i64,
                    ..Default::default()
                }],
                ..Default::default()
            });
        } else if !removed.contains(&i) {
            nodes.push(n.clone());
        }
    }
    let mut out = proto.clone();
    if let Some(og) = out.graph.as_mut() {
        og.node = nodes;
    }
    Some((out, found.len()))
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The export's form: every window position gathered, then max and first argmax over the
    /// last axis, index 0 the newest.
    fn reference(x: &[f32], w: usize) -> (Vec<f32>, Vec<i64>) {
        let l = x.len() - w + 1;
        let mut m = vec![0.0; l];
        let mut a = vec![0; l];
        for t in 0..l {
            let row: Vec<f32> = (0..w).map(|k| x[t + w - 1 - k]).collect();
            let best = row.iter().copied().fold(f32::NEG_INFINITY, f32::max);
            m[t] = best;
            a[t] = row.iter().position(|v| *v == best).unwrap() as i64;
        }
        (m, a)
    }

    #[test]
    fn the_sliding_maximum_matches_the_gathered_form_ties_to_the_newest() {
        let w = 5;
        // A stuck stretch (ties), a ramp and a pad-like low value in front.
        let mut x = vec![-1.0e4; w - 1];
        x.extend([
            0.3, 0.3, 0.3, 0.1, 0.9, 0.9, 0.2, -0.5, -0.5, -0.5, -0.5, -0.5, 1.0, 0.0,
        ]);
        let (rm, ra) = reference(&x, w);
        let l = x.len() - w + 1;
        let (mut m, mut a) = (vec![0.0; l], vec![0; l]);
        slide(&x, w, &mut m, &mut a);
        assert_eq!(m, rm);
        assert_eq!(a, ra);
        // The stuck stretch of three 0.3s: its newest sample (age 0) while it grows, then
        // age 1 once a lower sample follows it.
        assert_eq!(&a[..4], &[0, 0, 0, 1]);
    }

    #[test]
    fn the_op_evaluates_rows_and_refuses_rows_shorter_than_the_window() {
        let op = SlidingMax { window: 3 };
        let x = Tensor::from_shape(&[2, 4], &[1.0f32, 3.0, 2.0, 0.0, 0.0, 0.0, 5.0, 5.0]).unwrap();
        let out = op
            .eval(&EvalContext::out_of_plan(), tvec!(x.into_tvalue()))
            .unwrap();
        let m: Vec<f32> = out[0]
            .to_plain_array_view::<f32>()
            .unwrap()
            .iter()
            .copied()
            .collect();
        let a: Vec<i64> = out[1]
            .to_plain_array_view::<i64>()
            .unwrap()
            .iter()
            .copied()
            .collect();
        assert_eq!(m, [3.0, 3.0, 5.0, 5.0]);
        assert_eq!(a, [1, 2, 0, 0]);
        let short = Tensor::from_shape(&[1, 2], &[1.0f32, 2.0]).unwrap();
        let err = op
            .eval(&EvalContext::out_of_plan(), tvec!(short.into_tvalue()))
            .unwrap_err();
        assert!(
            format!("{err}").contains("shorter than the window"),
            "{err}"
        );
    }
}
