//! Safety checks of every input sample and every model output.
//!
//! A sample is invalid when a channel is NaN or infinite, at the sensor's full scale
//! (saturation), or has repeated the exact same value for longer than a real sensor can (a
//! stuck channel: MEMS gyro and accelerometer noise changes the last bits every sample), or when
//! the time since the previous sample is a gap. A model output is invalid when the (cos, sin)
//! pair is far from the unit circle or the phase rate is outside physiological bounds.

use exo_schemas::SensorLayout;

/// Full scales of the sensors, in SI units.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields)]
pub struct FullScale {
    /// Accelerometer full scale, m/s² (±16 g: InvenSense ICM-20948 and Bosch BMI160 data
    /// sheets, the largest range of common MEMS IMUs).
    pub acc_m_s2: f32,
    /// Gyroscope full scale, rad/s (±2000 °/s, the same data sheets).
    pub gyro_rad_s: f32,
    /// Angles, rad (a joint encoder or an orientation filter never reads beyond ±π).
    pub angle_rad: f32,
}

impl Default for FullScale {
    fn default() -> Self {
        FullScale {
            acc_m_s2: 16.0 * 9.80665,
            gyro_rad_s: 2000f32.to_radians(),
            angle_rad: std::f32::consts::PI,
        }
    }
}

/// Check thresholds.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct CheckConfig {
    /// Sensor full scales; a value within 0.5 % of full scale counts as saturated.
    pub full_scale: FullScale,
    /// Identical consecutive values on an IMU channel for this long make it stuck, s.
    pub stuck_s: f64,
    /// A time step longer than this many nominal periods is a gap.
    pub gap_periods: f64,
    /// Accepted norm of the model's (cos, sin) pair.
    pub pair_norm: (f64, f64),
    /// Accepted stride duration while walking, s (the phase rate must lie between 1/max and
    /// 1/min strides per second).
    pub stride_s: (f64, f64),
    /// Below this phase rate (strides per second) the model reports standing, not a failure.
    pub standing_rate_hz: f64,
}

impl Default for CheckConfig {
    fn default() -> Self {
        CheckConfig {
            full_scale: FullScale::default(),
            stuck_s: 0.25,
            gap_periods: 2.5,
            pair_norm: (0.6, 1.4),
            // Normal adult strides last about 0.9–1.4 s, slow and stair strides up to ~2.5 s.
            stride_s: (0.5, 3.0),
            standing_rate_hz: 0.15,
        }
    }
}

/// Why a sample was rejected.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum SampleFault {
    /// Channel `0` is NaN or infinite.
    NonFinite(usize),
    /// Channel `0` is at full scale.
    Saturated(usize),
    /// Channel `0` has not changed for too long.
    Stuck(usize),
    /// Time went backwards or jumped.
    Gap,
}

impl SampleFault {
    /// Counter name.
    pub fn counter(self) -> &'static str {
        match self {
            SampleFault::NonFinite(_) => "sample_non_finite",
            SampleFault::Saturated(_) => "sample_saturated",
            SampleFault::Stuck(_) => "sample_stuck",
            SampleFault::Gap => "sample_gap",
        }
    }
}

#[derive(Debug, Clone, Copy)]
enum Kind {
    Acc,
    Gyro,
    Angle,
    Other,
}

/// Per-channel state of the input checks (fixed size, no allocation after construction).
#[derive(Debug, Clone)]
pub struct SampleChecker {
    cfg: CheckConfig,
    kinds: Vec<Kind>,
    last: Vec<f32>,
    same: Vec<u32>,
    stuck_after: u32,
    last_t: Option<f64>,
    period: f64,
}

impl SampleChecker {
    /// Checks for `layout` at `rate_hz`.
    pub fn new(layout: &SensorLayout, rate_hz: f64, cfg: CheckConfig) -> Self {
        let kinds: Vec<Kind> = layout
            .channels
            .iter()
            .map(|c| match c.unit {
                "m/s^2" => Kind::Acc,
                // Encoder-derived joint velocities may legitimately repeat while standing;
                // only IMU gyros are checked for sticking.
                "rad/s" if c.name.contains("gyro") => Kind::Gyro,
                "rad/s" => Kind::Other,
                "rad" => Kind::Angle,
                _ => Kind::Other,
            })
            .collect();
        let n = kinds.len();
        SampleChecker {
            cfg,
            kinds,
            last: vec![f32::NAN; n],
            same: vec![0; n],
            stuck_after: (cfg.stuck_s * rate_hz).ceil().max(2.0) as u32,
            last_t: None,
            period: 1.0 / rate_hz,
        }
    }

    /// Checks one sample at time `t`; returns the first fault found.
    pub fn check(&mut self, t: f64, x: &[f32]) -> Option<SampleFault> {
        let mut fault = None;
        if let Some(lt) = self.last_t {
            let forward = t > lt;
            if !forward || t - lt > self.cfg.gap_periods * self.period {
                fault = Some(SampleFault::Gap);
            }
        }
        self.last_t = Some(t);
        let fs = self.cfg.full_scale;
        for (j, (&v, kind)) in x.iter().zip(&self.kinds).enumerate() {
            if !v.is_finite() {
                fault = fault.or(Some(SampleFault::NonFinite(j)));
                self.same[j] = 0;
                self.last[j] = f32::NAN;
                continue;
            }
            let limit = match kind {
                Kind::Acc => fs.acc_m_s2,
                Kind::Gyro => fs.gyro_rad_s,
                Kind::Angle => fs.angle_rad,
                Kind::Other => f32::MAX,
            };
            if v.abs() >= 0.995 * limit {
                fault = fault.or(Some(SampleFault::Saturated(j)));
            }
            if v == self.last[j] {
                self.same[j] = self.same[j].saturating_add(1);
            } else {
                self.same[j] = 0;
            }
            self.last[j] = v;
            if matches!(kind, Kind::Acc | Kind::Gyro) && self.same[j] >= self.stuck_after {
                fault = fault.or(Some(SampleFault::Stuck(j)));
            }
        }
        fault
    }

    /// Forgets the history (after a source restart).
    pub fn reset(&mut self) {
        self.last.iter_mut().for_each(|v| *v = f32::NAN);
        self.same.iter_mut().for_each(|v| *v = 0);
        self.last_t = None;
    }
}

/// Why a model output was rejected.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum OutputFault {
    /// A value is NaN or infinite.
    NonFinite,
    /// The (cos, sin) pair's norm is outside the accepted range.
    PairNorm(f64),
    /// The phase rate implies an implausible stride.
    Rate(f64),
}

/// Checks a model output; `rate_hz` is the phase rate in strides per second. Returns
/// `Ok(true)` when the model says the wearer is standing (rate below the walking range).
pub fn check_output(
    cfg: &CheckConfig,
    g: [f32; 3],
    pair_norm: f64,
    rate_hz: f64,
) -> Result<bool, OutputFault> {
    if !g.iter().all(|v| v.is_finite()) {
        return Err(OutputFault::NonFinite);
    }
    if pair_norm < cfg.pair_norm.0 || pair_norm > cfg.pair_norm.1 {
        return Err(OutputFault::PairNorm(pair_norm));
    }
    if rate_hz < cfg.standing_rate_hz {
        return Ok(true);
    }
    if rate_hz < 1.0 / cfg.stride_s.1 || rate_hz > 1.0 / cfg.stride_s.0 {
        return Err(OutputFault::Rate(rate_hz));
    }
    Ok(false)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn checker() -> SampleChecker {
        SampleChecker::new(
            exo_schemas::layout("hipexo10").unwrap(),
            100.0,
            CheckConfig::default(),
        )
    }

    fn sample(i: usize) -> [f32; 10] {
        let v = i as f32 * 0.001;
        [
            0.1 + v,
            -0.1,
            0.01 + v,
            0.0,
            0.01 + v,
            -0.02 + v,
            0.03 - v,
            0.5 + v,
            -9.7 + v,
            0.2 - v,
        ]
    }

    #[test]
    fn good_samples_pass() {
        let mut c = checker();
        for i in 0..200 {
            assert_eq!(c.check(i as f64 * 0.01, &sample(i)), None);
        }
    }

    #[test]
    fn nan_saturation_stuck_and_gaps_are_caught() {
        let mut c = checker();
        let mut s = sample(0);
        s[3] = f32::NAN;
        assert_eq!(c.check(0.0, &s), Some(SampleFault::NonFinite(3)));
        let mut s = sample(1);
        s[8] = -16.0 * 9.80665;
        assert_eq!(c.check(0.01, &s), Some(SampleFault::Saturated(8)));
        // Pelvis gyro x frozen for 0.3 s.
        let mut hit = None;
        for i in 2..40 {
            let mut s = sample(i);
            s[4] = 0.123;
            hit = hit.or(c.check(i as f64 * 0.01, &s));
        }
        assert_eq!(hit, Some(SampleFault::Stuck(4)));
        assert_eq!(c.check(1.0, &sample(100)), Some(SampleFault::Gap));
        assert_eq!(c.check(0.99, &sample(101)), Some(SampleFault::Gap));
    }

    #[test]
    fn output_bounds() {
        let cfg = CheckConfig::default();
        assert_eq!(check_output(&cfg, [1.0, 0.0, 0.87], 1.0, 0.87), Ok(false));
        assert_eq!(check_output(&cfg, [1.0, 0.0, 0.0], 1.0, 0.0), Ok(true));
        assert!(matches!(
            check_output(&cfg, [0.1, 0.1, 0.8], 0.14, 0.8),
            Err(OutputFault::PairNorm(_))
        ));
        assert!(matches!(
            check_output(&cfg, [1.0, 0.0, 9.0], 1.0, 9.0),
            Err(OutputFault::Rate(_))
        ));
        assert_eq!(
            check_output(&cfg, [f32::NAN, 0.0, 0.8], 1.0, 0.8),
            Err(OutputFault::NonFinite)
        );
    }
}
