//! The graph rewrite: each product of an activation with a constant weight in the decluttered
//! model, with the bias, ReLU and residual addition that follow it, replaced by one
//! [`PackedLinear`].

use super::*;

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
pub(super) struct Shape2 {
    pub(super) m: usize,
    pub(super) k: usize,
    pub(super) n: usize,
    /// `W` is stored `[n, k]`.
    pub(super) transposed: bool,
    /// Position in the output of its first `n` axis (the bias's axes from there on).
    pub(super) first_n: usize,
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

pub(super) fn replace_with(model: &mut TypedModel, isa: Isa) -> TractResult<usize> {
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
