//! The phase model: an ONNX graph of the training package's export contract, loaded and
//! optimised by tract once, then run every tick on one reusable state.
//!
//! Contract (see `training/exo_train/export.py`): input `imu` float32 `[1, C, L]` of raw SI
//! samples in layout order, oldest first; output `g` `[1, 3]` = (cos 2πφ, sin 2πφ, φ' in % of
//! the cycle per sample); optional output `terrain` `[1, 6]` of probabilities in
//! [`Terrain::ALL`] order.
//!
//! When the graph starts with the TCTST channel embedding (recognised by [`crate::engine::stream`]),
//! the embedding's convolutions are computed one new column per sample outside tract and only
//! the graph after them runs in tract; the result is checked against the full graph on
//! synthetic windows at load, and the full graph is used when it differs or does not apply.

use crate::window::RingWindow;
use exo_schemas::{ModelManifest, Terrain};
use std::sync::Arc;
use tract_onnx::prelude::*;

/// Errors loading or running a model.
#[derive(Debug, thiserror::Error)]
pub enum ModelError {
    /// The ONNX bytes do not match the manifest's sha256.
    #[error("model bytes do not match the manifest's sha256 (expected {expected}, found {found})")]
    Digest {
        /// From the manifest.
        expected: String,
        /// Of the bytes.
        found: String,
    },
    /// tract could not load, optimise or run the graph.
    #[error("tract: {0}")]
    Tract(String),
    /// The graph's inputs or outputs do not match the manifest.
    #[error("model contract: {0}")]
    Contract(String),
    /// The window has a different shape than the model's input.
    #[error("window is [{channels}, {len}], model expects [{want_c}, {want_l}]")]
    Shape {
        /// Window channels.
        channels: usize,
        /// Window length.
        len: usize,
        /// Model channels.
        want_c: usize,
        /// Model window.
        want_l: usize,
    },
}

fn tract_err(e: impl std::fmt::Display) -> ModelError {
    ModelError::Tract(format!("{e:#}"))
}

/// One model output.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ModelOutput {
    /// Raw G vector.
    pub g: [f32; 3],
    /// Phase in [0, 1) from the normalised (cos, sin) pair.
    pub phase: f64,
    /// Norm of the (cos, sin) pair (≈ 1 for an in-distribution input).
    pub pair_norm: f64,
    /// φ' in % of the gait cycle per sample.
    pub rate_pct_per_sample: f64,
    /// Most probable terrain and its probability, when the model has the head.
    pub terrain: Option<(Terrain, f32)>,
}

/// One node's share of an inference ([`PhaseModel::profile`]).
#[derive(Debug, Clone, serde::Serialize)]
pub struct NodeTime {
    /// The node's name in the optimised graph (ONNX node name plus tract's suffixes).
    pub name: String,
    /// tract's op (e.g. `OptMatMul`, `Im2col`).
    pub op: String,
    /// Median time of one evaluation, µs.
    pub micros: f64,
}

/// The streamed form of a model: the embedding's front and the graph after it.
struct Streaming {
    front: crate::engine::stream::Front,
    state: TypedSimpleState,
    input: Arc<Tensor>,
    /// The window `[1, C, L]` as the remainder's second input, when nodes left in it read the
    /// window too (the other members of an ensemble).
    window: Option<Arc<Tensor>>,
}

/// Whether models loaded from now on run a peak-channel graph's sliding maximum as one op
/// (the default, as the agent does) or as exported (`exo-edge bench --peak-as-exported`, for
/// comparison).
pub fn set_sliding_max_op(on: bool) {
    crate::engine::slidingmax::set_enabled(on);
}

/// Largest difference between the streamed and the full graph's outputs accepted at load.
pub const STREAM_TOLERANCE: f64 = 1e-4;

/// A loaded model with its reusable state and input buffer.
pub struct PhaseModel {
    state: TypedSimpleState,
    input: Arc<Tensor>,
    stream: Option<Streaming>,
    stream_on: bool,
    stream_note: String,
    /// Sliding maxima of peak channels run as one op ([`crate::engine::slidingmax`]).
    sliding_max: usize,
    rewrite_note: String,
    channels: usize,
    window: usize,
    has_terrain: bool,
    manifest: ModelManifest,
}

impl std::fmt::Debug for PhaseModel {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("PhaseModel")
            .field("id", &self.manifest.id)
            .field("version", &self.manifest.version)
            .field("channels", &self.channels)
            .field("window", &self.window)
            .field("streaming", &self.streaming())
            .finish()
    }
}

impl PhaseModel {
    /// Loads `onnx` described by `manifest` (whose contract the caller has validated and whose
    /// signature it has verified): checks the digest, fixes the input shape, optimises, and
    /// runs it once on zeros to check the outputs.
    pub fn load(manifest: &ModelManifest, onnx: &[u8]) -> Result<PhaseModel, ModelError> {
        let _span =
            tracing::info_span!("model_load", id = %manifest.id, version = manifest.version)
                .entered();
        let found = exo_schemas::signing::sha256_hex(onnx);
        if found != manifest.onnx_sha256 {
            return Err(ModelError::Digest {
                expected: manifest.onnx_sha256.clone(),
                found,
            });
        }
        let spec = manifest
            .inputs
            .first()
            .ok_or_else(|| ModelError::Contract("manifest has no input".into()))?;
        let (c, l) = match spec.shape.as_slice() {
            [1, c, l] => (*c, *l),
            s => {
                return Err(ModelError::Contract(format!(
                    "input shape {s:?}, expected [1, C, L]"
                )))
            }
        };
        let mut reader = onnx;
        let proto = tract_onnx::onnx()
            .proto_model_for_read(&mut reader)
            .map_err(tract_err)?;
        let mut state = full_graph(&proto, c, l).map_err(tract_err)?;
        let n_out = state.model().output_outlets().map_err(tract_err)?.len();
        if n_out != manifest.outputs.len() {
            return Err(ModelError::Contract(format!(
                "graph has {n_out} outputs, manifest lists {}",
                manifest.outputs.len()
            )));
        }
        // Peak channels: their sliding maximum as one op, if the rewritten graph computes
        // what the original does.
        let mut sliding_max = 0;
        let mut rewrite_note = String::new();
        if let Some((rewritten, n)) = crate::engine::slidingmax::rewrite(&proto) {
            match full_graph(&rewritten, c, l)
                .map_err(|e| format!("{e:#}"))
                .and_then(|mut r| same_outputs(&mut state, &mut r, c, l).map(|d| (r, d)))
            {
                Ok((r, worst)) => {
                    state = r;
                    sliding_max = n;
                    rewrite_note = format!(
                        "{n} sliding maximum(s) as one op: largest difference to the graph as exported {worst:.1e}"
                    );
                }
                Err(why) => rewrite_note = format!("sliding maximum not rewritten: {why}"),
            }
        }
        let input = Arc::new(Tensor::zero::<f32>(&[1, c, l]).map_err(tract_err)?);
        let (stream, note) = match streamed(&proto, c, l, n_out) {
            Ok(s) => (Some(s), String::new()),
            Err(why) => (None, why),
        };
        let mut m = PhaseModel {
            state,
            input,
            stream,
            stream_on: false,
            stream_note: note,
            sliding_max,
            rewrite_note,
            channels: c,
            window: l,
            has_terrain: n_out > 1,
            manifest: manifest.clone(),
        };
        m.run_input()?;
        if m.stream.is_some() {
            match m.check_stream() {
                Ok(worst) => {
                    m.stream_on = true;
                    m.stream_note = format!(
                        "streaming embedding: largest difference to the full graph {worst:.1e}"
                    );
                }
                Err(why) => {
                    m.stream = None;
                    m.stream_note = why;
                }
            }
        }
        tracing::info!(
            streaming = m.stream_on,
            note = %m.stream_note,
            sliding_max = m.sliding_max,
            rewrite = %m.rewrite_note,
            "model loaded"
        );
        Ok(m)
    }

    /// Runs the streamed and the full graph side by side on a synthetic signal (a first window,
    /// a jump of several samples, then sample by sample) and returns the largest difference of
    /// their outputs, or why it is above [`STREAM_TOLERANCE`].
    fn check_stream(&mut self) -> Result<f64, String> {
        let (c, l) = (self.channels, self.window);
        let (mean, std) = match &self.stream {
            Some(s) => s.front.sensor_scale(),
            None => return Err("no streamed form".into()),
        };
        let mut win = RingWindow::new(c, l);
        let mut x = vec![0f32; c];
        let mut worst = 0f64;
        for n in 0..l + 24 {
            let t = n as f64 * 0.01;
            for (j, v) in x.iter_mut().enumerate() {
                let u = (std::f64::consts::TAU * (0.9 * t + 0.13 * j as f64)).sin()
                    + 0.4 * (std::f64::consts::TAU * (2.7 * t + 0.31 * j as f64)).cos();
                *v = mean[j] + std[j] * u as f32;
            }
            win.push(&x);
            if !(n + 1 == l || n >= l + 8) {
                continue;
            }
            self.stream_on = false;
            let a = self.infer(&win).map_err(|e| format!("full graph: {e}"))?;
            self.stream_on = true;
            let b = self
                .infer(&win)
                .map_err(|e| format!("streamed graph: {e}"))?;
            self.stream_on = false;
            let mut d = (0..3)
                .map(|k| (a.g[k] as f64 - b.g[k] as f64).abs())
                .fold(0.0, f64::max);
            if let (Some((ta, pa)), Some((tb, pb))) = (a.terrain, b.terrain) {
                if ta != tb && (pa - pb).abs() > 1e-3 {
                    return Err(format!("streamed terrain {tb:?} differs from {ta:?}"));
                }
                d = d.max((pa as f64 - pb as f64).abs());
            }
            if d.is_nan() || d > STREAM_TOLERANCE {
                return Err(format!(
                    "streamed outputs differ from the full graph's by {d:.2e} (> {STREAM_TOLERANCE:e}) at sample {n}"
                ));
            }
            worst = worst.max(d);
        }
        Ok(worst)
    }

    /// How many sliding maxima of peak channels the full graph runs as one op each
    /// ([`crate::engine::slidingmax`]); 0 for models without peak channels or when the rewritten graph
    /// did not match the original (see [`rewrite_note`](Self::rewrite_note)).
    pub fn sliding_max_ops(&self) -> usize {
        self.sliding_max
    }

    /// What the load did with the graph's sliding maxima (empty when it has none).
    pub fn rewrite_note(&self) -> &str {
        &self.rewrite_note
    }

    /// Whether ticks use the streaming embedding.
    pub fn streaming(&self) -> bool {
        self.stream_on && self.stream.is_some()
    }

    /// How the model runs: the streaming embedding's check at load, or why it is not used.
    pub fn streaming_note(&self) -> &str {
        &self.stream_note
    }

    /// Turns the streaming embedding off (every tick runs the full graph) or back on when the
    /// model has it; returns whether it is on.
    pub fn set_streaming(&mut self, on: bool) -> bool {
        self.stream_on = on && self.stream.is_some();
        self.stream_on
    }

    /// Follows the window without inferring: keeps the streaming embedding's columns current,
    /// so that the next [`infer`](Self::infer) only adds the newest sample. Call it after every
    /// push (cheap; nothing without the streaming form).
    pub fn observe(&mut self, window: &RingWindow) {
        if let (true, Some(s)) = (self.stream_on, self.stream.as_mut()) {
            if window.channels() == self.channels && window.len() == self.window {
                s.front.catch_up(window);
            }
        }
    }

    /// Loads a bare ONNX file without a manifest (benchmarks): the input shape must be fixed
    /// `[1, C, L]` in the graph; the manifest is synthesised from the graph (layout
    /// `unknown`, never signed, never deployable).
    pub fn load_bare(onnx: &[u8]) -> Result<PhaseModel, ModelError> {
        let mut reader = onnx;
        let model = tract_onnx::onnx()
            .model_for_read(&mut reader)
            .map_err(tract_err)?;
        let fact = model.input_fact(0).map_err(tract_err)?;
        let shape = fact
            .shape
            .as_concrete_finite()
            .map_err(tract_err)?
            .ok_or_else(|| ModelError::Contract("input shape is not fixed".into()))?;
        let (c, l) = match shape.as_slice() {
            [1, c, l] => (*c, *l),
            s => {
                return Err(ModelError::Contract(format!(
                    "input shape {s:?}, expected [1, C, L]"
                )))
            }
        };
        let n_out = model.output_outlets().map_err(tract_err)?.len();
        let spec = |name: &str, shape: Vec<usize>| exo_schemas::messages::manifest::TensorSpec {
            name: name.into(),
            shape,
            dtype: "float32".into(),
        };
        let mut outputs = vec![spec("g", vec![1, 3])];
        if n_out > 1 {
            outputs.push(spec("terrain", vec![1, Terrain::ALL.len()]));
        }
        let manifest = ModelManifest {
            id: "bare".into(),
            version: 0,
            parent_version: None,
            architecture: "unknown".into(),
            layout: "unknown".into(),
            sample_rate_hz: 100.0,
            window: l,
            inputs: vec![spec("imu", vec![1, c, l])],
            outputs,
            phase_rate_unit: "pct_per_sample".into(),
            terrain_classes: if n_out > 1 {
                Terrain::ALL.to_vec()
            } else {
                vec![]
            },
            normalisation: exo_schemas::messages::manifest::Normalisation {
                mode: "unknown".into(),
                fitted_on: vec![],
                mean: vec![],
                std: vec![],
            },
            onnx_sha256: exo_schemas::signing::sha256_hex(onnx),
            training_data: Default::default(),
            metrics: Default::default(),
            created_at: String::new(),
            key_id: String::new(),
            signature: None,
        };
        PhaseModel::load(&manifest, onnx)
    }

    /// Times every node of the optimised graph over `runs` inferences on the current input
    /// (tract's per-node evaluation with a timer around each op): for each node, its name, op
    /// and the median time of one evaluation, slowest first. For finding where a tick goes;
    /// not for the loop (it allocates).
    ///
    /// With the streaming embedding, the graph after the embedding is profiled, and one more
    /// entry (op `StreamFront`) times the front's assembly of the features (the boundary columns
    /// and the copy; a new sample's columns come on top, in [`observe`](Self::observe)).
    pub fn profile(&mut self, runs: usize) -> Result<Vec<NodeTime>, ModelError> {
        let mut front_us = vec![];
        // The streamed remainder of an ensemble reads the window as well (its last contents,
        // as `infer` left them).
        let (state, input, window) = match (self.stream_on, self.stream.as_mut()) {
            (true, Some(s)) if s.front.covers_window() => {
                for _ in 0..runs.max(1) {
                    let t0 = std::time::Instant::now();
                    let t = Arc::get_mut(&mut s.input)
                        .ok_or_else(|| ModelError::Tract("input tensor still shared".into()))?;
                    let mut view = t.try_as_plain_ram_mut().map_err(tract_err)?;
                    s.front
                        .assemble(view.as_slice_mut::<f32>().map_err(tract_err)?);
                    front_us.push(t0.elapsed().as_secs_f64() * 1e6);
                }
                (&mut s.state, s.input.clone(), s.window.clone())
            }
            _ => (&mut self.state, self.input.clone(), None),
        };
        let n = state.model().nodes().len();
        let mut times: Vec<Vec<f64>> = vec![Vec::with_capacity(runs); n];
        for _ in 0..runs.max(1) {
            let mut inputs = tvec![TValue::from_const(input.clone())];
            if let Some(w) = &window {
                inputs.push(TValue::from_const(w.clone()));
            }
            state
                .run_plan_with_eval(inputs, |ctx, st, node, input| {
                    let t0 = std::time::Instant::now();
                    let r = tract_onnx::tract_core::plan::eval(ctx, st, node, input);
                    times[node.id].push(t0.elapsed().as_secs_f64() * 1e6);
                    r
                })
                .map_err(tract_err)?;
        }
        let model = state.model();
        let mut out: Vec<NodeTime> = times
            .into_iter()
            .enumerate()
            .filter(|(_, t)| !t.is_empty())
            .map(|(id, mut t)| {
                let node = model.node(id);
                NodeTime {
                    name: node.name.clone(),
                    op: node.op().name().to_string(),
                    micros: exo_gait::metrics::percentile(&mut t, 50.0),
                }
            })
            .collect();
        if !front_us.is_empty() {
            out.push(NodeTime {
                name: "streaming embedding (boundary columns and copy)".into(),
                op: "StreamFront".into(),
                micros: exo_gait::metrics::percentile(&mut front_us, 50.0),
            });
        }
        out.sort_by(|a, b| b.micros.total_cmp(&a.micros));
        Ok(out)
    }

    /// The manifest the model was loaded with.
    pub fn manifest(&self) -> &ModelManifest {
        &self.manifest
    }

    /// Input channels C.
    pub fn channels(&self) -> usize {
        self.channels
    }

    /// Window length L.
    pub fn window(&self) -> usize {
        self.window
    }

    /// Runs the model on the window (which must be full and of the model's shape).
    pub fn infer(&mut self, window: &RingWindow) -> Result<ModelOutput, ModelError> {
        if window.channels() != self.channels || window.len() != self.window {
            return Err(ModelError::Shape {
                channels: window.channels(),
                len: window.len(),
                want_c: self.channels,
                want_l: self.window,
            });
        }
        if let (true, Some(s)) = (self.stream_on, self.stream.as_mut()) {
            if !window.is_full() {
                return Err(ModelError::Shape {
                    channels: window.channels(),
                    len: window.filled(),
                    want_c: self.channels,
                    want_l: self.window,
                });
            }
            s.front.catch_up(window);
            let t = Arc::get_mut(&mut s.input)
                .ok_or_else(|| ModelError::Tract("input tensor still shared".into()))?;
            let mut view = t.try_as_plain_ram_mut().map_err(tract_err)?;
            s.front
                .assemble(view.as_slice_mut::<f32>().map_err(tract_err)?);
            let mut inputs = tvec![TValue::from_const(s.input.clone())];
            if let Some(wt) = s.window.as_mut() {
                let t = Arc::get_mut(wt)
                    .ok_or_else(|| ModelError::Tract("window tensor still shared".into()))?;
                let mut view = t.try_as_plain_ram_mut().map_err(tract_err)?;
                window.copy_channel_major(view.as_slice_mut::<f32>().map_err(tract_err)?);
                inputs.push(TValue::from_const(wt.clone()));
            }
            let outputs = s.state.run(inputs).map_err(tract_err)?;
            return read_outputs(&outputs, self.has_terrain);
        }
        {
            let t = Arc::get_mut(&mut self.input)
                .ok_or_else(|| ModelError::Tract("input tensor still shared".into()))?;
            let mut view = t.try_as_plain_ram_mut().map_err(tract_err)?;
            let buf = view.as_slice_mut::<f32>().map_err(tract_err)?;
            window.copy_channel_major(buf);
        }
        self.run_input()
    }

    fn run_input(&mut self) -> Result<ModelOutput, ModelError> {
        let outputs = self
            .state
            .run(tvec![TValue::from_const(self.input.clone())])
            .map_err(tract_err)?;
        read_outputs(&outputs, self.has_terrain)
    }
}

/// tract's declutter passes, the edge's own linear layers in place of tract's products
/// ([`crate::engine::linear`]), tract's code generation, then the edge's row softmax
/// ([`crate::engine::rowsoftmax`]).
fn optimise(model: &mut TypedModel) -> TractResult<()> {
    model.declutter()?;
    let linear = crate::engine::linear::rewrite::replace(model)?;
    model.optimize()?;
    let softmax = crate::engine::rowsoftmax::replace(model)?;
    tracing::debug!(linear, softmax, "edge ops in the plan");
    Ok(())
}

/// The whole graph for input `[1, c, l]`, loaded (with [`crate::engine::slidingmax`]'s op known),
/// optimised and ready to run.
fn full_graph(
    proto: &tract_onnx::pb::ModelProto,
    c: usize,
    l: usize,
) -> TractResult<TypedSimpleState> {
    let mut model = crate::engine::slidingmax::onnx()
        .model_for_proto_model(proto)?
        .with_input_fact(0, f32::fact([1, c, l]).into())?
        .into_typed()?;
    optimise(&mut model)?;
    model.into_runnable()?.spawn()
}

/// Runs two forms of one graph on the same synthetic windows (smooth signals with maxima
/// inside the window, and a window of stuck channels, whose maxima tie) and returns the
/// largest difference of any output, or why it is above [`STREAM_TOLERANCE`].
fn same_outputs(
    a: &mut TypedSimpleState,
    b: &mut TypedSimpleState,
    c: usize,
    l: usize,
) -> Result<f64, String> {
    let mut worst = 0f64;
    for case in 0..4 {
        let mut x = vec![0f32; c * l];
        for (j, row) in x.chunks_mut(l).enumerate() {
            for (n, v) in row.iter_mut().enumerate() {
                let t = n as f64 * 0.01 + 0.37 * case as f64;
                *v = if case == 3 {
                    0.2 * j as f32 - 0.5
                } else {
                    ((std::f64::consts::TAU * (0.9 * t + 0.13 * j as f64)).sin()
                        + 0.4 * (std::f64::consts::TAU * (2.7 * t + 0.31 * j as f64)).cos())
                        as f32
                };
            }
        }
        let input = Tensor::from_shape(&[1, c, l], &x).map_err(|e| format!("{e:#}"))?;
        let run = |s: &mut TypedSimpleState| -> Result<Vec<Vec<f32>>, String> {
            let out = s
                .run(tvec![input.clone().into_tvalue()])
                .map_err(|e| format!("{e:#}"))?;
            out.iter()
                .map(|t| {
                    t.to_plain_array_view::<f32>()
                        .map(|v| v.iter().copied().collect())
                        .map_err(|e| format!("{e:#}"))
                })
                .collect()
        };
        let (oa, ob) = (run(a)?, run(b)?);
        if oa.len() != ob.len() {
            return Err(format!("{} outputs against {}", ob.len(), oa.len()));
        }
        for (p, q) in oa.iter().zip(&ob) {
            for (u, v) in p.iter().zip(q) {
                let d = (*u as f64 - *v as f64).abs();
                if d.is_nan() || d > STREAM_TOLERANCE {
                    return Err(format!(
                        "outputs differ from the graph as exported by {d:.2e} (> {STREAM_TOLERANCE:e})"
                    ));
                }
                worst = worst.max(d);
            }
        }
    }
    Ok(worst)
}

/// The graph after the streaming embedding, loaded and optimised, or why it cannot be.
fn streamed(
    proto: &tract_onnx::pb::ModelProto,
    c: usize,
    l: usize,
    n_out: usize,
) -> Result<Streaming, String> {
    let sp = crate::engine::stream::split(proto, c, l)?;
    let err = |e: TractError| format!("the graph after the embedding: {e:#}");
    let tail = crate::engine::slidingmax::rewrite(&sp.tail).map(|(p, _)| p);
    let mut model = crate::engine::slidingmax::onnx()
        .model_for_proto_model(tail.as_ref().unwrap_or(&sp.tail))
        .map_err(err)?
        .with_input_fact(0, f32::fact(sp.tail_shape).into())
        .map_err(err)?;
    if sp.reads_window {
        model = model
            .with_input_fact(1, f32::fact([1, c, l]).into())
            .map_err(err)?;
    }
    let mut model = model.into_typed().map_err(err)?;
    optimise(&mut model).map_err(err)?;
    let n = model.output_outlets().map_err(err)?.len();
    if n != n_out {
        return Err(format!(
            "the graph after the embedding has {n} outputs, not {n_out}"
        ));
    }
    let state = model.into_runnable().map_err(err)?.spawn().map_err(err)?;
    let input = Arc::new(Tensor::zero::<f32>(&sp.tail_shape).map_err(err)?);
    let window = if sp.reads_window {
        Some(Arc::new(Tensor::zero::<f32>(&[1, c, l]).map_err(err)?))
    } else {
        None
    };
    Ok(Streaming {
        front: sp.front,
        state,
        input,
        window,
    })
}

fn read_outputs(outputs: &TVec<TValue>, has_terrain: bool) -> Result<ModelOutput, ModelError> {
    {
        let g0 = outputs[0].try_as_plain_ram().map_err(tract_err)?;
        let g = g0.as_slice::<f32>().map_err(tract_err)?;
        if g.len() != 3 {
            return Err(ModelError::Contract(format!(
                "output g has {} values, expected 3",
                g.len()
            )));
        }
        let g = [g[0], g[1], g[2]];
        let terrain = if has_terrain {
            let p1 = outputs[1].try_as_plain_ram().map_err(tract_err)?;
            let p = p1.as_slice::<f32>().map_err(tract_err)?;
            if p.len() != Terrain::ALL.len() {
                return Err(ModelError::Contract(format!(
                    "terrain output has {} values, expected {}",
                    p.len(),
                    Terrain::ALL.len()
                )));
            }
            let (k, pk) =
                p.iter().enumerate().fold(
                    (0, f32::MIN),
                    |b, (i, v)| if *v > b.1 { (i, *v) } else { b },
                );
            Some((Terrain::ALL[k], pk))
        } else {
            None
        };
        let (c, s) = (g[0] as f64, g[1] as f64);
        Ok(ModelOutput {
            g,
            phase: (s.atan2(c) / std::f64::consts::TAU).rem_euclid(1.0),
            pair_norm: (c * c + s * s).sqrt(),
            rate_pct_per_sample: g[2] as f64,
            terrain,
        })
    }
}
