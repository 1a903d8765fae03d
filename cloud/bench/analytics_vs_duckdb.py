"""The cloud's built-in queries (Polars, `exo-cloud query`) against DuckDB on the same Parquet
files, in the same run: wall time per query (median of --runs), and the results compared.

    .venv/bin/python cloud/bench/analytics_vs_duckdb.py --store STORE --exo-cloud target/debug/exo-cloud

Both sides are timed as wall time per query (exo-cloud as a process, so its start is
included) and exo-cloud also by its own `--timing` figure (opening the store + the query, the
same span DuckDB's in-process query covers). Prints a JSON object; the DuckDB side runs the same definitions in SQL (strides 0.4–3.0 s,
cadence = 120 / mean stride, asymmetry = |L − R| / mean(L, R)).
"""
from __future__ import annotations

import argparse
import io
import json
import statistics
import subprocess
import time
from pathlib import Path

import duckdb
import polars as pl

TERRAINS = ["LW", "SA", "SD", "SLA", "SLD", "ST"]


def summary_sql(samples: str, sessions: str) -> str:
    n_terrain = ", ".join(f"sum(CASE WHEN terrain = '{t}' THEN 1 ELSE 0 END) AS n_{t}" for t in TERRAINS)
    time_terrain = ", ".join(f"b.n_{t} / r.rate_hz AS time_{t}_s" for t in TERRAINS)
    keys = "fleet, device, date, session"
    return f"""
WITH s AS (SELECT * FROM read_parquet('{samples}', hive_partitioning = true, hive_types_autocast = false)),
base AS (SELECT {keys}, count(*) AS samples, count(phase) AS labelled_samples,
                max(t_s) - min(t_s) AS duration_s, {n_terrain} FROM s GROUP BY {keys}),
hs AS (SELECT {keys}, t_s, 'left' AS leg FROM s WHERE heel_strike
       UNION ALL SELECT {keys}, t_s, 'right' AS leg FROM s WHERE heel_strike_other),
iv AS (SELECT *, t_s - lag(t_s) OVER (PARTITION BY {keys}, leg ORDER BY t_s, leg) AS stride_s,
              CASE WHEN lag(leg) OVER w <> leg THEN t_s - lag(t_s) OVER w END AS step_s
       FROM hs WINDOW w AS (PARTITION BY {keys} ORDER BY t_s, leg)),
iv2 AS (SELECT *, CASE WHEN stride_s BETWEEN 0.4 AND 3.0 THEN stride_s END AS st,
               CASE WHEN step_s * 2 BETWEEN 0.4 AND 3.0 THEN step_s END AS sp FROM iv),
agg AS (SELECT {keys},
          count(st) FILTER (WHERE leg = 'left') AS strides,
          avg(st) FILTER (WHERE leg = 'left') AS stride_mean_s,
          stddev_samp(st) FILTER (WHERE leg = 'left') AS stride_sd_s,
          avg(st) FILTER (WHERE leg = 'left') AS sl, avg(st) FILTER (WHERE leg = 'right') AS sr,
          avg(sp) FILTER (WHERE leg = 'left') AS pl, avg(sp) FILTER (WHERE leg = 'right') AS pr
        FROM iv2 GROUP BY {keys}),
r AS (SELECT fleet, device, session, rate_hz FROM read_parquet('{sessions}'))
SELECT b.fleet, b.device, b.date, b.session, b.samples, b.labelled_samples, b.duration_s, a.strides,
       120.0 / a.stride_mean_s AS cadence_steps_min, a.stride_mean_s,
       100.0 * a.stride_sd_s / a.stride_mean_s AS stride_cv_pct,
       100.0 * abs(a.sl - a.sr) / ((a.sl + a.sr) / 2) AS stride_asymmetry_pct,
       100.0 * abs(a.pl - a.pr) / ((a.pl + a.pr) / 2) AS step_asymmetry_pct, {time_terrain}
FROM base b LEFT JOIN agg a USING ({keys}) LEFT JOIN r USING (fleet, device, session)
ORDER BY b.fleet, b.device, b.date, b.session
"""


def trends_sql(summary: str) -> str:
    walking = " + ".join(f"time_{t}_s" for t in TERRAINS if t != "ST")
    return f"""
WITH s AS ({summary})
SELECT fleet, device, date, count(*) AS sessions, sum({walking}) / 60 AS walking_min, sum(strides) AS strides,
       avg(cadence_steps_min) AS cadence_steps_min, avg(stride_cv_pct) AS stride_cv_pct,
       avg(step_asymmetry_pct) AS step_asymmetry_pct
FROM s GROUP BY fleet, device, date ORDER BY fleet, device, date
"""


def overview_sql(sessions: str) -> str:
    return f"""
SELECT fleet, device, count(*) AS sessions, sum(samples) AS samples, sum(samples / rate_hz / 3600) AS hours,
       max(last_received_ms) AS last_seen_ms
FROM read_parquet('{sessions}') GROUP BY fleet, device ORDER BY fleet, device
"""


def timed(f, runs):
    ts, out = [], None
    for _ in range(runs):
        t0 = time.perf_counter()
        out = f()
        ts.append(time.perf_counter() - t0)
    return statistics.median(ts), ts, out


def compare(a: pl.DataFrame, b: pl.DataFrame) -> dict:
    """Rows, and the largest relative difference over the numeric columns both have."""
    common = [c for c in a.columns if c in b.columns and a[c].dtype.is_numeric()]
    worst = 0.0
    if a.height == b.height:
        for c in common:
            x, y = a[c].cast(pl.Float64).fill_null(float("nan")), b[c].cast(pl.Float64).fill_null(float("nan"))
            d = ((x - y).abs() / (y.abs() + 1e-9)).fill_nan(0.0).max()
            worst = max(worst, float(d or 0.0))
    return {"rows": [a.height, b.height], "columns_compared": len(common), "max_rel_diff": worst}


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--store", required=True, type=Path)
    ap.add_argument("--exo-cloud", default="target/debug/exo-cloud")
    ap.add_argument("--layout", default="hipexo10")
    ap.add_argument("--runs", type=int, default=3)
    a = ap.parse_args()
    samples = f"{a.store}/tables/samples_{a.layout}/**/*.parquet"
    sessions = f"{a.store}/tables/sessions/sessions.parquet"
    con = duckdb.connect()
    hours = con.sql(f"SELECT sum(samples / rate_hz) / 3600 FROM read_parquet('{sessions}')").fetchall()[0][0]
    files = list(Path(a.store, "tables", f"samples_{a.layout}").rglob("*.parquet"))
    result = {"device_hours": hours, "parquet_files": len(files),
              "parquet_bytes": sum(f.stat().st_size for f in files), "runs": a.runs, "queries": {}}
    sqls = {"session-summary": summary_sql(samples, sessions),
            "user-trends": trends_sql(summary_sql(samples, sessions)),
            "fleet-overview": overview_sql(sessions)}
    for name, sql in sqls.items():
        inside = []  # exo-cloud's own figure: opening the store + the query, no process start

        def ours():
            p = subprocess.run([a.exo_cloud, "query", name, "--data", str(a.store), "--format", "csv", "--timing"],
                               check=True, capture_output=True)
            line = [x for x in p.stderr.decode().splitlines() if x.startswith("query_s ")][-1]
            inside.append(float(line.split()[1]))
            return p.stdout

        t_ours, all_ours, out = timed(ours, a.runs)
        t_duck, all_duck, dd = timed(lambda: pl.from_arrow(con.sql(sql).to_arrow_table()), a.runs)
        po = pl.read_csv(io.BytesIO(out.strip()), infer_schema_length=10000)
        t_in = statistics.median(inside)
        result["queries"][name] = {"exo_cloud_polars_s": t_ours, "duckdb_s": t_duck,
                                   "ratio_polars_over_duckdb": t_ours / t_duck,
                                   "exo_cloud_in_process_s": t_in,
                                   "ratio_in_process_over_duckdb": t_in / t_duck,
                                   "runs_s": {"exo_cloud": all_ours, "exo_cloud_in_process": inside,
                                              "duckdb": all_duck},
                                   "agreement": compare(po, dd)}
        print(name, json.dumps(result["queries"][name]), flush=True)
    print(json.dumps(result, indent=2))


if __name__ == "__main__":
    main()
