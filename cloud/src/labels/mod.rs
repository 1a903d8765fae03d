//! Retrospective labels: heel strikes detected offline (non-causal, both legs) from stored raw
//! samples, the gait phase φ and its rate φ' derived from them exactly as the paper defines
//! them (φ = L_n / L, the samples since the last heel strike over the samples of the stride;
//! φ' = 1 / L per sample), and the terrain of each stride.
//!
//! # The detector
//! 1. **Anchors**: the sagittal joint angle of each leg (hip encoder for `hipexo10`, thigh
//!    pitch for `paper21`) is low-passed with a zero-phase 2nd-order Butterworth filter
//!    (6 Hz), and its extrema of the calibrated sign are found (at least 0.4 s apart, a
//!    prominence of at least 0.1 rad), refined to sub-sample time by a parabola.
//! 2. **Heel strike** = anchor + a calibrated fraction of the interval to the next anchor
//!    (non-causal: the stride's own duration); optionally snapped to the nearest
//!    extremum of a band-passed (3–20 Hz) IMU channel within ±`snap_window_s`, plus its own
//!    offset, when calibration found an impact signature that times heel strikes better.
//! 3. A stride is the interval between two heel strikes of a leg lasting 0.4–3.0 s; samples in
//!    longer gaps are labelled standing (φ = 0, φ' = 0, terrain ST), samples before the first
//!    and after the last heel strike are unlabelled (NaN / null).
//! 4. **Terrain** per left stride by a Gaussian naive Bayes classifier over stride features
//!    (duration, range, mean, extremes of both joint angles, mean and SD of each accelerometer
//!    axis, SD of each gyroscope axis), then a majority over the stride and its two neighbours.
//!    `transition` follows the dataset rule (`exo_gait::recording::transition_flags`).
//!
//! # Calibration
//! Which extremum, the offsets, whether and on which channel to snap, and the classifier are
//! fitted on labelled recordings of the same device type ([`calibration::Calibration::fit`]): a lab
//! session with reference heel strikes, or simulated walking (what ships per layout:
//! [`calibration::Calibration::shipped`]), and stored as JSON beside the store.

//!
//! # Modules
//! [`dsp`] filters and peaks; [`detect`] the detector and the labels it derives; [`terrain`]
//! the stride classifier; [`calibration`] fitting and the shipped calibrations; [`evaluate`]
//! the comparison with reference labels and the dataset side; [`relabel`] labelling the store.

pub mod calibration;
pub mod detect;
pub mod dsp;
pub mod evaluate;
pub mod relabel;
pub mod terrain;

use crate::CloudError;
use dsp::clean;
use exo_gait::recording::Recording;
use exo_schemas::{layout, SensorLayout};

/// Shortest and longest stride, s.
pub const STRIDE_S: (f64, f64) = (0.4, 3.0);
/// Walking strides on each side whose median duration a stride is checked against
/// ([`calibration::Calibration::max_stride_change`]).
pub const CONSISTENCY_NEIGHBOURS: usize = 3;
/// The default of [`calibration::Calibration::max_stride_change`]: on the 8 real subjects (each fold's
/// labeller calibrated on its training subjects), ±20 % leaves 86–97 % of the labelled strides
/// and halves the labels' phase RMSE against the reference (e.g. 10.7 → 4.4 % for the worst
/// subject); cadence changes at terrain transitions stay well inside it.
pub const MAX_STRIDE_CHANGE: f64 = 0.2;

pub(super) fn default_max_stride_change() -> Option<f64> {
    Some(MAX_STRIDE_CHANGE)
}

/// Heel strikes within this of a reference one match it, s.
pub(super) const MATCH_TOL_S: f64 = 0.15;

/// The two sagittal joint-angle channels of a layout: (left, right).
pub fn joint_channels(l: &SensorLayout) -> Result<(usize, usize), CloudError> {
    l.joint_channels()
        .map(|[a, b]| (a, b))
        .ok_or_else(|| CloudError::Config {
            field: "layout".into(),
            reason: format!(
                "layout {} lacks its joint angle channels {} and {}",
                l.id, l.joints[0].channel, l.joints[1].channel
            ),
        })
}

/// Raw samples of one session, column-major.
pub struct Session<'a> {
    /// Layout.
    pub layout: &'static SensorLayout,
    /// Sample rate, Hz.
    pub rate_hz: f64,
    /// Time of each sample, s.
    pub t_s: &'a [f64],
    /// One slice per layout channel.
    pub channels: Vec<&'a [f32]>,
}

impl<'a> Session<'a> {
    /// A view of a recording.
    pub fn of(r: &'a Recording) -> Result<Session<'a>, CloudError> {
        Ok(Session {
            layout: layout(r.layout)?,
            rate_hz: r.rate_hz,
            t_s: &r.t_s,
            channels: r.channels.iter().map(|c| c.as_slice()).collect(),
        })
    }

    pub(super) fn channel(&self, name: &str) -> Option<Vec<f64>> {
        let i = self.layout.index_of(name)?;
        Some(clean(self.channels[i]))
    }
}
