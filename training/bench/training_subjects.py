"""Held-out error against the number of training subjects: the same benchmark run with
different fold counts (`exo-train benchmark --folds N`: with 8 subjects, 2 folds train on 3,
4 folds on 5, 8 folds on 6), every subject tested once in each.

    .venv/bin/python training/bench/training_subjects.py runs/bench-real-f2 docs/benchmark-hipexo10 \
        runs/bench-real-f8 --methods tcn tbe-oracle --out docs/benchmark-hipexo10/training_subjects

Folders of the same size (e.g. `--seed 1`: other folds and initialisations) are averaged per
subject. Writes OUT.json (per method and training-set size: per-subject phase RMSE, mean ± std
over subjects, and the paired difference against the largest size) and OUT.png; prints the table.
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from exo_train.bench_report import paired_t  # noqa: E402
from exo_train.methods import LABELS  # noqa: E402


def load(folder: Path, methods: list[str], window: int) -> tuple[int, dict[str, dict[str, float]]]:
    """(training subjects per fold, {method: {subject: phase RMSE %}}) of one benchmark folder."""
    folds = json.loads((folder / "folds.json").read_text())
    sizes = {len(f["train"]) for f in folds}
    if len(sizes) != 1:
        raise SystemExit(f"{folder}: folds of different training-set sizes {sorted(sizes)}")
    res = json.loads((folder / "summary.json").read_text())["results"]
    out = {}
    for m in methods:
        by_s = res.get(m, {}).get(str(window))
        if by_s:
            out[m] = {s: float(v["phase_rmse_pct"]) for s, v in sorted(by_s.items())}
    return sizes.pop(), out


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("folders", nargs="+", type=Path, help="benchmark folders (results of one fold count each)")
    p.add_argument("--methods", nargs="+", default=["tcn", "tbe-oracle"])
    p.add_argument("--window", type=int, default=100)
    p.add_argument("--bar", type=float, help="draw this phase-RMSE bar (%%) on the figure")
    p.add_argument("--out", type=Path, required=True, help="output stem: OUT.json and OUT.png")
    a = p.parse_args()

    # Folders of the same training-set size (other seeds: other folds and initialisations) are
    # averaged per subject.
    by_n: dict[int, list[tuple[Path, dict]]] = {}
    for f in a.folders:
        n, by = load(f, a.methods, a.window)
        by_n.setdefault(n, []).append((f, by))
    table = {}
    for m in a.methods:
        pts = []
        for n in sorted(by_n):
            runs = [(f, by[m]) for f, by in by_n[n] if m in by]
            if runs:
                subj = sorted(set.intersection(*(set(r) for _, r in runs)))
                pts.append((n, {s: float(np.mean([r[s] for _, r in runs])) for s in subj}, [str(f) for f, _ in runs]))
        if not pts:
            continue
        ref_n, ref, _ = pts[-1]
        rows = []
        for n, by, folders in pts:
            common = sorted(set(by) & set(ref))
            x = np.array([by[s] for s in common])
            y = np.array([ref[s] for s in common])
            t, pv = paired_t(x, y) if n != ref_n else (float("nan"), float("nan"))
            t, pv = (None, None) if not np.isfinite(t) else (t, pv)
            v = np.array(list(by.values()))
            rows.append({"train_subjects": n, "folders": folders, "by_subject": by, "mean": float(v.mean()),
                         "std": float(v.std(ddof=1)) if len(v) > 1 else 0.0,
                         f"minus_{ref_n}_mean": float((x - y).mean()), "t": t, "p": pv})
            vs = "" if n == ref_n else f"  ({(x - y).mean():+.2f} against {ref_n}" + (
                "" if t is None else f"; t = {t:.2f}, p = {pv:.3f}") + ")"
            print(f"{m:12s} {n} training subjects ({len(folders)} run(s)): {v.mean():.2f} ± {rows[-1]['std']:.2f} %{vs}")
        table[m] = rows
    a.out.parent.mkdir(parents=True, exist_ok=True)
    Path(f"{a.out}.json").write_text(json.dumps({"window": a.window, "methods": table}, indent=1))

    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(5.5, 3.8))
    for i, (m, rows) in enumerate(table.items()):
        dx = 0.08 * (i - (len(table) - 1) / 2)  # side by side, not on top of each other
        n = np.array([r["train_subjects"] for r in rows]) + dx
        eb = ax.errorbar(n, [r["mean"] for r in rows], yerr=[r["std"] for r in rows], marker="o", capsize=3,
                         label=LABELS.get(m, m))
        for x, r in zip(n, rows):
            ax.scatter([x] * len(r["by_subject"]), list(r["by_subject"].values()), s=8, alpha=0.35,
                       color=eb.lines[0].get_color())
    if a.bar is not None:
        ax.axhline(a.bar, color="k", ls="--", lw=1, label=f"bar {a.bar:g} %")
    ax.set_xticks(sorted(by_n))
    ax.set_xlabel("training subjects per fold")
    ax.set_ylabel("phase RMSE, % of the gait cycle")
    ax.set_title(f"held-out subjects, look-back {a.window}: mean ± std over subjects")
    ax.grid(alpha=0.3)
    ax.legend()
    fig.tight_layout()
    fig.savefig(f"{a.out}.png", dpi=120)
    print(f"wrote {a.out}.json, {a.out}.png")


if __name__ == "__main__":
    main()
