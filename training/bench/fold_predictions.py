"""Studies on the benchmark's fold models through their per-sample predictions: each fold's model
run on its own test subjects once (cached), then ensembles, a gated output filter and a per-wearer
offset scored on the cache in seconds.

    P=training/bench/fold_predictions.py; R=runs/bench-real/runs; C=runs/fold-predictions
    .venv/bin/python $P cache --data /tmp/data/gt-hipexo-100 --folds docs/benchmark-hipexo10/folds.json \\
        --run $R/tctst-pre-vpos-w100 --out $C            # add --average-last: best + last weights averaged
    .venv/bin/python $P ensemble $C/tctst-pre-vpos-w100 $C/tctst-vpos-w100
    .venv/bin/python $P filter $C/tctst-pre-vpos-w100 --k 0.2 --gate 0.2 --hold 3
    .venv/bin/python $P offset $C/tctst-pre-vpos-w100
    .venv/bin/python $P compare $C/tctst-pre-vpos-w150-avg --results runs/bench-real/results \
        --method tctst-pre-vpos --window 150       # against the benchmark's own per-subject results
    .venv/bin/python $P cache ... --run $R/tctst-pre-vpos-avg-warp-bal25-w200 --epoch-average tail
                                                   # a --keep-epochs run: the selected to the last epoch
    .venv/bin/python $P cache ... --run $R/tctst-pre-vpos-avg-warp-w200 --soup $R/tctst-pre-vpos-avg-warp-bal25-w200
                                                   # a weight soup: each fold's models of several runs
                                                   # fitted from the same pre-training, weights averaged

Phase RMSE in % of the cycle over walking samples, per subject and the mean over subjects.
"""
from __future__ import annotations

import argparse
import itertools
import json
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from exo_train.metrics import circ_err, g_to_phase, phase_rmse_pct  # noqa: E402


def cache(a) -> None:
    import torch

    from exo_train import data as D
    from exo_train.train import (average_weights, epoch_average, evaluate_model, load_checkpoint, mean_weights,
                                 model_from_checkpoint)

    torch.set_num_threads(1)
    folds = json.loads(Path(a.folds).read_text())
    if a.epoch_average and (a.average_last or a.checkpoint != "best.pt"):
        raise SystemExit("--epoch-average averages the kept epochs itself: no --average-last or --checkpoint")
    tag = ("-avg" if a.average_last else "") + (f"-{Path(a.checkpoint).stem}" if a.checkpoint != "best.pt" else "") \
        + (f"-{a.epoch_average}" if a.epoch_average else "") \
        + "".join(f"-soup-{Path(r).name}" for r in a.soup)
    out = Path(a.out) / (Path(a.run).name + tag)
    out.mkdir(parents=True, exist_ok=True)
    runs = [Path(a.run), *map(Path, a.soup)]
    for k, f in enumerate(folds):
        todo = [s for s in f["test"] if not (out / f"{s}.npz").exists()]
        if not todo:
            continue
        unfinished = [str(r) for r in runs if not (r / f"fold{k}" / "metrics.json").exists()]
        if unfinished:
            print(f"fold {k + 1}: {unfinished} have not finished this fold (no metrics.json), skipped")
            continue
        d = runs[0] / f"fold{k}" / "ckpt"
        if not (d / a.checkpoint).exists():
            print(f"fold {k + 1}: no {a.checkpoint} in {d}, skipped")
            continue
        ck = epoch_average(d, a.epoch_average) if a.epoch_average else load_checkpoint(d / a.checkpoint)
        if a.epoch_average:
            print(f"fold {k + 1}: epochs {ck['averaged']['epochs']} averaged", flush=True)
        if a.average_last:
            last = load_checkpoint(d / "last.pt")["model"]
            ck = {**ck, "model": average_weights(ck["model"], last)}
        if a.soup:
            others = [load_checkpoint(r / f"fold{k}" / "ckpt" / "best.pt") for r in runs[1:]]
            bad = [r for r, o in zip(a.soup, others) if o["window"] != ck["window"]
                   or o["model"].keys() != ck["model"].keys() or o["norm"] != ck["norm"]]
            if bad:
                raise SystemExit(f"--soup: {bad} fold {k + 1} is not the same model as {a.run}'s")
            ck = {**ck, "model": mean_weights([ck["model"]] + [o["model"] for o in others])}
            print(f"fold {k + 1}: weights of {1 + len(others)} runs averaged", flush=True)
        model = model_from_checkpoint(ck)
        for s in todo:
            t0 = time.time()
            w = D.windows(D.load([a.data], [s]), ck["window"], 1)
            _, g, _ = evaluate_model(model, w)
            e = w.ends
            np.savez(out / f"{s}.npz", g=g, tg=w.g[:, e].T, walking=w.walking[e], ends=e)
            print(f"fold {k + 1} {s}: {len(e)} windows, {time.time() - t0:.0f} s", flush=True)
    print(f"cached in {out}")


def _load(folder: Path) -> dict[str, dict]:
    return {p.stem: dict(np.load(p)) for p in sorted(Path(folder).glob("*.npz"))}


def rmse(g: np.ndarray, z: dict) -> float:
    m = z["walking"].astype(bool)
    return phase_rmse_pct(g_to_phase(g)[0][m], g_to_phase(z["tg"])[0][m])


def _print(name: str, by: dict[str, float]) -> None:
    print(f"{name:50s}", " ".join(f"{s} {v:.2f}" for s, v in by.items()), f"| mean {np.mean(list(by.values())):.3f}")


def _common(zs: list[dict]) -> list[dict]:
    """The caches of one subject cut to the windows they all have (the same end sample): models of
    different look-backs start estimating at different samples of each recording."""
    common = zs[0]["ends"]
    for z in zs[1:]:
        common = np.intersect1d(common, z["ends"])
    out = []
    for z in zs:
        i = np.searchsorted(z["ends"], common)
        out.append({k: v[i] for k, v in z.items()})
    return out


def ensemble(a) -> None:
    caches = [_load(f) for f in a.folders]
    subjects = sorted(set.intersection(*(set(c) for c in caches)))
    if not subjects:
        raise SystemExit("no subject is in every cache")
    names = [Path(f).name for f in a.folders]
    # every combination scored on the same windows: those all the caches have
    cut = {s: _common([c[s] for c in caches]) for s in subjects}
    need = set(range(a.keep))
    for k in range(1, min(len(caches), a.max_size) + 1):
        for idx in itertools.combinations(range(len(caches)), k):
            if not need <= set(idx):
                continue
            by = {}
            for s in subjects:
                zs = [cut[s][i] for i in idx]
                by[s] = rmse(np.mean([z["g"] for z in zs], axis=0), zs[0])
            _print(" + ".join(names[i] for i in idx), by)


def gated(phi: np.ndarray, rate_pct: np.ndarray, ends: np.ndarray, k: float, gate: float, hold: int) -> np.ndarray:
    """Causal: the phase carried forward by the model's rate (% per sample), corrected by k × the
    innovation; innovations over `gate` (cycles) ignored until they persist `hold` samples; restarted
    at every gap between windows (a new recording)."""
    out = np.empty_like(phi)
    psi, streak = 0.0, 0
    for i in range(len(phi)):
        if i == 0 or ends[i] != ends[i - 1] + 1:
            psi, streak = phi[i], 0
        else:
            pred = psi + rate_pct[i] / 100.0
            d = (phi[i] - pred + 0.5) % 1.0 - 0.5
            if abs(d) < gate:
                psi, streak = pred + k * d, 0
            else:
                streak += 1
                psi, streak = (phi[i], 0) if streak >= hold else (pred, streak)
            psi %= 1.0
        out[i] = psi
    return out


def filt(a) -> None:
    c = _load(a.folder)
    _print("model", {s: rmse(z["g"], z) for s, z in c.items()})
    by = {}
    for s, z in c.items():
        phi, rate = g_to_phase(z["g"])
        p = gated(phi, rate, z["ends"], a.k, a.gate, a.hold)
        by[s] = rmse(np.stack([np.cos(2 * np.pi * p), np.sin(2 * np.pi * p), rate], axis=1), z)
    _print(f"gated k {a.k} gate {a.gate} hold {a.hold}", by)


def offset(a) -> None:
    c = _load(a.folder)
    base, fixed = {}, {}
    for s, z in c.items():
        m = z["walking"].astype(bool)
        e = circ_err(g_to_phase(z["g"])[0][m], g_to_phase(z["tg"])[0][m])
        base[s] = rmse(z["g"], z)
        fixed[s] = float(100 * np.sqrt(np.mean((e - e.mean()) ** 2)))
        print(f"{s}: mean error {100 * e.mean():+.2f} % of the cycle")
    _print("model", base)
    _print("each subject's own mean error removed (oracle)", fixed)


def compare(a) -> None:
    """A cache against the benchmark's results of a method (its fold models as they are), paired
    by subject."""
    from exo_train.bench_report import paired_t

    c = _load(a.folder)
    base = {}
    for p in sorted(Path(a.results).glob(f"{a.method}-w{a.window}-fold*.json")):
        for s, m in json.loads(p.read_text())["subjects"].items():
            if s in c:
                base[s] = m["phase_rmse_pct"]
    if not base:
        raise SystemExit(f"no result of {a.method} at look-back {a.window} in {a.results} for the cached subjects")
    subjects = sorted(base)
    got = {s: rmse(c[s]["g"], c[s]) for s in subjects}
    _print(f"{a.method} (benchmark results)", {s: base[s] for s in subjects})
    _print(Path(a.folder).name, got)
    t, p = paired_t([got[s] for s in subjects], [base[s] for s in subjects])
    better = sum(got[s] < base[s] for s in subjects)
    d = np.mean([got[s] - base[s] for s in subjects])
    print(f"paired over {len(subjects)} subjects: {d:+.3f} points, better on {better}, t = {t:.2f}, p = {p:.3f}")


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    sub = p.add_subparsers(dest="cmd", required=True)
    c = sub.add_parser("cache", help="run each fold's model on its test subjects; one .npz per subject")
    c.add_argument("--data", required=True)
    c.add_argument("--folds", required=True, help="the benchmark's folds.json")
    c.add_argument("--run", required=True, help="a method's run folder (with fold0/, fold1/, ...)")
    c.add_argument("--out", required=True)
    c.add_argument("--average-last", action="store_true", help="the best and last checkpoints' weights averaged")
    c.add_argument("--checkpoint", default="best.pt",
                   help="which of each fold's ckpt/ files (default best.pt; selected.pt is the selected epoch's "
                        "weights of an --average-last run)")
    c.add_argument("--soup", nargs="+", default=[], metavar="RUN",
                   help="more run folders of the same model fitted from the same pre-training: each fold's "
                        "best.pt weights averaged with --run's (a weight soup, one model's inference)")
    c.add_argument("--epoch-average", metavar="HOW",
                   help="a run made with --keep-epochs: its kept epochs averaged, 'tail' (the selected epoch to "
                        "the last) or 'topK' (the K of lowest validation loss)")
    e = sub.add_parser("ensemble", help="every combination of the caches, G averaged over the windows they share "
                                        "(caches of different look-backs are cut to the same end samples)")
    e.add_argument("folders", nargs="+")
    e.add_argument("--keep", type=int, default=0, metavar="N",
                   help="only the combinations that contain the first N caches")
    e.add_argument("--max-size", type=int, default=99, metavar="K", help="combinations of at most K caches")
    f = sub.add_parser("filter", help="the gated phase filter on one cache")
    f.add_argument("folder")
    f.add_argument("--k", type=float, default=0.2)
    f.add_argument("--gate", type=float, default=0.2)
    f.add_argument("--hold", type=int, default=3)
    o = sub.add_parser("offset", help="each subject's constant phase error, and the error without it")
    o.add_argument("folder")
    q = sub.add_parser("compare", help="a cache against the benchmark's results of a method, paired by subject")
    q.add_argument("folder")
    q.add_argument("--results", required=True, help="the benchmark's results/ folder")
    q.add_argument("--method", required=True)
    q.add_argument("--window", type=int, required=True)
    a = p.parse_args()
    {"cache": cache, "ensemble": ensemble, "filter": filt, "offset": offset, "compare": compare}[a.cmd](a)


if __name__ == "__main__":
    main()
