//! Sensor layouts: the ordered channel list, units and nominal rate a device streams.
//!
//! A model is trained for one layout and one sample rate; the edge refuses a model whose
//! manifest names another. Channel order is the order of the model's input rows.

use crate::SchemaError;
use std::sync::OnceLock;

/// One sensor channel of a layout.
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct Channel {
    /// Column name, used verbatim in datasets, Arrow batches and SQL.
    pub name: String,
    /// SI unit of the raw values (`m/s^2`, `rad/s`, `rad`).
    pub unit: &'static str,
    /// What the channel measures and its sign convention.
    pub description: String,
}

/// A leg's sagittal joint angle channel: what the planner drives, the retrospective labeller
/// anchors heel strikes on and the trajectory templates θ(φ) describe.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize)]
pub struct Joint {
    /// Joint name in templates and joint targets (`hip_l`, `thigh_r`, …).
    pub name: &'static str,
    /// Its angle channel.
    pub channel: &'static str,
}

/// An ordered list of channels with a nominal sample rate.
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct SensorLayout {
    /// Stable id (`paper21`, `hipexo10`).
    pub id: &'static str,
    /// Channels in model-input order.
    pub channels: Vec<Channel>,
    /// Nominal sample rate in Hz.
    pub sample_rate_hz: f32,
    /// Where the layout comes from.
    pub description: &'static str,
    /// The two legs' joint angles, the reference leg (left) first: the one place that says
    /// which channels are joint angles.
    pub joints: [Joint; 2],
}

impl SensorLayout {
    /// Number of channels.
    pub fn n_channels(&self) -> usize {
        self.channels.len()
    }

    /// Position of a channel by name.
    pub fn index_of(&self, name: &str) -> Option<usize> {
        self.channels.iter().position(|c| c.name == name)
    }

    /// Channel names in order.
    pub fn names(&self) -> impl Iterator<Item = &str> {
        self.channels.iter().map(|c| c.name.as_str())
    }

    /// The positions of the two joint-angle channels ([`SensorLayout::joints`]); `None` when the
    /// layout lacks one.
    pub fn joint_channels(&self) -> Option<[usize; 2]> {
        Some([
            self.index_of(self.joints[0].channel)?,
            self.index_of(self.joints[1].channel)?,
        ])
    }
}

/// Ids of every layout this build ships.
pub const LAYOUT_IDS: [&str; 2] = ["paper21", "hipexo10"];

/// Looks a layout up by id.
///
/// ```
/// let l = exo_schemas::layout("paper21").unwrap();
/// assert_eq!(l.n_channels(), 21);
/// assert!(exo_schemas::layout("nope").is_err());
/// ```
pub fn layout(id: &str) -> Result<&'static SensorLayout, SchemaError> {
    static PAPER21: OnceLock<SensorLayout> = OnceLock::new();
    static HIPEXO10: OnceLock<SensorLayout> = OnceLock::new();
    match id {
        "paper21" => Ok(PAPER21.get_or_init(paper21)),
        "hipexo10" => Ok(HIPEXO10.get_or_init(hipexo10)),
        other => Err(SchemaError::UnknownLayout(other.chars().take(80).collect())),
    }
}

/// Three IMUs (front of the left thigh, front of the right thigh, posterior pelvis), each with
/// tri-axial acceleration, tri-axial angular velocity and an onboard pitch estimate, sampled
/// at 100 Hz: the configuration of Ji et al., "Human Locomotion Implicit Modeling Based
/// Real-Time Gait Phase Estimation", Sec. II-A. Pitch is the sagittal segment angle to
/// gravity, anterior rotation positive.
fn paper21() -> SensorLayout {
    let mut channels = Vec::with_capacity(21);
    for (seg, where_) in [
        ("thigh_l", "left thigh IMU (front of the thigh)"),
        ("thigh_r", "right thigh IMU (front of the thigh)"),
        ("pelvis", "pelvis IMU (posterior pelvis)"),
    ] {
        for axis in ["x", "y", "z"] {
            channels.push(Channel {
                name: format!("{seg}_acc_{axis}"),
                unit: "m/s^2",
                description: format!("{where_}: specific force along sensor {axis}"),
            });
        }
        for axis in ["x", "y", "z"] {
            channels.push(Channel {
                name: format!("{seg}_gyro_{axis}"),
                unit: "rad/s",
                description: format!("{where_}: angular velocity about sensor {axis}"),
            });
        }
        channels.push(Channel {
            name: format!("{seg}_pitch"),
            unit: "rad",
            description: format!(
                "{where_}: sagittal angle to gravity from the onboard filter, anterior positive"
            ),
        });
    }
    SensorLayout {
        id: "paper21",
        channels,
        sample_rate_hz: 100.0,
        description: "3 IMUs (thighs, pelvis) x (acc xyz, gyro xyz, pitch), 100 Hz (Ji et al.)",
        joints: [
            Joint {
                name: "thigh_l",
                channel: "thigh_l_pitch",
            },
            Joint {
                name: "thigh_r",
                channel: "thigh_r_pitch",
            },
        ],
    }
}

/// The powered hip exoskeleton of Kang et al., "Real-time gait phase estimation for robotic
/// hip exoskeleton control during multimodal locomotion", IEEE RA-L 2021: hip encoders
/// (angle and velocity, flexion negative) and the back-pack IMU, 200 Hz. Names, units and
/// signs are those of the `gt-hipexo` dataset so that real and simulated data interchange.
fn hipexo10() -> SensorLayout {
    let ch = |name: &str, unit: &'static str, d: &str| Channel {
        name: name.to_string(),
        unit,
        description: d.to_string(),
    };
    SensorLayout {
        id: "hipexo10",
        channels: vec![
            ch(
                "hip_l_pos_rad",
                "rad",
                "left hip joint angle (encoder), flexion negative",
            ),
            ch(
                "hip_r_pos_rad",
                "rad",
                "right hip joint angle (encoder), flexion negative",
            ),
            ch(
                "hip_l_vel_rad_s",
                "rad/s",
                "left hip joint angular velocity (encoder)",
            ),
            ch(
                "hip_r_vel_rad_s",
                "rad/s",
                "right hip joint angular velocity (encoder)",
            ),
            ch("pelvis_gyro_x", "rad/s", "pelvis IMU angular velocity x"),
            ch("pelvis_gyro_y", "rad/s", "pelvis IMU angular velocity y"),
            ch("pelvis_gyro_z", "rad/s", "pelvis IMU angular velocity z"),
            ch("pelvis_acc_x", "m/s^2", "pelvis IMU specific force x"),
            ch(
                "pelvis_acc_y",
                "m/s^2",
                "pelvis IMU specific force y (gravity mostly on -y)",
            ),
            ch("pelvis_acc_z", "m/s^2", "pelvis IMU specific force z"),
        ],
        sample_rate_hz: 200.0,
        description: "hip exoskeleton: hip encoders L/R (angle, velocity) + pelvis IMU, 200 Hz",
        joints: [
            Joint {
                name: "hip_l",
                channel: "hip_l_pos_rad",
            },
            Joint {
                name: "hip_r",
                channel: "hip_r_pos_rad",
            },
        ],
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_layout_declares_its_two_joint_angles() {
        for id in LAYOUT_IDS {
            let l = layout(id).unwrap();
            let [a, b] = l.joint_channels().unwrap();
            assert_ne!(a, b, "{id}");
            assert!(l.joints[0].name.ends_with("_l") && l.joints[1].name.ends_with("_r"));
            assert_eq!(l.channels[a].unit, "rad", "{id}");
        }
    }

    #[test]
    fn paper21_order_and_units() {
        let l = layout("paper21").unwrap();
        assert_eq!(l.n_channels(), 21);
        assert_eq!(l.channels[0].name, "thigh_l_acc_x");
        assert_eq!(l.channels[6].name, "thigh_l_pitch");
        assert_eq!(l.channels[7].name, "thigh_r_acc_x");
        assert_eq!(l.channels[20].name, "pelvis_pitch");
        assert_eq!(l.channels[3].unit, "rad/s");
        assert_eq!(l.sample_rate_hz, 100.0);
    }

    #[test]
    fn hipexo10_matches_dataset_columns() {
        let l = layout("hipexo10").unwrap();
        assert_eq!(l.n_channels(), 10);
        assert_eq!(l.index_of("pelvis_acc_y"), Some(8));
        assert_eq!(l.sample_rate_hz, 200.0);
    }

    #[test]
    fn unknown_layout_is_typed_error() {
        assert!(matches!(
            layout("paper22"),
            Err(SchemaError::UnknownLayout(_))
        ));
    }
}
