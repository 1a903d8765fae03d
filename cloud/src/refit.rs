//! Per-wearer trajectory templates θ(φ), refit as a quadratic program solved with Clarabel.
//!
//! θ(φ) = a0 + Σ_{k=1..K} a_k cos 2πkφ + b_k sin 2πkφ (periodic by construction), fitted to
//! the wearer's recent strides placed on their retrospective phases:
//!
//! ```text
//! minimise   (1/n) Σ_i (θ(φ_i) − y_i)²                       data: the wearer's samples
//!          + λ Σ_k (2πk)⁴ (a_k² + b_k²) / 2                  smoothness: ∫ θ''(φ)² dφ
//!          + w(N) (1/G) Σ_j (θ(φ_j) − θ_fleet(φ_j))²         prior toward the fleet template
//! subject to min ≤ θ(φ_j) ≤ max                              on the template's grid φ_j = j/G
//!            |θ(φ_{j+1}) − θ(φ_j)| · G / T ≤ v_max           joint velocity at the nominal stride T
//! ```
//! with w(N) = N₀ / (N₀ + N): a wearer with few strides stays near the fleet template, one
//! with many is fitted to their own. The velocity constraint is exactly the check the edge
//! applies to a template (`TrajectoryTemplate::validate`), so a solved template is never
//! refused for it.

use crate::CloudError;
use clarabel::algebra::CscMatrix;
use clarabel::solver::{
    DefaultSettingsBuilder, DefaultSolver, IPSolver, NonnegativeConeT, SolverStatus,
};
use exo_gait::templates::fourier_basis;
use exo_schemas::messages::template::TemplateBounds;
use exo_schemas::{Terrain, TrajectoryTemplate};
use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;
use std::f64::consts::TAU;

/// Settings of the refit.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct RefitConfig {
    /// Harmonics K.
    pub harmonics: usize,
    /// Grid points G of the template (and of the constraints).
    pub grid: usize,
    /// Smoothness weight λ.
    pub smoothness: f64,
    /// N₀: strides at which the prior and the wearer's data weigh the same.
    pub prior_strides: f64,
}

impl Default for RefitConfig {
    fn default() -> Self {
        RefitConfig {
            harmonics: 6,
            grid: 100,
            smoothness: 1e-6,
            prior_strides: 10.0,
        }
    }
}

/// One refit problem.
#[derive(Debug, Clone)]
pub struct RefitProblem {
    /// Phase of each sample in [0, 1).
    pub phase: Vec<f64>,
    /// Joint angle of each sample, degrees.
    pub angle_deg: Vec<f64>,
    /// Strides the samples come from.
    pub strides: usize,
    /// The fleet template (its grid angles are the prior).
    pub prior: TrajectoryTemplate,
    /// Angle and velocity bounds.
    pub bounds: TemplateBounds,
}

/// The QP in Clarabel's form: minimise ½ xᵀPx + qᵀx subject to Ax ≤ b (dense, row-major),
/// exported so that an independent solver can be run on exactly the same problem.
#[derive(Debug, Clone, Serialize)]
pub struct Qp {
    /// P (upper and lower triangle), n × n.
    pub p: Vec<Vec<f64>>,
    /// q.
    pub q: Vec<f64>,
    /// A, m × n.
    pub a: Vec<Vec<f64>>,
    /// b.
    pub b: Vec<f64>,
}

/// A solved refit.
#[derive(Debug, Clone, Serialize)]
pub struct RefitSolution {
    /// `[a0, a1, b1, …]`.
    pub coefficients: Vec<f64>,
    /// θ on the grid, degrees.
    pub angles_deg: Vec<f64>,
    /// The prior's weight w(N).
    pub prior_weight: f64,
    /// Solver iterations.
    pub iterations: u32,
    /// Solver wall time, ms.
    pub solve_ms: f64,
    /// RMS of the fit to the wearer's samples, degrees.
    pub fit_rms_deg: f64,
}

fn basis_row(phi: f64, k: usize) -> Vec<f64> {
    let mut r = vec![0.0; 2 * k + 1];
    fourier_basis(phi, &mut r);
    r
}

/// Builds the QP of `p`.
pub fn build_qp(p: &RefitProblem, cfg: &RefitConfig) -> Result<Qp, CloudError> {
    let bad = |reason: String| CloudError::Config {
        field: "refit".into(),
        reason,
    };
    if p.phase.len() != p.angle_deg.len() || p.phase.is_empty() {
        return Err(bad(format!(
            "{} phases for {} angles",
            p.phase.len(),
            p.angle_deg.len()
        )));
    }
    if p.phase.iter().chain(&p.angle_deg).any(|v| !v.is_finite()) {
        return Err(bad("non-finite sample".into()));
    }
    if p.prior.angles_deg.is_empty() || cfg.grid < 8 || cfg.harmonics == 0 {
        return Err(bad("empty prior, grid < 8 or no harmonics".into()));
    }
    let nv = 2 * cfg.harmonics + 1;
    let g = cfg.grid;
    let n = p.phase.len() as f64;
    let w = cfg.prior_strides / (cfg.prior_strides + p.strides as f64);
    let mut pm = vec![vec![0.0; nv]; nv];
    let mut q = vec![0.0; nv];
    let mut r = vec![0.0; nv];
    for (phi, y) in p.phase.iter().zip(&p.angle_deg) {
        fourier_basis(*phi, &mut r);
        for i in 0..nv {
            q[i] -= 2.0 * r[i] * y / n;
            let ri = 2.0 * r[i] / n;
            for j in i..nv {
                pm[i][j] += ri * r[j];
            }
        }
    }
    let upper = pm.clone();
    for (i, row) in pm.iter_mut().enumerate() {
        for (j, v) in row.iter_mut().enumerate().take(i) {
            *v = upper[j][i];
        }
    }
    let grid_rows: Vec<Vec<f64>> = (0..g)
        .map(|j| basis_row(j as f64 / g as f64, cfg.harmonics))
        .collect();
    for (j, r) in grid_rows.iter().enumerate() {
        let prior = p.prior.angle_at(j as f64 / g as f64);
        for i in 0..nv {
            q[i] -= 2.0 * w * r[i] * prior / g as f64;
            for k in 0..nv {
                pm[i][k] += 2.0 * w * r[i] * r[k] / g as f64;
            }
        }
    }
    for h in 1..=cfg.harmonics {
        let s = cfg.smoothness * (TAU * h as f64).powi(4);
        pm[2 * h - 1][2 * h - 1] += s;
        pm[2 * h][2 * h] += s;
    }
    let b = p.bounds;
    let mut a = Vec::with_capacity(4 * g);
    let mut bv = Vec::with_capacity(4 * g);
    for r in &grid_rows {
        a.push(r.clone());
        bv.push(b.max_deg);
        a.push(r.iter().map(|v| -v).collect());
        bv.push(-b.min_deg);
    }
    let scale = g as f64 / b.nominal_stride_s;
    for j in 0..g {
        let d: Vec<f64> = grid_rows[(j + 1) % g]
            .iter()
            .zip(&grid_rows[j])
            .map(|(x, y)| (x - y) * scale)
            .collect();
        a.push(d.clone());
        bv.push(b.max_vel_deg_s);
        a.push(d.iter().map(|v| -v).collect());
        bv.push(b.max_vel_deg_s);
    }
    Ok(Qp { p: pm, q, a, b: bv })
}

fn csc(m: &[Vec<f64>], upper_only: bool) -> CscMatrix<f64> {
    let rows = m.len();
    let cols = m.first().map_or(0, |r| r.len());
    let (mut colptr, mut rowval, mut nzval) = (vec![0usize], Vec::new(), Vec::new());
    for j in 0..cols {
        for (i, row) in m
            .iter()
            .enumerate()
            .take(if upper_only { j + 1 } else { rows })
        {
            if row[j] != 0.0 {
                rowval.push(i);
                nzval.push(row[j]);
            }
        }
        colptr.push(rowval.len());
    }
    CscMatrix::new(rows, cols, colptr, rowval, nzval)
}

/// Solves the refit with Clarabel.
#[tracing::instrument(skip_all, fields(samples = p.phase.len(), strides = p.strides))]
pub fn solve(p: &RefitProblem, cfg: &RefitConfig) -> Result<RefitSolution, CloudError> {
    let qp = build_qp(p, cfg)?;
    let t0 = std::time::Instant::now();
    let settings = DefaultSettingsBuilder::default()
        .verbose(false)
        .tol_gap_abs(1e-9)
        .tol_gap_rel(1e-9)
        .tol_feas(1e-9)
        .build()
        .map_err(|e| CloudError::Config {
            field: "refit solver".into(),
            reason: e.to_string(),
        })?;
    let pm = csc(&qp.p, true);
    let am = csc(&qp.a, false);
    let cones = [NonnegativeConeT(qp.b.len())];
    let mut solver = DefaultSolver::new(&pm, &qp.q, &am, &qp.b, &cones, settings).map_err(|e| {
        CloudError::Config {
            field: "refit solver".into(),
            reason: e.to_string(),
        }
    })?;
    solver.solve();
    let solve_ms = t0.elapsed().as_secs_f64() * 1e3;
    if !matches!(
        solver.solution.status,
        SolverStatus::Solved | SolverStatus::AlmostSolved
    ) {
        return Err(CloudError::Config {
            field: "refit".into(),
            reason: format!(
                "Clarabel: {:?} (bounds infeasible for this wearer?)",
                solver.solution.status
            ),
        });
    }
    let x = solver.solution.x.clone();
    let eval = |phi: f64| -> f64 {
        basis_row(phi, cfg.harmonics)
            .iter()
            .zip(&x)
            .map(|(a, b)| a * b)
            .sum()
    };
    let angles_deg: Vec<f64> = (0..cfg.grid)
        .map(|j| eval(j as f64 / cfg.grid as f64))
        .collect();
    let se: f64 = p
        .phase
        .iter()
        .zip(&p.angle_deg)
        .map(|(f, y)| (eval(*f) - y).powi(2))
        .sum();
    Ok(RefitSolution {
        coefficients: x,
        angles_deg,
        prior_weight: cfg.prior_strides / (cfg.prior_strides + p.strides as f64),
        iterations: solver.info.iterations,
        solve_ms,
        fit_rms_deg: (se / p.phase.len() as f64).sqrt(),
    })
}

/// Most recent fraction of a wearer's samples held out to score a refit against the fleet
/// template it starts from.
pub const HOLDOUT: f64 = 0.25;

/// The N₀ candidates (strides at which prior and data weigh the same) a guarded refit chooses
/// among on the wearer's newest walking ([`guarded_refit`]). Fitting only the most recent
/// strides was tried as well and dropped: on the 8 real subjects the newest quarter of a
/// wearer's strides is often another assistance condition than the strides scored after it,
/// and a recent-only refit followed it (AB01: 3.15 → 8.42°).
pub const GUARD_PRIOR_STRIDES: [f64; 4] = [3.0, 10.0, 30.0, 100.0];

/// What a guarded refit chose on the wearer's newest walking.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct GuardChoice {
    /// N₀ of the chosen refit (`None`: keep the prior, no refit beat it).
    pub prior_strides: Option<f64>,
    /// RMS on the validation part (the newest [`HOLDOUT`] of the samples), degrees: the prior's
    /// and the best candidate's.
    pub validation_prior_rms_deg: f64,
    /// See `validation_prior_rms_deg`.
    pub validation_rms_deg: f64,
}

/// A refit chosen over the prior it replaces only when it beats it on the wearer's newest
/// walking: the first 75 % of `p`'s samples fit one refit per N₀ ([`GUARD_PRIOR_STRIDES`]), the
/// newest 25 % ([`HOLDOUT`]) score them and the prior; the best, when it beats the prior, is
/// refitted on all of `p` with its N₀. Returns that solution and its config (`None`: keep the
/// prior) and the choice. Too few strides for the split: the refit with `cfg` on all of `p`,
/// unguarded, and no choice.
#[allow(clippy::type_complexity)]
pub fn guarded_refit(
    p: &RefitProblem,
    cfg: &RefitConfig,
) -> Result<(Option<(RefitSolution, RefitConfig)>, Option<GuardChoice>), CloudError> {
    let n = p.phase.len();
    let cut = ((1.0 - HOLDOUT) * n as f64) as usize;
    let fit_strides = (p.strides as f64 * (1.0 - HOLDOUT)).floor() as usize;
    if fit_strides < MIN_REFIT_STRIDES || n - cut < 100 {
        return Ok((Some((solve(p, cfg)?, cfg.clone())), None));
    }
    let fit = RefitProblem {
        phase: p.phase[..cut].to_vec(),
        angle_deg: p.angle_deg[..cut].to_vec(),
        strides: fit_strides,
        prior: p.prior.clone(),
        bounds: p.bounds,
    };
    let rms = |t: &TrajectoryTemplate| {
        let se: f64 = p.phase[cut..]
            .iter()
            .zip(&p.angle_deg[cut..])
            .map(|(phi, y)| (t.angle_at(*phi) - y).powi(2))
            .sum();
        (se / (n - cut) as f64).sqrt()
    };
    let prior_rms = rms(&p.prior);
    let mut best: Option<(f64, f64)> = None; // (rms, N0)
    for n0 in GUARD_PRIOR_STRIDES {
        let c = RefitConfig {
            prior_strides: n0,
            ..cfg.clone()
        };
        let sol = solve(&fit, &c)?;
        let r = rms(&template(&fit, &sol, &p.prior.user, 0, &c));
        if best.is_none_or(|b| r < b.0) {
            best = Some((r, n0));
        }
    }
    let (r, n0) = best.expect("candidates");
    let choice = GuardChoice {
        prior_strides: (r < prior_rms).then_some(n0),
        validation_prior_rms_deg: prior_rms,
        validation_rms_deg: r,
    };
    if r >= prior_rms {
        return Ok((None, Some(choice)));
    }
    let c = RefitConfig {
        prior_strides: n0,
        ..cfg.clone()
    };
    Ok((Some((solve(p, &c)?, c)), Some(choice)))
}

/// The refit as an unsigned template for `user` (the caller signs it).
pub fn template(
    p: &RefitProblem,
    sol: &RefitSolution,
    user: &str,
    version: u64,
    cfg: &RefitConfig,
) -> TrajectoryTemplate {
    let mut provenance = BTreeMap::new();
    provenance.insert("method".into(), serde_json::json!("clarabel QP refit"));
    provenance.insert("strides".into(), serde_json::json!(p.strides));
    provenance.insert("samples".into(), serde_json::json!(p.phase.len()));
    provenance.insert("prior".into(), serde_json::json!(p.prior.id));
    // The fleet template it was fitted against, for the console's plot of the two.
    provenance.insert(
        "prior_angles_deg".into(),
        serde_json::json!(p.prior.angles_deg),
    );
    provenance.insert("prior_weight".into(), serde_json::json!(sol.prior_weight));
    provenance.insert("fit_rms_deg".into(), serde_json::json!(sol.fit_rms_deg));
    provenance.insert(
        "config".into(),
        serde_json::to_value(cfg).unwrap_or_default(),
    );
    let terrain: Terrain = p.prior.terrain;
    TrajectoryTemplate {
        id: format!("{user}-{}-{}", terrain.code().to_lowercase(), p.prior.joint),
        version,
        user: user.into(),
        terrain,
        joint: p.prior.joint.clone(),
        angles_deg: sol.angles_deg.clone(),
        basis: "fourier".into(),
        coefficients: sol.coefficients.clone(),
        bounds: p.bounds,
        provenance,
        key_id: String::new(),
        signature: None,
    }
}

/// A column of a wearer's batch as f64.
fn column(data: &crate::wearer::WearerData, name: &str) -> Result<Vec<f64>, CloudError> {
    use arrow::array::{Array, Float32Array};
    let c = data
        .batch
        .column_by_name(name)
        .ok_or_else(|| CloudError::query("refit", format!("no column `{name}`")))?;
    let a = c
        .as_any()
        .downcast_ref::<Float32Array>()
        .ok_or_else(|| CloudError::query("refit", format!("`{name}` is not f32")))?;
    Ok((0..a.len()).map(|i| a.value(i) as f64).collect())
}

/// Stable walking samples of one terrain: (phase, joint angle in degrees, strides), for the
/// joint angle `channel` (rad) against the reference leg's phase or, with `other_leg`, the
/// other leg's.
pub fn wearer_samples(
    data: &crate::wearer::WearerData,
    channel: &str,
    other_leg: bool,
    terrain: Terrain,
) -> Result<(Vec<f64>, Vec<f64>, usize), CloudError> {
    use arrow::array::{Array, BooleanArray, StringArray};
    let phase = column(data, if other_leg { "phase_other" } else { "phase" })?;
    let rate = column(data, "phase_rate")?;
    let angle = column(data, channel)?;
    let b = &data.batch;
    let ter = b
        .column_by_name("terrain")
        .and_then(|c| c.as_any().downcast_ref::<StringArray>().cloned())
        .ok_or_else(|| CloudError::query("refit", "no terrain column"))?;
    let tr = b
        .column_by_name("transition")
        .and_then(|c| c.as_any().downcast_ref::<BooleanArray>().cloned())
        .ok_or_else(|| CloudError::query("refit", "no transition column"))?;
    let (mut p, mut a) = (Vec::new(), Vec::new());
    let mut wraps = 0;
    let mut last = f64::NAN;
    for i in 0..b.num_rows() {
        if ter.value(i) != terrain.code() || tr.value(i) || rate[i] <= 0.0 {
            continue;
        }
        if !(phase[i].is_finite() && angle[i].is_finite()) {
            continue;
        }
        if phase[i] < last - 0.5 {
            wraps += 1;
        }
        last = phase[i];
        p.push(phase[i]);
        a.push(angle[i].to_degrees());
    }
    Ok((p, a, wraps))
}

/// The fleet-average templates of a joint per terrain from every wearer's labelled walking
/// (the phase-binned mean, Fourier smoothed, as the edge's own builder).
pub fn fleet_templates(
    wearers: &[&crate::wearer::WearerData],
    channel: &str,
    other_leg: bool,
    joint: &str,
) -> Result<BTreeMap<Terrain, TrajectoryTemplate>, CloudError> {
    use exo_gait::templates::{template_from_grid, PhaseBins};
    let mut out = BTreeMap::new();
    for t in Terrain::ALL.into_iter().filter(|t| *t != Terrain::ST) {
        let mut bins = PhaseBins::default();
        for w in wearers {
            let (p, a, _) = wearer_samples(w, channel, other_leg, t)?;
            for (x, y) in p.iter().zip(&a) {
                bins.add(*x, *y);
            }
        }
        if let Some(means) = bins.means() {
            out.insert(
                t,
                template_from_grid(&means, t, joint, "fleet", bins.count()),
            );
        }
    }
    Ok(out)
}

/// The joints of a layout the templates drive (`SensorLayout::joints`): (angle channel, joint
/// name, other leg?); none for an unknown layout.
pub fn joints_of(layout_id: &str) -> Vec<(&'static str, &'static str, bool)> {
    exo_schemas::layout(layout_id)
        .map(|l| {
            l.joints
                .iter()
                .enumerate()
                .map(|(i, j)| (j.channel, j.name, i == 1))
                .collect()
        })
        .unwrap_or_default()
}

/// Fewest labelled strides of a terrain for a wearer's refit of it.
pub const MIN_REFIT_STRIDES: usize = 10;

/// Refits every joint × terrain of one wearer that has at least [`MIN_REFIT_STRIDES`] labelled
/// strides, against the fleet templates `priors` (joint → terrain → template), versioned after
/// `last_version(id)`; skips a template whose data did not change since `last_strides(id)`.
/// Returns the unsigned templates to push.
pub fn refit_wearer(
    data: &crate::wearer::WearerData,
    device: &str,
    priors: &BTreeMap<String, BTreeMap<Terrain, TrajectoryTemplate>>,
    cfg: &RefitConfig,
    last_version: impl Fn(&str) -> u64,
    last_strides: impl Fn(&str) -> Option<u64>,
) -> Result<Vec<TrajectoryTemplate>, CloudError> {
    let mut out = Vec::new();
    for (channel, joint, other) in joints_of(&data.layout) {
        let Some(by_terrain) = priors.get(joint) else {
            continue;
        };
        for (terrain, prior) in by_terrain {
            let (phase, angle_deg, strides) = wearer_samples(data, channel, other, *terrain)?;
            if strides < MIN_REFIT_STRIDES {
                continue;
            }
            let id = format!("{device}-{}-{joint}", terrain.code().to_lowercase());
            if last_strides(&id) == Some(strides as u64) {
                continue;
            }
            let (lo, hi) = angle_deg
                .iter()
                .fold((f64::MAX, f64::MIN), |(a, b), v| (a.min(*v), b.max(*v)));
            // The device's own limits are −60..110° and 400 °/s (edge TemplateLimits).
            let bounds = TemplateBounds {
                min_deg: (lo - 15.0).max(-60.0),
                max_deg: (hi + 15.0).min(110.0),
                max_vel_deg_s: 400.0,
                nominal_stride_s: prior.bounds.nominal_stride_s,
            };
            let p = RefitProblem {
                phase,
                angle_deg,
                strides,
                prior: prior.clone(),
                bounds,
            };
            // Pushed only when a refit beats the fleet template on the wearer's newest walking.
            let (chosen, choice) = guarded_refit(&p, cfg)?;
            let Some((sol, used)) = chosen else {
                if let Some(c) = &choice {
                    tracing::info!(
                        device,
                        id,
                        prior_rms_deg = c.validation_prior_rms_deg,
                        best_refit_rms_deg = c.validation_rms_deg,
                        "no refit beats the fleet template on the newest walking: not pushed"
                    );
                }
                continue;
            };
            let mut t = template(&p, &sol, device, last_version(&id) + 1, &used);
            if let Some(c) = choice {
                t.provenance.insert(
                    "holdout_fleet_rms_deg".into(),
                    c.validation_prior_rms_deg.into(),
                );
                t.provenance
                    .insert("holdout_refit_rms_deg".into(), c.validation_rms_deg.into());
            }
            out.push(t);
        }
    }
    Ok(out)
}
