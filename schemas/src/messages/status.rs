//! `DeviceStatus`: a device's heartbeat.

use super::in_range;
use super::short_text;
use super::JsonMessage;
use crate::keys;
use crate::SchemaError;
use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;

/// Outcome of the last model or template update a device processed.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct UpdateOutcome {
    /// `model` or `template`.
    pub what: String,
    /// Version of the candidate.
    pub version: u64,
    /// Whether it is now active.
    pub accepted: bool,
    /// Why it was rejected or rolled back, or `ok`.
    pub reason: String,
}

/// The device heartbeat.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct DeviceStatus {
    /// Fleet id.
    pub fleet: String,
    /// Device id.
    pub device: String,
    /// Session id.
    pub session: String,
    /// Time since the session start, seconds.
    pub t_s: f64,
    /// Version of the active model (0 when none).
    pub model_version: u64,
    /// Version of each active template by terrain code.
    pub template_versions: BTreeMap<String, u64>,
    /// Median tick duration, µs.
    pub tick_p50_us: f32,
    /// 99th percentile tick duration, µs.
    pub tick_p99_us: f32,
    /// Longest tick, µs.
    pub tick_max_us: f32,
    /// Ticks that overran the sample period.
    pub deadline_misses: u64,
    /// Ticks run.
    pub ticks: u64,
    /// Batches spooled and not yet acknowledged.
    pub spool_depth: u64,
    /// Bytes spooled and not yet acknowledged.
    pub spool_bytes: u64,
    /// Whether the fallback estimator is active.
    pub fallback: bool,
    /// Seconds spent in fallback this session.
    pub fallback_s: f64,
    /// Named counters (rejected updates, invalid samples, …).
    pub counters: BTreeMap<String, u64>,
    /// The last update processed.
    pub last_update: Option<UpdateOutcome>,
    /// Planned against measured joint angle this session, per planner that planned
    /// (`templates`, `stepwise`): the target planned at one sample against the angle measured
    /// at the next, both joints, walking samples only (the paper's trajectory metric, on the
    /// device). Absent before the first walking sample.
    #[serde(default, skip_serializing_if = "BTreeMap::is_empty")]
    pub planned_vs_measured: BTreeMap<String, PlanQuality>,
}

/// How close one planner's targets came to the measured joint angle.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PlanQuality {
    /// Root mean square of planned − measured, degrees.
    pub rmse_deg: f32,
    /// Joint samples it is over.
    pub samples: u64,
}

impl JsonMessage for DeviceStatus {
    const KIND: &'static str = "DeviceStatus";
    const VERSION: u32 = 1;
    const MAX_BYTES: usize = 64 * 1024;

    fn validate(&self) -> Result<(), SchemaError> {
        keys::validate_origin(&self.fleet, &self.device, &self.session)?;
        in_range("t_s", self.t_s, 0.0, 1e9)?;
        for (f, x) in [
            ("tick_p50_us", self.tick_p50_us),
            ("tick_p99_us", self.tick_p99_us),
            ("tick_max_us", self.tick_max_us),
        ] {
            in_range(f, x as f64, 0.0, 1e9)?;
        }
        in_range("fallback_s", self.fallback_s, 0.0, 1e9)?;
        if self.counters.len() > 256 || self.template_versions.len() > 64 {
            return Err(SchemaError::Oversized {
                what: "DeviceStatus maps",
                len: self.counters.len().max(self.template_versions.len()),
                max: 256,
            });
        }
        if let Some(u) = &self.last_update {
            short_text("last_update.reason", &u.reason, 1024)?;
        }
        if self.planned_vs_measured.len() > 8 {
            return Err(SchemaError::Oversized {
                what: "DeviceStatus.planned_vs_measured",
                len: self.planned_vs_measured.len(),
                max: 8,
            });
        }
        for (k, q) in &self.planned_vs_measured {
            keys::validate_id("planned_vs_measured key", k)?;
            in_range(
                "planned_vs_measured.rmse_deg",
                q.rmse_deg as f64,
                0.0,
                360.0,
            )?;
        }
        Ok(())
    }
}
