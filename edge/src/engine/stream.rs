//! The streaming channel embedding: the TCN embedding's two convolutions computed one new column
//! per sample instead of over the whole window every tick.
//!
//! The TCTST embedding (the paper's Fig. 2) runs each channel alone through `Conv1d 1→O1 k3
//! (same) → ReLU → max-pool 2 → Conv1d O1→O2 k3 (same) → ReLU → max-pool 2`, then a linear map of
//! the flattened `[O2, L/4]` features. A window that moves by one sample shares all but its edges
//! with the previous one: away from the zero padding at the window's two ends, every column of
//! every layer is a function of absolute time, not of the window's position —
//!
//! * `Y1[a]` = conv1 of `z[a−1..=a+1]` (z the normalised sample),
//! * `P1[a]` = relu(max(`Y1[a]`, `Y1[a+1]`)),
//! * `Y2[a]` = conv2 of `P1[a−2]`, `P1[a]`, `P1[a+2]`,
//! * `P2[a]` = relu(max(`Y2[a]`, `Y2[a+2]`)),
//!
//! and a window starting at absolute sample `s` reads `p2[i] = P2[s + 4i]` for its interior
//! columns. Each new sample therefore adds one column per stream (about 6 k multiply-adds per
//! channel for the `edge` preset) and only the two pooled columns next to the window's ends,
//! which see the padding, are computed afresh each tick. The rest of the graph (the linear map,
//! the Transformer, the heads) stays in tract, cut at the embedding's pooled features.
//!
//! The TCN baseline has the same two stages over all channels at once (its first convolution
//! reads every channel, `Conv1d C→O1`): one stream whose columns hold all C normalised values,
//! the same recurrences with a C-wide first tap, the linear map and the head in tract.
//!
//! [`split`] recognises the embedding in the exported ONNX graph (the export's own form and the
//! form its edge rewrite produces, `onnx_rewrite.py`) and returns the front's weights and the
//! graph's remainder. [`crate::engine::model::PhaseModel`] checks the streamed outputs against the full
//! graph on synthetic windows before it uses them, and falls back to the full graph otherwise.
//! Nothing here allocates after construction.

use std::collections::HashMap;
use tract_onnx::pb;

/// Why a graph's embedding cannot be streamed (the full graph is used instead).
pub(crate) type NotStreamable = String;

/// The front's weights and sizes, read from the graph.
#[derive(Debug, Clone)]
struct Weights {
    /// Sensor channels (the graph's input channels).
    sensors: usize,
    /// Constant channels concatenated after the sensors (e.g. zero phase-state channels of an
    /// unfolded TCTST export), one value each, constant over time.
    extra: Vec<f32>,
    mean: Vec<f32>,
    std: Vec<f32>,
    /// Input channels of the first convolution: 1 for the TCTST embedding (each channel a token
    /// of its own), every channel for the TCN baseline (one token).
    cin: usize,
    o1: usize,
    o2: usize,
    /// `[3][cin][O1]`.
    w1: Vec<f32>,
    b1: Vec<f32>,
    /// `[3][O1][O2]`.
    w2: Vec<f32>,
    /// `[O1][3][O2]`: the three taps of one input channel side by side.
    w2t: Vec<f32>,
    b2: Vec<f32>,
}

/// The streaming front: weights, the per-channel streams in rings indexed by absolute sample
/// number, and where the streams stand.
#[derive(Debug, Clone)]
pub(crate) struct Front {
    w: Weights,
    /// Tokens (streams through the embedding): sensors + extra for the TCTST embedding, 1 for the
    /// TCN baseline (whose first convolution reads every channel).
    tokens: usize,
    /// Window length L, p1 length H = L/2, p2 length Q = H/2 (floor).
    l: usize,
    h: usize,
    q: usize,
    /// Whether the features go out as `[tokens, Q, O2]` (the linear map's weight permuted to
    /// match) rather than `[tokens, O2, Q]`.
    time_major: bool,
    /// Ring length (a power of two ≥ L + 8) and its mask.
    ring: usize,
    mask: usize,
    /// `[tokens][ring][cin]`.
    z: Vec<f32>,
    /// `[tokens][ring][O1]`.
    y1: Vec<f32>,
    p1: Vec<f32>,
    /// `[tokens][ring][O2]`.
    y2: Vec<f32>,
    /// `[tokens][ring][3][O2]`: `W_k · P1[a]` for the three conv2 taps k, so that a conv2
    /// column is three sums and the boundary columns reuse the interior's products.
    taps: Vec<f32>,
    p2: Vec<f32>,
    /// Scratch: two O1 columns and four O2 columns.
    s1: Vec<f32>,
    s2: Vec<f32>,
    /// The window lineage the streams follow ([`crate::window::RingWindow::epoch`]).
    epoch: u64,
    /// First absolute sample of the streams, and the next one to ingest.
    start: u64,
    next: u64,
}

/// The parts of a graph: the streaming front and the remainder, whose input is the front's
/// output `[tokens, O2, Q]`.
pub(crate) struct Split {
    pub(crate) front: Front,
    pub(crate) tail: pb::ModelProto,
    /// The remainder's input shape.
    pub(crate) tail_shape: [usize; 3],
    /// Whether the remainder also reads the window `[1, C, L]` (its second input): other
    /// readers of the input, e.g. the other members of an ensemble.
    pub(crate) reads_window: bool,
}

/// An ONNX graph indexed for pattern matching: who consumes each tensor, and the constants
/// (initializers and `Constant` nodes) by name. Also used by [`crate::engine::slidingmax`].
pub(crate) struct Graph<'a> {
    pub(crate) g: &'a pb::GraphProto,
    pub(crate) consumers: HashMap<&'a str, Vec<usize>>,
    consts: HashMap<&'a str, &'a pb::TensorProto>,
}

impl<'a> Graph<'a> {
    pub(crate) fn new(g: &'a pb::GraphProto) -> Self {
        let mut consumers: HashMap<&str, Vec<usize>> = HashMap::new();
        let mut consts: HashMap<&str, &pb::TensorProto> = HashMap::new();
        for t in &g.initializer {
            consts.insert(&t.name, t);
        }
        for (i, n) in g.node.iter().enumerate() {
            for x in &n.input {
                consumers.entry(x.as_str()).or_default().push(i);
            }
            if n.op_type == "Constant" && n.output.len() == 1 {
                if let Some(t) = n
                    .attribute
                    .iter()
                    .find(|a| a.name == "value")
                    .and_then(|a| a.t.as_ref())
                {
                    consts.insert(&n.output[0], t);
                }
            }
        }
        Graph {
            g,
            consumers,
            consts,
        }
    }

    /// The single node consuming `name`, which must be of op `op`.
    pub(crate) fn only_consumer(&self, name: &str, op: &str) -> Result<usize, NotStreamable> {
        match self.consumers.get(name).map(|v| v.as_slice()) {
            Some([i]) if self.g.node[*i].op_type == op => Ok(*i),
            Some([i]) => Err(format!(
                "`{name}` feeds a {} where the embedding has a {op}",
                self.g.node[*i].op_type
            )),
            Some(v) => Err(format!(
                "`{name}` feeds {} nodes, expected one {op}",
                v.len()
            )),
            None => Err(format!("`{name}` feeds nothing")),
        }
    }

    fn consts_f32(&self, name: &str) -> Result<(Vec<usize>, Vec<f32>), NotStreamable> {
        self.consts_as::<f32>(name)
    }

    /// An integer constant's shape and values.
    pub(crate) fn consts_i64(&self, name: &str) -> Result<(Vec<usize>, Vec<i64>), NotStreamable> {
        self.consts_as::<i64>(name)
    }

    fn consts_as<T: tract_onnx::prelude::Datum + Copy>(
        &self,
        name: &str,
    ) -> Result<(Vec<usize>, Vec<T>), NotStreamable> {
        let t = self
            .consts
            .get(name)
            .ok_or_else(|| format!("`{name}` is not a constant"))?;
        let t =
            tract_onnx::tensor::load_tensor(&tract_onnx::data_resolver::MmapDataResolver, t, None)
                .map_err(|e| format!("constant `{name}`: {e}"))?;
        let t = t
            .cast_to::<T>()
            .map_err(|e| format!("constant `{name}`: {e}"))?;
        let view = t
            .try_as_plain_ram()
            .map_err(|e| format!("constant `{name}`: {e}"))?;
        let v = view
            .as_slice::<T>()
            .map_err(|e| format!("constant `{name}`: {e}"))?;
        Ok((t.shape().to_vec(), v.to_vec()))
    }

    fn ints(&self, node: usize, attr: &str) -> Option<Vec<i64>> {
        self.g.node[node]
            .attribute
            .iter()
            .find(|a| a.name == attr)
            .map(|a| a.ints.clone())
    }

    /// One `Conv k3 (same) → ReLU → max-pool 2` stage starting at tensor `x`, in the export's
    /// form or in the edge rewrite's (two stride-2 convolutions, their `Max`, `Relu`). Returns the
    /// stage's nodes, its output tensor, and the convolution's weight and bias names.
    fn stage(&self, x: &str) -> Result<(Vec<usize>, String, String, String), NotStreamable> {
        let cons = self
            .consumers
            .get(x)
            .ok_or_else(|| format!("`{x}` feeds nothing"))?;
        let conv_io = |i: usize| -> Result<(String, String), NotStreamable> {
            let n = &self.g.node[i];
            if n.op_type != "Conv" || n.input.len() != 3 {
                return Err(format!("expected a Conv with a bias after `{x}`"));
            }
            if self.ints(i, "kernel_shape").as_deref() != Some(&[3]) {
                return Err(format!("convolution after `{x}` is not of kernel 3"));
            }
            if let Some(d) = self.ints(i, "dilations") {
                if d.iter().any(|v| *v != 1) {
                    return Err(format!("convolution after `{x}` is dilated"));
                }
            }
            if let Some(gr) = self.g.node[i].attribute.iter().find(|a| a.name == "group") {
                if gr.i != 1 {
                    return Err(format!("convolution after `{x}` is grouped"));
                }
            }
            Ok((n.input[1].clone(), n.input[2].clone()))
        };
        match cons.as_slice() {
            [c] => {
                let (w, b) = conv_io(*c)?;
                let n = &self.g.node[*c];
                if self.ints(*c, "pads").as_deref() != Some(&[1, 1])
                    || self.ints(*c, "strides").is_some_and(|s| s != [1])
                {
                    return Err(format!("convolution after `{x}` is not `same`"));
                }
                let r = self.only_consumer(&n.output[0], "Relu")?;
                let p = self.only_consumer(&self.g.node[r].output[0], "MaxPool")?;
                if self.ints(p, "kernel_shape").as_deref() != Some(&[2])
                    || self.ints(p, "strides").as_deref() != Some(&[2])
                    || self
                        .ints(p, "pads")
                        .is_some_and(|v| v.iter().any(|p| *p != 0))
                {
                    return Err(format!("pool after `{x}` is not max-pool 2"));
                }
                Ok((vec![*c, r, p], self.g.node[p].output[0].clone(), w, b))
            }
            [a, b] => {
                let (wa, ba) = conv_io(*a)?;
                let (wb, bb) = conv_io(*b)?;
                if wa != wb || ba != bb {
                    return Err(format!("the two convolutions after `{x}` differ"));
                }
                let pads: Vec<_> = [*a, *b].iter().map(|i| self.ints(*i, "pads")).collect();
                let strides_ok = [*a, *b]
                    .iter()
                    .all(|i| self.ints(*i, "strides").as_deref() == Some(&[2]));
                let even_odd = matches!(
                    (pads[0].as_deref(), pads[1].as_deref()),
                    (Some([1, _]), Some([0, _])) | (Some([0, _]), Some([1, _]))
                );
                if !strides_ok || !even_odd {
                    return Err(format!(
                        "the convolutions after `{x}` are not the pool's even and odd phases"
                    ));
                }
                let m = self.only_consumer(&self.g.node[*a].output[0], "Max")?;
                if self.g.node[m].input.len() != 2
                    || !self.g.node[m].input.contains(&self.g.node[*b].output[0])
                {
                    return Err(format!("the maximum after `{x}` is not of the two phases"));
                }
                let r = self.only_consumer(&self.g.node[m].output[0], "Relu")?;
                Ok((vec![*a, *b, m, r], self.g.node[r].output[0].clone(), wa, ba))
            }
            v => Err(format!("`{x}` feeds {} nodes", v.len())),
        }
    }
}

impl Graph<'_> {
    /// When the pooled features `x` (`[tokens, O2, Q]`) go only through `Reshape` (or a
    /// `Flatten` from axis 1) to `[tokens, O2·Q]` and a `Gemm` with a constant `[E, O2·Q]` weight (`transB = 1`), the
    /// weight's name and its columns permuted to the time-major order `i·O2 + o`, so that the
    /// front can hand the features over as `[tokens, Q, O2]` (whole columns copied, the same
    /// products summed in another order).
    fn time_major_linear(&self, x: &str, o2: usize, q: usize) -> Option<(String, Vec<u8>)> {
        let rs = self.only_consumer(x, "Reshape").ok().or_else(|| {
            let f = self.only_consumer(x, "Flatten").ok()?;
            let axis = self.g.node[f]
                .attribute
                .iter()
                .find(|a| a.name == "axis")
                .map_or(1, |a| a.i);
            (axis == 1).then_some(f)
        })?;
        let gm = self
            .only_consumer(&self.g.node[rs].output[0], "Gemm")
            .ok()?;
        let n = &self.g.node[gm];
        if n.input.first() != Some(&self.g.node[rs].output[0])
            || self.g.node[gm]
                .attribute
                .iter()
                .any(|a| (a.name == "transA" && a.i != 0) || (a.name == "transB" && a.i != 1))
            || !n.attribute.iter().any(|a| a.name == "transB")
        {
            return None;
        }
        let w = n.input.get(1)?;
        if self.consumers.get(w.as_str()).map(|v| v.len()) != Some(1) {
            return None;
        }
        let (shape, v) = self.consts_f32(w).ok()?;
        let [e, k] = shape.as_slice() else {
            return None;
        };
        if *k != o2 * q {
            return None;
        }
        let mut out = Vec::with_capacity(v.len() * 4);
        for r in 0..*e {
            let row = &v[r * k..(r + 1) * k];
            for i in 0..q {
                for o in 0..o2 {
                    out.extend_from_slice(&row[o * q + i].to_le_bytes());
                }
            }
        }
        Some((w.clone(), out))
    }
}

/// Recognises `imu → Sub(mean) → Div(std) → [Concat(constant channels)] → Reshape → Unsqueeze →
/// stage → stage` (the TCTST embedding) or `… → Div(std) → stage → stage` (the TCN baseline) at
/// the start of the graph, for a `[1, C, L]` input, and splits it off. Other
/// readers of the input or of the normalisation (the other members of an ensemble) stay in the
/// remainder, which then reads the window as its second input.
pub(crate) fn split(
    proto: &pb::ModelProto,
    channels: usize,
    window: usize,
) -> Result<Split, NotStreamable> {
    let g = proto.graph.as_ref().ok_or("the model has no graph")?;
    let gr = Graph::new(g);
    let inputs: Vec<&pb::ValueInfoProto> = g
        .input
        .iter()
        .filter(|i| !gr.consts.contains_key(i.name.as_str()))
        .collect();
    let [input] = inputs.as_slice() else {
        return Err(format!("the graph has {} inputs", inputs.len()));
    };
    if !window.is_multiple_of(2) || window < 16 {
        return Err(format!("window {window} is odd or shorter than 16"));
    }
    let per_channel = |name: &str, what: &str| -> Result<Vec<f32>, NotStreamable> {
        let (_, v) = gr.consts_f32(name)?;
        match v.len() {
            1 => Ok(vec![v[0]; channels]),
            n if n == channels => Ok(v),
            n => Err(format!("{what} has {n} values for {channels} channels")),
        }
    };
    let mut front_nodes = vec![];
    // The input and the normalisation may have other readers (another member of an ensemble
    // reads the window too): the embedding is the path through a `Sub` of the input, its `Div`,
    // and the `Reshape` (or `Concat`) after it; the other readers stay in the remainder.
    let consumers_of = |name: &str, op: &str| -> Vec<usize> {
        gr.consumers
            .get(name)
            .map(|v| {
                v.iter()
                    .copied()
                    .filter(|i| {
                        g.node[*i].op_type == op
                            && g.node[*i].input.first().map(String::as_str) == Some(name)
                    })
                    .collect()
            })
            .unwrap_or_default()
    };
    // With several (members normalised differently), the first member's is the one streamed.
    let sub = *consumers_of(&input.name, "Sub")
        .first()
        .ok_or("the input is not the minuend of a normalisation (`Sub`)")?;
    let mean = per_channel(&g.node[sub].input[1], "the mean")?;
    let div = match consumers_of(&g.node[sub].output[0], "Div").as_slice() {
        [i] => *i,
        v => {
            return Err(format!(
                "the normalisation's `Sub` feeds {} `Div`s, expected one",
                v.len()
            ))
        }
    };
    let std = per_channel(&g.node[div].input[1], "the std")?;
    front_nodes.extend([sub, div]);
    let mut cur = g.node[div].output[0].clone();
    let mut extra = vec![];
    // The normalised window may feed a concatenation with constant channels (the phase-state
    // channels of an unfolded TCTST export) or, in an ensemble, also other members' own inputs
    // (e.g. a concatenation with channels derived in the graph, `PeakFeatures`): the streamed
    // path is a `[x, const]` concatenation if there is one, else a member's direct `Reshape`.
    let concats = consumers_of(&cur, "Concat");
    let x_const = concats.iter().copied().find(|&c| {
        let n = &g.node[c];
        n.input.len() == 2 && n.input[0] == cur && gr.consts.contains_key(n.input[1].as_str())
    });
    if x_const.is_none() && !concats.is_empty() && consumers_of(&cur, "Reshape").is_empty() {
        return Err("the concatenation after the normalisation is not [x, const]".into());
    }
    if let Some(c) = x_const {
        let n = &g.node[c];
        let (shape, v) = gr.consts_f32(&n.input[1])?;
        let [1, k, len] = shape.as_slice() else {
            return Err(format!("concatenated constant of shape {shape:?}"));
        };
        if *len != window {
            return Err("concatenated constant is not of the window's length".into());
        }
        for ch in 0..*k {
            let row = &v[ch * len..(ch + 1) * len];
            if row.iter().any(|x| *x != row[0]) {
                return Err("concatenated channel varies over time".into());
            }
            extra.push(row[0]);
        }
        front_nodes.push(c);
        cur = n.output[0].clone();
    }
    // The TCTST embedding reshapes the channels into tokens of one channel each
    // (`Reshape → Unsqueeze`); the TCN baseline convolves the normalised window directly.
    let reshapes = consumers_of(&cur, "Reshape");
    let per_token = !reshapes.is_empty();
    let first = if per_token {
        let rs = reshapes[0];
        let un = gr.only_consumer(&g.node[rs].output[0], "Unsqueeze")?;
        front_nodes.extend([rs, un]);
        g.node[un].output[0].clone()
    } else if gr
        .consumers
        .get(cur.as_str())
        .is_some_and(|c| c.iter().all(|i| g.node[*i].op_type == "Conv"))
    {
        cur.clone()
    } else {
        return Err(format!("`{cur}` feeds neither a Reshape nor convolutions"));
    };
    let (n1, out1, w1n, b1n) = gr.stage(&first)?;
    let (n2, out2, w2n, b2n) = gr.stage(&out1)?;
    front_nodes.extend(n1);
    front_nodes.extend(n2);
    let (w1s, w1v) = gr.consts_f32(&w1n)?;
    let (_, b1) = gr.consts_f32(&b1n)?;
    let (w2s, w2v) = gr.consts_f32(&w2n)?;
    let (_, b2) = gr.consts_f32(&b2n)?;
    let inputs_per_token = if per_token { 1 } else { channels + extra.len() };
    let (cin, o1, o2) = match (w1s.as_slice(), w2s.as_slice()) {
        ([o1, c, 3], [o2, i2, 3])
            if *c == inputs_per_token && i2 == o1 && b1.len() == *o1 && b2.len() == *o2 =>
        {
            (*c, *o1, *o2)
        }
        _ => return Err(format!("convolution weights {w1s:?} and {w2s:?}")),
    };
    // Transposed for the per-column products: w1 [k][c][o], w2 [k][i][o].
    let mut w1 = vec![0f32; 3 * cin * o1];
    for o in 0..o1 {
        for c in 0..cin {
            for k in 0..3 {
                w1[(k * cin + c) * o1 + o] = w1v[(o * cin + c) * 3 + k];
            }
        }
    }
    let mut w2 = vec![0f32; 3 * o1 * o2];
    let mut w2t = vec![0f32; 3 * o1 * o2];
    for o in 0..o2 {
        for i in 0..o1 {
            for k in 0..3 {
                w2[(k * o1 + i) * o2 + o] = w2v[(o * o1 + i) * 3 + k];
                w2t[(i * 3 + k) * o2 + o] = w2v[(o * o1 + i) * 3 + k];
            }
        }
    }
    // Front nodes read outside the front may only be the normalisation (shared with another
    // member of an ensemble): it stays in the remainder as well (`Div` with the `Sub` it reads);
    // anything else read outside would leave nothing to stream.
    let inside: std::collections::HashSet<usize> = front_nodes.iter().copied().collect();
    let read_outside = |i: usize| {
        g.node[i].output.iter().any(|o| {
            o != &out2
                && gr
                    .consumers
                    .get(o.as_str())
                    .is_some_and(|c| c.iter().any(|j| !inside.contains(j)))
        })
    };
    if let Some(&i) = front_nodes
        .iter()
        .find(|&&i| i != sub && i != div && read_outside(i))
    {
        let o = &g.node[i].output[0];
        return Err(format!("`{o}` is read outside the embedding"));
    }
    let mut kept = std::collections::HashSet::new();
    if read_outside(div) {
        kept.extend([sub, div]);
    } else if read_outside(sub) {
        kept.insert(sub);
    }
    let removed: std::collections::HashSet<usize> = inside.difference(&kept).copied().collect();
    if g.output
        .iter()
        .any(|o| removed.iter().any(|i| g.node[*i].output.contains(&o.name)))
    {
        return Err("a graph output comes from the embedding".into());
    }
    let q = window / 4;
    let time_major = gr.time_major_linear(&out2, o2, q);
    let mut tail = proto.clone();
    let tg = tail.graph.as_mut().ok_or("the model has no graph")?;
    if let Some((name, bytes)) = &time_major {
        let t = tg
            .initializer
            .iter_mut()
            .find(|t| &t.name == name)
            .ok_or("the linear map's weight is not an initializer")?;
        t.raw_data = bytes.clone();
        t.float_data.clear();
        t.data_type = 1; // FLOAT
    }
    let mut keep = Vec::with_capacity(tg.node.len());
    for (i, n) in tg.node.drain(..).enumerate() {
        if !removed.contains(&i) {
            keep.push(n);
        }
    }
    tg.node = keep;
    // The remainder reads the window too when a node left in it does (its second input).
    let reads_window = tg.node.iter().any(|n| n.input.contains(&input.name));
    let mut cut = (*input).clone();
    cut.name = out2;
    if !reads_window {
        tg.input.retain(|i| i.name != input.name);
    }
    // The features' shape is set when the remainder is loaded (it may be time-major now).
    tg.value_info.retain(|v| v.name != cut.name);
    tg.input.insert(0, cut);
    let w = Weights {
        sensors: channels,
        extra,
        mean,
        std,
        cin,
        o1,
        o2,
        w1,
        b1,
        w2,
        w2t,
        b2,
    };
    let front = Front::new(w, window, time_major.is_some());
    let tail_shape = if front.time_major {
        [front.tokens, front.q, o2]
    } else {
        [front.tokens, o2, front.q]
    };
    Ok(Split {
        front,
        tail,
        tail_shape,
        reads_window,
    })
}

/// `out += W · p`: `w` is `[I][O]` (O = `out.len()`), `p` has I values. With AVX2 (checked
/// once per call, cached by the standard library) the same loop compiled 8 floats wide.
#[inline]
fn acc(out: &mut [f32], w: &[f32], p: &[f32]) {
    #[cfg(target_arch = "x86_64")]
    if std::arch::is_x86_feature_detected!("avx2") {
        // SAFETY: the CPU has AVX2 (checked just above); the function is safe otherwise.
        unsafe { acc_avx2(out, w, p) };
        return;
    }
    acc_body(out, w, p)
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
unsafe fn acc_avx2(out: &mut [f32], w: &[f32], p: &[f32]) {
    acc_body(out, w, p)
}

#[inline(always)]
fn acc_body(out: &mut [f32], w: &[f32], p: &[f32]) {
    let o = out.len();
    for (row, &v) in w.chunks_exact(o).zip(p) {
        for (y, wv) in out.iter_mut().zip(row) {
            *y += wv * v;
        }
    }
}

/// `out = relu(max(a, b))`.
#[inline]
fn relu_max(out: &mut [f32], a: &[f32], b: &[f32]) {
    for ((y, x), z) in out.iter_mut().zip(a).zip(b) {
        *y = x.max(*z).max(0.0);
    }
}

impl Front {
    fn new(w: Weights, l: usize, time_major: bool) -> Front {
        let tokens = (w.sensors + w.extra.len()) / w.cin;
        let ring = (l + 8).next_power_of_two();
        let (o1, o2) = (w.o1, w.o2);
        Front {
            tokens,
            time_major,
            l,
            h: l / 2,
            q: l / 4,
            ring,
            mask: ring - 1,
            z: vec![0.0; tokens * ring * w.cin],
            y1: vec![0.0; tokens * ring * o1],
            p1: vec![0.0; tokens * ring * o1],
            y2: vec![0.0; tokens * ring * o2],
            taps: vec![0.0; tokens * ring * 3 * o2],
            p2: vec![0.0; tokens * ring * o2],
            s1: vec![0.0; 2 * o1],
            s2: vec![0.0; 4 * o2],
            epoch: u64::MAX,
            start: 0,
            next: 0,
            w,
        }
    }

    /// Brings the streams up to the window's newest sample: ingests the samples not seen yet,
    /// or, for a window of another lineage (cleared, a different window, or too far ahead),
    /// starts over from the window's oldest sample.
    pub(crate) fn catch_up(&mut self, win: &crate::window::RingWindow) {
        let (seq, filled) = (win.seq(), win.filled() as u64);
        if win.epoch() != self.epoch || seq < self.next || seq - self.next > filled {
            self.epoch = win.epoch();
            self.start = seq - filled;
            self.next = self.start;
        }
        while self.next < seq {
            let back = (seq - 1 - self.next) as usize;
            let a = self.next;
            self.ingest(a, win.sample(filled as usize - 1 - back));
            self.next += 1;
        }
    }

    fn col1(v: &mut [f32], t: usize, a: u64, ring: usize, o: usize) -> &mut [f32] {
        let k = (t * ring + (a as usize & (ring - 1))) * o;
        &mut v[k..k + o]
    }

    /// One new sample at absolute index `a`: one new column of every stream.
    fn ingest(&mut self, a: u64, x: &[f32]) {
        let (ring, mask, o1, o2, st) = (self.ring, self.mask, self.w.o1, self.w.o2, self.start);
        let cin = self.w.cin;
        let w = &self.w;
        let values = x[..w.sensors]
            .iter()
            .zip(w.mean.iter().zip(&w.std))
            .map(|(v, (m, s))| (v - m) / s)
            .chain(w.extra.iter().copied());
        for (i, v) in values.enumerate() {
            let (t, c) = (i / cin, i % cin);
            self.z[(t * ring + (a as usize & mask)) * cin + c] = v;
        }
        for t in 0..self.tokens {
            if a >= st + 2 {
                // Y1[a-1] from z[a-2..=a] (each z column the token's `cin` input values).
                let y = Self::col1(&mut self.y1, t, a - 1, ring, o1);
                y.copy_from_slice(&self.w.b1);
                for k in 0..3u64 {
                    let zi = (t * ring + ((a - 2 + k) as usize & mask)) * cin;
                    let wk = &self.w.w1[k as usize * cin * o1..(k as usize + 1) * cin * o1];
                    acc(y, wk, &self.z[zi..zi + cin]);
                }
            }
            if a >= st + 3 {
                // P1[a-2] = relu(max(Y1[a-2], Y1[a-1])), and its three conv2 taps.
                let (i0, i1) = (
                    (t * ring + ((a - 2) as usize & mask)) * o1,
                    (t * ring + ((a - 1) as usize & mask)) * o1,
                );
                let (ya, yb) = (&self.y1[i0..i0 + o1], &self.y1[i1..i1 + o1]);
                relu_max(&mut self.p1[i0..i0 + o1], ya, yb);
                let kd = (t * ring + ((a - 2) as usize & mask)) * 3 * o2;
                let taps = &mut self.taps[kd..kd + 3 * o2];
                taps.fill(0.0);
                acc(taps, &self.w.w2t, &self.p1[i0..i0 + o1]);
            }
            if a >= st + 7 {
                // Y2[a-4] = b2 + W0·P1[a-6] + W1·P1[a-4] + W2·P1[a-2].
                let dst = (t * ring + ((a - 4) as usize & mask)) * o2;
                let y = &mut self.y2[dst..dst + o2];
                y.copy_from_slice(&self.w.b2);
                for (k, back) in [6u64, 4, 2].iter().enumerate() {
                    let i = (t * ring + ((a - back) as usize & mask)) * 3 * o2 + k * o2;
                    for (yo, v) in y.iter_mut().zip(&self.taps[i..i + o2]) {
                        *yo += v;
                    }
                }
            }
            if a >= st + 9 {
                // P2[a-6] = relu(max(Y2[a-6], Y2[a-4])).
                let (i0, i1) = (
                    (t * ring + ((a - 6) as usize & mask)) * o2,
                    (t * ring + ((a - 4) as usize & mask)) * o2,
                );
                relu_max(
                    &mut self.p2[i0..i0 + o2],
                    &self.y2[i0..i0 + o2],
                    &self.y2[i1..i1 + o2],
                );
            }
        }
    }

    /// Writes the embedding's pooled features `[tokens, O2, Q]` of the window whose newest
    /// sample is the last one ingested (the streams must cover the whole window).
    pub(crate) fn assemble(&mut self, out: &mut [f32]) {
        let (ring, mask, o1, o2) = (self.ring, self.mask, self.w.o1, self.w.o2);
        let (l, h, q) = (self.l, self.h, self.q);
        let s = self.next - l as u64;
        let w = &self.w;
        let cin = w.cin;
        let w1k = |k: usize| &w.w1[k * cin * o1..(k + 1) * cin * o1];
        for t in 0..self.tokens {
            let zr = &self.z[t * ring * cin..(t + 1) * ring * cin];
            let z = |a: u64| {
                let i = (a as usize & mask) * cin;
                &zr[i..i + cin]
            };
            let y1 = &self.y1;
            let y1at = |a: u64| {
                let i = (t * ring + (a as usize & mask)) * o1;
                &y1[i..i + o1]
            };
            // The two pooled conv1 columns that see the window's padding.
            {
                let (sp0, spl) = self.s1.split_at_mut(o1);
                // Y1[s] without its left tap (the padding), max Y1[s+1].
                sp0.copy_from_slice(&w.b1);
                acc(sp0, w1k(1), z(s));
                acc(sp0, w1k(2), z(s + 1));
                for (y, n) in sp0.iter_mut().zip(y1at(s + 1)) {
                    *y = y.max(*n).max(0.0);
                }
                // Y1[s+L-2] max Y1[s+L-1] without its right tap.
                spl.copy_from_slice(&w.b1);
                acc(spl, w1k(0), z(s + l as u64 - 2));
                acc(spl, w1k(1), z(s + l as u64 - 1));
                for (y, p) in spl.iter_mut().zip(y1at(s + l as u64 - 2)) {
                    *y = p.max(*y).max(0.0);
                }
            }
            let (sp0, spl) = self.s1.split_at(o1);
            let taps = &self.taps;
            // conv2 columns 0, 1, 2Q-2, 2Q-1 of the window: tap k reads p1[j-1+k], the
            // boundary columns by a product, the others from the cached taps.
            for (slot, j) in [0, 1, 2 * q - 2, 2 * q - 1].into_iter().enumerate() {
                let dst = &mut self.s2[slot * o2..(slot + 1) * o2];
                dst.copy_from_slice(&w.b2);
                for k in 0..3 {
                    let jj = j + k;
                    if jj == 0 || jj > h {
                        continue; // the zero padding at p1[-1] and p1[H]
                    }
                    let wk = &w.w2[k * o1 * o2..(k + 1) * o1 * o2];
                    match jj - 1 {
                        0 => acc(dst, wk, sp0),
                        x if x == h - 1 => acc(dst, wk, spl),
                        x => {
                            let i =
                                (t * ring + ((s + 2 * x as u64) as usize & mask)) * 3 * o2 + k * o2;
                            for (y, v) in dst.iter_mut().zip(&taps[i..i + o2]) {
                                *y += v;
                            }
                        }
                    }
                }
            }
            let base = t * o2 * q;
            let s2 = &self.s2;
            if self.time_major {
                let feats = &mut out[base..base + q * o2];
                let (first, rest) = feats.split_at_mut(o2);
                relu_max(first, &s2[..o2], &s2[o2..2 * o2]);
                let last = (q - 2) * o2;
                relu_max(&mut rest[last..], &s2[2 * o2..3 * o2], &s2[3 * o2..]);
                for (i, col) in rest[..last].chunks_exact_mut(o2).enumerate() {
                    let k = (t * ring + ((s + 4 * (i + 1) as u64) as usize & mask)) * o2;
                    col.copy_from_slice(&self.p2[k..k + o2]);
                }
            } else {
                for o in 0..o2 {
                    out[base + o * q] = s2[o].max(s2[o2 + o]).max(0.0);
                    out[base + o * q + q - 1] = s2[2 * o2 + o].max(s2[3 * o2 + o]).max(0.0);
                }
                for i in 1..q - 1 {
                    let k = (t * ring + ((s + 4 * i as u64) as usize & mask)) * o2;
                    for (o, v) in self.p2[k..k + o2].iter().enumerate() {
                        out[base + o * q + i] = *v;
                    }
                }
            }
        }
    }

    /// The sensor channels' normalisation (mean, std), as in the graph.
    pub(crate) fn sensor_scale(&self) -> (Vec<f32>, Vec<f32>) {
        (self.w.mean.clone(), self.w.std.clone())
    }

    /// Whether the streams cover the window ending at the last sample ingested.
    pub(crate) fn covers_window(&self) -> bool {
        self.next >= self.start + self.l as u64
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use tract_onnx::prelude::Framework;

    fn fixture() -> pb::ModelProto {
        let p = std::path::Path::new(env!("CARGO_MANIFEST_DIR"))
            .join("tests/fixtures/tiny-hipexo10/model.onnx");
        let bytes = std::fs::read(p).unwrap();
        tract_onnx::onnx()
            .proto_model_for_read(&mut bytes.as_slice())
            .unwrap()
    }

    #[test]
    fn the_embedding_of_the_fixture_splits_off_with_its_sizes() {
        let sp = split(&fixture(), 10, 50).unwrap();
        // 10 sensor channels + 3 constant (zero) phase-state channels, conv 32 then 64, 50 → 12,
        // handed over time-major (the linear map's weight permuted to match).
        assert!(sp.front.time_major);
        assert_eq!(sp.tail_shape, [13, 12, 64]);
        assert_eq!(sp.front.w.extra, vec![0.0; 3]);
        let g = sp.tail.graph.as_ref().unwrap();
        assert_eq!(g.input[0].name, "max_pool1d_1");
        assert!(g.node.iter().all(|n| n.op_type != "Conv"));
    }

    /// An ensemble's graph: the TCTST member's embedding splits off; the normalisation it
    /// shares with the TCN member and the TCN member itself stay in the remainder, which then
    /// reads the window as its second input.
    #[test]
    fn an_ensembles_tctst_member_splits_off_and_the_rest_reads_the_window() {
        let p = std::path::Path::new(env!("CARGO_MANIFEST_DIR"))
            .join("tests/fixtures/tiny-ensemble-hipexo10/model.onnx");
        let bytes = std::fs::read(p).unwrap();
        let proto = tract_onnx::onnx()
            .proto_model_for_read(&mut bytes.as_slice())
            .unwrap();
        let n_conv = |g: &pb::GraphProto| g.node.iter().filter(|n| n.op_type == "Conv").count();
        let all = n_conv(proto.graph.as_ref().unwrap());
        let sp = split(&proto, 10, 48).unwrap();
        assert!(sp.reads_window);
        let g = sp.tail.graph.as_ref().unwrap();
        assert_eq!(g.input.len(), 2);
        assert_eq!(g.input[1].name, proto.graph.as_ref().unwrap().input[0].name);
        // The TCTST member's convolutions (two stages, each as the rewrite's even and odd
        // phases) left the graph; the TCN member's stayed.
        let left = n_conv(g);
        assert!(left > 0 && left < all, "{left} of {all} convolutions left");
        assert_eq!(all - left, 4);
    }

    /// The TCN baseline's graph: one stream over all ten channels (the first convolution reads
    /// them all), handed over time-major to the linear map; no convolution is left in tract.
    #[test]
    fn the_tcn_baselines_convolutions_split_off_as_one_stream() {
        let p = std::path::Path::new(env!("CARGO_MANIFEST_DIR"))
            .join("tests/fixtures/tiny-tcn-hipexo10/model.onnx");
        let bytes = std::fs::read(p).unwrap();
        let proto = tract_onnx::onnx()
            .proto_model_for_read(&mut bytes.as_slice())
            .unwrap();
        let sp = split(&proto, 10, 48).unwrap();
        assert_eq!((sp.front.tokens, sp.front.w.cin), (1, 10));
        assert!(sp.front.time_major);
        assert_eq!(sp.tail_shape, [1, 12, 64]);
        assert!(!sp.reads_window);
        let g = sp.tail.graph.as_ref().unwrap();
        assert!(g.node.iter().all(|n| n.op_type != "Conv"));
    }

    #[test]
    fn a_graph_that_is_not_the_embedding_says_why() {
        let mut p = fixture();
        let g = p.graph.as_mut().unwrap();
        let conv = g.node.iter_mut().find(|n| n.op_type == "Conv").unwrap();
        for a in conv.attribute.iter_mut().filter(|a| a.name == "pads") {
            a.ints = vec![0, 0];
        }
        let why = split(&p, 10, 50).err().unwrap();
        assert!(why.contains("not `same`"), "{why}");
        assert!(split(&fixture(), 10, 49).err().unwrap().contains("odd"));
        let mut p = fixture();
        let g = p.graph.as_mut().unwrap();
        let relu = g.node.iter().position(|n| n.op_type == "Relu").unwrap();
        // A second reader of an inner value: the embedding cannot be cut out.
        let inner = g.node[relu].output[0].clone();
        let mut extra = g.node[relu].clone();
        extra.input = vec![inner];
        extra.output = vec!["stray".into()];
        extra.name = "stray".into();
        g.node.push(extra);
        let why = split(&p, 10, 50).err().unwrap();
        assert!(why.contains("feeds 2 nodes"), "{why}");
    }
}
