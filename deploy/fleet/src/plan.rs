//! What a demo run is: its options, its wearers and its fleet id — shared by the orchestrator
//! ([`crate::demo`]) and the report ([`crate::report`]); the orchestrator calls the report, the
//! report never imports the orchestrator.

use std::path::PathBuf;

/// The fleet id of the demo.
pub const FLEET: &str = "demo";

/// What the demo runs.
#[derive(Debug, Clone)]
pub struct DemoOpts {
    /// Output folder (emptied first).
    pub out: PathBuf,
    /// Simulated wearers.
    pub wearers: usize,
    /// Clock acceleration of the wearers.
    pub speed: f64,
    /// Seconds of walking (simulated time) of the first walk, the one the cloud learns from.
    pub first_walk_s: f64,
    /// Seconds of walking on the second walk after the wearer's updates are installed.
    pub after_s: f64,
    /// Training budget per wearer, s.
    pub finetune_s: f64,
    /// Give up waiting for updates after this many seconds of wall time in all.
    pub max_s: f64,
    /// The fleet base model (model.onnx, manifest.json, checkpoint.pt).
    pub base_model: PathBuf,
    /// The step-wise predictor (`exo-train stride`'s folder) the wearers of odd index plan
    /// with (the others plan from the templates), so that the report compares the two
    /// planners; none: every wearer on the templates.
    pub stride_predictor: Option<PathBuf>,
    /// The training venv.
    pub venv: PathBuf,
    /// Simulator seed (the wearers are its subjects 0..N).
    pub seed: u64,
    /// Only rebuild the report of an earlier run in `out` (its store and updates.json).
    pub report_only: bool,
}

/// One wearer of the demo.
#[derive(Debug, Clone)]
pub struct Wearer {
    /// Device id.
    pub device: String,
    /// Simulated subject (0-based) of the seed.
    pub subject: usize,
}
