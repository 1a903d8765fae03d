//! Model and template updates: verification against the pinned fleet key, the contract of the
//! running loop, and the canary run of a candidate model on the recently buffered windows.
//!
//! Nothing here runs on the loop thread: updates are verified, loaded and canaried on the
//! updater thread, and only a verified, loaded model reaches the loop, as one pointer to swap
//! between two ticks.

use crate::checks::{check_output, CheckConfig, OutputFault};
use crate::core::Joints;
use crate::engine::model::{ModelError, PhaseModel};
use crate::window::RingWindow;
use ed25519_dalek::VerifyingKey;
use exo_schemas::messages::JsonMessage;
use exo_schemas::{signing, ModelManifest, ModelUpdate, SchemaError, Terrain, TrajectoryTemplate};

/// Why an update was rejected.
#[derive(Debug, thiserror::Error)]
pub enum UpdateError {
    /// The bytes are not a valid update frame or message (truncated, corrupt, digest mismatch).
    #[error("malformed update: {0}")]
    Malformed(#[source] SchemaError),
    /// The signature does not verify with the pinned fleet key (or is missing).
    #[error("signature: {0}")]
    Signature(#[source] SchemaError),
    /// The model or template does not fit the running loop.
    #[error("contract: {0}")]
    Contract(String),
    /// Not newer than what runs.
    #[error("stale: version {got} is not newer than the running {have}")]
    Stale {
        /// Running version.
        have: u64,
        /// Candidate version.
        got: u64,
    },
    /// tract could not load the candidate.
    #[error("load: {0}")]
    Load(#[source] ModelError),
    /// The candidate failed the canary run.
    #[error("canary: {0}")]
    Canary(String),
    /// The template violates the device's safety limits.
    #[error("template limits: {0}")]
    Limits(String),
}

impl UpdateError {
    /// The rejection of every update when no fleet public key is pinned.
    pub fn no_key() -> UpdateError {
        UpdateError::Signature(SchemaError::BadSignature(
            "no fleet public key is configured: updates cannot be verified".into(),
        ))
    }

    /// Counter name of the rejection reason.
    pub fn counter(&self) -> &'static str {
        match self {
            UpdateError::Malformed(_) => "update_rejected_malformed",
            UpdateError::Signature(_) => "update_rejected_signature",
            UpdateError::Contract(_) => "update_rejected_contract",
            UpdateError::Stale { .. } => "update_rejected_stale",
            UpdateError::Load(_) => "update_rejected_load",
            UpdateError::Canary(_) => "update_rejected_canary",
            UpdateError::Limits(_) => "update_rejected_limits",
        }
    }
}

/// What a model must match to replace the running one.
#[derive(Debug, Clone, PartialEq)]
pub struct Contract {
    /// Layout id.
    pub layout: String,
    /// Sample rate, Hz.
    pub rate_hz: f64,
    /// Channels C.
    pub channels: usize,
    /// Window length L of the model the loop started with (the window's length before any
    /// update).
    pub window: usize,
    /// The longest window a replacement may have (the loop's window capacity,
    /// `core.max_window`); any length from 16 up to it is accepted.
    pub max_window: usize,
}

/// Checks a manifest against the contract of the running loop.
pub fn check_contract(m: &ModelManifest, c: &Contract) -> Result<(), UpdateError> {
    let bad = |s: String| Err(UpdateError::Contract(s));
    if m.layout != c.layout {
        return bad(format!(
            "layout `{}`, the loop runs `{}`",
            m.layout, c.layout
        ));
    }
    if (m.sample_rate_hz as f64 - c.rate_hz).abs() > 1e-3 {
        return bad(format!(
            "sample rate {} Hz, the loop runs at {} Hz",
            m.sample_rate_hz, c.rate_hz
        ));
    }
    let max = c.max_window.max(c.window);
    if m.window < 16 || m.window > max {
        return bad(format!(
            "window {}, the loop keeps 16 to {max} samples (core.max_window)",
            m.window
        ));
    }
    match m.inputs.as_slice() {
        [i] if i.shape == [1, c.channels, m.window] && i.dtype == "float32" => {}
        other => {
            return bad(format!(
                "inputs {:?}, expected one float32 [1, {}, {}]",
                other
                    .iter()
                    .map(|i| (&i.name, &i.shape))
                    .collect::<Vec<_>>(),
                c.channels,
                m.window
            ))
        }
    }
    match m.outputs.as_slice() {
        [g] | [g, _] if g.shape == [1, 3] => {}
        _ => return bad("first output must be g [1, 3], at most one more (terrain)".into()),
    }
    if let [_, t] = m.outputs.as_slice() {
        if t.shape != [1, Terrain::ALL.len()] || m.terrain_classes != Terrain::ALL {
            return bad(format!(
                "terrain output {:?} / classes {:?}, expected [1, 6] in the order {:?}",
                t.shape,
                m.terrain_classes,
                Terrain::ALL
            ));
        }
    }
    if m.phase_rate_unit != "pct_per_sample" {
        return bad(format!(
            "phase rate unit `{}`, expected pct_per_sample",
            m.phase_rate_unit
        ));
    }
    Ok(())
}

/// Decodes a model update frame, checks the digest, the signature and the contract, and that
/// it is newer than `running_version`.
pub fn verify_model_update(
    bytes: &[u8],
    key: &VerifyingKey,
    contract: &Contract,
    running_version: u64,
) -> Result<ModelUpdate, UpdateError> {
    let u = ModelUpdate::decode(bytes).map_err(UpdateError::Malformed)?;
    signing::verify_manifest(key, &u.manifest).map_err(UpdateError::Signature)?;
    check_contract(&u.manifest, contract)?;
    if u.manifest.version <= running_version {
        return Err(UpdateError::Stale {
            have: running_version,
            got: u.manifest.version,
        });
    }
    Ok(u)
}

/// Canary settings.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct CanaryConfig {
    /// Seconds of the most recent samples the candidate runs on.
    pub seconds: f64,
    /// Run every this many samples (window stride).
    pub stride: usize,
    /// Fewest clean windows required.
    pub min_windows: usize,
    /// Longest wait for enough buffered samples, s.
    pub wait_s: f64,
    /// Largest RMS circular phase difference to the running model, % of the cycle.
    pub max_disagreement_pct: f64,
    /// Largest fraction of windows whose output fails the output checks.
    pub max_invalid_fraction: f64,
    /// After a swap: this many invalid outputs of the new model within `rollback_window_s`
    /// roll back to the previous model.
    pub rollback_invalid: u64,
    /// Watch period after a swap, s.
    pub rollback_window_s: f64,
}

impl Default for CanaryConfig {
    fn default() -> Self {
        CanaryConfig {
            seconds: 10.0,
            stride: 5,
            min_windows: 40,
            wait_s: 60.0,
            max_disagreement_pct: 12.0,
            max_invalid_fraction: 0.02,
            rollback_invalid: 5,
            rollback_window_s: 10.0,
        }
    }
}

/// Recent samples kept for the canary: a ring of the last `cap` samples with a clean flag.
#[derive(Debug, Clone)]
pub struct History {
    channels: usize,
    cap: usize,
    data: Vec<f32>,
    clean: Vec<bool>,
    head: usize,
    filled: usize,
}

impl History {
    /// A history of `cap` samples of `channels` values.
    pub fn new(channels: usize, cap: usize) -> History {
        History {
            channels,
            cap: cap.max(1),
            data: vec![0.0; channels * cap.max(1)],
            clean: vec![false; cap.max(1)],
            head: 0,
            filled: 0,
        }
    }

    /// Appends a sample (`clean`: it passed the input checks).
    pub fn push(&mut self, x: &[f32], clean: bool) {
        let c = self.channels;
        self.data[self.head * c..(self.head + 1) * c].copy_from_slice(&x[..c]);
        self.clean[self.head] = clean;
        self.head = (self.head + 1) % self.cap;
        self.filled = (self.filled + 1).min(self.cap);
    }

    /// Samples held.
    pub fn len(&self) -> usize {
        self.filled
    }

    /// Whether no sample is held.
    pub fn is_empty(&self) -> bool {
        self.filled == 0
    }

    /// Sample `i` (0 oldest) and its clean flag.
    pub fn get(&self, i: usize) -> (&[f32], bool) {
        let start = (self.head + self.cap - self.filled) % self.cap;
        let k = (start + i) % self.cap;
        (
            &self.data[k * self.channels..(k + 1) * self.channels],
            self.clean[k],
        )
    }
}

/// Figures of a canary run.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize)]
pub struct CanaryReport {
    /// Windows run.
    pub windows: usize,
    /// Windows whose candidate output failed the output checks.
    pub invalid: usize,
    /// RMS circular phase difference to the running model on walking windows, %.
    pub disagreement_pct: f64,
    /// Walking windows compared.
    pub compared: usize,
    /// Windows where the candidate's streaming embedding differed from its full graph by more
    /// than [`crate::engine::model::STREAM_TOLERANCE`] (the full graph's output is the one checked;
    /// any such window turns streaming off for this model).
    pub stream_mismatch: usize,
}

fn circ_pct(a: f64, b: f64) -> f64 {
    let d = (a - b).rem_euclid(1.0);
    100.0 * d.min(1.0 - d)
}

/// Runs `candidate` (and `running`, if any) over the clean windows of `history`; accepts when
/// the outputs are finite, pass the output checks, and agree with the running model.
pub fn canary(
    candidate: &mut PhaseModel,
    mut running: Option<&mut PhaseModel>,
    history: &History,
    cfg: &CanaryConfig,
    checks: &CheckConfig,
    rate_hz: f64,
) -> Result<CanaryReport, UpdateError> {
    let l = candidate.window();
    // The running model may have another look-back: one ring keeps enough samples for both,
    // each reads its own length.
    let lr = running.as_deref().map(|r| r.window()).unwrap_or(l);
    let need = l.max(lr);
    let mut win = RingWindow::with_capacity(candidate.channels(), l, need);
    let (mut windows, mut invalid, mut compared, mut se) = (0usize, 0usize, 0usize, 0.0f64);
    let (mut clean_run, mut stream_mismatch, mut faults) = (0usize, 0usize, [0usize; 3]);
    for i in 0..history.len() {
        let (x, clean) = history.get(i);
        win.push(x);
        clean_run = if clean { clean_run + 1 } else { 0 };
        if clean_run < need || (i + 1) % cfg.stride.max(1) != 0 {
            continue;
        }
        windows += 1;
        let mut c = candidate.infer(&win).map_err(UpdateError::Load)?;
        if candidate.streaming() {
            // Every canary window also checks the streamed form against the full graph.
            candidate.set_streaming(false);
            let full = candidate.infer(&win).map_err(UpdateError::Load)?;
            candidate.set_streaming(true);
            let d = (0..3)
                .map(|k| (c.g[k] as f64 - full.g[k] as f64).abs())
                .fold(0.0, f64::max);
            if d.is_nan() || d > crate::engine::model::STREAM_TOLERANCE {
                stream_mismatch += 1;
            }
            c = full;
        }
        let c_rate = c.rate_pct_per_sample / 100.0 * rate_hz;
        match check_output(checks, c.g, c.pair_norm, c_rate) {
            Ok(_) => {}
            Err(f) => {
                invalid += 1;
                match f {
                    OutputFault::NonFinite => faults[0] += 1,
                    OutputFault::PairNorm(_) => faults[1] += 1,
                    OutputFault::Rate(_) => faults[2] += 1,
                }
                continue;
            }
        }
        if let Some(r) = running.as_deref_mut() {
            win.set_len(lr);
            let o = r.infer(&win).map_err(UpdateError::Load);
            win.set_len(l);
            let o = o?;
            let r_rate = o.rate_pct_per_sample / 100.0 * rate_hz;
            if let Ok(false) = check_output(checks, o.g, o.pair_norm, r_rate) {
                se += circ_pct(c.phase, o.phase).powi(2);
                compared += 1;
            }
        }
    }
    let disagreement_pct = if compared > 0 {
        (se / compared as f64).sqrt()
    } else {
        0.0
    };
    if stream_mismatch > 0 {
        candidate.set_streaming(false);
        tracing::warn!(
            stream_mismatch,
            windows,
            "the candidate's streaming embedding differs from its full graph; it runs the full graph"
        );
    }
    let rep = CanaryReport {
        windows,
        invalid,
        disagreement_pct,
        compared,
        stream_mismatch,
    };
    if windows < cfg.min_windows {
        return Err(UpdateError::Canary(format!(
            "only {windows} clean windows buffered, need {}",
            cfg.min_windows
        )));
    }
    if invalid as f64 > cfg.max_invalid_fraction * windows as f64 {
        return Err(UpdateError::Canary(format!(
            "{invalid} of {windows} outputs fail the output checks ({} non-finite, {} off the unit circle, {} outside the stride bounds)",
            faults[0], faults[1], faults[2]
        )));
    }
    if disagreement_pct > cfg.max_disagreement_pct {
        return Err(UpdateError::Canary(format!(
            "phase differs from the running model by {disagreement_pct:.1} % RMS over {compared} windows (bound {} %)",
            cfg.max_disagreement_pct
        )));
    }
    Ok(rep)
}

/// Safety limits of the device's joints, applied to every template before it is installed.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct TemplateLimits {
    /// Lowest commanded angle, degrees.
    pub min_deg: f64,
    /// Highest commanded angle, degrees.
    pub max_deg: f64,
    /// Largest |dθ/dt| at the template's nominal stride, degrees per second.
    pub max_vel_deg_s: f64,
}

impl Default for TemplateLimits {
    fn default() -> Self {
        // Hip flexion/extension spans about −20° to +35° in level walking (Winter, Biomechanics
        // and Motor Control of Human Movement, 4th ed., 2009) and reaches about 60–65° of
        // flexion in stair ascent (Protopapadaki et al., Clin. Biomech. 22:203–210, 2007);
        // its angular velocity stays below about 250 °/s in walking. A hip encoder's zero sits
        // where the device was mounted, not at the anatomical zero (the gt-hipexo level-walking
        // extension reaches −38°), and the planner's templates carry bounds of the fitted range
        // ± 10°: the defaults leave room for both; a clinic sets the wearer's own range.
        TemplateLimits {
            min_deg: -60.0,
            max_deg: 110.0,
            max_vel_deg_s: 400.0,
        }
    }
}

/// Decodes and verifies a template for `device`: signature, joint of this layout, user (the
/// device or `fleet`), bounds within the device limits, and newer than the installed one.
/// Returns the joint slot (0 reference, 1 other leg) and the template.
pub fn verify_template_update(
    bytes: &[u8],
    key: &VerifyingKey,
    joints: &Joints,
    device: &str,
    limits: &TemplateLimits,
    installed_version: impl Fn(Terrain, usize) -> Option<u64>,
) -> Result<(usize, TrajectoryTemplate), UpdateError> {
    let t = TrajectoryTemplate::decode(bytes).map_err(UpdateError::Malformed)?;
    signing::verify_template(key, &t).map_err(UpdateError::Signature)?;
    let slot = joints
        .names
        .iter()
        .position(|j| *j == t.joint)
        .ok_or_else(|| {
            UpdateError::Contract(format!(
                "joint `{}`, this device drives {:?}",
                t.joint, joints.names
            ))
        })?;
    if t.user != device && t.user != "fleet" {
        return Err(UpdateError::Contract(format!(
            "template of user `{}`, this device is `{device}`",
            t.user
        )));
    }
    let b = t.bounds;
    if b.min_deg < limits.min_deg || b.max_deg > limits.max_deg {
        return Err(UpdateError::Limits(format!(
            "angle bounds [{}, {}]° exceed the device's [{}, {}]°",
            b.min_deg, b.max_deg, limits.min_deg, limits.max_deg
        )));
    }
    if b.max_vel_deg_s > limits.max_vel_deg_s {
        return Err(UpdateError::Limits(format!(
            "velocity bound {} °/s exceeds the device's {} °/s",
            b.max_vel_deg_s, limits.max_vel_deg_s
        )));
    }
    if let Some(have) = installed_version(t.terrain, slot) {
        if t.version <= have {
            return Err(UpdateError::Stale {
                have,
                got: t.version,
            });
        }
    }
    Ok((slot, t))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn history_keeps_the_last_samples_in_order() {
        let mut h = History::new(2, 3);
        for i in 0..5 {
            h.push(&[i as f32, -(i as f32)], i != 3);
        }
        assert_eq!(h.len(), 3);
        assert_eq!(h.get(0), (&[2.0f32, -2.0][..], true));
        assert_eq!(h.get(1), (&[3.0f32, -3.0][..], false));
        assert_eq!(h.get(2), (&[4.0f32, -4.0][..], true));
    }

    /// The canary runs the candidate's streamed and full graph on every window: equal on the
    /// fixture model (through an unclean stretch that breaks the windows' continuity).
    #[test]
    fn the_canary_checks_the_streamed_model_against_its_full_graph() {
        let dir =
            std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/tiny-hipexo10");
        let man =
            ModelManifest::decode(&std::fs::read(dir.join("manifest.json")).unwrap()).unwrap();
        let onnx = std::fs::read(dir.join("model.onnx")).unwrap();
        let mut cand = PhaseModel::load(&man, &onnx).unwrap();
        assert!(cand.streaming(), "{}", cand.streaming_note());
        let c = cand.channels();
        let mut h = History::new(c, 1000);
        for n in 0..600 {
            let t = n as f64 * 0.01;
            let x: Vec<f32> = (0..c)
                .map(|j| {
                    let (m, s) = (man.normalisation.mean[j], man.normalisation.std[j]);
                    (m + s * (std::f64::consts::TAU * (1.1 * t + 0.1 * j as f64)).sin()) as f32
                })
                .collect();
            h.push(&x, !(300..310).contains(&n));
        }
        let cfg = CanaryConfig {
            min_windows: 1,
            max_invalid_fraction: 1.0,
            max_disagreement_pct: 100.0,
            ..Default::default()
        };
        let rep = canary(&mut cand, None, &h, &cfg, &CheckConfig::default(), 100.0).unwrap();
        assert!(rep.windows > 50, "{rep:?}");
        assert_eq!(rep.stream_mismatch, 0, "{rep:?}");
        assert!(cand.streaming());
    }

    /// A candidate of another look-back than the running model: each reads its own window
    /// of the same samples, and the windows start once both are full.
    #[test]
    fn the_canary_compares_models_of_different_look_backs() {
        let root = std::path::Path::new(env!("CARGO_MANIFEST_DIR"));
        let read = |d: &str| {
            let dir = root.join(d);
            let man =
                ModelManifest::decode(&std::fs::read(dir.join("manifest.json")).unwrap()).unwrap();
            let onnx = std::fs::read(dir.join("model.onnx")).unwrap();
            PhaseModel::load(&man, &onnx).unwrap()
        };
        let mut tiny = read("tests/fixtures/tiny-hipexo10");
        let mut base = read("models/base-hipexo10");
        assert_eq!((tiny.window(), base.window()), (50, 100));
        let c = base.channels();
        let mut h = History::new(c, 400);
        for n in 0..400 {
            let t = n as f64 * 0.01;
            let x: Vec<f32> = (0..c)
                .map(|j| {
                    let m = &base.manifest().normalisation;
                    let w = (std::f64::consts::TAU * (1.0 * t + 0.1 * j as f64)).sin();
                    (m.mean[j] + m.std[j] * w) as f32
                })
                .collect();
            h.push(&x, true);
        }
        let cfg = CanaryConfig {
            stride: 10,
            min_windows: 1,
            max_invalid_fraction: 1.0,
            max_disagreement_pct: 100.0,
            ..Default::default()
        };
        let checks = CheckConfig::default();
        // Windows end at samples 100, 110, ..., 400 (both models full from sample 100 on).
        let rep = canary(&mut base, Some(&mut tiny), &h, &cfg, &checks, 100.0).unwrap();
        assert_eq!(rep.windows, 31, "{rep:?}");
        let rep = canary(&mut tiny, Some(&mut base), &h, &cfg, &checks, 100.0).unwrap();
        assert_eq!(rep.windows, 31, "{rep:?}");
    }

    #[test]
    fn circular_difference() {
        assert!((circ_pct(0.99, 0.01) - 2.0).abs() < 1e-9);
        assert!((circ_pct(0.25, 0.75) - 50.0).abs() < 1e-9);
    }
}
