//! Time-based phase estimation from a causal gait-event detector, and the paper's gait-event
//! rule on an estimated phase.
//!
//! [`PeakDetector`] finds, in real time, the peak of a sagittal angle (thigh pitch, or hip
//! flexion from the encoder) once the angle has fallen a hysteresis below it. The peak occurs
//! at a fixed phase of the stride, [`TimeBased::event_phase`], calibrated on labelled data;
//! between peaks the phase advances at 1 / (mean of the last strides). The same estimator is
//! the edge's fallback when the model's input or output fails its checks.

use std::collections::VecDeque;

/// Causal peak detector with hysteresis and a refractory time.
#[derive(Debug, Clone)]
pub struct PeakDetector {
    hysteresis: f64,
    refractory_s: f64,
    rising_from: f64,
    best: f64,
    best_t: f64,
    armed: bool,
    last_peak_t: f64,
}

impl PeakDetector {
    /// `hysteresis` in the angle's unit; `refractory_s` between peaks.
    pub fn new(hysteresis: f64, refractory_s: f64) -> Self {
        PeakDetector {
            hysteresis,
            refractory_s,
            rising_from: f64::MAX,
            best: f64::MIN,
            best_t: 0.0,
            armed: false,
            last_peak_t: f64::MIN,
        }
    }

    /// Feeds one sample; returns the time of a peak confirmed by this sample.
    pub fn push(&mut self, t: f64, x: f64) -> Option<f64> {
        if !x.is_finite() {
            return None;
        }
        if !self.armed {
            self.rising_from = self.rising_from.min(x);
            if x > self.rising_from + self.hysteresis {
                self.armed = true;
                self.best = x;
                self.best_t = t;
            }
            return None;
        }
        if x > self.best {
            self.best = x;
            self.best_t = t;
        }
        if x < self.best - self.hysteresis {
            self.armed = false;
            self.rising_from = x;
            if self.best_t - self.last_peak_t >= self.refractory_s {
                self.last_peak_t = self.best_t;
                return Some(self.best_t);
            }
        }
        None
    }
}

/// Time-based phase estimation: phase = event phase + (t − last event) / mean stride.
#[derive(Debug, Clone)]
pub struct TimeBased {
    /// Phase at which the detected event occurs (calibrated).
    pub event_phase: f64,
    detector: PeakDetector,
    last_event: Option<f64>,
    strides: VecDeque<f64>,
    /// Longest gap (in strides) before the estimate is declared stale.
    pub max_gap_strides: f64,
}

/// One time-based estimate.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TbeEstimate {
    /// Phase in [0, 1).
    pub phase: f64,
    /// Phase rate, 1/s.
    pub rate_hz: f64,
    /// Whether the last events are recent enough to trust it.
    pub valid: bool,
}

impl TimeBased {
    /// A new estimator; `event_phase` from [`calibrate_event_phase`].
    pub fn new(event_phase: f64) -> Self {
        TimeBased {
            event_phase,
            detector: PeakDetector::new(10f64.to_radians(), 0.5),
            last_event: None,
            strides: VecDeque::with_capacity(4),
            max_gap_strides: 1.6,
        }
    }

    /// Feeds one angle sample (rad, peak at `event_phase`); returns a detected event time.
    pub fn push(&mut self, t: f64, angle: f64) -> Option<f64> {
        let ev = self.detector.push(t, angle)?;
        if let Some(prev) = self.last_event {
            let d = ev - prev;
            if (0.4..2.5).contains(&d) {
                if self.strides.len() == 3 {
                    self.strides.pop_front();
                }
                self.strides.push_back(d);
            } else {
                self.strides.clear();
            }
        }
        self.last_event = Some(ev);
        Some(ev)
    }

    /// The estimate at time `t`.
    pub fn estimate(&self, t: f64) -> TbeEstimate {
        let (Some(ev), false) = (self.last_event, self.strides.is_empty()) else {
            return TbeEstimate {
                phase: 0.0,
                rate_hz: 0.0,
                valid: false,
            };
        };
        let mean = self.strides.iter().sum::<f64>() / self.strides.len() as f64;
        let since = t - ev;
        TbeEstimate {
            phase: (self.event_phase + since / mean).rem_euclid(1.0),
            rate_hz: 1.0 / mean,
            valid: since < self.max_gap_strides * mean,
        }
    }
}

/// Median label phase at the detected events of a labelled angle series: the event phase of
/// [`TimeBased`] for this signal and layout.
pub fn calibrate_event_phase(t: &[f64], angle: &[f32], phase: &[f32], walking: &[bool]) -> f64 {
    let mut det = PeakDetector::new(10f64.to_radians(), 0.5);
    let mut s = 0.0f64;
    let mut c = 0.0f64;
    let mut n = 0usize;
    for i in 0..t.len() {
        if let Some(tp) = det.push(t[i], angle[i] as f64) {
            let k = t[..=i].partition_point(|x| *x < tp).min(t.len() - 1);
            if walking[k] {
                let a = std::f64::consts::TAU * phase[k] as f64;
                s += a.sin();
                c += a.cos();
                n += 1;
            }
        }
    }
    if n == 0 {
        return 0.0;
    }
    (s.atan2(c) / std::f64::consts::TAU).rem_euclid(1.0)
}

/// The paper's gait-event rule: an event when φ_{n−1} > 97 % and φ_n < 3 %, at most one per
/// refractory period.
#[derive(Debug, Clone)]
pub struct GaitEventRule {
    prev: Option<f64>,
    last_t: f64,
    /// Minimum time between events, s.
    pub refractory_s: f64,
}

impl GaitEventRule {
    /// A rule with the given refractory period.
    pub fn new(refractory_s: f64) -> Self {
        GaitEventRule {
            prev: None,
            last_t: f64::MIN,
            refractory_s,
        }
    }

    /// Feeds the phase at time `t`; true at a heel strike.
    pub fn push(&mut self, t: f64, phase: f64) -> bool {
        let hit = matches!(self.prev, Some(p) if p > 0.97 && phase < 0.03)
            && t - self.last_t >= self.refractory_s;
        self.prev = Some(phase);
        if hit {
            self.last_t = t;
        }
        hit
    }

    /// Forgets the previous phase (after a gap or a model swap).
    pub fn reset(&mut self) {
        self.prev = None;
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn peak_detector_finds_sine_peaks_once() {
        let mut d = PeakDetector::new(0.1, 0.5);
        let mut peaks = vec![];
        for i in 0..1000 {
            let t = i as f64 * 0.01;
            if let Some(p) = d.push(t, (std::f64::consts::TAU * t).sin()) {
                peaks.push(p);
            }
        }
        assert_eq!(peaks.len(), 10);
        for (k, p) in peaks.iter().enumerate() {
            assert!((p - (0.25 + k as f64)).abs() < 0.011);
        }
    }

    #[test]
    fn event_rule_fires_on_wrap_with_refractory() {
        let mut r = GaitEventRule::new(0.3);
        assert!(!r.push(0.0, 0.5));
        assert!(!r.push(0.01, 0.98));
        assert!(r.push(0.02, 0.01));
        assert!(!r.push(0.03, 0.99));
        assert!(!r.push(0.04, 0.01)); // refractory
    }
}
