"""`exo-train benchmark`: the paper's Section III as a reproducible, resumable benchmark.

Subject-wise cross-validation (`data.cv_folds`: 10 subjects → 5 folds of 7/1/2, 8 → 4 folds of
5/1/2, each subject tested exactly once), every method on the same folds, per test subject
metrics (phase RMSE in % of the cycle, circular; phase-rate MAE in % per sample; overall,
stable, transition, per terrain), mean ± std over subjects, paired t-tests of the proposed
method against each other (Table IV), look-back windows, and a Markdown report with the tables
and figures. Every (method, window, fold) result is a JSON file under `OUT/results/`; a run
that finds it skips the work, so a benchmark spans sessions.
"""
from __future__ import annotations

import json
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

from . import baselines as B
from . import data as D
from .metrics import summarise
from .bench_report import write_report
from .methods import DEFAULT_METHODS, METHODS
from .models import TERRAINS
from .results import pretrain_dir, run_cost

def n_folds_for(n_subjects: int) -> int:
    return {10: 5, 8: 4}.get(n_subjects, max(2, n_subjects // 2))


def _metrics_on(s_list: list[D.Session], phi: list[np.ndarray], rate: list[np.ndarray], window: int) -> dict:
    """The learned models' metric over the same samples: every labelled walking sample from the
    window's end on (the first `window − 1` samples of a session have no window)."""
    pg, tg, te, tr, wk = [], [], [], [], []
    n_all = 0
    for s, p, r in zip(s_list, phi, rate):
        idx = np.arange(window - 1, len(s))
        ok = np.isfinite(s.phase[idx]) & np.isfinite(s.rate[idx])
        idx = idx[ok]
        # Samples with no estimate yet (a time-based estimator needs two strides first) are
        # left out and the share scored is reported as `coverage`.
        est_ok = np.isfinite(p[idx]) & np.isfinite(r[idx])
        n_all += len(idx)
        idx = idx[est_ok]
        pg.append(D.phase_state(p[idx], r[idx]).T)
        tg.append(D.phase_state(s.phase[idx], s.rate[idx]).T)
        te.append(s.terrain[idx])
        tr.append(s.transition[idx])
        wk.append((s.rate[idx] > 0) & (s.terrain[idx] != TERRAINS.index("ST")))
    m = summarise(np.concatenate(pg), np.concatenate(tg), np.concatenate(te), np.concatenate(tr),
                  np.concatenate(wk))
    m["coverage"] = float(sum(len(x) for x in te) / max(n_all, 1))
    return m


def _non_learned(kind: str, ds: D.Dataset, train: list[str], test: list[str], window: int) -> dict:
    out = {}
    tr_sessions = ds.select(train).sessions
    if kind == "tbe":
        ev_phase = B.calibrate_event_phase(tr_sessions, ds.layout, ds.rate_hz)
    if kind == "ao":
        # The oscillator is slow in Python (an ODE solve per sample): calibrated on the two
        # longest sessions of different training subjects.
        by_len = sorted(tr_sessions, key=len, reverse=True)
        calib = [next(s for s in by_len if s.subject == subj) for subj in dict.fromkeys(s.subject for s in by_len)][:2]
        ao_gain, ao_off = B.ao_calibrate(calib, ds.layout, ds.rate_hz)
    for subj in test:
        ss = ds.select([subj]).sessions
        phis, rates = [], []
        for s in ss:
            if kind == "tbe-oracle":
                p, r = B.tbe(len(s), B.true_events(s), rate_hz=ds.rate_hz)
            elif kind == "tbe":
                p, r = B.tbe(len(s), B.peak_events(B.angle_of(s, ds.layout), ds.rate_hz), ev_phase,
                             rate_hz=ds.rate_hz)
            else:
                p, r = B.ao_raw(s, ds.layout, ds.rate_hz, ao_gain)
                p = (p + ao_off) % 1.0
            phis.append(p)
            rates.append(r)
        out[subj] = _metrics_on(ss, phis, rates, window)
    return out


def _learned(name: str, over: dict, data: list[str], ds: D.Dataset, fold: tuple, k: int, window: int,
             budget: str, root: Path, threads: int, seed: int, epochs: int | None = None) -> dict:
    from .api import evaluate_run
    from .train import RunConfig, run

    train, val, test = fold
    base = RunConfig(data=data, out="", budget=budget, window=window, train_subjects=train, val_subjects=val,
                     test_subjects=test, threads=threads, seed=seed, progress=False, log_epochs=True,
                     epochs=epochs)
    pre_dir = None
    if over.get("pretrain"):
        pre_dir = pretrain_dir(root, over, window, k)
        if not (pre_dir / "metrics.json").exists():
            run(replace(base, out=str(pre_dir), mode="pretrain", arch="tctst", embedding=over.get("embedding", "tcn"),
                        preset=over.get("preset"), channel_pos=over.get("channel_pos", "scalar"),
                        time_warp=over.get("pretrain_warp", 0.0),
                        **({"peak_features": over["peak_features"], "peak_window": over.get("peak_window", 100)}
                           if over.get("pretrain_peaks") else {})), ds)
    run_dir = root / "runs" / f"{name}-w{window}" / f"fold{k}"
    if not (run_dir / "metrics.json").exists():
        kw = {k_: v for k_, v in over.items() if k_ not in ("pretrain", "seed_offset", "pretrain_warp", "pretrain_peaks")}
        run(replace(base, out=str(run_dir), pretrain=str(pre_dir) if pre_dir else None,
                    seed=seed + over.get("seed_offset", 0), **kw), ds)
    # The run scored its test subjects on every sample when its budget evaluates at stride 1;
    # otherwise score them here on every sample, as the non-learned methods are.
    from .train import BUDGETS

    if BUDGETS[budget].eval_stride == 1:
        by_subject = json.loads((run_dir / "metrics.json").read_text()).get("test_by_subject", {})
        if set(by_subject) == set(test):
            return by_subject
    return {s: evaluate_run(run_dir, data, [s]) for s in test}


def _ensemble(over: dict, data: list[str], ds: D.Dataset, fold: tuple, k: int, window: int, budget: str,
              root: Path, threads: int, seed: int, epochs: int | None = None, log=print) -> dict:
    """An ensemble method's per-subject results on fold `k`: each member's fold run (made when
    missing), combined into one `models.Ensemble` and scored on every window of each test
    subject, as a learned method's run scores them."""
    from .api import evaluate_checkpoint
    from .train import ensemble_checkpoint, load_checkpoint

    cks = []
    for m, mw in over["members"]:
        mw = mw or window
        d = root / "runs" / f"{m}-w{mw}" / f"fold{k}"
        if not (d / "metrics.json").exists():
            log(f"[benchmark]   member {m} window {mw}: fold run first")
            _learned(m, METHODS[m][1], data, ds, fold, k, mw, budget, root, threads, seed, epochs)
        cks.append(load_checkpoint(d / "ckpt" / "best.pt"))
    ck = ensemble_checkpoint(cks, [f"{m}@{mw or window}" for m, mw in over["members"]])
    if ck["window"] != window:
        raise ValueError(f"the ensemble's longest member reads {ck['window']} samples; run it at --windows "
                         f"{ck['window']}")
    return {s: evaluate_checkpoint(ck, ds.select([s])) for s in fold[2]}


def _fold_checkpoint(m: str, w: int, k: int, root: Path) -> dict:
    """The model a learned or ensemble method made on fold `k` (its run folders must be on disk)."""
    from .train import ensemble_checkpoint, load_checkpoint

    kind, over = METHODS[m]
    if kind == "learned":
        p = root / "runs" / f"{m}-w{w}" / f"fold{k}" / "ckpt" / "best.pt"
        if not p.exists():
            raise ValueError(f"{p}: {m}'s fold {k + 1} model is not on disk; a nested selection scores it on the "
                             "fold's validation subjects (rerun the method without its result file)")
        return load_checkpoint(p)
    if kind == "ensemble":
        cks = [_fold_checkpoint(mm, mw or w, k, root) for mm, mw in over["members"]]
        return ensemble_checkpoint(cks, [f"{mm}@{mw or w}" for mm, mw in over["members"]])
    raise ValueError(f"{m}: a {kind} method cannot be a nested candidate")


def _nested(over: dict, data: list[str], ds: D.Dataset, fold: tuple, k: int, window: int, budget: str,
            root: Path, threads: int, seed: int, epochs: int | None = None, log=print) -> tuple[dict, dict]:
    """A nested method's result on fold `k`: every candidate's fold result (made when missing,
    and shared with that method's own results), each candidate's model scored on the fold's
    validation subject(s), the one lowest there chosen; returns (its test results, the choice
    and every candidate's validation figures). Test subjects play no part in the choice."""
    from .api import evaluate_checkpoint

    _, val, test = fold
    val_pct, tests = {}, {}
    for m, mw in over["candidates"]:
        mw = mw or window
        rec = method_result(m, mw, k, fold, data, ds, budget, root, threads, seed, epochs, log)
        name = f"{m}@{mw}"
        recorded = rec.get("validation_phase_rmse_pct", {})
        if set(recorded) == set(val):
            # The candidate's own record holds its fold model's validation figures (the same
            # evaluation as below, made when the record was written).
            val_pct[name] = float(np.mean([recorded[s] for s in val]))
        else:
            ck = _fold_checkpoint(m, mw, k, root)
            v = [evaluate_checkpoint(ck, ds.select([s]))["phase_rmse_pct"] for s in val]
            val_pct[name] = float(np.mean(v))
        tests[name] = rec["subjects"]
    choice = min(val_pct, key=val_pct.get)
    log(f"[benchmark]   nested choice on validation {', '.join(val)}: {choice} "
        f"({', '.join(f'{n} {v:.2f} %' for n, v in val_pct.items())})")
    return {s: tests[choice][s] for s in test}, {"choice": choice, "validation_subjects": list(val),
                                                   "validation_phase_rmse_pct": val_pct}


def method_result(m: str, w: int, k: int, fold: tuple, data: list[str], ds: D.Dataset, budget: str, out: Path,
                  threads: int, seed: int, epochs: int | None = None, log=print) -> dict:
    """Method `m`'s result record on fold `k` at look-back `w`: read from `out/results/` when
    there, else made (runs trained as needed) and written there."""
    p = Path(out) / "results" / f"{m}-w{w}-fold{k}.json"
    if p.exists():
        return json.loads(p.read_text())
    kind, over = METHODS[m]
    t1 = time.time()
    log(f"[benchmark] {m} window {w} fold {k + 1} (test {', '.join(fold[2])})")
    extra = {}
    if kind == "learned":
        res = _learned(m, over, data, ds, fold, k, w, budget, out, threads, seed, epochs)
    elif kind == "ensemble":
        res = _ensemble(over, data, ds, fold, k, w, budget, out, threads, seed, epochs, log)
    elif kind == "nested":
        res, extra = _nested(over, data, ds, fold, k, w, budget, out, threads, seed, epochs, log)
    else:
        res = _non_learned(kind, ds, fold[0], fold[2], w)
    rec = {"method": m, "window": w, "fold": k, "seconds": time.time() - t1, "subjects": res, **extra}
    if kind in ("learned", "ensemble") and fold[1]:
        # Its fold model on every window of the fold's validation subject(s), one figure each:
        # what a nested selection chooses on, kept so that the choice can be made again
        # without the fold's run folders.
        from .api import evaluate_checkpoint

        ck = _fold_checkpoint(m, w, k, out)
        rec["validation_phase_rmse_pct"] = {
            s: float(evaluate_checkpoint(ck, ds.select([s]))["phase_rmse_pct"]) for s in fold[1]}
    if kind == "learned":
        rec["cost"] = run_cost(out, m, w, k)
        if epochs is not None and rec["cost"] is not None:
            rec["cost"]["epochs_cap"] = epochs
    p.parent.mkdir(parents=True, exist_ok=True)
    p.write_text(json.dumps(rec, default=float, indent=1))
    return rec


def run_benchmark(data: list[str], out: Path, budget: str = "cpu", methods: list[str] | None = None,
                  windows: list[int] | None = None, threads: int = 1, seed: int = 0, folds: int | None = None,
                  log=print, epochs: int | None = None, bar_pct: float | None = None,
                  report_only: bool = False, restore_from: Path | None = None,
                  only_folds: list[int] | None = None, proposed: str = "tctst-pre",
                  report_dir: Path | None = None) -> dict:
    """Runs (or resumes) every method × window × fold; writes the results and the report.

    The report covers every result on disk under `out` (so runs of method subsets or of fold
    subsets, `only_folds` (0-based), in parallel processes end in one report); `report_only`
    skips the runs. The t-tests, the bar and the per-terrain heatmap are against `proposed`;
    the report goes to `report_dir` (default `out`), so reports against other methods can stand
    beside the main one. With `epochs`, each learned result records the cap (`epochs_cap`), and the
    report's cost table shows it."""
    out = Path(out)
    (out / "results").mkdir(parents=True, exist_ok=True)
    methods = methods or DEFAULT_METHODS
    windows = windows or [100]
    for m in [*methods, proposed]:
        if m not in METHODS:
            raise ValueError(f"unknown method {m!r}; choose from {sorted(METHODS)}")
    ds = D.load(data)
    subjects = ds.subjects
    n_folds = folds or n_folds_for(len(subjects))
    if not 2 <= n_folds <= len(subjects):
        raise ValueError(f"{n_folds} folds of {len(subjects)} subjects: choose 2–{len(subjects)} "
                         f"(every fold needs a test subject; {len(subjects)} is leave-one-subject-out)")
    cv = D.cv_folds(subjects, n_folds, seed=seed)
    (out / "folds.json").write_text(json.dumps([{"train": a, "val": b, "test": c} for a, b, c in cv], indent=2))
    if only_folds is not None and any(not 0 <= k < len(cv) for k in only_folds):
        raise ValueError(f"folds {[k + 1 for k in only_folds]}: this dataset has folds 1–{len(cv)}")
    if restore_from is not None:
        log(f"[benchmark] restored {restore(Path(restore_from), out, cv)} result files from {restore_from}")
    t0 = time.time()
    for w in ([] if report_only else windows):
        for m in methods:
            for k, fold in enumerate(cv):
                if only_folds is not None and k not in only_folds:
                    continue
                method_result(m, w, k, fold, data, ds, budget, out, threads, seed, epochs, log)
    results = collect(out)
    all_methods = [m for m in METHODS if m in results]
    all_windows = sorted({w for by_w in results.values() for w in by_w}) or windows
    write_report(out, results, ds, all_methods, all_windows, budget, time.time() - t0, proposed=proposed,
                 bar_pct=bar_pct, dest=report_dir)
    return results


def restore(src: Path, out: Path, cv: list) -> int:
    """Seeds `out/results/` from an earlier report folder (its `summary.json` and `folds.json`,
    e.g. the committed copy under `docs/`), so a benchmark whose run folder was lost resumes
    where the report left off. Only whole folds are restored (every test subject present), only
    when the folds are the same, and never over an existing result. Returns the files written."""
    src = Path(src)
    try:
        folds = json.loads((src / "folds.json").read_text())
        summary = json.loads((src / "summary.json").read_text())
        results, cost = summary["results"], summary.get("costs", {})
    except (OSError, ValueError, KeyError) as e:
        raise ValueError(f"{src}: not a benchmark report folder (summary.json, folds.json): {e}") from e
    if [sorted(f["test"]) for f in folds] != [sorted(c[2]) for c in cv] or \
            [sorted(f["train"]) for f in folds] != [sorted(c[0]) for c in cv]:
        raise ValueError(f"{src}/folds.json: other folds than this dataset and seed give; nothing restored")
    n = 0
    for m, by_w in results.items():
        for w, by_s in by_w.items():
            for k, fold in enumerate(cv):
                p = out / "results" / f"{m}-w{w}-fold{k}.json"
                if p.exists() or not all(s in by_s for s in fold[2]):
                    continue
                rec = {"method": m, "window": int(w), "fold": k, "seconds": None, "restored_from": str(src),
                       "subjects": {s: by_s[s] for s in fold[2]}}
                if cost.get(m, {}).get(str(w), {}).get(str(k)):
                    rec["cost"] = cost[m][str(w)][str(k)]
                p.write_text(json.dumps(rec, default=float, indent=1))
                n += 1
    fig = src / "fig_transition.png"
    if fig.exists() and not (out / "fig_transition.png").exists():
        (out / "fig_transition.png").write_bytes(fig.read_bytes())
    return n


def collect(out: Path) -> dict:
    """method → window → subject → metrics, from every result file."""
    res: dict = {}
    for p in sorted((Path(out) / "results").glob("*.json")):
        r = json.loads(p.read_text())
        res.setdefault(r["method"], {}).setdefault(int(r["window"]), {}).update(r["subjects"])
    return res
