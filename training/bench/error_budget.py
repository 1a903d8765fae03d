"""Where a new wearer's phase error comes from: per test wearer, each terrain's share of the
squared error, its RMSE and signed mean (a wearer-specific bias), and what removing an oracle
bias per terrain, or a per-stride offset, would leave.

Reads the fold models' predictions cached by `phase_filter.py` (computed when missing), scores
each fold's test wearers against the reference labels on every walking sample, and writes
OUT/budget.json and OUT/budget.md.

    .venv/bin/python training/bench/error_budget.py --data /tmp/data/gt-hipexo-100 \\
        --runs runs/bench-shift/runs/tcn-warp-shift-w100 --folds runs/bench-shift/folds.json \\
        --out runs/filter/tcn-warp-shift
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
sys.path.insert(0, str(Path(__file__).resolve().parent))
from exo_train import data as D  # noqa: E402
from phase_filter import predict, wrap  # noqa: E402


def rms(v) -> float:
    v = np.asarray(v)
    return float(100 * np.sqrt(np.mean(v ** 2))) if v.size else float("nan")


def budget(preds: list[dict], sessions: list[D.Session]) -> dict:
    err, terr, stride_res = [], [], []
    for p, s in zip(preds, sessions):
        m = p["ok"] & p["walking"] & np.isfinite(p["label"])
        e = wrap(p["phi"] - p["label"])
        err.append(e[m])
        terr.append(s.terrain[m])
        lab = p["label"]
        ok = np.isfinite(lab)
        hs = [i for i in range(1, len(lab)) if ok[i] and ok[i - 1] and lab[i] - lab[i - 1] < -0.5]
        for a, b in zip(hs[:-1], hs[1:]):
            mm = m[a:b]
            if mm.sum() > 10:
                x = e[a:b][mm]
                stride_res.append(x - x.mean())
    e, t = np.concatenate(err), np.concatenate(terr)
    total = float(np.sum(e ** 2))
    out = {"phase_rmse_pct": rms(e), "samples": int(len(e)), "terrains": {}}
    debiased = e.copy()
    for k in np.unique(t):
        sel = t == k
        out["terrains"][D.TERRAINS[k]] = {
            "share_of_squared_error_pct": 100 * float(np.sum(e[sel] ** 2)) / total,
            "share_of_samples_pct": 100 * float(sel.mean()),
            "phase_rmse_pct": rms(e[sel]),
            "mean_error_pct": float(100 * e[sel].mean()),
        }
        debiased[sel] -= e[sel].mean()
    out["terrain_bias_removed_pct"] = rms(debiased)
    out["stride_offset_removed_pct"] = rms(np.concatenate(stride_res)) if stride_res else float("nan")
    return out


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--data", type=Path, required=True)
    p.add_argument("--runs", type=Path, required=True)
    p.add_argument("--folds", type=Path, required=True)
    p.add_argument("--out", type=Path, required=True)
    a = p.parse_args(argv)
    a.out.mkdir(parents=True, exist_ok=True)
    rows = {}
    for k, fold in enumerate(json.loads(a.folds.read_text())):
        for s in fold["test"]:
            rows[s] = budget(predict(a.data, a.runs, k, s, a.out), D.load(a.data, subjects=[s]).sessions)
    (a.out / "budget.json").write_text(json.dumps(rows, indent=1))
    terr = sorted({t for r in rows.values() for t in r["terrains"]})
    md = ["| wearer | RMSE % | " + " | ".join(f"{t} RMSE % (share of sq. error, mean error)" for t in terr)
          + " | terrain bias removed % | per-stride offset removed % |",
          "|---" * (len(terr) + 4) + "|"]
    for s, r in rows.items():
        cells = []
        for t in terr:
            x = r["terrains"].get(t)
            cells.append(f"{x['phase_rmse_pct']:.1f} ({x['share_of_squared_error_pct']:.0f} %, "
                         f"{x['mean_error_pct']:+.1f})" if x else "–")
        md.append(f"| {s} | {r['phase_rmse_pct']:.2f} | " + " | ".join(cells)
                  + f" | {r['terrain_bias_removed_pct']:.2f} | {r['stride_offset_removed_pct']:.2f} |")
    (a.out / "budget.md").write_text("\n".join(md) + "\n")
    print("\n".join(md))
    return 0


if __name__ == "__main__":
    sys.exit(main())
