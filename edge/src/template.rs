//! Trajectory templates θ(φ) on the edge: the generic builders live in
//! [`exo_gait::templates`] (shared with the cloud's refit); this module adds the fleet prior.

use exo_gait::templates::templates_from_recordings;
use exo_schemas::Terrain;
use exo_schemas::TrajectoryTemplate;
use std::collections::BTreeMap;

/// The fleet's prior knowledge before any wearer data: templates for both joints per terrain
/// and the time-based detector's event phase, from a simulated population (never from the
/// wearer).
#[derive(Debug, Clone)]
pub struct FleetPrior {
    /// Templates per terrain of the reference joint (slot 0) and of the other leg's (slot 1).
    pub templates: [BTreeMap<Terrain, TrajectoryTemplate>; 2],
    /// Phase of the joint-angle peak the time-based detector finds.
    pub event_phase: f64,
}

impl FleetPrior {
    /// Builds the prior from `subjects` simulated subjects of `minutes` each of `layout` at
    /// `rate_hz`.
    pub fn simulate(
        layout: &str,
        rate_hz: f64,
        seed: u64,
        subjects: usize,
        minutes: f64,
    ) -> Result<FleetPrior, exo_sim::SimError> {
        let recs =
            exo_sim::simulate_sessions(layout, rate_hz, seed ^ 0xF1EE7, 0..subjects, minutes)?;
        let joints = crate::core::Joints::of(exo_schemas::layout(layout)?);
        let templates = [0, 1].map(|j| {
            templates_from_recordings(&recs, joints.channels[j], j == 1, joints.names[j], "fleet")
        });
        let (mut t, mut a, mut p, mut w) = (vec![], vec![], vec![], vec![]);
        for r in &recs {
            let off = t.last().copied().unwrap_or(0.0) + 10.0;
            t.extend(r.t_s.iter().map(|x| x + off));
            a.extend(r.channels[joints.channels[0]].iter().copied());
            p.extend(r.labels.phase.iter().copied());
            w.extend(r.labels.phase_rate.iter().map(|x| *x > 0.0));
        }
        Ok(FleetPrior {
            templates,
            event_phase: crate::tbe::calibrate_event_phase(&t, &a, &p, &w),
        })
    }

    /// The templates as the loop's [`TemplateSet`](crate::core::TemplateSet).
    pub fn template_set(&self) -> crate::core::TemplateSet {
        let mut set = crate::core::TemplateSet::default();
        for (j, m) in self.templates.iter().enumerate() {
            for t in m.values() {
                set.set(j, t.clone());
            }
        }
        set
    }
}
