"""Where a dataset's phase labels start each stride, measured against the leg angle, and what
knowing that start would be worth to a fold model.

`events`: for every labelled heel strike (the phase wrapping from ≈1 to ≈0), whether the
labelled leg's angle (`baselines.ANGLE_CHANNEL`) has a local maximum there (within ±1 sample),
how far back that maximum is the highest value, and the angle's shape around it — per terrain.

`anchor`: on a fold-prediction cache (`fold_predictions.py cache`), the phase RMSE when, for
the first K samples after each labelled heel strike seen D samples late, the estimate is replaced
by (samples since it) × the model's own rate — an oracle: it is told which sample the label starts
the stride on, what no causal estimator knows, and bounds what a sharper reading of that event
could give.

    .venv/bin/python training/bench/label_events.py events --data /tmp/data/gt-hipexo-100
    .venv/bin/python training/bench/label_events.py anchor --data /tmp/data/gt-hipexo-100 \\
        --cache runs/fold-predictions/tctst-pre-vpos-avg-warp-w200
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from exo_train import data as D  # noqa: E402
from exo_train.baselines import ANGLE_CHANNEL, true_events  # noqa: E402
from exo_train.metrics import circ_err, g_to_phase  # noqa: E402


def events(a) -> dict:
    ds = D.load([a.data])
    ch = D.LAYOUTS[ds.layout].index(ANGLE_CHANNEL[ds.layout])
    rows: dict[str, list] = {}
    for s in ds.sessions:
        x = np.degrees(s.x[ch].astype(np.float64))
        for h in true_events(s):
            if h < a.span + 1 or h + a.span + 1 >= len(x) or not np.isfinite(x[h - a.span: h + a.span + 1]).all():
                continue
            t = D.TERRAINS[s.terrain[h]]
            # the highest of the three samples around the strike (labels made at another rate
            # fall between samples), and whether it is the highest of ±span samples
            pk = h - 1 + int(np.argmax(x[h - 1: h + 2]))
            at_max = x[pk] >= x[pk - a.span + 1: pk + a.span].max()
            # how far back it stays the highest value (capped at 2 s)
            back = 0
            while back < 2 * int(ds.rate_hz) and pk - back - 1 >= 0 and x[pk - back - 1] <= x[pk]:
                back += 1
            rows.setdefault(t, []).append((at_max, back, x[pk + 3] - x[pk]))
    out = {}
    print(f"| terrain | labelled heel strikes | within a sample of the highest {ANGLE_CHANNEL[ds.layout]} of ±{a.span} samples | "
          "highest of the last … samples (median; 5th percentile) | change 3 samples later (median, °) |")
    print("|---|---|---|---|---|")
    for t in D.TERRAINS:
        if t not in rows:
            continue
        r = np.array(rows[t], dtype=float)
        out[t] = {"strikes": len(r), "at_local_max": float(r[:, 0].mean()), "back_median": float(np.median(r[:, 1])),
                  "back_p5": float(np.percentile(r[:, 1], 5)), "drop3_median_deg": float(np.median(r[:, 2]))}
        o = out[t]
        print(f"| {t} | {o['strikes']} | {100 * o['at_local_max']:.1f} % | {o['back_median']:.0f}; {o['back_p5']:.0f} | "
              f"{o['drop3_median_deg']:+.2f} |")
    return out


def anchor(a) -> dict:
    caches = {p.stem: dict(np.load(p)) for p in sorted(Path(a.cache).glob("*.npz"))}
    if not caches:
        raise SystemExit(f"no *.npz in {a.cache}")
    L = int(a.window)
    prep = {}
    for subj, z in caches.items():
        w = D.windows(D.load([a.data], [subj]), L, 1)
        if not np.array_equal(w.ends, z["ends"]):
            raise SystemExit(f"{subj}: the cache's windows are not the look-back-{L} windows of {a.data}")
        tp = g_to_phase(w.g.T)[0]
        hs = np.zeros(len(tp), bool)
        hs[1:] = np.diff(tp) < -0.5
        last = np.maximum.accumulate(np.where(hs, np.arange(len(hs)), -1))[w.ends]
        prep[subj] = (w.ends - last, last >= w.start[w.ends])
    res = {}
    for d, k in [(0, 0)] + [(d, k) for d in a.delays for k in a.spans]:
        by = {}
        for subj, z in caches.items():
            dt, ok = prep[subj]
            ph, r = g_to_phase(z["g"])[0], z["g"][:, 2] / 100.0
            p = np.where(ok & (dt >= d) & (dt < k), dt * r, ph)
            m = z["walking"].astype(bool)
            by[subj] = float(100 * np.sqrt(np.mean(circ_err(p[m], g_to_phase(z["tg"])[0][m]) ** 2)))
        res[f"delay{d}_span{k}"] = by
        name = "the model alone" if k == 0 else f"told the labelled strike {d} samples late, for {k} samples"
        print(f"{name:55s} mean {np.mean(list(by.values())):.2f} %  " + " ".join(f"{s} {v:.2f}" for s, v in by.items()))
    return res


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    sub = p.add_subparsers(dest="cmd", required=True)
    e = sub.add_parser("events", help="labelled heel strikes against the leg angle, per terrain")
    e.add_argument("--data", required=True)
    e.add_argument("--span", type=int, default=8, help="samples each side a strike needs (default 8)")
    e.add_argument("--json", help="also write the numbers here")
    an = sub.add_parser("anchor", help="the oracle: a fold-prediction cache told where each labelled stride starts")
    an.add_argument("--data", required=True)
    an.add_argument("--cache", required=True, help="a fold_predictions.py cache folder")
    an.add_argument("--window", type=int, default=200, help="the cache's look-back (default 200)")
    an.add_argument("--delays", type=int, nargs="+", default=[0, 3, 5])
    an.add_argument("--spans", type=int, nargs="+", default=[15, 30, 50])
    an.add_argument("--json", help="also write the numbers here")
    a = p.parse_args(argv)
    out = events(a) if a.cmd == "events" else anchor(a)
    if a.json:
        Path(a.json).write_text(json.dumps(out, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
