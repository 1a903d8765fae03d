//! Store integrity: every Parquet file of the tables checked, damaged ones set aside.
//!
//! A file is damaged when its content is not one its checksum file accepts
//! ([`crate::store::checksum_path`]: the CRC-32 and length written with it), when its footer
//! cannot be read, when a row group does not decode (or decodes to another row count than the
//! footer says), or when its columns are not its table's. [`check_store`] reads every file of
//! `STORE/tables` once and reports; with `quarantine` it also moves each damaged file (and its
//! checksum file) to `STORE/quarantine/tables/…` with a `.why` note beside it, rebuilds the
//! tables the store derives from its own state (`sessions`, `models`, `templates`), removes the
//! temporary files a crash left behind and the checksum files of files that are gone.
//! Quarantining takes the store's writer lock, so it refuses to run beside `exo-cloud serve`;
//! the check alone reads only and can run any time.
//!
//! [`locate_damage`] is the quick form the queries use when Polars fails: which files of the
//! given table folders are damaged, so the error can name them.

use crate::store::{checksum_path, read_checksums, samples_schema, Store};
use crate::CloudError;
use parquet::arrow::arrow_reader::ParquetRecordBatchReaderBuilder;
use serde::Serialize;
use std::collections::BTreeMap;
use std::fs::File;
use std::io::Read;
use std::path::{Path, PathBuf};

/// Why a Parquet file is damaged.
#[derive(Debug, Clone, PartialEq, Eq, Serialize)]
#[serde(tag = "kind", rename_all = "snake_case")]
pub enum Damage {
    /// Its content is not one its checksum file accepts.
    Checksum {
        /// CRC-32 (hex) and length of the file as it is.
        found: String,
        /// The accepted CRC-32s and lengths.
        expected: Vec<String>,
    },
    /// The footer (the file's metadata) cannot be read: truncated or overwritten.
    Footer {
        /// The reader's error.
        reason: String,
    },
    /// A row group does not decode, or decodes to another row count than the footer's.
    Decode {
        /// The reader's error, or the two counts.
        reason: String,
    },
    /// Its columns are not the table's.
    Schema {
        /// The columns the table has, and the file's.
        reason: String,
    },
}

impl std::fmt::Display for Damage {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            Damage::Checksum { found, expected } => write!(
                f,
                "checksum mismatch: the file is {found}, its checksum file accepts {}",
                expected.join(", ")
            ),
            Damage::Footer { reason } => write!(f, "unreadable footer: {reason}"),
            Damage::Decode { reason } => write!(f, "undecodable data: {reason}"),
            Damage::Schema { reason } => write!(f, "wrong columns: {reason}"),
        }
    }
}

/// One damaged file.
#[derive(Debug, Clone, Serialize)]
pub struct Damaged {
    /// The file, relative to the store's `tables` folder.
    pub file: PathBuf,
    /// Its table.
    pub table: String,
    /// The session partition it belongs to (`fleet/device/date/session`), for the
    /// partitioned tables.
    pub partition: Option<String>,
    /// Rows the footer says it holds, when the footer is readable.
    pub rows: Option<u64>,
    /// What is wrong.
    pub damage: Damage,
}

/// What [`check_store`] found and did.
#[derive(Debug, Clone, Default, Serialize)]
pub struct FsckReport {
    /// Parquet files read.
    pub files: u64,
    /// Their bytes.
    pub bytes: u64,
    /// Rows in the intact files.
    pub rows: u64,
    /// Files checked against a checksum file.
    pub verified: u64,
    /// Files without one (written before checksums were kept): footer, data and columns
    /// checked only.
    pub unverified: u64,
    /// Damaged files.
    pub damaged: Vec<Damaged>,
    /// Temporary files of an interrupted write (relative to `tables`).
    pub stale_temporaries: Vec<PathBuf>,
    /// Checksum files whose Parquet file is gone (relative to `tables`).
    pub orphan_checksums: Vec<PathBuf>,
    /// Files moved to `quarantine/tables` (relative to the store).
    pub quarantined: Vec<PathBuf>,
    /// Tables rebuilt from the store's state.
    pub rebuilt: Vec<String>,
    /// Temporary and orphan checksum files removed.
    pub removed: u64,
}

impl FsckReport {
    /// Damage left in the tables after this run (none once quarantined).
    pub fn damage_left(&self) -> usize {
        self.damaged.len() - self.quarantined.len().min(self.damaged.len())
    }
}

/// CRC-32 and length of a file's bytes.
fn crc_of(path: &Path) -> Result<(u32, u64), CloudError> {
    let mut f = File::open(path).map_err(CloudError::io(path))?;
    let mut h = crc32fast::Hasher::new();
    let mut buf = vec![0u8; 1 << 16];
    let mut n = 0u64;
    loop {
        let k = f.read(&mut buf).map_err(CloudError::io(path))?;
        if k == 0 {
            break;
        }
        h.update(&buf[..k]);
        n += k as u64;
    }
    Ok((h.finalize(), n))
}

/// The footer's row count and column names of a Parquet file, and (with `decode`) every row
/// group read through; the damage otherwise.
fn read_part(path: &Path, decode: bool) -> Result<Result<(u64, Vec<String>), Damage>, CloudError> {
    let f = File::open(path).map_err(CloudError::io(path))?;
    let b = match ParquetRecordBatchReaderBuilder::try_new(f) {
        Ok(b) => b,
        Err(e) => {
            return Ok(Err(Damage::Footer {
                reason: e.to_string(),
            }))
        }
    };
    let rows = b.metadata().file_metadata().num_rows().max(0) as u64;
    let names: Vec<String> = b
        .schema()
        .fields()
        .iter()
        .map(|f| f.name().clone())
        .collect();
    if !decode {
        return Ok(Ok((rows, names)));
    }
    let reader = match b.build() {
        Ok(r) => r,
        Err(e) => {
            return Ok(Err(Damage::Decode {
                reason: e.to_string(),
            }))
        }
    };
    let mut got = 0u64;
    for batch in reader {
        match batch {
            Ok(b) => got += b.num_rows() as u64,
            Err(e) => {
                return Ok(Err(Damage::Decode {
                    reason: e.to_string(),
                }))
            }
        }
    }
    if got != rows {
        return Ok(Err(Damage::Decode {
            reason: format!("{got} rows decoded, the footer says {rows}"),
        }));
    }
    Ok(Ok((rows, names)))
}

/// An intact Parquet file.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Intact {
    /// Its rows.
    pub rows: u64,
    /// Its columns.
    pub columns: Vec<String>,
    /// Whether a checksum file vouched for its bytes.
    pub verified: bool,
}

/// Checks one Parquet file: checksum (when it has a checksum file), footer, every row group.
/// `Ok(Err(damage))` when damaged; `Err` only when the file cannot be read at all.
pub fn check_part(path: &Path) -> Result<Result<Intact, Damage>, CloudError> {
    let sums = read_checksums(path);
    let verified = !sums.is_empty();
    if verified {
        let (crc, len) = crc_of(path)?;
        if !sums.contains(&(crc, len)) {
            return Ok(Err(Damage::Checksum {
                found: format!("{crc:08x} ({len} bytes)"),
                expected: sums
                    .iter()
                    .map(|(c, n)| format!("{c:08x} ({n} bytes)"))
                    .collect(),
            }));
        }
    }
    Ok(read_part(path, true)?.map(|(rows, columns)| Intact {
        rows,
        columns,
        verified,
    }))
}

/// Every file under `dir`, recursively, sorted.
fn walk(dir: &Path, out: &mut Vec<PathBuf>) {
    let Ok(rd) = std::fs::read_dir(dir) else {
        return;
    };
    let mut entries: Vec<PathBuf> = rd.flatten().map(|e| e.path()).collect();
    entries.sort();
    for p in entries {
        if p.is_dir() {
            walk(&p, out);
        } else {
            out.push(p);
        }
    }
}

fn is_part(p: &Path) -> bool {
    let name = p
        .file_name()
        .map(|n| n.to_string_lossy())
        .unwrap_or_default();
    !name.starts_with('.') && name.ends_with(".parquet")
}

/// The table (first folder under `tables`) and session partition of a file.
fn table_and_partition(rel: &Path) -> (String, Option<String>) {
    let parts: Vec<String> = rel
        .components()
        .map(|c| c.as_os_str().to_string_lossy().to_string())
        .collect();
    let table = parts.first().cloned().unwrap_or_default();
    let keys: Vec<&str> = parts
        .iter()
        .skip(1)
        .filter_map(|p| {
            ["fleet=", "device=", "date=", "session="]
                .iter()
                .find_map(|k| p.strip_prefix(k))
        })
        .collect();
    let partition = (keys.len() == 4).then(|| keys.join("/"));
    (table, partition)
}

/// Checks every Parquet file of the store's tables; with `quarantine`, also repairs (module
/// docs). `progress` is called with (files done, files in all).
#[tracing::instrument(skip(store, progress))]
pub fn check_store(
    store: &Store,
    quarantine: bool,
    progress: impl Fn(u64, u64),
) -> Result<FsckReport, CloudError> {
    // Repairs hold the writer lock for the whole run, and finish an interrupted relabelling
    // first (its staged file is not a stale one).
    let _lock = if quarantine {
        let l = store.lock()?;
        crate::labels::relabel::finish_replacement(store)?;
        Some(l)
    } else {
        None
    };
    let replacing = store.root().join("state").join("replace.json").exists();
    let tables = store.tables_dir();
    let mut files = Vec::new();
    walk(&tables, &mut files);
    let rel = |p: &Path| p.strip_prefix(&tables).unwrap_or(p).to_path_buf();
    let mut report = FsckReport::default();
    let parts: Vec<&PathBuf> = files.iter().filter(|p| is_part(p)).collect();
    // The columns each table's intact files have: samples tables against their layout's
    // schema, the others against the columns most of their files have.
    let mut columns: BTreeMap<String, BTreeMap<Vec<String>, u64>> = BTreeMap::new();
    let mut intact: Vec<(PathBuf, String, Vec<String>, u64)> = Vec::new();
    let total = parts.len() as u64;
    for (i, p) in parts.iter().enumerate() {
        let r = rel(p);
        let (table, partition) = table_and_partition(&r);
        report.files += 1;
        report.bytes += std::fs::metadata(p).map(|m| m.len()).unwrap_or(0);
        match check_part(p)? {
            Ok(Intact {
                rows,
                columns: names,
                verified,
            }) => {
                if verified {
                    report.verified += 1;
                } else {
                    report.unverified += 1;
                }
                *columns
                    .entry(table.clone())
                    .or_default()
                    .entry(names.clone())
                    .or_default() += 1;
                intact.push((r, table, names, rows));
            }
            Err(damage) => {
                let rows = read_part(p, false)?.ok().map(|(n, _)| n);
                tracing::warn!(file = %p.display(), %damage, "damaged Parquet file");
                report.damaged.push(Damaged {
                    file: r,
                    table,
                    partition,
                    rows,
                    damage,
                });
            }
        }
        progress(i as u64 + 1, total);
    }
    for (r, table, names, rows) in intact {
        let want: Option<Vec<String>> = match table.strip_prefix("samples_") {
            Some(layout) => samples_schema(layout)
                .ok()
                .map(|s| s.fields().iter().map(|f| f.name().clone()).collect()),
            None => columns
                .get(&table)
                .and_then(|m| m.iter().max_by_key(|(_, n)| **n).map(|(c, _)| c.clone())),
        };
        match want {
            Some(w) if w != names => {
                let missing: Vec<&String> = w.iter().filter(|c| !names.contains(c)).collect();
                let extra: Vec<&String> = names.iter().filter(|c| !w.contains(c)).collect();
                let (_, partition) = table_and_partition(&r);
                report.damaged.push(Damaged {
                    file: r,
                    table,
                    partition,
                    rows: Some(rows),
                    damage: Damage::Schema {
                        reason: if missing.is_empty() && extra.is_empty() {
                            "the table's columns in another order".to_string()
                        } else {
                            format!("missing {missing:?}; not of the table {extra:?}")
                        },
                    },
                });
            }
            _ => report.rows += rows,
        }
    }
    for p in &files {
        let name = p
            .file_name()
            .map(|n| n.to_string_lossy().to_string())
            .unwrap_or_default();
        if !name.starts_with('.') {
            continue;
        }
        if name.ends_with(".tmp") || (name.ends_with(".staged") && !replacing) {
            report.stale_temporaries.push(rel(p));
        } else if let Some(stem) = name
            .strip_prefix('.')
            .and_then(|n| n.strip_suffix(".crc32"))
        {
            let part = p.with_file_name(format!("{stem}.parquet"));
            let staged = p.with_file_name(format!(".{stem}.staged"));
            if !part.exists() && !staged.exists() {
                report.orphan_checksums.push(rel(p));
            }
        }
    }
    if quarantine {
        repair(store, &mut report)?;
    }
    Ok(report)
}

fn repair(store: &Store, report: &mut FsckReport) -> Result<(), CloudError> {
    let tables = store.tables_dir();
    let qdir = store.quarantine_dir().join("tables");
    let mut rebuild = std::collections::BTreeSet::new();
    for d in &report.damaged {
        let from = tables.join(&d.file);
        let to = qdir.join(&d.file);
        let dir = to.parent().expect("a file");
        std::fs::create_dir_all(dir).map_err(CloudError::io(dir))?;
        std::fs::rename(&from, &to).map_err(CloudError::io(&to))?;
        let sum = checksum_path(&from);
        if sum.exists() {
            let sto = checksum_path(&to);
            std::fs::rename(&sum, &sto).map_err(CloudError::io(&sto))?;
        }
        let why = to.with_extension("why");
        let note = serde_json::to_vec_pretty(d).map_err(|e| CloudError::format(&why, e))?;
        crate::store::write_atomic(&why, &note)?;
        crate::wal::sync_dir(from.parent().expect("a file"))?;
        report
            .quarantined
            .push(Path::new("quarantine/tables").join(&d.file));
        if matches!(d.table.as_str(), "sessions" | "models" | "templates") {
            rebuild.insert(d.table.clone());
        }
    }
    for t in rebuild {
        let reg = crate::rollout::Registry::of(store);
        match t.as_str() {
            "sessions" => store.write_sessions_table(&store.load_state()?.sessions)?,
            "models" => reg.write_models_table()?,
            _ => reg.write_templates_table()?,
        }
        report.rebuilt.push(t);
    }
    for f in report
        .stale_temporaries
        .iter()
        .chain(&report.orphan_checksums)
    {
        let p = tables.join(f);
        std::fs::remove_file(&p).map_err(CloudError::io(&p))?;
        report.removed += 1;
    }
    Ok(())
}

/// The damaged Parquet files under the table folders `dirs`, with why: footers first (cheap),
/// and when every footer reads, every row group. What a failed query names.
pub fn locate_damage(dirs: &[PathBuf]) -> Vec<(PathBuf, Damage)> {
    let mut files = Vec::new();
    for d in dirs {
        walk(d, &mut files);
    }
    files.retain(|p| is_part(p));
    let footer: Vec<(PathBuf, Damage)> = files
        .iter()
        .filter_map(|p| match read_part(p, false) {
            Ok(Err(d)) => Some((p.clone(), d)),
            _ => None,
        })
        .collect();
    if !footer.is_empty() {
        return footer;
    }
    files
        .iter()
        .filter_map(|p| match check_part(p) {
            Ok(Err(d)) => Some((p.clone(), d)),
            _ => None,
        })
        .collect()
}
