//! Environment checks of the cloud service: a Zenoh session on loopback, a Polars query, a
//! Clarabel QP and, with the `trainer` feature, the embedded CPython importing the training
//! package and torch from the project's venv.

use std::time::Instant;

/// The outcome of one check.
#[derive(Debug, Clone, serde::Serialize)]
pub struct Check {
    /// What was checked.
    pub name: &'static str,
    /// Whether it worked.
    pub ok: bool,
    /// What was found (versions, results) or what failed.
    pub detail: String,
    /// How long it took, ms.
    pub ms: f64,
}

/// Errors of a check.
#[derive(Debug, thiserror::Error)]
pub enum DoctorError {
    /// A component reported an error.
    #[error("{component}: {message}")]
    Component {
        /// Which component.
        component: &'static str,
        /// Its message.
        message: String,
    },
}

fn err(component: &'static str, e: impl std::fmt::Display) -> DoctorError {
    DoctorError::Component {
        component,
        message: e.to_string(),
    }
}

fn run(name: &'static str, f: impl FnOnce() -> Result<String, DoctorError>) -> Check {
    let t0 = Instant::now();
    let r = f();
    let ms = t0.elapsed().as_secs_f64() * 1e3;
    match r {
        Ok(detail) => Check {
            name,
            ok: true,
            detail,
            ms,
        },
        Err(e) => Check {
            name,
            ok: false,
            detail: e.to_string(),
            ms,
        },
    }
}

/// A Polars query over an in-memory frame: the mean stride time per terrain.
pub fn polars_check() -> Result<String, DoctorError> {
    use polars::prelude::*;
    let df = df!(
        "terrain" => ["LW", "LW", "SA", "SA", "LW"],
        "stride_s" => [1.10f64, 1.20, 1.30, 1.10, 1.15],
    )
    .map_err(|e| err("polars", e))?;
    let rows = df.height();
    let out = df
        .lazy()
        .group_by([col("terrain")])
        .agg([col("stride_s").mean().alias("mean")])
        .sort(["terrain"], Default::default())
        .collect()
        .map_err(|e| err("polars", e))?;
    let mean = out
        .column("mean")
        .and_then(|c| c.f64().map(|ca| ca.get(0)))
        .map_err(|e| err("polars", e))?
        .ok_or_else(|| err("polars", "empty result"))?;
    if (mean - 1.15).abs() > 1e-12 {
        return Err(err(
            "polars",
            format!("LW mean stride {mean}, expected 1.15"),
        ));
    }
    Ok(format!(
        "group-by over {rows} rows: LW mean stride {mean:.2} s"
    ))
}

/// A small QP with Clarabel: min ½‖x‖² − x₀ − x₁ s.t. x₀ + x₁ ≤ 1 (solution x = (½, ½)).
pub fn clarabel_check() -> Result<String, DoctorError> {
    use clarabel::algebra::CscMatrix;
    use clarabel::solver::{
        DefaultSettingsBuilder, DefaultSolver, IPSolver, NonnegativeConeT, SolverStatus,
    };
    let p = CscMatrix::new(2, 2, vec![0, 1, 2], vec![0, 1], vec![1.0, 1.0]);
    let q = [-1.0f64, -1.0];
    let a = CscMatrix::new(1, 2, vec![0, 1, 2], vec![0, 0], vec![1.0, 1.0]);
    let b = [1.0];
    let cones = [NonnegativeConeT(1)];
    let settings = DefaultSettingsBuilder::default()
        .verbose(false)
        .build()
        .map_err(|e| err("clarabel", e))?;
    let mut solver =
        DefaultSolver::new(&p, &q, &a, &b, &cones, settings).map_err(|e| err("clarabel", e))?;
    solver.solve();
    let x: &[f64] = &solver.solution.x;
    if solver.solution.status != SolverStatus::Solved
        || (x[0] - 0.5).abs() > 1e-6
        || (x[1] - 0.5).abs() > 1e-6
    {
        return Err(err(
            "clarabel",
            format!("status {:?}, x = {x:?}", solver.solution.status),
        ));
    }
    Ok(format!(
        "QP solved in {} iterations, x = ({:.4}, {:.4})",
        solver.info.iterations, x[0], x[1]
    ))
}

/// Opens and closes a Zenoh peer session listening on loopback (no scouting).
pub async fn zenoh_check() -> Result<String, DoctorError> {
    let cfg = exo_net::ZenohConfig {
        listen: vec!["tcp/127.0.0.1:0".into()],
        ..Default::default()
    }
    .build()
    .map_err(|e| err("zenoh", e))?;
    let session = zenoh::open(cfg).await.map_err(|e| err("zenoh", e))?;
    let zid = session.zid().to_string();
    session.close().await.map_err(|e| err("zenoh", e))?;
    Ok(format!("peer session {zid} opened and closed on loopback"))
}

/// Imports the training package and torch in the embedded interpreter, with the venv's
/// site-packages (`venv`) added to the path.
#[cfg(feature = "trainer")]
pub fn python_check(venv: Option<&std::path::Path>) -> Result<String, DoctorError> {
    use pyo3::prelude::*;
    Python::attach(|py| -> PyResult<String> {
        if let Some(v) = venv {
            let site = py.import("site")?;
            for sp in glob_site_packages(v) {
                site.call_method1("addsitedir", (sp,))?;
            }
        }
        let sys = py.import("sys")?;
        let version: String = sys.getattr("version")?.extract()?;
        let torch = py.import("torch")?;
        let tv: String = torch.getattr("__version__")?.extract()?;
        let exo = py.import("exo_train.models")?;
        let presets = exo.getattr("PRESETS")?.len()?;
        Ok(format!(
            "CPython {} with torch {tv}, exo_train ({presets} presets)",
            version.split_whitespace().next().unwrap_or("?")
        ))
    })
    .map_err(|e| err("python", e))
}

/// The `lib/python3.*/site-packages` folders of a venv.
pub fn glob_site_packages(venv: &std::path::Path) -> Vec<String> {
    let lib = venv.join("lib");
    let mut out = Vec::new();
    if let Ok(rd) = std::fs::read_dir(&lib) {
        for e in rd.flatten() {
            let sp = e.path().join("site-packages");
            if e.file_name().to_string_lossy().starts_with("python") && sp.is_dir() {
                out.push(sp.to_string_lossy().into_owned());
            }
        }
    }
    out.sort();
    out
}

/// Runs every check.
pub async fn run_all(venv: Option<std::path::PathBuf>) -> Vec<Check> {
    let mut out = vec![run("polars", polars_check), run("clarabel", clarabel_check)];
    let t0 = Instant::now();
    let z = zenoh_check().await;
    let ms = t0.elapsed().as_secs_f64() * 1e3;
    out.push(match z {
        Ok(detail) => Check {
            name: "zenoh",
            ok: true,
            detail,
            ms,
        },
        Err(e) => Check {
            name: "zenoh",
            ok: false,
            detail: e.to_string(),
            ms,
        },
    });
    #[cfg(feature = "trainer")]
    {
        // Python runs on its own thread, never on a tokio worker.
        let c =
            tokio::task::spawn_blocking(move || run("python", || python_check(venv.as_deref())))
                .await
                .unwrap_or_else(|e| Check {
                    name: "python",
                    ok: false,
                    detail: e.to_string(),
                    ms: 0.0,
                });
        out.push(c);
    }
    #[cfg(not(feature = "trainer"))]
    let _ = venv;
    out
}
