//! Cross-crate integration tests of exo (unpublished): the simulator, the wire format and the
//! edge loop together. The tests live in `tests/tests/`; this library holds their shared
//! helpers.

#![warn(missing_docs)]

use exo_gait::recording::Recording;
use exo_schemas::ImuBatch;

/// Cuts a recording into wire batches of `per_batch` samples, as a device streams them.
pub fn batches(rec: &Recording, device: &str, per_batch: usize) -> Vec<ImuBatch> {
    let c = rec.channels.len();
    (0..rec.len())
        .step_by(per_batch)
        .enumerate()
        .map(|(seq, start)| {
            let end = (start + per_batch).min(rec.len());
            let mut samples = Vec::with_capacity((end - start) * c);
            for i in start..end {
                samples.extend(rec.channels.iter().map(|ch| ch[i]));
            }
            ImuBatch {
                fleet: "test".into(),
                device: device.into(),
                session: rec.session.clone(),
                seq: seq as u64,
                sample_rate_hz: rec.rate_hz as f32,
                layout: rec.layout.into(),
                t_s: rec.t_s[start..end].to_vec(),
                samples,
            }
        })
        .collect()
}
