//! Sampled subjects: anthropometrics, cadence, asymmetry, curve shape, sensor mounting.

use crate::curves::{terrain_gait, Fourier, TerrainGait};
use exo_schemas::Terrain;
use rand::Rng;
use rand_distr::{Distribution, Normal};

/// Mounting and noise of one IMU.
#[derive(Debug, Clone)]
pub struct SensorMount {
    /// Distance from the joint centre along the segment, m.
    pub along_m: f64,
    /// Offset normal to the segment (anterior for thighs, posterior for the pelvis), m.
    pub normal_m: f64,
    /// In-plane (sagittal) misalignment, rad.
    pub pitch_err: f64,
    /// Out-of-plane misalignment (mixes sagittal into lateral axes), rad.
    pub roll_err: f64,
    /// Accelerometer white-noise standard deviation, m/s².
    pub acc_noise: f64,
    /// Gyroscope white-noise standard deviation, rad/s.
    pub gyro_noise: f64,
    /// Initial accelerometer biases, m/s².
    pub acc_bias: [f64; 3],
    /// Initial gyroscope biases, rad/s.
    pub gyro_bias: [f64; 3],
    /// Time constant of the onboard orientation filter, s.
    pub pitch_lag_s: f64,
}

/// One simulated person.
#[derive(Debug, Clone)]
pub struct Subject {
    /// Subject id (`SIM001`, …).
    pub id: String,
    /// Preferred level-walking stride duration, s.
    pub stride_lw_s: f64,
    /// Thigh length, m.
    pub thigh_m: f64,
    /// Stride length in level walking, m.
    pub stride_len_m: f64,
    /// Contralateral heel strike at this phase of the reference stride (≈ 0.5).
    pub contra_offset: f64,
    /// Amplitude ratio of the right leg to the left.
    pub right_gain: f64,
    /// Per terrain: the subject's own curves (normative mean + a few random harmonics).
    pub gaits: Vec<TerrainGait>,
    /// Pelvis tilt offset of this subject, degrees.
    pub tilt_offset_deg: f64,
    /// Sensors: left thigh, right thigh, pelvis.
    pub mounts: [SensorMount; 3],
    /// Encoder noise, rad.
    pub encoder_noise: f64,
}

impl Subject {
    /// Curves of terrain `t` for this subject.
    pub fn gait(&self, t: Terrain) -> &TerrainGait {
        &self.gaits[t.index()]
    }
}

fn n<R: Rng + ?Sized>(rng: &mut R, mean: f64, sd: f64) -> f64 {
    Normal::new(mean, sd).expect("finite sd").sample(rng)
}

/// Samples a subject. Ranges: level-ground stride 0.95–1.25 s; thigh 0.38–0.50 m
/// (Winter 2009, Table 4.1: thigh ≈ 0.245 × height for heights 1.55–2.0 m); sensor noise of
/// consumer MEMS IMUs (e.g. Bosch BMI160 data sheet: 180 µg/√Hz, 0.007 °/s/√Hz, inflated
/// for strap vibration).
pub fn sample_subject(rng: &mut impl Rng, id: String) -> Subject {
    let stride_lw_s = rng.gen_range(0.95..1.25);
    let height = rng.gen_range(1.55..1.95);
    let thigh_m = 0.245 * height;
    let mut gaits = Vec::with_capacity(6);
    // A subject-wide amplitude factor and per-terrain harmonics of 1–2.5° on harmonics 1–3.
    let amp = n(rng, 1.0, 0.07).clamp(0.85, 1.15);
    for t in Terrain::ALL {
        let mut g = terrain_gait(t);
        if t != Terrain::ST {
            let extra: Vec<(f64, f64)> = (0..3)
                .map(|h| {
                    let s = 2.0 / (h as f64 + 1.0);
                    (n(rng, 0.0, s), n(rng, 0.0, s))
                })
                .collect();
            g.thigh = g.thigh.perturbed(amp, n(rng, 0.0, 2.0), &extra);
        }
        gaits.push(g);
    }
    let mount = |rng: &mut dyn rand::RngCore, along: f64, normal: f64| SensorMount {
        along_m: along,
        normal_m: normal,
        pitch_err: n(rng, 0.0, 3f64.to_radians()),
        roll_err: n(rng, 0.0, 2f64.to_radians()),
        acc_noise: rng.gen_range(0.03..0.08),
        gyro_noise: rng.gen_range(0.004..0.012),
        acc_bias: [n(rng, 0.0, 0.05), n(rng, 0.0, 0.05), n(rng, 0.0, 0.05)],
        gyro_bias: [n(rng, 0.0, 0.005), n(rng, 0.0, 0.005), n(rng, 0.0, 0.005)],
        pitch_lag_s: rng.gen_range(0.01..0.04),
    };
    let along_l = rng.gen_range(0.3..0.6) * thigh_m;
    let along_r = along_l + n(rng, 0.0, 0.02);
    let (nl, nr) = (rng.gen_range(0.06..0.09), rng.gen_range(0.06..0.09));
    let (pa, pn) = (rng.gen_range(0.08..0.15), rng.gen_range(0.08..0.14));
    let mounts = [
        mount(rng, along_l, nl),
        mount(rng, along_r, nr),
        mount(rng, pa, pn),
    ];
    Subject {
        id,
        stride_lw_s,
        thigh_m,
        stride_len_m: 0.75 * height,
        contra_offset: 0.5 + n(rng, 0.0, 0.015),
        right_gain: n(rng, 1.0, 0.04),
        gaits,
        tilt_offset_deg: n(rng, 0.0, 3.0),
        mounts,
        encoder_noise: 0.0005,
    }
}

/// The thigh curve of a leg blended from terrain `a` to `b` with weight `w` and its
/// derivatives (w, dw/dφ, d²w/dφ²).
pub fn blend(fa: &Fourier, fb: &Fourier, phi: f64, w: (f64, f64, f64)) -> (f64, f64, f64) {
    let (a0, a1, a2) = fa.eval(phi);
    if w.0 <= 0.0 && w.1 == 0.0 {
        return (a0, a1, a2);
    }
    let (b0, b1, b2) = fb.eval(phi);
    let (d0, d1, d2) = (b0 - a0, b1 - a1, b2 - a2);
    (
        a0 + w.0 * d0,
        a1 + w.1 * d0 + w.0 * d1,
        a2 + w.2 * d0 + 2.0 * w.1 * d1 + w.0 * d2,
    )
}

/// Smoothstep weight over a transition stride and its derivatives in φ.
pub fn smoothstep(phi: f64) -> (f64, f64, f64) {
    let x = phi.clamp(0.0, 1.0);
    (x * x * (3.0 - 2.0 * x), 6.0 * x * (1.0 - x), 6.0 - 12.0 * x)
}
