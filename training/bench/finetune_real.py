"""Per-wearer fine-tuning on real wearers the base model has never seen.

For each fold of a benchmark run and each of its test subjects: the fold's model (trained on
other subjects only) is fine-tuned on part of the subject's recordings — `--split sessions`
(default): every fourth recording (by name) held out whole, the others to train on; `--split
tail`: the first 75 % of every recording, the last 25 % held out — as the cloud does
(`api.fine_tune`: wall-clock budget, L2-SP, best-on-inner-validation selection), once with the
reference labels and once with the cloud's retrospective labels (`exo-cloud labels
write`, the labeller calibrated on the fold's training subjects only). Both, and the base model,
are scored against the reference labels on the held-out part. (The recordings are circuits that
end on level ground and ramps: their last quarters have almost no stairs, so `tail` is the easier
test.)

    .venv/bin/python training/bench/finetune_real.py --data /tmp/data/gt-hipexo-100 \\
        --runs runs/bench-real/runs/tctst-vpos-w100 --folds docs/benchmark-hipexo10/folds.json \\
        --seconds 120 --out runs/ft-real/tctst-vpos-sessions

With several `--runs`, each fold's models are combined into one ensemble first (the shipped
`models/hipexo10` is such an ensemble) and fine-tuned as one model.

Resumable: one JSON per subject in OUT; the relabelled folders and calibrations are kept in
OUT/labels. Prints a Markdown table (and writes OUT/summary.json).
"""
import argparse
import io
import json
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from exo_train import data as D  # noqa: E402
from exo_train.api import _split_recent, fine_tune, table_of  # noqa: E402
from exo_train.train import ensemble_checkpoint, evaluate_model, load_checkpoint, model_from_checkpoint  # noqa: E402

ROOT = Path(__file__).resolve().parents[2]


def retrospective(data: Path, fold: dict, k: int, out: Path, exo_cloud: Path, role: str = "test") -> Path:
    """The fold's `role` subjects ("test" or "val") relabelled by the labeller calibrated on its
    training subjects."""
    cal, lab = out / f"cal-fold{k}.json", out / (f"fold{k}" if role == "test" else f"fold{k}-{role}")
    out.mkdir(parents=True, exist_ok=True)
    if not cal.exists():
        subprocess.run([str(exo_cloud), "labels", "calibrate", "--data", str(data), "--subjects", *fold["train"],
                        "--out", str(cal)], check=True)
    if not (lab / "dataset.json").exists():
        subprocess.run([str(exo_cloud), "labels", "write", "--data", str(data), "--subjects", *fold[role],
                        "--calibration", str(cal), "--out", str(lab)], check=True)
    return lab


def fold_model(runs: list[Path], k: int) -> dict:
    """Fold `k`'s model of a benchmark method's run folder, or of several as one ensemble."""
    cks = [load_checkpoint(r / f"fold{k}" / "ckpt" / "best.pt") for r in runs]
    return cks[0] if len(cks) == 1 else ensemble_checkpoint(cks, [str(r) for r in runs])


def score(ck: dict, held_out: D.Windows) -> dict:
    m = evaluate_model(model_from_checkpoint(ck), held_out)[0]
    return {k: m[k] for k in ("phase_rmse_pct", "stable_phase_rmse_pct", "transition_phase_rmse_pct",
                              "rate_mae_pct") if k in m}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--data", type=Path, required=True, help="the reference dataset folder")
    p.add_argument("--runs", type=Path, nargs="+", required=True,
                   help="a benchmark method's run folder (fold0, fold1, …); several: each fold's models as one "
                        "ensemble (`train.ensemble_checkpoint`), fine-tuned as one model")
    p.add_argument("--folds", type=Path, required=True, help="the benchmark's folds.json")
    p.add_argument("--seconds", type=float, default=120.0, help="fine-tuning wall-clock budget per model")
    p.add_argument("--split", choices=["sessions", "tail"], default="sessions",
                   help="hold out every fourth recording (sessions) or the last quarter of each (tail)")
    p.add_argument("--subjects", nargs="+", help="only these test subjects")
    p.add_argument("--exo-cloud", type=Path, default=ROOT / "target" / "debug" / "exo-cloud")
    p.add_argument("--out", type=Path, required=True)
    a = p.parse_args()
    torch.set_num_threads(1)
    folds = json.loads(a.folds.read_text())
    a.out.mkdir(parents=True, exist_ok=True)
    info = json.loads((a.data / "dataset.json").read_text())
    layout, rate = info["layout"], float(info["rate_hz"])
    rows = []
    for k, fold in enumerate(folds):
        for s in fold["test"]:
            if a.subjects and s not in a.subjects:
                continue
            res_p = a.out / f"{s}.json"
            if res_p.exists():
                rows.append(json.loads(res_p.read_text()))
                continue
            t0 = time.time()
            ck = fold_model(a.runs, k)
            sessions = D.load(a.data, subjects=[s]).sessions
            if a.split == "tail":
                _, te = _split_recent(sessions, 0.25)
                keep, holdout = {x.session for x in sessions}, 0.25
            else:
                names = sorted(x.session for x in sessions)
                out_names = set(names[3::4])
                te = [x for x in sessions if x.session in out_names]
                keep, holdout = set(names) - out_names, 0.0
            held = D.windows(D.Dataset(layout, rate, te), ck["window"], 1)
            row = {"subject": s, "fold": k, "split": a.split, "seconds": a.seconds,
                   "held_out_windows": int(len(held.ends)), "base": score(ck, held)}
            lab = retrospective(a.data, fold, k, a.out / "labels", a.exo_cloud)
            retro = D.load(lab, subjects=[s]).sessions
            for name, ss in (("reference labels", sessions), ("retrospective labels", retro)):
                table = table_of(D.Dataset(layout, rate, [x for x in ss if x.session in keep]))
                r = fine_tune(ck, table, layout, rate, seconds=a.seconds, holdout=holdout, threads=1)
                tuned = torch.load(io.BytesIO(r["checkpoint"]), map_location="cpu", weights_only=False)
                row[name] = {**score(tuned, held), "steps": r["steps"], "selected": r.get("selected"),
                             "eval_seconds": r.get("eval_seconds"),
                             "train_windows": r["windows_train"]}
            row["wall_s"] = time.time() - t0
            res_p.write_text(json.dumps(row, indent=1))
            rows.append(row)
            print(json.dumps(row), flush=True)
    cols = ["base", "reference labels", "retrospective labels"]
    print(f"\n| subject | {' | '.join(cols)} | steps (reference / retrospective) |")
    print("|---|" + "---|" * (len(cols) + 1))
    for r in rows:
        print(f"| {r['subject']} | " + " | ".join(f"{r[c]['phase_rmse_pct']:.2f}" for c in cols)
              + f" | {r[cols[1]]['steps']} / {r[cols[2]]['steps']} |")
    agg = {c: np.array([r[c]["phase_rmse_pct"] for r in rows]) for c in cols}
    if rows:
        print("| mean ± std | " + " | ".join(
            f"{v.mean():.2f} ± {v.std(ddof=1) if len(v) > 1 else 0.0:.2f}" for v in agg.values()) + " | |")
    (a.out / "summary.json").write_text(json.dumps(
        {"rows": rows, "mean": {c: float(v.mean()) for c, v in agg.items() if len(v)}}, indent=1))


if __name__ == "__main__":
    main()
