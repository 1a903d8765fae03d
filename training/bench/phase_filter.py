"""A causal phase tracker over the model's output, chosen on validation wearers, scored on new ones.

The model estimates (φ, φ') at every sample independently of its previous estimates. A tracker
with state (φ, ω) (cycles, cycles per sample) predicts φ + ω at the next sample and corrects
towards the model by fixed gains (an α-β filter on the circle, with the model's φ' as a second
measurement of ω):

    ν = wrap(φ_model − (φ + ω));  φ ← φ + ω + α ν;  ω ← ω + β ν + γ (φ'_model − ω)

and restarts from the model when |ν| exceeds a gate (a stop, a terrain change, a stumble). It
costs a handful of flops per tick on the edge.

For each fold of a benchmark the fold's model predicts every sample of its validation and test
wearers (never one it trained on). The gains are chosen on the fold's validation wearers only,
then the test wearers are scored once, base and tracked, on every walking sample from the first
full window on.

    .venv/bin/python training/bench/phase_filter.py --data /tmp/data/gt-hipexo-100 \\
        --runs runs/bench-shift/runs/tcn-warp-shift-w100 --folds runs/bench-shift/folds.json \\
        --out runs/filter/tcn-warp-shift

Resumable: the predictions are cached per subject in OUT/pred-fold<k>-<subject>.npz.
"""
from __future__ import annotations

import argparse
import itertools
import json
import sys
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from exo_train import data as D  # noqa: E402
from exo_train.train import evaluate_model, load_checkpoint, model_from_checkpoint  # noqa: E402

ALPHA = [0.02, 0.05, 0.1, 0.2, 0.35, 0.5, 1.0]
BETA = [0.0, 0.0003, 0.001, 0.003, 0.01]
GAMMA = [0.0, 0.01, 0.03, 0.1, 0.3]
GATE = [0.08, 0.15, 0.3]


def wrap(x):
    return (x + 0.5) % 1.0 - 0.5


def predict(data: Path, runs: Path, k: int, subject: str, out: Path) -> list[dict]:
    """The fold's model over every session of `subject`: φ, φ' (cycles/sample), valid, labels."""
    cache = out / f"pred-fold{k}-{subject}.npz"
    sessions = D.load(data, subjects=[subject]).sessions
    if not cache.exists():
        ck = load_checkpoint(runs / f"fold{k}" / "ckpt" / "best.pt")
        model = model_from_checkpoint(ck)
        arrs = {}
        for x in sessions:
            w = D.windows(D.Dataset(ck["layout"], float(ck["rate_hz"]), [x]), ck["window"], 1,
                          labelled_only=False)
            _, g, _ = evaluate_model(model, w)
            phi = np.zeros(len(x))
            rate = np.zeros(len(x))
            ok = np.zeros(len(x), bool)
            phi[w.ends] = (np.arctan2(g[:, 1], g[:, 0]) / (2 * np.pi)) % 1.0
            rate[w.ends] = g[:, 2] / 100.0
            ok[w.ends] = True
            arrs[f"{x.session}/phi"], arrs[f"{x.session}/rate"], arrs[f"{x.session}/ok"] = phi, rate, ok
        np.savez(cache, **arrs)
    z = np.load(cache)
    return [dict(phi=z[f"{x.session}/phi"], rate=z[f"{x.session}/rate"], ok=z[f"{x.session}/ok"],
                 label=x.phase.astype(np.float64), walking=x.walking) for x in sessions]


def track(phi, rate, ok, params: np.ndarray) -> np.ndarray:
    """Runs P trackers at once (params [P, 4] = α, β, γ, gate) over one session; [P, N]."""
    a, b, c, gate = (params[:, j] for j in range(4))
    n = len(phi)
    out = np.full((len(params), n), np.nan)
    p = np.zeros(len(params))
    w = np.zeros(len(params))
    started = False
    for i in range(n):
        if not ok[i]:
            started = False
            continue
        z, r = phi[i], rate[i]
        if not started:
            p[:], w[:] = z, r
            started = True
        else:
            pred = p + w
            nu = wrap(z - pred)
            far = np.abs(nu) > gate
            p = np.where(far, z, pred + a * nu) % 1.0
            w = np.where(far, r, w + b * nu + c * (r - w))
        out[:, i] = p
    return out


def errors(sessions: list[dict], params: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Squared errors summed per config, and the base's, over walking samples: ([P], scalar, n)."""
    se = np.zeros(len(params))
    base = 0.0
    n = 0
    for s in sessions:
        m = s["ok"] & s["walking"] & np.isfinite(s["label"])
        if not m.any():
            continue
        tr = track(s["phi"], s["rate"], s["ok"], params)
        se += np.sum(wrap(tr[:, m] - s["label"][m]) ** 2, axis=1)
        base += float(np.sum(wrap(s["phi"][m] - s["label"][m]) ** 2))
        n += int(m.sum())
    return se, base, n


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--data", type=Path, required=True)
    p.add_argument("--runs", type=Path, required=True, help="a benchmark method's run folder (fold0, …)")
    p.add_argument("--folds", type=Path, required=True)
    p.add_argument("--out", type=Path, required=True)
    a = p.parse_args(argv)
    torch.set_num_threads(1)
    a.out.mkdir(parents=True, exist_ok=True)
    folds = json.loads(a.folds.read_text())
    grid = np.array(list(itertools.product(ALPHA, BETA, GAMMA, GATE)), np.float64)
    rows = []
    for k, fold in enumerate(folds):
        val = [predict(a.data, a.runs, k, s, a.out) for s in fold["val"]]
        se, base, n = (np.zeros(len(grid)), 0.0, 0)
        for v in val:
            s_, b_, n_ = errors(v, grid)
            se, base, n = se + s_, base + b_, n + n_
        best = int(np.argmin(se))
        choice = dict(zip(["alpha", "beta", "gamma", "gate"], grid[best].tolist()))
        val_base, val_best = 100 * np.sqrt(base / n), 100 * np.sqrt(se[best] / n)
        print(f"fold {k}: val {fold['val']} {val_base:.2f} → {val_best:.2f} % with {choice}", flush=True)
        for s in fold["test"]:
            t = predict(a.data, a.runs, k, s, a.out)
            s_, b_, n_ = errors(t, grid[best:best + 1])
            row = dict(fold=k, subject=s, base_pct=float(100 * np.sqrt(b_ / n_)),
                       tracked_pct=float(100 * np.sqrt(s_[0] / n_)), samples=n_, choice=choice,
                       val_base_pct=float(val_base), val_tracked_pct=float(val_best))
            rows.append(row)
            print(f"  {s}: {row['base_pct']:.2f} → {row['tracked_pct']:.2f} % "
                  f"({100 * (row['tracked_pct'] / row['base_pct'] - 1):+.1f} %)", flush=True)
    rel = np.array([100 * (r["tracked_pct"] / r["base_pct"] - 1) for r in rows])
    summary = dict(rows=rows, relative_mean_pct=float(rel.mean()), worst_pct=float(rel.max()),
                   base_mean_pct=float(np.mean([r["base_pct"] for r in rows])),
                   tracked_mean_pct=float(np.mean([r["tracked_pct"] for r in rows])))
    (a.out / "summary.json").write_text(json.dumps(summary, indent=1))
    print(f"mean {summary['base_mean_pct']:.2f} → {summary['tracked_mean_pct']:.2f} %, "
          f"relative {rel.mean():+.1f} %, worst {rel.max():+.1f} %")
    return 0


if __name__ == "__main__":
    sys.exit(main())
