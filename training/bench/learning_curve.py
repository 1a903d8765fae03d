"""Per-wearer learning curve: phase error on a wearer's later walking after 0, 1, 2, 5 … minutes
of their own walking, labelled by the cloud's labeller.

For each fold of a benchmark and each of its test subjects (so every wearer is adapted from a
model that never saw them):

- the wearer's trials (whole trials: the clips of one trial stay together) are put in the order
  a wearer would walk them — round-robin over the circuits they walked (assistance condition ×
  direction), repetition 1 of each, then 2, … —; the **last repetition of every circuit** is held
  out (so the held-out walking covers every condition, direction and terrain the wearer walked),
  the rest is the adaptation pool;
- for each budget of M minutes the first trials of the pool are taken until they hold M minutes
  of samples (the last one whole), relabelled by the cloud's labeller (`exo-cloud labels write`,
  calibrated on the fold's training subjects only: never a reference label of the wearer), and
  the fold's model is adapted on them with `api.fine_tune` — the cloud's own code path, `--seconds`
  of training (60 by default, the service's budget), `--threads` torch threads;
- the base and every adapted model are scored on the held-out trials against the reference
  labels, every sample from the first full window on.

Methods (`--methods`) are `api.fine_tune`'s `adapt` kinds: `all` (today's L2-SP fine-tune of
every weight), `head`, `norm-bias`, `input` (a per-channel input calibration folded into the
model's normalisation), `input+head`; each optionally with `fine_tune` settings after a colon,
`KIND:key=value,…` with keys `lr`, `l2sp`, `warp` (time warp), `shift` (wearer-shift
augmentation), `balance` (terrain-balanced windows), `gate` (label gate), `select` (0: keep
the last step instead of the best on the inner validation) and `wise` (the weights interpolated
back towards the base's by this fraction of the change: WiSE-FT), e.g.
`all:lr=5e-4,l2sp=0,warp=0.2,shift=1`. `base` adapts nothing (the fold's model as it is).

**Nested choice of the method.** `--on val` runs the methods on each fold's *validation*
subject(s) (never a test subject; the fold's model was trained without them), adapted from that
fold's model with labels calibrated on its training subjects, results in OUT/results-val.
`--nested` then chooses, per fold and per budget, the method with the lowest phase RMSE on that
fold's validation subjects and runs only that one on the fold's test subjects: the report's
`nested` rows are the honest figure of the choice, and list each fold's pick. With `base` among
the methods (first, so that a tie keeps the model), a fold where no adaptation beat the model on
its validation subjects leaves its test subjects' models unchanged.

    .venv/bin/python training/bench/learning_curve.py --data /tmp/data/gt-hipexo-100 \\
        --runs runs/bench-shift/runs/tcn-warp-shift-w100 --folds runs/bench-shift/folds.json \\
        --out runs/curve/tcn-warp-shift

Resumable: one JSON per (subject, method, minutes) in OUT/results; the relabelled folders and
the calibrations in OUT/labels. Writes OUT/report.md, OUT/summary.json and OUT/curve.png.
"""
from __future__ import annotations

import argparse
import io
import json
import re
import sys
import time
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
sys.path.insert(0, str(Path(__file__).resolve().parent))
from exo_train import data as D  # noqa: E402
from exo_train.api import ADAPT, fine_tune, table_of  # noqa: E402
from exo_train.models import TERRAINS  # noqa: E402
from exo_train.train import evaluate_model, model_from_checkpoint  # noqa: E402
from finetune_real import fold_model, retrospective  # noqa: E402

ROOT = Path(__file__).resolve().parents[2]
_REP = re.compile(r"^(?P<circuit>.*?)_(?P<rep>\d+)(?:_clip\d+)?$")


def trial_of(session: str) -> str:
    """A recording's trial: its name without a `_clipN` suffix."""
    return re.sub(r"_clip\d+$", "", session)


def walking_order(sessions: list[D.Session]) -> tuple[list[str], list[str]]:
    """(adaptation pool, held-out) trial names: round-robin over the circuits by repetition, the
    last repetition of every circuit held out. A trial name without a repetition number is its
    own circuit with repetition 1."""
    reps: dict[str, dict[int, str]] = {}
    for s in sessions:
        t = trial_of(s.session)
        m = _REP.match(t)
        circuit, rep = (m["circuit"], int(m["rep"])) if m else (t, 1)
        reps.setdefault(circuit, {})[rep] = t
    held = [r[max(r)] for r in reps.values() if len(r) > 1]
    order = []
    for k in range(1, max(max(r) for r in reps.values()) + 1):
        for c in sorted(reps):
            t = reps[c].get(k)
            if t is not None and t not in held:
                order.append(t)
    return order, held


def first_minutes(sessions: list[D.Session], order: list[str], minutes: float, rate_hz: float) -> list[str]:
    """The first trials of `order` holding at least `minutes` of samples (the last one whole);
    every trial of the pool when it holds less."""
    n = {}
    for s in sessions:
        n[trial_of(s.session)] = n.get(trial_of(s.session), 0) + len(s)
    out, total = [], 0
    for t in order:
        if total >= minutes * 60 * rate_hz:
            break
        out.append(t)
        total += n[t]
    return out


BASE = "base"
"""The method that adapts nothing: a candidate of the nested choice, so that a fold whose
validation wearers every adaptation made worse keeps its model."""

SPEC_KEYS = {"lr": "lr", "l2sp": "l2sp", "warp": "time_warp", "shift": "shift_aug", "balance": "balance",
             "gate": "label_gate", "select": "select", "wise": "wise"}
"""A method spec's keys (`KIND:key=value,…`) and the `api.fine_tune` argument each sets."""


def parse_method(spec: str) -> tuple[str, dict]:
    """(adapt kind, fine_tune keyword arguments) of a method spec `KIND[:key=value,…]`; `base` is
    the candidate that adapts nothing (the deployed model stays)."""
    if spec == BASE:
        return BASE, {}
    kind, _, rest = spec.partition(":")
    if kind not in ADAPT:
        raise ValueError(f"method {spec!r}: kind {kind!r} is not one of {', '.join(ADAPT)}")
    kw = {}
    for item in filter(None, rest.split(",")):
        key, eq, val = item.partition("=")
        if not eq or key not in SPEC_KEYS:
            raise ValueError(f"method {spec!r}: {item!r} is not key=value with a key of {', '.join(SPEC_KEYS)}")
        try:
            kw[SPEC_KEYS[key]] = float(val) if key != "select" else bool(float(val))
        except ValueError:
            raise ValueError(f"method {spec!r}: {key}={val!r} is not a number") from None
    return kind, kw


def nested_choice(val_rows: list[dict], fold: int, methods: list[str], minutes: str) -> tuple[str, float] | None:
    """The method of `methods` with the lowest mean phase RMSE relative to base over fold `fold`'s
    validation subjects at budget `minutes`, and that figure (%); None when any is missing. Ties
    go to the method listed first (list `base` first: no change unless a method beats it)."""
    rows = [r for r in val_rows if r["fold"] == fold]
    if not rows:
        return None
    best = None
    for meth in methods:
        vals = [r["adapted"].get(f"{meth}@{minutes}") for r in rows]
        if any(v is None for v in vals):
            return None
        rel = float(np.mean([100 * (v["phase_rmse_pct"] / r["base"]["phase_rmse_pct"] - 1)
                             for v, r in zip(vals, rows)]))
        if best is None or rel < best[1]:
            best = (meth, rel)
    return best


def score(ck: dict, held: D.Windows) -> dict:
    m = evaluate_model(model_from_checkpoint(ck), held)[0]
    keys = ("phase_rmse_pct", "stable_phase_rmse_pct", "transition_phase_rmse_pct", "rate_mae_pct",
            *(f"{t}_phase_rmse_pct" for t in TERRAINS))
    return {k: float(m[k]) for k in keys if k in m}


def minutes_label(m: float) -> str:
    return "all" if m == float("inf") else f"{m:g}"


def report(rows: list[dict], methods: list[str], minutes: list[float], out: Path, seconds: float,
           choices: dict | None = None, role: str = "test", labels: str = "labeller") -> dict:
    """report.md, summary.json and curve.png from the result rows (`choices`: the nested picks,
    "fold K @ M min" → (method, its validation figure))."""
    out.mkdir(parents=True, exist_ok=True)
    subjects = sorted({r["subject"] for r in rows})
    base = {r["subject"]: r["base"]["phase_rmse_pct"] for r in rows}
    got: dict[tuple[str, str], dict[str, dict]] = {}
    for r in rows:
        for key, v in r.get("adapted", {}).items():
            meth, mins = key.split("@")
            got.setdefault((meth, mins), {})[r["subject"]] = v
    summary = {"seconds": seconds, "subjects": subjects, "role": role, "labels": labels, "base": base, "curve": {},
               "nested_choices": {k: {"method": m, "validation_relative_pct": v} for k, (m, v) in (choices or {}).items()}}
    lines = [
        "# Per-wearer learning curve" + (" (validation subjects)" if role == "val" else "")
        + (" with the reference labels (an oracle bound, not the product's path)" if labels == "reference" else ""),
        "",
        f"Each {'validation ' if role == 'val' else ''}subject adapted from its own fold's model (trained on other "
        "subjects only), on its first "
        + ("minutes of walking with the dataset's reference labels (an oracle: the product only has its labeller's), "
           if labels == "reference" else
           "minutes of walking relabelled by the cloud's labeller (calibrated on the fold's training subjects), ")
        + f"{seconds:g} s of training; phase RMSE % on its held-out trials (the last repetition of every "
        f"circuit it walked) against the reference labels. Relative change against the base per subject, "
        f"then the mean over subjects. Made with `training/bench/learning_curve.py`.",
        "",
        "| method | minutes | phase RMSE % (mean ± std) | relative to base (mean) | worst subject | better / subjects | minutes used (mean) |",
        "|---|---|---|---|---|---|---|",
    ]
    b = np.array([base[s] for s in subjects])
    lines.append(f"| base | 0 | {b.mean():.2f} ± {b.std(ddof=1) if len(b) > 1 else 0:.2f} | — | — | — | 0 |")
    for meth in methods:
        for m in minutes:
            v = got.get((meth, minutes_label(m)), {})
            ss = [s for s in subjects if s in v]
            if len(ss) < len(subjects):  # a mean over some subjects only would not compare
                continue
            x = np.array([v[s]["phase_rmse_pct"] for s in ss])
            rel = np.array([100 * (v[s]["phase_rmse_pct"] / base[s] - 1) for s in ss])
            used = np.mean([v[s]["minutes_used"] for s in ss])
            summary["curve"].setdefault(meth, {})[minutes_label(m)] = {
                "mean_pct": float(x.mean()), "relative_pct": float(rel.mean()), "worst_relative_pct": float(rel.max()),
                "by_subject": {s: v[s] for s in ss}}
            lines.append(f"| {meth} | {minutes_label(m)} | {x.mean():.2f} ± {x.std(ddof=1) if len(x) > 1 else 0:.2f} | "
                         f"{rel.mean():+.1f} % | {rel.max():+.1f} % | {int((rel < 0).sum())} / {len(ss)} | {used:.1f} |")
    if choices:
        lines += ["", "## Nested choice", "",
                  "`nested`: per fold and budget, the method with the lowest phase RMSE relative to base on the "
                  "fold's validation subjects (`--on val`), then run once on its test subjects.", "",
                  "| fold, budget | chosen | its validation figure |", "|---|---|---|"]
        lines += [f"| {k} | `{m}` | {v:+.1f} % |" for k, (m, v) in sorted(choices.items())]
    lines += ["", "## Per subject (phase RMSE %)", "",
              "| subject | base | " + " | ".join(f"{meth}@{minutes_label(m)}" for meth in methods for m in minutes) + " |",
              "|---|---|" + "---|" * (len(methods) * len(minutes))]
    for s in subjects:
        cells = []
        for meth in methods:
            for m in minutes:
                v = got.get((meth, minutes_label(m)), {}).get(s)
                cells.append(f"{v['phase_rmse_pct']:.2f}" if v else "—")
        lines.append(f"| {s} | {base[s]:.2f} | " + " | ".join(cells) + " |")
    (out / "report.md").write_text("\n".join(lines) + "\n")
    (out / "summary.json").write_text(json.dumps(summary, indent=1))
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt

        fig, ax = plt.subplots(figsize=(6, 4))
        for meth in methods:
            pts = [(np.mean([v["minutes_used"] for v in got[(meth, minutes_label(m))].values()]),
                    summary["curve"][meth][minutes_label(m)]["relative_pct"])
                   for m in minutes if minutes_label(m) in summary["curve"].get(meth, {})]
            if pts:
                ax.plot([0] + [p[0] for p in pts], [0] + [p[1] for p in pts], marker="o", label=meth)
        ax.axhline(-30, color="grey", ls=":", lw=1)
        ax.set_xlabel("minutes of the wearer's walking")
        ax.set_ylabel("phase RMSE vs base, % (mean of subjects)")
        ax.legend()
        fig.tight_layout()
        fig.savefig(out / "curve.png", dpi=120)
        plt.close(fig)
    except ImportError:
        pass
    return summary


def adapt_subject(a, k: int, fold: dict, s: str, todo_of, res_p: Path, role: str, layout: str,
                  rate: float) -> dict:
    """Subject `s` of fold `k` (`role`: "test" or "val"): its base score and every method@minutes
    `todo_of(row)` yields, resumed from and saved to `res_p` after each."""
    row = json.loads(res_p.read_text()) if res_p.exists() else None
    todo = todo_of(row)
    if not todo:
        return row
    ck = fold_model(a.runs, k)
    sessions = D.load(a.data, subjects=[s]).sessions
    order, held_trials = walking_order(sessions)
    held = D.windows(D.Dataset(layout, rate, [x for x in sessions if trial_of(x.session) in held_trials]),
                     ck["window"], 1)
    if row is None:
        row = {"subject": s, "fold": k, "role": role, "held_out_trials": held_trials, "pool_trials": order,
               "held_out_minutes": sum(len(x) for x in sessions if trial_of(x.session) in held_trials)
               / rate / 60, "base": score(ck, held), "adapted": {}}
    if a.labels == "reference":  # the oracle: what adaptation could do with perfect labels
        retro = sessions
    else:
        lab = retrospective(a.data, fold, k, a.out / "labels", a.exo_cloud, role)
        retro = D.load(lab, subjects=[s]).sessions
    for meth, m in todo:
        kind, kw = parse_method(meth)
        if kind == BASE:
            row["adapted"][f"{meth}@{minutes_label(m)}"] = {**row["base"], "trials": [], "minutes_used": 0.0,
                                                             "steps": 0, "selected": "base", "wall_s": 0.0}
            res_p.write_text(json.dumps(row, indent=1))
            continue
        kw.setdefault("label_gate", a.label_gate)
        t0 = time.time()
        use = set(first_minutes(retro, order, m, rate))
        part = [x for x in retro if trial_of(x.session) in use]
        r = fine_tune(ck, table_of(D.Dataset(layout, rate, part)), layout, rate, seconds=a.seconds,
                      holdout=0.0, threads=a.threads, adapt=kind, **kw)
        tuned = torch.load(io.BytesIO(r["checkpoint"]), map_location="cpu", weights_only=False)
        row["adapted"][f"{meth}@{minutes_label(m)}"] = {
            **score(tuned, held), "trials": sorted(use), "minutes_used": sum(len(x) for x in part) / rate / 60,
            "steps": r["steps"], "selected": r["selected"], "train_seconds": r["seconds"],
            "gated_windows": r.get("gated_windows", 0), "label_gate": kw["label_gate"],
            "wall_s": time.time() - t0}
        res_p.write_text(json.dumps(row, indent=1))
        v = row["adapted"][f"{meth}@{minutes_label(m)}"]
        print(f"[curve] {role} {s} {meth}@{minutes_label(m)} min: {row['base']['phase_rmse_pct']:.2f} → "
              f"{v['phase_rmse_pct']:.2f} % ({v['minutes_used']:.1f} min of walking, {r['steps']} steps, "
              f"selected {r['selected']})", flush=True)
    return row


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--data", type=Path, required=True, help="the reference dataset folder")
    p.add_argument("--runs", type=Path, nargs="+", required=True,
                   help="a benchmark method's run folder (fold0, fold1, …); several: each fold's models as one ensemble")
    p.add_argument("--folds", type=Path, required=True, help="the benchmark's folds.json")
    p.add_argument("--minutes", type=float, nargs="+", default=[1, 2, 5],
                   help="adaptation budgets in minutes of the wearer's walking (default 1 2 5); 'inf' = the whole pool")
    p.add_argument("--methods", nargs="+", default=["all"],
                   help="api.fine_tune adapt kinds, each optionally KIND:key=value,… (see above)")
    p.add_argument("--on", choices=["test", "val"], default="test",
                   help="adapt and score each fold's test subjects (default) or its validation subjects")
    p.add_argument("--nested", action="store_true",
                   help="per fold and budget, run on the test subjects only the method of --methods that scored "
                        "best on the fold's validation subjects (run --on val with the same methods first)")
    p.add_argument("--seconds", type=float, default=60.0, help="training wall-clock budget per adaptation")
    p.add_argument("--threads", type=int, default=2, help="torch threads per adaptation (default 2)")
    p.add_argument("--label-gate", type=float, default=0.0,
                   help="api.fine_tune's label_gate: drop windows whose label the base contradicts by more "
                        "than this many cycles (default 0: off)")
    p.add_argument("--labels", choices=["labeller", "reference"], default="labeller",
                   help="what the wearer's walking is labelled with: the cloud's labeller (default, the product's "
                        "path) or the dataset's reference labels (an oracle: the bound perfect labels would give)")
    p.add_argument("--subjects", nargs="+", help="only these subjects")
    p.add_argument("--exo-cloud", type=Path, default=ROOT / "target" / "debug" / "exo-cloud")
    p.add_argument("--out", type=Path, required=True)
    a = p.parse_args(argv)
    for meth in a.methods:
        try:
            parse_method(meth)
        except ValueError as e:
            p.error(str(e))
    if a.nested and a.on != "test":
        p.error("--nested scores the test subjects: leave out --on val")
    torch.set_num_threads(a.threads)
    folds = json.loads(a.folds.read_text())
    res_dir = a.out / ("results" if a.on == "test" else "results-val")
    res_dir.mkdir(parents=True, exist_ok=True)
    info = json.loads((a.data / "dataset.json").read_text())
    layout, rate = info["layout"], float(info["rate_hz"])
    val_rows = [json.loads(f.read_text()) for f in sorted((a.out / "results-val").glob("*.json"))] \
        if a.nested else []
    rows, choices = [], {}
    for k, fold in enumerate(folds):
        if a.nested:
            for m in a.minutes:
                c = nested_choice(val_rows, k, a.methods, minutes_label(m))
                if c is None:
                    p.error(f"fold {k}: no validation results for every method at {minutes_label(m)} min in "
                            f"{a.out / 'results-val'}: run with --on val first")
                choices[(k, minutes_label(m))] = c
        want = [(meth, m) for meth in a.methods for m in a.minutes] if not a.nested else \
            [(choices[(k, minutes_label(m))][0], m) for m in a.minutes]
        for s in fold[a.on]:
            if a.subjects and s not in a.subjects:
                continue
            res_p = res_dir / f"{s}.json"
            if a.on == "val" and res_p.exists() and json.loads(res_p.read_text())["fold"] != k:
                res_p = res_dir / f"{s}-fold{k}.json"
            todo_of = lambda row: [(meth, m) for meth, m in want  # noqa: E731
                                   if row is None or f"{meth}@{minutes_label(m)}" not in row["adapted"]]
            row = adapt_subject(a, k, fold, s, todo_of, res_p, a.on, layout, rate)
            if a.nested:
                for m in a.minutes:
                    meth, rel = choices[(k, minutes_label(m))]
                    row["adapted"][f"nested@{minutes_label(m)}"] = {
                        **row["adapted"][f"{meth}@{minutes_label(m)}"], "chosen": meth, "validation_relative_pct": rel}
            rows.append(row)
    shown = (["nested"] if a.nested else []) + a.methods
    summary = report(rows, shown, a.minutes, a.out if a.on == "test" else a.out / "val", a.seconds,
                     {f"fold {k} @ {mm} min": c for (k, mm), c in choices.items()}, a.on, a.labels)
    for meth, c in summary["curve"].items():
        print(meth, " ".join(f"{mm} min {v['relative_pct']:+.1f} %" for mm, v in c.items()))
    print(f"report: {(a.out if a.on == 'test' else a.out / 'val')}/report.md")
    return 0


if __name__ == "__main__":
    sys.exit(main())
