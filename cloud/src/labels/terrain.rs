//! The terrain of each stride: a Gaussian naive Bayes classifier over stride features.

use super::calibration::Calibration;
use super::{joint_channels, Session};
use crate::CloudError;
use exo_schemas::Terrain;
use serde::{Deserialize, Serialize};

/// One class of the terrain classifier.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TerrainClass {
    /// The terrain.
    pub terrain: Terrain,
    /// Log prior.
    pub log_prior: f64,
    /// Mean of each standardised feature.
    pub mean: Vec<f64>,
    /// SD of each standardised feature.
    pub sd: Vec<f64>,
}

impl Calibration {
    pub(super) fn fit_classifier(&mut self, feats: &[(Terrain, Vec<f64>)]) {
        let Some(dim) = feats.first().map(|f| f.1.len()) else {
            return;
        };
        let n = feats.len() as f64;
        let mean: Vec<f64> = (0..dim)
            .map(|j| feats.iter().map(|f| f.1[j]).sum::<f64>() / n)
            .collect();
        let sd: Vec<f64> = (0..dim)
            .map(|j| {
                let v = feats
                    .iter()
                    .map(|f| (f.1[j] - mean[j]).powi(2))
                    .sum::<f64>()
                    / n;
                v.sqrt().max(1e-9)
            })
            .collect();
        let mut classes = Vec::new();
        for t in Terrain::ALL {
            let z: Vec<Vec<f64>> = feats
                .iter()
                .filter(|f| f.0 == t)
                .map(|f| (0..dim).map(|j| (f.1[j] - mean[j]) / sd[j]).collect())
                .collect();
            if z.is_empty() {
                continue;
            }
            let m = z.len() as f64;
            let cm: Vec<f64> = (0..dim)
                .map(|j| z.iter().map(|v| v[j]).sum::<f64>() / m)
                .collect();
            let cs: Vec<f64> = (0..dim)
                .map(|j| (z.iter().map(|v| (v[j] - cm[j]).powi(2)).sum::<f64>() / m).sqrt() + 0.05)
                .collect();
            classes.push(TerrainClass {
                terrain: t,
                log_prior: (m / n).ln(),
                mean: cm,
                sd: cs,
            });
        }
        self.feature_mean = mean;
        self.feature_sd = sd;
        self.classes = classes;
    }

    pub(super) fn classify(&self, f: &[f64]) -> Terrain {
        let z: Vec<f64> = f
            .iter()
            .zip(self.feature_mean.iter().zip(&self.feature_sd))
            .map(|(x, (m, s))| (x - m) / s)
            .collect();
        self.classes
            .iter()
            .map(|c| {
                let ll: f64 = z
                    .iter()
                    .zip(c.mean.iter().zip(&c.sd))
                    .map(|(x, (m, s))| -0.5 * ((x - m) / s).powi(2) - s.ln())
                    .sum();
                (c.terrain, ll + c.log_prior)
            })
            .max_by(|a, b| a.1.total_cmp(&b.1))
            .map(|c| c.0)
            .unwrap_or(Terrain::LW)
    }
}

/// The classifier's features of the stride from sample `a` to `b`.
pub(super) fn stride_features(s: &Session, a: usize, b: usize) -> Result<Vec<f64>, CloudError> {
    let (l, r) = joint_channels(s.layout)?;
    let mut f = vec![s.t_s[b] - s.t_s[a]];
    let stats = |x: &[f32]| {
        let v: Vec<f64> = x
            .iter()
            .filter(|v| v.is_finite())
            .map(|v| *v as f64)
            .collect();
        let n = v.len().max(1) as f64;
        let mean = v.iter().sum::<f64>() / n;
        let sd = (v.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / n).sqrt();
        let (lo, hi) = v
            .iter()
            .fold((f64::MAX, f64::MIN), |(lo, hi), x| (lo.min(*x), hi.max(*x)));
        (mean, sd, lo, hi)
    };
    for c in [l, r] {
        let (mean, _, lo, hi) = stats(&s.channels[c][a..b]);
        f.extend([hi - lo, mean, hi, lo]);
    }
    for (i, ch) in s.layout.channels.iter().enumerate() {
        if ch.name.contains("acc") {
            let (mean, sd, _, _) = stats(&s.channels[i][a..b]);
            f.extend([mean, sd]);
        } else if ch.name.contains("gyro") {
            f.push(stats(&s.channels[i][a..b]).1);
        }
    }
    Ok(f)
}
