//! The console's live view of one wearer: the newest phase estimates, gait events, planned
//! and measured joint angles of every device, kept from the service's own subscribers and
//! read by the page as server-sent events (`/api/live`, [`crate::console`]).
//!
//! Each device keeps the last [`KEEP`] points of each series, decimated on arrival to at
//! most [`RATE_HZ`] per second (a browser draws that smoothly; the devices send at 100 Hz), so
//! memory is bounded per device, and at most [`MAX_DEVICES`] devices are kept. Every point
//! carries a per-device sequence number: a reader asks for the points after the last one it
//! has, so a slow page misses nothing of the last few seconds and never gets a point twice.
//! Writers hold the lock for one push; nothing here waits on the network.

use exo_schemas::messages::Leg;
use exo_schemas::{GaitEvent, GaitEventKind, ImuBatch, JointTarget, PhaseEstimate};
use serde::{Deserialize, Serialize};
use std::collections::{HashMap, VecDeque};
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::RwLock;

/// Points kept per series and device (10 s at [`RATE_HZ`]).
pub const KEEP: usize = 250;
/// Most points per second per series.
pub const RATE_HZ: f64 = 25.0;
/// Most devices kept; a new device beyond it is not shown (counted in `dropped_devices`).
pub const MAX_DEVICES: usize = 4096;

/// A phase estimate, as the page draws it.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
pub struct PhasePoint {
    /// Per-device sequence number.
    pub seq: u64,
    /// Session time, s.
    pub t_s: f64,
    /// Gait phase φ, 0..1.
    pub phase: f32,
    /// Phase rate, Hz.
    pub phase_rate_hz: f32,
    /// Terrain estimate (code), when the model gives one.
    pub terrain: Option<String>,
    /// Its confidence.
    pub terrain_confidence: f32,
    /// Model version that made it (0: the time-based fallback).
    pub model_version: u64,
}

/// A gait event.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
pub struct EventPoint {
    /// Per-device sequence number.
    pub seq: u64,
    /// Session time, s.
    pub t_s: f64,
    /// `left` / `right`.
    pub leg: String,
    /// `heel_strike` / `toe_off`.
    pub event: String,
    /// The stride it closed, s.
    pub stride_s: f32,
}

/// Joint angles at one time (both joints of the layout, degrees).
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
pub struct AnglePoint {
    /// Per-device sequence number.
    pub seq: u64,
    /// Session time, s.
    pub t_s: f64,
    /// Angle per joint, ° (none where the planner had no target).
    pub deg: [Option<f32>; 2],
}

/// What a reader gets: the points after its last one.
#[derive(Debug, Clone, Serialize, Deserialize, Default, PartialEq)]
pub struct LiveFrame {
    /// The newest sequence number in the frame (ask for the points after it next).
    pub seq: u64,
    /// The device's current session.
    pub session: String,
    /// Its joints (`hip_l`, `hip_r`, … from the planned targets).
    pub joints: [String; 2],
    /// Phase estimates.
    pub phase: Vec<PhasePoint>,
    /// Gait events.
    pub events: Vec<EventPoint>,
    /// Planned joint angles θ(φ_{n+1}), at the time they were planned for.
    pub planned: Vec<AnglePoint>,
    /// Measured joint angles (the layout's joint channels of the sample batches).
    pub measured: Vec<AnglePoint>,
}

struct Series<T> {
    points: VecDeque<T>,
    last_t: Option<f64>,
}

impl<T> Default for Series<T> {
    fn default() -> Self {
        Series {
            points: VecDeque::new(),
            last_t: None,
        }
    }
}

impl<T> Series<T> {
    /// Whether a point at `t_s` is due (decimation) — a point earlier than the last (a new
    /// session, a clock reset) starts the series again.
    fn due(&mut self, t_s: f64) -> bool {
        match self.last_t {
            Some(l) if t_s >= l && t_s - l < 1.0 / RATE_HZ => false,
            _ => {
                self.last_t = Some(t_s);
                true
            }
        }
    }

    fn push(&mut self, p: T) {
        if self.points.len() == KEEP {
            self.points.pop_front();
        }
        self.points.push_back(p);
    }
}

#[derive(Default)]
struct DeviceLive {
    seq: u64,
    /// The sample period of its batches (a target is planned for the next sample).
    period_s: Option<f64>,
    session: String,
    joints: [String; 2],
    phase: Series<PhasePoint>,
    events: Series<EventPoint>,
    planned: Series<AnglePoint>,
    measured: Series<AnglePoint>,
}

impl DeviceLive {
    fn next(&mut self, session: &str) -> u64 {
        if self.session != session {
            self.session = session.to_string();
        }
        self.seq += 1;
        self.seq
    }
}

/// The live series of every device.
#[derive(Default)]
pub struct LiveHub {
    inner: RwLock<HashMap<(String, String), DeviceLive>>,
    /// Devices not kept (beyond [`MAX_DEVICES`]).
    pub dropped_devices: AtomicU64,
    /// Joint targets refused (undecodable, or ids that differ from their key).
    pub refused: AtomicU64,
}

impl LiveHub {
    fn with(&self, fleet: &str, device: &str, f: impl FnOnce(&mut DeviceLive)) {
        let Ok(mut m) = self.inner.write() else {
            return;
        };
        let key = (fleet.to_string(), device.to_string());
        if !m.contains_key(&key) && m.len() >= MAX_DEVICES {
            self.dropped_devices.fetch_add(1, Ordering::Relaxed);
            return;
        }
        f(m.entry(key).or_default());
    }

    /// A validated phase estimate.
    pub fn on_phase(&self, p: &PhaseEstimate) {
        self.with(&p.fleet, &p.device, |d| {
            if d.phase.due(p.t_s) {
                let seq = d.next(&p.session);
                d.phase.push(PhasePoint {
                    seq,
                    t_s: p.t_s,
                    phase: p.phase,
                    phase_rate_hz: p.phase_rate_hz,
                    terrain: p.terrain.map(|t| t.code().to_string()),
                    terrain_confidence: p.terrain_confidence,
                    model_version: p.model_version,
                });
            }
        });
    }

    /// A validated gait event (every one is kept: they are a few per second).
    pub fn on_event(&self, e: &GaitEvent) {
        self.with(&e.fleet, &e.device, |d| {
            let seq = d.next(&e.session);
            d.events.push(EventPoint {
                seq,
                t_s: e.t_s,
                leg: match e.leg {
                    Leg::Left => "left",
                    Leg::Right => "right",
                }
                .into(),
                event: match e.event {
                    GaitEventKind::HeelStrike => "heel_strike",
                    GaitEventKind::ToeOff => "toe_off",
                }
                .into(),
                stride_s: e.stride_s,
            });
        });
    }

    /// A validated joint target (planned for the next sample: drawn at `t_s` + one sample
    /// period of the device's batches, 10 ms until one has arrived).
    pub fn on_target(&self, t: &JointTarget) {
        self.with(&t.fleet, &t.device, |d| {
            if d.joints != t.joints {
                d.joints = t.joints.clone();
            }
            let at = t.t_s + d.period_s.unwrap_or(0.01);
            if d.planned.due(at) {
                let seq = d.next(&t.session);
                d.planned.push(AnglePoint {
                    seq,
                    t_s: at,
                    deg: t.target_deg,
                });
            }
        });
    }

    /// A validated sample batch: its joint channels (radians in every shipped layout), decimated.
    pub fn on_imu(&self, b: &ImuBatch) {
        let Ok(layout) = exo_schemas::layout(&b.layout) else {
            return;
        };
        let Some([a, c]) = layout.joint_channels() else {
            return;
        };
        let n_ch = layout.channels.len();
        self.with(&b.fleet, &b.device, |d| {
            if b.sample_rate_hz.is_finite() && b.sample_rate_hz > 0.0 {
                d.period_s = Some(1.0 / b.sample_rate_hz as f64);
            }
            for (i, &t) in b.t_s.iter().enumerate() {
                if !d.measured.due(t) {
                    continue;
                }
                // The decoder checked the shape; a short batch still never panics here.
                let Some(row) = b.samples.get(i * n_ch..(i + 1) * n_ch) else {
                    break;
                };
                let deg = |x: f32| x.is_finite().then_some(x.to_degrees());
                let seq = d.next(&b.session);
                d.measured.push(AnglePoint {
                    seq,
                    t_s: t,
                    deg: [deg(row[a]), deg(row[c])],
                });
            }
        });
    }

    /// The points of `device` after `after` (0: everything kept); `None` for a device never
    /// heard from.
    pub fn frame(&self, fleet: &str, device: &str, after: u64) -> Option<LiveFrame> {
        let m = self.inner.read().ok()?;
        let d = m.get(&(fleet.to_string(), device.to_string()))?;
        // A device that restarted its numbering (never: it only grows) or a reader ahead of it
        // gets everything kept.
        let after = if after > d.seq { 0 } else { after };
        fn newer<T: Clone>(s: &Series<T>, after: u64, seq: impl Fn(&T) -> u64) -> Vec<T> {
            s.points
                .iter()
                .filter(|p| seq(p) > after)
                .cloned()
                .collect()
        }
        Some(LiveFrame {
            seq: d.seq,
            session: d.session.clone(),
            joints: d.joints.clone(),
            phase: newer(&d.phase, after, |p| p.seq),
            events: newer(&d.events, after, |p| p.seq),
            planned: newer(&d.planned, after, |p| p.seq),
            measured: newer(&d.measured, after, |p| p.seq),
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use exo_schemas::PhaseFlags;

    fn estimate(t_s: f64, phase: f32) -> PhaseEstimate {
        PhaseEstimate {
            fleet: "f".into(),
            device: "d".into(),
            session: "s".into(),
            t_s,
            phase,
            phase_rate_hz: 0.9,
            phase_rate_pct_per_sample: 0.9,
            g: [1.0, 0.0, 0.9],
            phase_other: 0.5,
            terrain: None,
            terrain_confidence: 0.0,
            model_version: 3,
            flags: PhaseFlags::default(),
        }
    }

    #[test]
    fn series_are_decimated_bounded_and_read_after_a_sequence_number() {
        let hub = LiveHub::default();
        assert!(hub.frame("f", "d", 0).is_none());
        // 20 s at 100 Hz: 25 points a second kept, the last 10 s of them.
        for n in 0..2000 {
            let t = n as f64 * 0.01;
            hub.on_phase(&estimate(t, (t % 1.0) as f32));
        }
        let f = hub.frame("f", "d", 0).unwrap();
        assert_eq!(f.phase.len(), KEEP);
        let dt = f.phase[1].t_s - f.phase[0].t_s;
        assert!((dt - 0.04).abs() < 1e-9, "{dt}");
        assert!(f.phase.last().unwrap().t_s > 19.9);
        // After the newest point: nothing; after an older one: only the newer points.
        assert!(hub.frame("f", "d", f.seq).unwrap().phase.is_empty());
        let later = hub.frame("f", "d", f.seq - 3).unwrap();
        assert_eq!(later.phase.len(), 3);
        assert_eq!(later.phase[2], *f.phase.last().unwrap());
        // A new session starts at time 0 again: its points are kept, not decimated away.
        let mut e = estimate(0.0, 0.1);
        e.session = "s2".into();
        hub.on_phase(&e);
        let g = hub.frame("f", "d", f.seq).unwrap();
        assert_eq!((g.session.as_str(), g.phase.len()), ("s2", 1));
    }
}
