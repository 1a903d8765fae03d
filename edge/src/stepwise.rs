//! Step-wise joint-angle prediction, the planner's second strategy (the paper's Section IV):
//! at each heel strike of either leg the next stride's hip curves θ(φ), predicted from the last
//! strides the device measured, replace the terrain templates until the next event.
//!
//! Three parts, split by thread:
//! * [`StrideHistory`] (loop thread, inside [`crate::core::LoopCore`]): both joints' angles
//!   binned by the estimated phase into the stride under way, closed at each event of the leg
//!   it follows, the last K strides kept in fixed arrays. At an event with a usable history it
//!   fills one [`StepRequest`] in place. No heap, no waiting.
//! * [`StridePredictor`](crate::engine::stride::StridePredictor) (planner thread): the
//!   exported ONNX graph of `training/exo_train/stride.py` run by tract on a request, giving a
//!   [`StepPlan`]. tract allocates, which is why it never runs on the loop thread.
//! * The agent carries requests and plans between the two over bounded channels of plain
//!   values; the loop keeps planning from the last curve until the new one arrives.
//!
//! The rule that cuts strides, bins them and accepts a history is the training package's
//! (`exo_train.stride`: `events`, `stride_curve`, `history_ok`), with its parameters read
//! from the predictor's manifest, so the device sees the strides the predictor was trained
//! and scored on.

use exo_gait::templates::GRID;
use exo_schemas::messages::manifest::TensorSpec;
use serde::Deserialize;

/// Most strides a predictor may read.
pub const MAX_HISTORY: usize = 8;

/// Errors of loading or running a predictor.
#[derive(Debug, thiserror::Error)]
pub enum StepwiseError {
    /// A file could not be read.
    #[error("{path}: {source}")]
    Io {
        /// The file.
        path: String,
        /// The error.
        source: std::io::Error,
    },
    /// The manifest is not valid JSON of the expected shape.
    #[error("{path}: manifest: {reason}")]
    Manifest {
        /// The file.
        path: String,
        /// What is wrong.
        reason: String,
    },
    /// The graph does not match its manifest (digest, shapes, grid).
    #[error("stride predictor contract: {0}")]
    Contract(String),
    /// tract could not load, optimise or run the graph.
    #[error("tract: {0}")]
    Tract(String),
}

/// How strides are cut, binned and accepted (`exo_train.stride`).
#[derive(Debug, Clone, Copy, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct EventRule {
    /// An event when the leg's phase goes from above this …
    pub high: f64,
    /// … to below this.
    pub low: f64,
    /// Minimum time between two events of one leg, s.
    pub refractory_s: f64,
    /// A longer stride (a stop) is not a usable curve, s.
    pub max_stride_s: f64,
    /// The longest stride of a history may be at most this × its shortest.
    pub max_ratio: f64,
    /// Fraction of the grid's bins a stride must fill.
    pub min_filled: f64,
}

impl Default for EventRule {
    fn default() -> Self {
        EventRule {
            high: 0.97,
            low: 0.03,
            refractory_s: 0.5,
            max_stride_s: 3.0,
            max_ratio: 1.6,
            min_filled: 0.6,
        }
    }
}

/// `stride.json`: what `exo-train stride` exported (only the fields the device needs are
/// read; the rest — metrics, training subjects, configuration — is provenance).
#[derive(Debug, Clone, Deserialize)]
pub struct StrideManifest {
    /// `StridePredictorManifest`.
    pub kind: String,
    /// Format version (1).
    pub v: u32,
    /// Predictor id.
    pub id: String,
    /// Version.
    pub version: u64,
    /// Sensor layout it was trained on.
    pub layout: String,
    /// The joint-angle channels, reference leg first.
    pub joints: Vec<String>,
    /// Points of the phase grid.
    pub grid: usize,
    /// Strides it reads (K).
    pub history: usize,
    /// The stride rule.
    pub event_rule: EventRule,
    /// Inputs: `history` [1, K, 2, GRID], `durations` [1, K], `offset` [1, 1].
    pub inputs: Vec<TensorSpec>,
    /// Output: `curve` [1, 2, GRID].
    pub outputs: Vec<TensorSpec>,
    /// SHA-256 of `stride.onnx`, hex.
    pub sha256: String,
}

impl StrideManifest {
    pub(crate) fn check(&self) -> Result<(), String> {
        if self.kind != "StridePredictorManifest" || self.v != 1 {
            return Err(format!(
                "kind {:?} v{}, expected StridePredictorManifest v1",
                self.kind, self.v
            ));
        }
        if self.grid != GRID {
            return Err(format!("grid {} (the device plans on {GRID})", self.grid));
        }
        if !(1..=MAX_HISTORY).contains(&self.history) {
            return Err(format!(
                "history {} outside 1..={MAX_HISTORY}",
                self.history
            ));
        }
        let k = self.history;
        let want: [(&str, Vec<usize>); 3] = [
            ("history", vec![1, k, 2, GRID]),
            ("durations", vec![1, k]),
            ("offset", vec![1, 1]),
        ];
        if self.inputs.len() != 3
            || self
                .inputs
                .iter()
                .zip(&want)
                .any(|(s, (n, sh))| s.name != *n || &s.shape != sh)
        {
            return Err(format!("inputs must be {want:?}"));
        }
        if self.outputs.len() != 1 || self.outputs[0].shape != [1, 2, GRID] {
            return Err(format!("output must be curve [1, 2, {GRID}]"));
        }
        let r = &self.event_rule;
        let ok = (0.5..1.0).contains(&r.high)
            && (0.0..0.5).contains(&r.low)
            && (0.0..10.0).contains(&r.refractory_s)
            && r.max_stride_s > 0.0
            && r.max_ratio >= 1.0
            && (0.0..=1.0).contains(&r.min_filled);
        if !ok {
            return Err(format!("event rule out of range: {r:?}"));
        }
        Ok(())
    }
}

/// What the loop hands to the planner thread at an event (plain data, copied by value).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct StepRequest {
    /// The event's time, s.
    pub t_s: f64,
    /// 0: the reference leg's heel strike; 0.5: the other leg's.
    pub offset: f32,
    /// Strides filled (the predictor's K).
    pub k: usize,
    /// The last K strides, oldest first: `[stride][joint][bin]`, degrees.
    pub history: [[[f32; GRID]; 2]; MAX_HISTORY],
    /// Their durations, s.
    pub durations: [f32; MAX_HISTORY],
}

/// A predicted stride: both joints' curves against the reference leg's phase.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct StepPlan {
    /// Time of the event it answers, s.
    pub t_s: f64,
    /// `[joint][bin]`, degrees, on φ_k = k / GRID.
    pub curve: [[f32; GRID]; 2],
    /// The predictor's version.
    pub version: u64,
}

impl StepPlan {
    /// θ of `joint` at phase `phase` (any real; wrapped), linear between grid points, as
    /// `TrajectoryTemplate::angle_at`.
    pub fn angle_at(&self, joint: usize, phase: f64) -> f64 {
        exo_schemas::messages::template::angle_on_grid(&self.curve[joint.min(1)], phase)
    }
}

/// One leg's strides: the one under way and the last K closed ones.
#[derive(Debug, Clone)]
struct Leg {
    offset: f64,
    sum: [[f64; GRID]; 2],
    n: [u32; GRID],
    start_t: Option<f64>,
    last_event_t: f64,
    prev_phase: Option<f64>,
    /// Ring of closed strides (None: not usable, it breaks the history).
    ring: [Option<([[f32; GRID]; 2], f32)>; MAX_HISTORY],
    head: usize,
    filled: usize,
}

impl Leg {
    fn new(offset: f64) -> Leg {
        Leg {
            offset,
            sum: [[0.0; GRID]; 2],
            n: [0; GRID],
            start_t: None,
            last_event_t: f64::MIN,
            prev_phase: None,
            ring: [None; MAX_HISTORY],
            head: 0,
            filled: 0,
        }
    }

    fn reset(&mut self) {
        self.clear_stride();
        self.start_t = None;
        self.prev_phase = None;
        self.filled = 0;
    }

    fn clear_stride(&mut self) {
        self.sum = [[0.0; GRID]; 2];
        self.n = [0; GRID];
    }

    /// The stride under way as a curve (empty bins filled linearly around the cycle), or None
    /// when it fills too few bins.
    fn close(&self, min_filled: f64) -> Option<[[f32; GRID]; 2]> {
        let have = self.n.iter().filter(|&&c| c > 0).count();
        if have < 2 || (have as f64) < min_filled * GRID as f64 {
            return None;
        }
        let mut out = [[0f32; GRID]; 2];
        for (j, o) in out.iter_mut().enumerate() {
            for (k, v) in o.iter_mut().enumerate() {
                if self.n[k] > 0 {
                    *v = (self.sum[j][k] / self.n[k] as f64) as f32;
                    continue;
                }
                // the nearest filled bins before and after k, around the cycle
                let (mut a, mut b) = (1, 1);
                while self.n[(k + GRID - a) % GRID] == 0 {
                    a += 1;
                }
                while self.n[(k + b) % GRID] == 0 {
                    b += 1;
                }
                let ya = self.sum[j][(k + GRID - a) % GRID] / self.n[(k + GRID - a) % GRID] as f64;
                let yb = self.sum[j][(k + b) % GRID] / self.n[(k + b) % GRID] as f64;
                *v = (ya + (yb - ya) * a as f64 / (a + b) as f64) as f32;
            }
            if o.iter().any(|v| !v.is_finite()) {
                return None;
            }
        }
        Some(out)
    }
}

/// Both legs' stride histories, fed every tick by the loop core.
#[derive(Debug, Clone)]
pub struct StrideHistory {
    k: usize,
    rule: EventRule,
    legs: [Leg; 2],
    pub(crate) request: StepRequest,
    pending: bool,
}

impl StrideHistory {
    /// A history for a predictor reading `k` strides (clamped to 1..=[`MAX_HISTORY`]).
    pub fn new(k: usize, rule: EventRule) -> StrideHistory {
        StrideHistory {
            k: k.clamp(1, MAX_HISTORY),
            rule,
            legs: [Leg::new(0.0), Leg::new(0.5)],
            request: StepRequest {
                t_s: 0.0,
                offset: 0.0,
                k: 0,
                history: [[[0.0; GRID]; 2]; MAX_HISTORY],
                durations: [0.0; MAX_HISTORY],
            },
            pending: false,
        }
    }

    /// Strides read per request.
    pub fn k(&self) -> usize {
        self.k
    }

    /// Forgets every stride (a gap in the samples or the estimate).
    pub fn reset(&mut self) {
        for l in &mut self.legs {
            l.reset();
        }
        self.pending = false;
    }

    /// Feeds one tick: time, the reference leg's phase, both joints' angles (degrees). Returns
    /// which legs had an event at this sample (`[reference, other]`); at an event with K usable
    /// strides behind it a request is pending ([`StrideHistory::take_request`]).
    pub fn push(&mut self, t: f64, phase: f64, angles_deg: [f64; 2]) -> [bool; 2] {
        let mut hit = [false; 2];
        if !phase.is_finite() || angles_deg.iter().any(|a| !a.is_finite()) {
            self.reset();
            return hit;
        }
        for (li, h) in hit.iter_mut().enumerate() {
            let r = self.rule;
            let leg = &mut self.legs[li];
            let p = (phase - leg.offset).rem_euclid(1.0);
            let event = matches!(leg.prev_phase, Some(q) if q > r.high && p < r.low)
                && t - leg.last_event_t >= r.refractory_s;
            leg.prev_phase = Some(p);
            if event {
                leg.last_event_t = t;
                *h = true;
                self.pending = false;
                if let Some(t0) = leg.start_t {
                    let dur = t - t0;
                    let curve = if dur <= r.max_stride_s {
                        leg.close(r.min_filled)
                    } else {
                        None
                    };
                    leg.ring[leg.head] = curve.map(|c| (c, dur as f32));
                    leg.head = (leg.head + 1) % MAX_HISTORY;
                    leg.filled = (leg.filled + 1).min(MAX_HISTORY);
                }
                leg.clear_stride();
                leg.start_t = Some(t);
            }
            if leg.start_t.is_some() {
                let b = ((phase.rem_euclid(1.0) * GRID as f64) as usize).min(GRID - 1);
                for (j, a) in angles_deg.iter().enumerate() {
                    leg.sum[j][b] += a;
                }
                leg.n[b] += 1;
            }
            if event && self.fill_request(li, t) {
                self.pending = true;
            }
        }
        hit
    }

    /// Copies leg `li`'s last K strides into the request when they make a history (every one
    /// usable, the longest at most `max_ratio` × the shortest).
    fn fill_request(&mut self, li: usize, t: f64) -> bool {
        let leg = &self.legs[li];
        if leg.filled < self.k {
            return false;
        }
        let (mut lo, mut hi) = (f32::MAX, 0f32);
        for i in 0..self.k {
            // oldest first: head − k … head − 1
            let idx = (leg.head + MAX_HISTORY - self.k + i) % MAX_HISTORY;
            let Some((c, d)) = &leg.ring[idx] else {
                return false;
            };
            self.request.history[i] = *c;
            self.request.durations[i] = *d;
            lo = lo.min(*d);
            hi = hi.max(*d);
        }
        if hi as f64 > self.rule.max_ratio * lo as f64 {
            return false;
        }
        self.request.t_s = t;
        self.request.offset = leg.offset as f32;
        self.request.k = self.k;
        true
    }

    /// Whether the latest event left a request not taken yet.
    pub fn has_request(&self) -> bool {
        self.pending
    }

    /// The request of the latest event, once.
    pub fn take_request(&mut self) -> Option<&StepRequest> {
        if self.pending {
            self.pending = false;
            Some(&self.request)
        } else {
            None
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A walk at `stride_s` per stride: the phase, and hip-like curves of both joints.
    fn walk(h: &mut StrideHistory, t0: f64, seconds: f64, stride_s: f64) -> (usize, usize) {
        let (mut events, mut requests) = (0, 0);
        for n in 0..(seconds * 100.0) as usize {
            let t = t0 + n as f64 * 0.01;
            let ph = (t / stride_s).rem_euclid(1.0);
            let a = |p: f64| -20.0 + 25.0 * (std::f64::consts::TAU * p).cos();
            let hit = h.push(t, ph, [a(ph), a(ph + 0.5)]);
            events += hit.iter().filter(|x| **x).count();
            let k = h.k();
            if let Some(r) = h.take_request() {
                requests += 1;
                assert_eq!(r.k, k);
                for s in &r.history[..r.k] {
                    for (k, v) in s[0].iter().enumerate() {
                        // a bin's mean over the samples in it: within the curve's change over a bin
                        let want = a((k as f64 + 0.5) / GRID as f64);
                        assert!((*v as f64 - want).abs() < 1.0, "bin {k}: {v} vs {want}");
                    }
                }
                for d in &r.durations[..r.k] {
                    assert!((*d as f64 - stride_s).abs() < 0.015, "duration {d}");
                }
            }
        }
        (events, requests)
    }

    #[test]
    fn a_steady_walk_gives_a_request_at_every_event_once_k_strides_are_closed() {
        let mut h = StrideHistory::new(3, EventRule::default());
        let (events, requests) = walk(&mut h, 0.0, 20.0, 1.0);
        // 20 strides: ~20 events per leg; the first K events of each leg (the opening one and
        // K − 1 closing strides) leave no request, every later one does.
        assert!((38..=40).contains(&events), "{events} events");
        assert_eq!(requests, events - 2 * 3, "{requests} requests");
    }

    #[test]
    fn a_gap_or_a_stop_breaks_the_history() {
        let mut h = StrideHistory::new(2, EventRule::default());
        walk(&mut h, 0.0, 5.0, 1.0);
        h.push(5.0, f64::NAN, [0.0, 0.0]);
        assert!(h.take_request().is_none());
        // after the gap each leg starts again: its first event opens a stride and the next
        // K − 1 close strides without a full history, so the first K events of each leg leave
        // no request (without the reset every event would)
        let (events, requests) = walk(&mut h, 5.01, 3.5, 1.0);
        assert_eq!(
            requests,
            events - 2 * 2,
            "{events} events, {requests} requests"
        );
        // a 4 s stride (a stop) is not usable: no request until K good strides follow it
        let mut h = StrideHistory::new(2, EventRule::default());
        let (_, r_slow) = walk(&mut h, 0.0, 12.0, 4.0);
        assert_eq!(r_slow, 0);
    }

    #[test]
    fn manifests_that_do_not_fit_the_device_are_refused() {
        let good = StrideManifest {
            kind: "StridePredictorManifest".into(),
            v: 1,
            id: "s".into(),
            version: 1,
            layout: "hipexo10".into(),
            joints: vec!["hip_l_pos_rad".into(), "hip_r_pos_rad".into()],
            grid: GRID,
            history: 3,
            event_rule: EventRule::default(),
            inputs: vec![
                TensorSpec {
                    name: "history".into(),
                    shape: vec![1, 3, 2, GRID],
                    dtype: "float32".into(),
                },
                TensorSpec {
                    name: "durations".into(),
                    shape: vec![1, 3],
                    dtype: "float32".into(),
                },
                TensorSpec {
                    name: "offset".into(),
                    shape: vec![1, 1],
                    dtype: "float32".into(),
                },
            ],
            outputs: vec![TensorSpec {
                name: "curve".into(),
                shape: vec![1, 2, GRID],
                dtype: "float32".into(),
            }],
            sha256: String::new(),
        };
        assert!(good.check().is_ok());
        let mut m = good.clone();
        m.grid = 50;
        assert!(m.check().unwrap_err().contains("grid"));
        let mut m = good.clone();
        m.history = 9;
        assert!(m.check().unwrap_err().contains("history"));
        let mut m = good.clone();
        m.inputs[1].shape = vec![1, 4];
        assert!(m.check().unwrap_err().contains("inputs"));
        let mut m = good;
        m.event_rule.high = 0.2;
        assert!(m.check().unwrap_err().contains("event rule"));
    }
}
