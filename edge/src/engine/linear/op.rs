//! [`PackedLinear`] as a tract op: its evaluation on the tile kernels and its output shape.

use super::*;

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
