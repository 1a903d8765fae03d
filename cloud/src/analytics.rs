//! Analytics with Polars over the stored Parquet: built-in queries and ad-hoc SQL.
//!
//! Tables (registered for SQL under these names, when they hold data):
//! `samples_<layout>` and `samples` (every layout's samples: with several layouts, every
//! layout's columns, null where a layout has no such channel), `estimates`,
//! `events`, `status`, `sessions`, plus `models` and `templates` once the registry has
//! entries. Hive partition columns (`fleet`, `device`, `date`, `session`) are strings.
//!
//! Opening a store also indexes the samples tables' session folders; the per-session
//! aggregates of the built-in queries then run per partition (no hashing of the four string
//! keys over every sample, partitions in parallel), which is what makes them faster than one
//! plan over the hive scan (docs/benchmarks.md, "analytics against DuckDB").
//!
//! Built-in queries ([`BUILTIN`]): `sessions`, `session-summary`, `user-trends`,
//! `estimator-quality`, `fleet-overview`, `wearer-curve`. Stride figures come from the heel-strike labels of
//! the samples (imported datasets, or retrospective labels); a stride counts when it lasts
//! 0.4–3.0 s (shorter or longer intervals are pauses, turns or detector faults).

use crate::CloudError;
use polars::prelude::*;
use polars::sql::SQLContext;
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

/// The built-in queries and what they answer.
pub const BUILTIN: [(&str, &str); 7] = [
    ("sessions", "every stored session: source, layout, rate, samples, batches"),
    (
        "session-summary",
        "per session: duration, strides, cadence mean and CV, time per terrain, left/right stride- and step-time asymmetry",
    ),
    (
        "user-trends",
        "per device (wearer) and day: sessions, walking minutes, strides, cadence, stride CV",
    ),
    (
        "estimator-quality",
        "per model version, terrain and stable/transition: phase RMSE (% of the cycle, circular) of the device estimates against the stored labels",
    ),
    (
        "fleet-overview",
        "per device: last seen, sessions, stored samples and hours, deadline misses, fallback time, tick p99",
    ),
    (
        "model-registry",
        "per device (wearer) and model version, newest first: parent, decision and reason, where the round started, held-out and anchor figures, training data (strides, new strides, seconds), sha256 and signing key id",
    ),
    (
        "wearer-curve",
        "per device (wearer) and model version: phase RMSE of the device's model estimates against the stored labels on the walking that version ran on, beside its fine-tuning round (decision, start, held-out before/after, fleet base, anchor)",
    ),
];

/// Shortest and longest interval between two heel strikes of one leg counted as a stride, s.
pub const STRIDE_RANGE_S: (f64, f64) = (0.4, 3.0);

/// Filters of the built-in queries.
#[derive(Debug, Clone, Default)]
pub struct QueryParams {
    /// Only this fleet.
    pub fleet: Option<String>,
    /// Only this device.
    pub device: Option<String>,
    /// Only this session.
    pub session: Option<String>,
}

/// The store's tables as lazy Polars frames.
pub struct Tables {
    root: PathBuf,
    frames: BTreeMap<String, LazyFrame>,
    /// The samples tables' folders (every layout, every store), indexed on first use.
    sample_dirs: Vec<PathBuf>,
    /// The samples tables' Parquet files by session partition (`fleet`, `device`, `date`,
    /// `session`), every layout together; `None` when a folder name needs decoding (or the
    /// index is switched off), so the per-partition plans are not used. Built by the first
    /// query that reads samples: the others (fleet overview, SQL over small tables) do not
    /// walk the store's folders.
    sample_parts: std::sync::OnceLock<Option<BTreeMap<[String; 4], Vec<PathBuf>>>>,
    /// Every store's `tables` folder: where a failed query looks for the damaged file.
    table_dirs: Vec<PathBuf>,
    /// Tables that could not be registered (a damaged file), with why; the others stay
    /// queryable.
    broken: BTreeMap<String, String>,
}

/// The Parquet files of every `fleet=/device=/date=/session=` folder under `dir`, into `out`;
/// false when a folder is not of that form or its value is percent-encoded.
fn index_partitions(dir: &Path, out: &mut BTreeMap<[String; 4], Vec<PathBuf>>) -> bool {
    const KEYS: [&str; 4] = ["fleet", "device", "date", "session"];
    fn walk(
        dir: &Path,
        depth: usize,
        vals: &mut Vec<String>,
        out: &mut BTreeMap<[String; 4], Vec<PathBuf>>,
    ) -> bool {
        let Ok(rd) = std::fs::read_dir(dir) else {
            return false;
        };
        for e in rd.flatten() {
            let path = e.path();
            let name = e.file_name().to_string_lossy().to_string();
            if name.starts_with('.') {
                continue;
            }
            if depth == KEYS.len() {
                if path.is_file() && name.ends_with(".parquet") {
                    let key = [0, 1, 2, 3].map(|i| vals[i].clone());
                    out.entry(key).or_default().push(path);
                } else if path.is_dir() {
                    return false;
                }
                continue;
            }
            if !path.is_dir() {
                if name.ends_with(".parquet") {
                    return false;
                }
                continue;
            }
            let Some(v) = name.strip_prefix(&format!("{}=", KEYS[depth])) else {
                return false;
            };
            if v.contains('%') {
                return false;
            }
            vals.push(v.to_string());
            let ok = walk(&path, depth + 1, vals, out);
            vals.pop();
            if !ok {
                return false;
            }
        }
        true
    }
    walk(dir, 0, &mut Vec::new(), out)
}

fn pe(name: &str) -> impl Fn(PolarsError) -> CloudError + '_ {
    move |e| CloudError::query(name, e)
}

/// `reason`, followed by the damaged Parquet files under `dirs` when there are any, and how to
/// set them aside.
fn damage_note(reason: &str, dirs: &[PathBuf], root: &Path) -> String {
    let found = crate::fsck::locate_damage(dirs);
    if found.is_empty() {
        return reason.to_string();
    }
    let files: Vec<String> = found
        .iter()
        .map(|(p, d)| format!("{} ({d})", p.display()))
        .collect();
    format!(
        "{reason}; damaged store file(s): {}; `exo-cloud fsck --store {} --quarantine` sets them aside (the rest of the store stays queryable)",
        files.join("; "),
        root.display()
    )
}

fn hive_schema() -> SchemaRef {
    Arc::new(
        ["fleet", "device", "date", "session"]
            .into_iter()
            .map(|c| Field::new(c.into(), DataType::String))
            .collect(),
    )
}

fn has_parquet(dir: &Path) -> bool {
    let Ok(rd) = std::fs::read_dir(dir) else {
        return false;
    };
    rd.flatten().any(|e| {
        let p = e.path();
        if p.is_dir() {
            has_parquet(&p)
        } else {
            p.extension().is_some_and(|x| x == "parquet")
                && !e.file_name().to_string_lossy().starts_with('.')
        }
    })
}

/// Registers `samples`: the one layout's table, or the union of several (below).
fn register_samples(frames: &mut BTreeMap<String, LazyFrame>) -> Result<(), CloudError> {
    let parts: Vec<LazyFrame> = frames
        .iter()
        .filter(|(k, _)| k.starts_with("samples_"))
        .map(|(_, v)| v.clone())
        .collect();
    let lf = match parts.len() {
        0 => return Ok(()),
        1 => parts.into_iter().next().expect("one"),
        _ => union_of_layouts(&parts)?,
    };
    frames.insert("samples".into(), lf);
    Ok(())
}

/// The samples of several layouts as one frame: every layout's columns in order of first
/// appearance, null where a layout has no such channel (its type from the first layout that
/// has it).
fn union_of_layouts(frames: &[LazyFrame]) -> Result<LazyFrame, CloudError> {
    let mut schemas = Vec::with_capacity(frames.len());
    let mut columns: Vec<(PlSmallStr, DataType)> = Vec::new();
    for lf in frames {
        let s = lf.clone().collect_schema().map_err(pe("samples"))?;
        for (name, dt) in s.iter() {
            if !columns.iter().any(|(c, _)| c == name) {
                columns.push((name.clone(), dt.clone()));
            }
        }
        schemas.push(s);
    }
    let parts: Vec<LazyFrame> = frames
        .iter()
        .zip(&schemas)
        .map(|(lf, s)| {
            let exprs: Vec<Expr> = columns
                .iter()
                .map(|(name, dt)| match s.get(name) {
                    Some(have) if have == dt => col(name.clone()),
                    Some(_) => col(name.clone()).cast(dt.clone()),
                    None => lit(NULL).cast(dt.clone()).alias(name.clone()),
                })
                .collect();
            lf.clone().select(exprs)
        })
        .collect();
    concat(parts, UnionArgs::default()).map_err(pe("samples"))
}

impl Tables {
    /// Registers every table of the store at `root` that holds data.
    pub fn open(root: &Path) -> Result<Tables, CloudError> {
        let tables = root.join("tables");
        let mut frames = BTreeMap::new();
        let mut broken = BTreeMap::new();
        let rd = match std::fs::read_dir(&tables) {
            Ok(rd) => rd,
            Err(_) => {
                return Err(CloudError::format(
                    root,
                    "no tables folder: not a store, or nothing stored yet",
                ))
            }
        };
        let mut names: Vec<String> = rd
            .flatten()
            .filter(|e| e.path().is_dir())
            .map(|e| e.file_name().to_string_lossy().to_string())
            .collect();
        names.sort();
        for name in names {
            let dir = tables.join(&name);
            if !has_parquet(&dir) {
                continue;
            }
            let scan = if name == "sessions" || name == "models" || name == "templates" {
                let p = dir.join(format!("{name}.parquet"));
                LazyFrame::scan_parquet(
                    PlRefPath::new(p.to_string_lossy().to_string()),
                    ScanArgsParquet::default(),
                )
            } else {
                let glob = format!("{}/**/*.parquet", dir.display());
                let args = ScanArgsParquet {
                    hive_options: HiveOptions {
                        enabled: Some(true),
                        hive_start_idx: 0,
                        schema: Some(hive_schema()),
                        try_parse_dates: false,
                    },
                    ..Default::default()
                };
                LazyFrame::scan_parquet(PlRefPath::new(glob), args)
            };
            match scan {
                Ok(lf) => {
                    frames.insert(name, lf);
                }
                Err(e) => {
                    let why = damage_note(&e.to_string(), &[dir], root);
                    broken.insert(name, why);
                }
            }
        }
        let layouts: Vec<String> = frames
            .keys()
            .filter(|k| k.starts_with("samples_"))
            .cloned()
            .collect();
        let sample_dirs: Vec<PathBuf> = layouts.iter().map(|l| tables.join(l)).collect();
        if let Err(e) = register_samples(&mut frames) {
            broken.insert(
                "samples".into(),
                damage_note(&e.to_string(), &sample_dirs, root),
            );
        }
        Ok(Tables {
            root: root.to_path_buf(),
            frames,
            sample_dirs,
            sample_parts: Default::default(),
            table_dirs: vec![tables],
            broken,
        })
    }

    /// The tables of several stores as one (ingest shards over disjoint parts of a fleet, each
    /// with its own store folder): every table is the union of the stores' tables.
    pub fn open_many(roots: &[PathBuf]) -> Result<Tables, CloudError> {
        let Some(first) = roots.first() else {
            return Err(CloudError::query("open", "no store given"));
        };
        if roots.len() == 1 {
            return Tables::open(first);
        }
        let mut parts: BTreeMap<String, Vec<LazyFrame>> = BTreeMap::new();
        let mut sample_dirs = Vec::new();
        let mut table_dirs = Vec::new();
        let mut broken = BTreeMap::new();
        for r in roots {
            let t = Tables::open(r)?;
            sample_dirs.extend(t.sample_dirs);
            table_dirs.extend(t.table_dirs);
            broken.extend(t.broken);
            for (name, lf) in t.frames {
                if name != "samples" {
                    parts.entry(name).or_default().push(lf);
                }
            }
        }
        let mut frames = BTreeMap::new();
        for (name, lfs) in parts {
            let lf = if lfs.len() == 1 {
                lfs.into_iter().next().expect("one")
            } else {
                concat(lfs, UnionArgs::default()).map_err(pe(&name))?
            };
            frames.insert(name, lf);
        }
        if let Err(e) = register_samples(&mut frames) {
            broken.insert(
                "samples".into(),
                damage_note(&e.to_string(), &sample_dirs, first),
            );
        }
        Ok(Tables {
            root: first.clone(),
            frames,
            sample_dirs,
            sample_parts: Default::default(),
            table_dirs,
            broken,
        })
    }

    /// The same tables without the partition index: every built-in query then runs as one
    /// plan over the hive-partitioned scans (what the per-partition plans are checked against).
    pub fn without_partition_index(self) -> Tables {
        let off = std::sync::OnceLock::new();
        let _ = off.set(None);
        Tables {
            sample_parts: off,
            ..self
        }
    }

    /// The partition index (see `sample_parts`), built on first use.
    fn parts(&self) -> Option<&BTreeMap<[String; 4], Vec<PathBuf>>> {
        self.sample_parts
            .get_or_init(|| {
                let mut parts = BTreeMap::new();
                self.sample_dirs
                    .iter()
                    .all(|d| index_partitions(d, &mut parts))
                    .then_some(parts)
            })
            .as_ref()
    }

    /// The registered table names.
    pub fn names(&self) -> Vec<String> {
        self.frames.keys().cloned().collect()
    }

    /// One table.
    pub fn table(&self, name: &str) -> Result<LazyFrame, CloudError> {
        if let Some(why) = self.broken.get(name) {
            return Err(CloudError::query(name, why));
        }
        self.frames.get(name).cloned().ok_or_else(|| {
            CloudError::query(
                name,
                format!(
                    "table `{name}` has no data in {} (tables: {})",
                    self.root.display(),
                    self.names().join(", ")
                ),
            )
        })
    }

    /// Runs SQL over the registered tables.
    #[tracing::instrument(skip(self))]
    pub fn sql(&self, query: &str) -> Result<DataFrame, CloudError> {
        let mut ctx = SQLContext::new();
        for (k, v) in &self.frames {
            ctx.register(k, v.clone());
        }
        ctx.execute(query)
            .and_then(|lf| lf.collect())
            .map_err(|e| self.failed("sql", e))
    }

    /// Runs a built-in query.
    #[tracing::instrument(skip(self))]
    pub fn builtin(&self, name: &str, p: &QueryParams) -> Result<DataFrame, CloudError> {
        let lf = match name {
            "sessions" => filtered(self.table("sessions")?, p),
            "session-summary" => self.session_summary(p)?,
            "user-trends" => self.user_trends(p)?,
            "estimator-quality" => self.estimator_quality(p)?,
            "fleet-overview" => self.fleet_overview(p)?,
            "wearer-curve" => self.wearer_curve(p)?,
            "model-registry" => self.model_registry(p)?,
            _ => {
                return Err(CloudError::query(
                    name,
                    format!(
                        "unknown query; built-in queries: {}",
                        BUILTIN.map(|b| b.0).join(", ")
                    ),
                ))
            }
        };
        lf.collect().map_err(|e| self.failed(name, e))
    }

    /// A query that Polars could not run: the error, and the damaged store files that explain
    /// it when there are any ([`crate::fsck::locate_damage`]).
    fn failed(&self, name: &str, e: PolarsError) -> CloudError {
        CloudError::query(
            name,
            damage_note(&e.to_string(), &self.table_dirs, &self.root),
        )
    }

    /// Samples of every layout, with the columns every layout shares.
    fn all_samples(&self) -> Result<LazyFrame, CloudError> {
        let keep = [
            "fleet",
            "device",
            "date",
            "session",
            "t_s",
            "phase",
            "terrain",
            "transition",
            "heel_strike",
            "heel_strike_other",
        ];
        let parts: Vec<LazyFrame> = self
            .frames
            .iter()
            .filter(|(k, _)| k.starts_with("samples_"))
            .map(|(_, v)| v.clone().select(keep.map(col)))
            .collect();
        if parts.is_empty() {
            return Err(CloudError::query("samples", "the store holds no samples"));
        }
        concat(parts, UnionArgs::default()).map_err(pe("samples"))
    }

    /// `aggs` over each session partition's samples on their own (partitions in parallel, no
    /// key hashing), with the partition's `fleet`, `device`, `date` and `session` as columns;
    /// `None` when the store's folders are not indexed or no partition matches `p`.
    fn per_session(&self, p: &QueryParams, aggs: &[Expr]) -> Result<Option<LazyFrame>, CloudError> {
        let Some(parts) = self.parts() else {
            return Ok(None);
        };
        let wanted = |k: &[String; 4]| {
            [(&p.fleet, 0), (&p.device, 1), (&p.session, 3)]
                .iter()
                .all(|(f, i)| f.as_ref().is_none_or(|v| *v == k[*i]))
        };
        let mut frames = Vec::new();
        for (k, files) in parts.iter().filter(|(k, _)| wanted(k)) {
            let mut scans = Vec::with_capacity(files.len());
            for f in files {
                // The keys come from the index: no hive parsing of the file's path.
                let args = ScanArgsParquet {
                    hive_options: HiveOptions {
                        enabled: Some(false),
                        hive_start_idx: 0,
                        schema: None,
                        try_parse_dates: false,
                    },
                    ..Default::default()
                };
                scans.push(
                    LazyFrame::scan_parquet(PlRefPath::new(f.to_string_lossy().to_string()), args)
                        .map_err(pe("samples"))?,
                );
            }
            let lf = match scans.len() {
                1 => scans
                    .pop()
                    .ok_or_else(|| CloudError::query("samples", "no file"))?,
                _ => concat(scans, UnionArgs::default()).map_err(pe("samples"))?,
            };
            frames.push(lf.select(aggs).with_columns([
                lit(k[0].as_str()).alias("fleet"),
                lit(k[1].as_str()).alias("device"),
                lit(k[2].as_str()).alias("date"),
                lit(k[3].as_str()).alias("session"),
            ]));
        }
        if frames.is_empty() {
            return Ok(None);
        }
        let args = UnionArgs {
            parallel: true,
            ..Default::default()
        };
        concat(frames, args).map(Some).map_err(pe("samples"))
    }

    fn session_summary(&self, p: &QueryParams) -> Result<LazyFrame, CloudError> {
        let keys = [col("fleet"), col("device"), col("date"), col("session")];
        let samples = filtered(self.all_samples()?, p);
        let rates = self.table("sessions")?.select([
            col("fleet"),
            col("device"),
            col("session"),
            col("rate_hz"),
        ]);
        let mut aggs = vec![
            len().alias("samples"),
            (col("t_s").max() - col("t_s").min()).alias("duration_s"),
            col("heel_strike")
                .cast(DataType::UInt32)
                .sum()
                .alias("heel_strikes"),
            col("phase").is_not_null().sum().alias("labelled_samples"),
        ];
        for t in exo_schemas::Terrain::ALL {
            aggs.push(
                col("terrain")
                    .eq(lit(t.code()))
                    .cast(DataType::UInt32)
                    .sum()
                    .alias(format!("n_{}", t.code())),
            );
        }
        // Per partition when the store's folders are indexed: the same figures without hashing
        // four string keys over every sample (the slow part of a group-by on hive columns).
        let per_session = match self.per_session(p, &aggs)? {
            Some(lf) => lf,
            None => samples.clone().group_by(keys.clone()).agg(aggs),
        };
        let base = per_session.join(
            rates,
            [col("fleet"), col("device"), col("session")],
            [col("fleet"), col("device"), col("session")],
            JoinArgs::new(JoinType::Left),
        );
        let mut with_terrain = Vec::new();
        for t in exo_schemas::Terrain::ALL {
            with_terrain.push(
                (col(format!("n_{}", t.code())).cast(DataType::Float64) / col("rate_hz"))
                    .alias(format!("time_{}_s", t.code())),
            );
        }
        let base = base.with_columns(with_terrain);
        // Strides per leg from the heel-strike labels.
        let strikes = |flag: &str, leg: &str| {
            samples.clone().filter(col(flag).eq(lit(true))).select([
                col("fleet"),
                col("device"),
                col("date"),
                col("session"),
                col("t_s"),
                lit(leg).alias("leg"),
            ])
        };
        let hs = concat(
            [
                strikes("heel_strike", "left"),
                strikes("heel_strike_other", "right"),
            ],
            UnionArgs::default(),
        )
        .map_err(pe("session-summary"))?
        .sort(
            ["fleet", "device", "date", "session", "t_s", "leg"],
            SortMultipleOptions::default().with_maintain_order(true),
        );
        let by_leg = [
            col("fleet"),
            col("device"),
            col("date"),
            col("session"),
            col("leg"),
        ];
        let ovr = |e: Expr, by: &[Expr]| e.over(by).map_err(pe("session-summary"));
        let stride = (col("t_s") - ovr(col("t_s").shift(lit(1)), &by_leg)?).alias("stride_s");
        let by_session = [col("fleet"), col("device"), col("date"), col("session")];
        let step_dt = col("t_s") - ovr(col("t_s").shift(lit(1)), &by_session)?;
        let other_before = ovr(col("leg").shift(lit(1)), &by_session)?.neq(col("leg"));
        let in_range = |e: Expr| {
            e.clone()
                .gt_eq(lit(STRIDE_RANGE_S.0))
                .and(e.lt_eq(lit(STRIDE_RANGE_S.1)))
        };
        let intervals = hs
            .with_columns([
                stride,
                when(other_before)
                    .then(step_dt)
                    .otherwise(lit(NULL).cast(DataType::Float64))
                    .alias("step_s"),
            ])
            .with_columns([
                when(in_range(col("stride_s")))
                    .then(col("stride_s"))
                    .otherwise(lit(NULL).cast(DataType::Float64))
                    .alias("stride_s"),
                when(in_range(col("step_s") * lit(2.0)))
                    .then(col("step_s"))
                    .otherwise(lit(NULL).cast(DataType::Float64))
                    .alias("step_s"),
            ]);
        let leg_mean = |leg: &str, c: &str| {
            col(c)
                .filter(col("leg").eq(lit(leg)))
                .mean()
                .alias(format!("{c}_{leg}"))
        };
        let strides = intervals.clone().group_by(keys.clone()).agg([
            col("stride_s")
                .filter(col("leg").eq(lit("left")))
                .count()
                .alias("strides"),
            col("stride_s")
                .filter(col("leg").eq(lit("left")))
                .mean()
                .alias("stride_mean_s"),
            col("stride_s")
                .filter(col("leg").eq(lit("left")))
                .std(1)
                .alias("stride_sd_s"),
            leg_mean("left", "stride_s"),
            leg_mean("right", "stride_s"),
            leg_mean("left", "step_s"),
            leg_mean("right", "step_s"),
        ]);
        let asym = |l: &str, r: &str| {
            let d = col(l) - col(r);
            lit(100.0) * (d.clone() * d).sqrt() / ((col(l) + col(r)) / lit(2.0))
        };
        let out = base
            .join(
                strides,
                keys.clone(),
                keys.clone(),
                JoinArgs::new(JoinType::Left).with_coalesce(JoinCoalesce::CoalesceColumns),
            )
            .with_columns([
                (lit(120.0) / col("stride_mean_s")).alias("cadence_steps_min"),
                (lit(100.0) * col("stride_sd_s") / col("stride_mean_s")).alias("stride_cv_pct"),
                asym("stride_s_left", "stride_s_right").alias("stride_asymmetry_pct"),
                asym("step_s_left", "step_s_right").alias("step_asymmetry_pct"),
            ]);
        let mut sel = vec![
            col("fleet"),
            col("device"),
            col("date"),
            col("session"),
            col("samples"),
            col("labelled_samples"),
            col("duration_s"),
            col("strides"),
            col("cadence_steps_min"),
            col("stride_mean_s"),
            col("stride_cv_pct"),
            col("stride_asymmetry_pct"),
            col("step_asymmetry_pct"),
        ];
        for t in exo_schemas::Terrain::ALL {
            sel.push(col(format!("time_{}_s", t.code())));
        }
        Ok(out.select(sel).sort(
            ["fleet", "device", "date", "session"],
            SortMultipleOptions::default(),
        ))
    }

    fn user_trends(&self, p: &QueryParams) -> Result<LazyFrame, CloudError> {
        let s = self.session_summary(p)?;
        let walking = walking_seconds();
        Ok(s.with_columns([walking.alias("walking_s")])
            .group_by([col("fleet"), col("device"), col("date")])
            .agg([
                len().alias("sessions"),
                (col("walking_s").sum() / lit(60.0)).alias("walking_min"),
                col("strides").sum().alias("strides"),
                col("cadence_steps_min").mean().alias("cadence_steps_min"),
                col("stride_cv_pct").mean().alias("stride_cv_pct"),
                col("step_asymmetry_pct").mean().alias("step_asymmetry_pct"),
            ])
            .sort(["fleet", "device", "date"], SortMultipleOptions::default()))
    }

    /// The device estimates joined to the stored labels on walking (not standing), with the
    /// circular error `err` in cycles.
    fn labelled_estimates(&self, p: &QueryParams) -> Result<LazyFrame, CloudError> {
        let key_us = |lf: LazyFrame| {
            lf.with_column(
                (col("t_s") * lit(1e6) + lit(0.5))
                    .cast(DataType::Int64)
                    .alias("t_us"),
            )
        };
        let labels = key_us(
            self.all_samples()?
                .filter(col("phase").is_not_null())
                .select([
                    col("fleet"),
                    col("device"),
                    col("session"),
                    col("t_s"),
                    col("phase").alias("phase_true"),
                    col("terrain").alias("terrain_true"),
                    col("transition"),
                ]),
        );
        let est = key_us(filtered(self.table("estimates")?, p).select([
            col("fleet"),
            col("device"),
            col("session"),
            col("t_s"),
            col("phase"),
            col("model_version"),
            col("fallback"),
        ]));
        let k = [col("fleet"), col("device"), col("session"), col("t_us")];
        let j = est.join(labels, k.clone(), k, JoinArgs::new(JoinType::Inner));
        // Circular error in [-0.5, 0.5): w − floor(w) − 0.5 with w = d + 1.5.
        let w = col("phase").cast(DataType::Float64) - col("phase_true").cast(DataType::Float64)
            + lit(1.5);
        let err = w.clone() - w.floor_div(lit(1.0)) - lit(0.5);
        Ok(j.filter(col("terrain_true").neq(lit("ST")))
            .with_column(err.alias("err")))
    }

    fn estimator_quality(&self, p: &QueryParams) -> Result<LazyFrame, CloudError> {
        Ok(self
            .labelled_estimates(p)?
            .group_by([col("model_version"), col("terrain_true"), col("transition")])
            .agg([
                len().alias("samples"),
                (lit(100.0) * (col("err") * col("err")).mean().sqrt()).alias("phase_rmse_pct"),
                (lit(100.0) * col("fallback").cast(DataType::Float64).mean()).alias("fallback_pct"),
                col("device").n_unique().alias("devices"),
            ])
            .rename(["terrain_true"], ["terrain"], true)
            .sort(
                ["model_version", "terrain", "transition"],
                SortMultipleOptions::default(),
            ))
    }

    /// Per wearer and model version: how the version did on the walking it ran on (which no
    /// version was trained on before it ran), beside the fine-tuning round that made it.
    fn wearer_curve(&self, p: &QueryParams) -> Result<LazyFrame, CloudError> {
        let live = self
            .labelled_estimates(p)?
            .filter(col("fallback").not().and(col("model_version").gt(lit(0))))
            .group_by([col("fleet"), col("device"), col("model_version")])
            .agg([
                len().alias("samples"),
                (lit(100.0) * (col("err") * col("err")).mean().sqrt()).alias("phase_rmse_pct"),
                col("session").n_unique().alias("sessions"),
            ]);
        let k = [col("fleet"), col("device"), col("model_version")];
        let rounds_cols = [
            col("decision"),
            col("start"),
            col("heldout_before_pct"),
            col("heldout_after_pct"),
            col("heldout_base_pct"),
            col("anchor_before_pct"),
            col("anchor_after_pct"),
            col("t_ms").alias("decided_t_ms"),
        ];
        // A store written before the round's figures were columns has a models table without
        // them until its next round: the versions alone then.
        let models = self.table("models").ok().filter(|m| {
            m.clone()
                .collect_schema()
                .is_ok_and(|s| s.contains("heldout_after_pct"))
        });
        let by_device = QueryParams {
            session: None,
            ..p.clone()
        };
        let j = match models {
            Some(m) => {
                let mut sel = vec![
                    col("fleet"),
                    col("device"),
                    col("version").alias("model_version"),
                ];
                sel.extend(rounds_cols);
                live.join(
                    filtered(m, &by_device).select(sel),
                    k.clone(),
                    k,
                    JoinArgs::new(JoinType::Left),
                )
            }
            // No fine-tuning round yet: the versions the devices ran, without a round's figures.
            None => live,
        };
        Ok(j.sort(
            ["fleet", "device", "model_version"],
            SortMultipleOptions::default(),
        ))
    }

    /// The models table as the registry page shows it: one row per device and version, the
    /// newest first, without the raw details (columns a store written before them lacks are
    /// left out).
    fn model_registry(&self, p: &QueryParams) -> Result<LazyFrame, CloudError> {
        let by_device = QueryParams {
            session: None,
            ..p.clone()
        };
        let m = filtered(self.table("models")?, &by_device);
        let have = m.clone().collect_schema().map_err(pe("models"))?;
        let cols: Vec<Expr> = [
            "fleet",
            "device",
            "model_id",
            "version",
            "parent_version",
            "decision",
            "reason",
            "start",
            "heldout_before_pct",
            "heldout_after_pct",
            "heldout_base_pct",
            "anchor_before_pct",
            "anchor_after_pct",
            "strides",
            "new_strides",
            "train_seconds",
            "sha256",
            "key_id",
            "t_ms",
        ]
        .iter()
        .filter(|c| have.contains(c))
        .map(|c| col(*c))
        .collect();
        Ok(m.select(cols).sort(
            ["fleet", "device", "version"],
            SortMultipleOptions::default().with_order_descending_multi([false, false, true]),
        ))
    }

    fn fleet_overview(&self, p: &QueryParams) -> Result<LazyFrame, CloudError> {
        let sessions = filtered(self.table("sessions")?, p)
            .group_by([col("fleet"), col("device")])
            .agg([
                len().alias("sessions"),
                col("samples").sum().alias("samples"),
                (col("samples").cast(DataType::Float64) / col("rate_hz") / lit(3600.0))
                    .sum()
                    .alias("hours"),
                col("last_received_ms").max().alias("last_seen_ms"),
            ]);
        let k = [col("fleet"), col("device")];
        let out = match self.table("status") {
            Ok(st) => {
                let per_session = filtered(st, p)
                    .group_by([col("fleet"), col("device"), col("session")])
                    .agg([
                        col("deadline_misses").max().alias("deadline_misses"),
                        col("fallback_s").max().alias("fallback_s"),
                        col("tick_p99_us").max().alias("tick_p99_us"),
                    ])
                    .group_by(k.clone())
                    .agg([
                        col("deadline_misses").sum().alias("deadline_misses"),
                        col("fallback_s").sum().alias("fallback_s"),
                        col("tick_p99_us").max().alias("tick_p99_max_us"),
                    ]);
                sessions.join(
                    per_session,
                    k.clone(),
                    k,
                    JoinArgs::new(JoinType::Left).with_coalesce(JoinCoalesce::CoalesceColumns),
                )
            }
            Err(_) => sessions,
        };
        Ok(out.sort(["fleet", "device"], SortMultipleOptions::default()))
    }
}

fn walking_seconds() -> Expr {
    exo_schemas::Terrain::ALL
        .into_iter()
        .filter(|t| *t != exo_schemas::Terrain::ST)
        .map(|t| col(format!("time_{}_s", t.code())))
        .reduce(|a, b| a + b)
        .expect("terrains")
}

fn filtered(lf: LazyFrame, p: &QueryParams) -> LazyFrame {
    let mut lf = lf;
    for (c, v) in [
        ("fleet", &p.fleet),
        ("device", &p.device),
        ("session", &p.session),
    ] {
        if let Some(v) = v {
            lf = lf.filter(col(c).eq(lit(v.as_str())));
        }
    }
    lf
}

/// Output formats of query results.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Format {
    /// An aligned text table.
    Table,
    /// A JSON array of row objects.
    Json,
    /// CSV with a header row.
    Csv,
    /// A Markdown (GitHub) table, numbers to 4 significant digits.
    Markdown,
}

fn any_to_json(v: AnyValue) -> serde_json::Value {
    use serde_json::Value as J;
    match v {
        AnyValue::Null => J::Null,
        AnyValue::Boolean(b) => J::Bool(b),
        AnyValue::String(s) => J::String(s.to_string()),
        AnyValue::StringOwned(s) => J::String(s.to_string()),
        AnyValue::UInt8(x) => x.into(),
        AnyValue::UInt16(x) => x.into(),
        AnyValue::UInt32(x) => x.into(),
        AnyValue::UInt64(x) => x.into(),
        AnyValue::Int8(x) => x.into(),
        AnyValue::Int16(x) => x.into(),
        AnyValue::Int32(x) => x.into(),
        AnyValue::Int64(x) => x.into(),
        AnyValue::Float32(x) if x.is_finite() => (x as f64).into(),
        AnyValue::Float64(x) if x.is_finite() => x.into(),
        AnyValue::Float32(_) | AnyValue::Float64(_) => J::Null,
        other => J::String(other.to_string()),
    }
}

/// The rows of a frame as JSON objects.
pub fn to_json(df: &DataFrame) -> serde_json::Value {
    let cols = df.columns();
    let rows: Vec<serde_json::Value> = (0..df.height())
        .map(|i| {
            let mut m = serde_json::Map::new();
            for c in cols {
                let v = c.get(i).map(any_to_json).unwrap_or(serde_json::Value::Null);
                m.insert(c.name().to_string(), v);
            }
            serde_json::Value::Object(m)
        })
        .collect();
    serde_json::Value::Array(rows)
}

/// A frame as CSV.
pub fn to_csv(df: &DataFrame) -> String {
    let cols = df.columns();
    let esc = |s: String| {
        if s.contains([',', '"', '\n']) {
            format!("\"{}\"", s.replace('"', "\"\""))
        } else {
            s
        }
    };
    let mut out = cols
        .iter()
        .map(|c| esc(c.name().to_string()))
        .collect::<Vec<_>>()
        .join(",");
    out.push('\n');
    for i in 0..df.height() {
        let row: Vec<String> = cols
            .iter()
            .map(|c| match c.get(i) {
                Ok(AnyValue::Null) | Err(_) => String::new(),
                Ok(AnyValue::String(s)) => esc(s.to_string()),
                Ok(v) => esc(v.to_string()),
            })
            .collect();
        out += &row.join(",");
        out.push('\n');
    }
    out
}

/// A frame in `format`.
pub fn render(df: &DataFrame, format: Format) -> String {
    match format {
        Format::Table => format!("{df}"),
        Format::Json => serde_json::to_string_pretty(&to_json(df)).unwrap_or_default(),
        Format::Csv => to_csv(df),
        Format::Markdown => to_markdown(df),
    }
}

/// A frame as a Markdown table (floats to 4 significant digits, `|` escaped).
pub fn to_markdown(df: &DataFrame) -> String {
    let cols = df.columns();
    let cell = |v: AnyValue| -> String {
        let s = match v {
            AnyValue::Null => String::new(),
            AnyValue::String(s) => s.to_string(),
            AnyValue::Float64(x) => sig4(x),
            AnyValue::Float32(x) => sig4(x as f64),
            v => v.to_string(),
        };
        s.replace('|', "\\|")
    };
    let mut out = format!(
        "| {} |\n|{}\n",
        cols.iter()
            .map(|c| c.name().to_string())
            .collect::<Vec<_>>()
            .join(" | "),
        "---|".repeat(cols.len())
    );
    for i in 0..df.height() {
        let row: Vec<String> = cols
            .iter()
            .map(|c| c.get(i).map(cell).unwrap_or_default())
            .collect();
        out += &format!("| {} |\n", row.join(" | "));
    }
    out
}

fn sig4(x: f64) -> String {
    if !x.is_finite() || x == 0.0 {
        return format!("{x}");
    }
    let digits = (3 - x.abs().log10().floor() as i32).clamp(0, 12) as usize;
    format!("{x:.digits$}")
}

/// A frame as one Arrow record batch (numeric, boolean and string columns keep their types;
/// any other column becomes text).
pub fn to_record_batch(df: &DataFrame) -> Result<arrow::array::RecordBatch, CloudError> {
    use arrow::array::{
        ArrayRef, BooleanArray, Float32Array, Float64Array, Int32Array, Int64Array, StringArray,
        UInt32Array, UInt64Array,
    };
    use arrow::datatypes::{DataType as A, Field as F, Schema as S};
    let mut fields = Vec::new();
    let mut cols: Vec<ArrayRef> = Vec::new();
    for c in df.columns() {
        let s = c.as_materialized_series();
        let name = c.name().to_string();
        let q = |e: PolarsError| CloudError::query("arrow", e);
        let (dt, a): (A, ArrayRef) = match s.dtype() {
            DataType::Float64 => (
                A::Float64,
                std::sync::Arc::new(Float64Array::from_iter(s.f64().map_err(q)?.iter())),
            ),
            DataType::Float32 => (
                A::Float32,
                std::sync::Arc::new(Float32Array::from_iter(s.f32().map_err(q)?.iter())),
            ),
            DataType::UInt64 => (
                A::UInt64,
                std::sync::Arc::new(UInt64Array::from_iter(s.u64().map_err(q)?.iter())),
            ),
            DataType::UInt32 => (
                A::UInt32,
                std::sync::Arc::new(UInt32Array::from_iter(s.u32().map_err(q)?.iter())),
            ),
            DataType::Int64 => (
                A::Int64,
                std::sync::Arc::new(Int64Array::from_iter(s.i64().map_err(q)?.iter())),
            ),
            DataType::Int32 => (
                A::Int32,
                std::sync::Arc::new(Int32Array::from_iter(s.i32().map_err(q)?.iter())),
            ),
            DataType::Boolean => (
                A::Boolean,
                std::sync::Arc::new(BooleanArray::from_iter(s.bool().map_err(q)?.iter())),
            ),
            DataType::String => (
                A::Utf8,
                std::sync::Arc::new(StringArray::from_iter(s.str().map_err(q)?.iter())),
            ),
            _ => (
                A::Utf8,
                std::sync::Arc::new(StringArray::from_iter((0..s.len()).map(|i| {
                    s.get(i)
                        .ok()
                        .filter(|v| !v.is_null())
                        .map(|v| v.to_string())
                }))),
            ),
        };
        fields.push(F::new(name, dt, true));
        cols.push(a);
    }
    arrow::array::RecordBatch::try_new(std::sync::Arc::new(S::new(fields)), cols)
        .map_err(|e| CloudError::query("arrow", e))
}

/// A frame as an Arrow IPC stream.
pub fn to_arrow_ipc(df: &DataFrame) -> Result<Vec<u8>, CloudError> {
    let batch = to_record_batch(df)?;
    let mut out = Vec::new();
    {
        let mut w = arrow::ipc::writer::StreamWriter::try_new(&mut out, &batch.schema())
            .map_err(|e| CloudError::query("arrow", e))?;
        w.write(&batch).map_err(|e| CloudError::query("arrow", e))?;
        w.finish().map_err(|e| CloudError::query("arrow", e))?;
    }
    Ok(out)
}
