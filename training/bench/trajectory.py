"""Planned against measured hip angle on held-out real walking — the paper's trajectory metric
(Section IV, Fig. 13) over all walking: every terrain and every transition, both hips, at the
phase the edge estimated, with the planner as the edge runs it.

For each fold of a benchmark (subject-wise; `folds.json`) and each of its test subjects:

- the fold's phase model (never trained on the subject) is run on every window of the subject's
  recordings, as the edge does; at sample n the planner aims at φ_{n+1} = φ̂_n + φ̂'_n and plans
  θ(φ_{n+1}) from the current curve, scored against the measured angle at n + 1 (RMSE in degrees
  and Pearson's r) on every walking sample (reference labels: walking, not standing);
- gait events are the edge's rule on φ̂ (`exo_train.stride.events`); strides are segmented and
  binned against φ̂, exactly what the device has.

Rows (strategies):
- `fleet-lw` — strategy 1 as the edge runs this model: fleet level-walking templates of the
  fold's other subjects (the model has no terrain head, so the planner stays on level walking);
- `fleet-terrain-oracle` — strategy 1 with the *reference* terrain switching the templates at
  once: an upper bound for any terrain recogniser (labelled oracle: it reads the labels);
- `last-stride` — the stride that just ended, replayed;
- `stepwise-stride` — the step-wise predictor (`exo_train.stride.StridePredictor`) trained on
  the fold's training subjects' strides (reference phase), early-stopped on its validation
  subject's, run at every heel strike of the reference leg on the last K strides (the paper's
  strategy 2);
- `stepwise` — the same predictor run at the heel strikes of both legs (every half cycle, on
  the last K cycles ending at that event), so a change of terrain reaches the plan half a
  stride sooner;
- `next-stride-oracle` — the stride that *follows* each event (either leg), binned against the
  edge's phase: what a perfect step-wise predictor would give, a floor set by the phase
  estimate and the within-stride variation (labelled oracle: it reads the future).
Before a row has its history (the first strides, after a stop) it plans from `fleet-lw`.

    .venv/bin/python training/bench/trajectory.py --data /tmp/data/gt-hipexo-100 \\
        --folds runs/bench-shift/folds.json --runs runs/bench-shift/runs/tcn-warp-shift-s1-w100 \\
        --out runs/trajectory

Resumable: the phase estimates (OUT/phase/foldK-SUBJECT.npz), the predictors (OUT/predictors/foldK.pt)
and the per-subject results (OUT/results/SUBJECT.json) are kept. Writes OUT/report.md,
OUT/summary.json and OUT/transition.png (planned and measured traces over a transition).
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
sys.path.insert(0, str(Path(__file__).resolve().parent))
from exo_train import data as D  # noqa: E402
from exo_train import stride as S  # noqa: E402
from exo_train.metrics import g_to_phase  # noqa: E402
from exo_train.models import TERRAINS  # noqa: E402

HARMONICS = 6  # the fleet templates' smoothing (`exo_gait::templates::HARMONICS`)
ROWS = ["fleet-lw", "fleet-terrain-oracle", "last-stride", "stepwise-stride", "stepwise", "next-stride-oracle"]


def log(msg: str) -> None:
    print(f"[{time.strftime('%H:%M:%S')}] {msg}", flush=True)


def joint_angles_deg(ds: D.Dataset, s: D.Session) -> np.ndarray:
    ch = [ds.channels.index(c) for c in D.JOINT_CHANNELS[ds.layout]]
    return np.degrees(s.x[ch].astype(np.float64))


def fleet_templates(ds: D.Dataset) -> dict[int, np.ndarray]:
    """Per terrain index, [2, GRID] mean curves of stable walking, Fourier-smoothed as
    `exo_gait::templates::templates_from_recordings`: the reference joint against its leg's
    phase, the other joint against the other leg's."""
    acc = {}
    for s in ds.sessions:
        a = joint_angles_deg(ds, s)
        stable = s.walking & ~s.transition
        for j, ph in enumerate([s.phase, s.phase_other if s.phase_other is not None else s.phase]):
            m = stable & np.isfinite(ph) & np.isfinite(a[j])
            for t in np.unique(s.terrain[m]):
                mm = m & (s.terrain == t)
                b = np.clip((ph[mm] * S.GRID).astype(int), 0, S.GRID - 1)
                sm, n = acc.setdefault((int(t), j), (np.zeros(S.GRID), np.zeros(S.GRID)))
                np.add.at(sm, b, a[j][mm])
                np.add.at(n, b, 1)
    f = S.fourier_matrix(HARMONICS)
    out = {}
    for t in range(len(TERRAINS)):
        if all((t, j) in acc and (acc[(t, j)][1] > 0).all() and acc[(t, j)][1].sum() >= 20 * S.GRID
               for j in range(2)):
            cur = np.stack([acc[(t, j)][0] / acc[(t, j)][1] for j in range(2)])
            out[t] = cur @ np.linalg.pinv(f).T @ f.T  # smoothed to HARMONICS harmonics
    return out


def at(curve: np.ndarray, phi: float) -> float:
    """θ at phase φ on the grid, linear between points, wrapping (`TrajectoryTemplate::angle_at`)."""
    x = (phi % 1.0) * S.GRID
    i = int(x) % S.GRID
    f = x - int(x)
    return (1 - f) * curve[i] + f * curve[(i + 1) % S.GRID]


def estimates(a, ds: D.Dataset, subject: str, run: Path, out: Path) -> list[tuple[np.ndarray, np.ndarray]]:
    """(φ̂, φ̂' in cycles per sample) per session of the subject, NaN where the model has no
    full window yet (or an input is not finite); cached."""
    from exo_train.train import evaluate_model, load_checkpoint, model_from_checkpoint

    if a.phase == "reference":
        return [(np.where(s.labelled, s.phase, np.nan).astype(np.float64), np.where(s.labelled, s.rate, np.nan))
                for s in ds.sessions]
    p = out / "phase" / f"{run.name}-{subject}.npz"  # a subject is a test subject of one fold, validation of another
    if p.exists():
        z = np.load(p)
        return [(z[f"phi{i}"], z[f"rate{i}"]) for i in range(int(z["n"]))]
    p.parent.mkdir(parents=True, exist_ok=True)
    ck = load_checkpoint(run / "ckpt" / "best.pt")
    model = model_from_checkpoint(ck)
    res = []
    for s in ds.sessions:
        one = D.Dataset(ds.layout, ds.rate_hz, [s])
        w = D.windows(one, ck["window"], 1, labelled_only=False)
        phi = np.full(len(s), np.nan)
        rate = np.full(len(s), np.nan)
        if len(w.ends):
            _, g, _ = evaluate_model(model, w)
            ph, r = g_to_phase(g)
            phi[w.ends] = ph
            rate[w.ends] = r / 100.0
        res.append((phi, rate))
    np.savez(p, n=len(res), **{f"phi{i}": r[0] for i, r in enumerate(res)},
             **{f"rate{i}": r[1] for i, r in enumerate(res)})
    return res


def predictor(a, ds: D.Dataset, fold: dict, k: int, out: Path) -> S.StridePredictor:
    p = out / "predictors" / f"fold{k}.pt"
    if p.exists():
        return S.predictor_from_checkpoint(torch.load(p, weights_only=False))
    p.parent.mkdir(parents=True, exist_ok=True)

    def strides_of(subjects):
        return [S.strides(joint_angles_deg(ds, s), s.phase, ds.rate_hz, offset=off)
                for s in ds.sessions if s.subject in subjects for off in (0.0, 0.5)]

    cfg = S.PredictorConfig(history=a.history, harmonics=a.harmonics, hidden=a.hidden)
    tr = S.samples(strides_of(fold["train"]), cfg.history)
    va = S.samples(strides_of(fold["val"]), cfg.history)
    log(f"fold {k + 1}: {len(tr[0])} training strides, {len(va[0])} validation strides")
    model, rec = S.fit_predictor(tr, va, cfg, seed=a.seed, log=lambda m: log(f"fold {k + 1}: {m}"))
    torch.save(S.predictor_checkpoint(model, rec), p)
    (p.with_suffix(".json")).write_text(json.dumps(rec, indent=1))
    return model


def plan(a, ds: D.Dataset, s: D.Session, phi: np.ndarray, rate: np.ndarray, fleet: dict,
         model: S.StridePredictor) -> dict[str, np.ndarray]:
    """Per row, the planned angles [2, N] (index n + 1 holds what was planned at n; NaN where
    nothing was planned)."""
    n = len(s)
    ang = joint_angles_deg(ds, s)
    lw = fleet[TERRAINS.index("LW")]
    K = model.cfg.history
    # At each event (sample index), per row, the curve planned from until the next event; None
    # where the row has no history there (it plans from the fleet template).
    at_event: dict[str, dict[int, np.ndarray | None]] = {
        r: {} for r in ("last-stride", "stepwise-stride", "stepwise", "next-stride-oracle")}
    for off in (0.0, 0.5):
        st = S.strides(ang, phi, ds.rate_hz, offset=off)
        keys, hist, durs = [], [], []
        for j, e in enumerate(st.end):
            e = int(e)
            one = S.history_ok(st, j, 1) and st.duration_s[j] <= 3.0
            if off == 0.0:
                at_event["last-stride"][e] = st.curves[j] if one else None
                at_event["stepwise-stride"][e] = None
            at_event["stepwise"][e] = None
            nxt_ok = j + 1 < len(st.start) and S.history_ok(st, j + 1, 1) and st.duration_s[j + 1] <= 3.0
            at_event["next-stride-oracle"][e] = st.curves[j + 1] if nxt_ok else None
            if S.history_ok(st, j, K):
                keys.append(e)
                hist.append(st.curves[j + 1 - K: j + 1])
                durs.append(st.duration_s[j + 1 - K: j + 1])
        if keys:
            with torch.no_grad():
                pr = model(torch.tensor(np.stack(hist), dtype=torch.float32),
                           torch.tensor(np.stack(durs), dtype=torch.float32),
                           torch.full((len(keys), 1), off)).numpy()
            for e, c in zip(keys, pr):
                at_event["stepwise"][e] = c
                if off == 0.0:
                    at_event["stepwise-stride"][e] = c
    out = {r: np.full((2, n), np.nan) for r in ROWS}
    cur: dict[str, np.ndarray | None] = {r: None for r in at_event}
    # With `--blend-ticks`, the switch to a new curve is blended: the jump between the last
    # target and the new curve's decays linearly over that many ticks. The edge switches at once
    # (blend 0): blending over 10 / 25 ticks raised the validation subjects' RMSE from 6.67° to
    # 6.81° / 6.99° (docs/trajectory-hipexo10).
    jump = {r: np.zeros(2) for r in at_event}
    since = {r: 10 ** 9 for r in at_event}
    last = {r: None for r in at_event}
    blend = a.blend_ticks
    for i in range(n - 1):
        switched = set()
        for r, evs in at_event.items():
            if i in evs and evs[i] is not cur[r]:
                cur[r] = evs[i]
                switched.add(r)
        if not (np.isfinite(phi[i]) and np.isfinite(rate[i])):
            cur = {r: None for r in cur}  # the edge's gap: the history starts again
            last = {r: None for r in cur}
            continue
        nxt = phi[i] + rate[i]
        oracle = fleet.get(int(s.terrain[i + 1]), lw)
        plans = [("fleet-lw", lw, True), ("fleet-terrain-oracle", oracle, True)]
        plans += [(r, c if c is not None else lw, c is None) for r, c in cur.items()]
        for row, c, template in plans:
            # Templates index the other joint by the other leg's phase (φ + 0.5, as the edge);
            # a stride curve holds both joints against the reference leg's phase.
            v = np.array([at(c[0], nxt), at(c[1], nxt + (0.5 if template else 0.0))])
            if row in at_event:
                if row in switched and blend > 0 and last[row] is not None:
                    jump[row], since[row] = last[row] - v, 0
                w = max(0.0, 1.0 - since[row] / blend) if blend > 0 else 0.0
                since[row] += 1
                v = v + w * jump[row]
                last[row] = v
            out[row][:, i + 1] = v
    return out


def score(pl: np.ndarray, meas: np.ndarray, m: np.ndarray) -> dict:
    p, y = pl[:, m].ravel(), meas[:, m].ravel()
    ok = np.isfinite(p) & np.isfinite(y)
    p, y = p[ok], y[ok]
    if len(p) < 10:
        return {"rmse_deg": None, "r": None, "samples": int(len(p))}
    return {"rmse_deg": float(np.sqrt(np.mean((p - y) ** 2))), "r": float(np.corrcoef(p, y)[0, 1]),
            "samples": int(len(p))}


def subject_result(a, ds: D.Dataset, subject: str, fold: dict, k: int, out: Path, fleet, model) -> dict:
    p = out / ("results" if a.on == "test" else "results-val") / f"{subject}.json"
    if p.exists():
        return json.loads(p.read_text())
    p.parent.mkdir(parents=True, exist_ok=True)
    sub = ds.select([subject])
    est = estimates(a, sub, subject, Path(a.runs) / f"fold{k}", out)
    acc = {r: [] for r in ROWS}
    meas_all, walk, terr, trans = [], [], [], []
    for s, (phi, rate) in zip(sub.sessions, est):
        pl = plan(a, ds, s, phi, rate, fleet, model)
        for r in ROWS:
            acc[r].append(pl[r])
        meas_all.append(joint_angles_deg(ds, s))
        walk.append(s.walking)
        terr.append(s.terrain)
        trans.append(s.transition)
    meas = np.concatenate(meas_all, axis=1)
    walk, terr, trans = np.concatenate(walk), np.concatenate(terr), np.concatenate(trans)
    res = {"subject": subject, "fold": k + 1, "rows": {}}
    for r in ROWS:
        pl = np.concatenate(acc[r], axis=1)
        row = {"all": score(pl, meas, walk), "stable": score(pl, meas, walk & ~trans),
               "transitions": score(pl, meas, walk & trans),
               "hip_l": score(pl[:1], meas[:1], walk), "hip_r": score(pl[1:], meas[1:], walk)}
        for t, name in enumerate(TERRAINS):
            if name != "ST":
                row[name] = score(pl, meas, walk & (terr == t))
        res["rows"][r] = row
    p.write_text(json.dumps(res, indent=1))
    return res


def adapted_result(a, ds: D.Dataset, subject: str, fold: dict, k: int, out: Path, fleet, model) -> dict:
    """Per-wearer adaptation of the step-wise predictor from the wearer's own strides, without a
    label: the first `--adapt-minutes` of the wearer's walking (whole trials, in the order of
    `learning_curve.walking_order`) cut and binned by the *edge's* phase estimate, exactly what
    the device measures; the fold's predictor fine-tuned on them (the last quarter of those
    strides for early stopping, the fold's predictor kept when no epoch beats it there);
    both scored on the wearer's held-out trials (the last repetition of every circuit)."""
    import learning_curve as LC

    # a subject is a test subject of one fold and the validation subject of another
    p = out / f"results-adapt-{a.adapt_minutes:g}{'-val' if a.on == 'val' else ''}" / f"{subject}.json"
    if p.exists():
        return json.loads(p.read_text())
    p.parent.mkdir(parents=True, exist_ok=True)
    sub = ds.select([subject])
    est = estimates(a, sub, subject, Path(a.runs) / f"fold{k}", out)
    order, held = LC.walking_order(sub.sessions)
    pool = set(LC.first_minutes(sub.sessions, order, a.adapt_minutes, ds.rate_hz))
    own = [S.strides(joint_angles_deg(ds, s), phi, ds.rate_hz, offset=off)
           for s, (phi, _) in zip(sub.sessions, est) if LC.trial_of(s.session) in pool for off in (0.0, 0.5)]
    h, d, o, y = S.samples(own, model.cfg.history)
    cut = int(0.75 * len(y))
    adapted, rec = S.fit_predictor((h[:cut], d[:cut], o[:cut], y[:cut]), (h[cut:], d[cut:], o[cut:], y[cut:]),
                                   init=model, epochs=60, lr=a.adapt_lr, patience=8, seed=a.seed)
    rows = {"fleet-lw": [], "stepwise": [], "stepwise-adapted": []}
    meas, walk = [], []
    for s, (phi, rate) in zip(sub.sessions, est):
        if LC.trial_of(s.session) not in held:
            continue
        base = plan(a, ds, s, phi, rate, fleet, model)
        mine = plan(a, ds, s, phi, rate, fleet, adapted)
        rows["fleet-lw"].append(base["fleet-lw"])
        rows["stepwise"].append(base["stepwise"])
        rows["stepwise-adapted"].append(mine["stepwise"])
        meas.append(joint_angles_deg(ds, s))
        walk.append(s.walking)
    m, w = np.concatenate(meas, axis=1), np.concatenate(walk)
    res = {"subject": subject, "fold": k + 1, "minutes": a.adapt_minutes, "pool_trials": sorted(pool),
           "held_trials": sorted(held), "strides": int(len(y)), "finetune": rec,
           "rows": {r: score(np.concatenate(v, axis=1), m, w) for r, v in rows.items()}}
    p.write_text(json.dumps(res, indent=1))
    return res


def figure(a, ds: D.Dataset, subject: str, fold: dict, k: int, out: Path, fleet, model) -> None:
    """Fig. 13 of the paper on real data: planned and measured left hip angle over the first
    transition of the subject's first session that has one."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    sub = ds.select([subject])
    est = estimates(a, sub, subject, Path(a.runs) / f"fold{k}", out)
    r4 = int(4 * ds.rate_hz)
    for s, (phi, rate) in zip(sub.sessions, est):
        # the first transition after at least 4 s of stable walking with estimates
        stable = s.walking & ~s.transition & np.isfinite(phi)
        idx = [i for i in np.flatnonzero(s.transition & s.walking)
               if i >= r4 and stable[i - r4: i].mean() > 0.9]
        if not idx:
            continue
        c = int(idx[0])
        lo, hi = c - r4, min(len(s), c + int(6 * ds.rate_hz))
        pl = plan(a, ds, s, phi, rate, fleet, model)
        t = np.arange(lo, hi) / ds.rate_hz
        fig, ax = plt.subplots(figsize=(10, 3.6))
        ax.plot(t, joint_angles_deg(ds, s)[0, lo:hi], "k", lw=2, label="measured")
        for r, st in (("fleet-lw", ":"), ("stepwise", "-")):
            ax.plot(t, pl[r][0, lo:hi], st, label=f"planned: {r}")
        tr = s.transition[lo:hi]
        ax.fill_between(t, *ax.get_ylim(), where=tr, color="0.9", label="transition")
        names = [TERRAINS[i] for i in np.unique(s.terrain[lo:hi])]
        ax.set(xlabel="s", ylabel="left hip angle (°)",
               title=f"{subject} {s.session}: {' / '.join(names)} (held out, fold {k + 1})")
        ax.legend(loc="upper right", fontsize=8)
        fig.tight_layout()
        fig.savefig(out / "transition.png", dpi=110)
        plt.close(fig)
        return


def mean_of(results: list[dict], row: str, part: str, key: str) -> float | None:
    v = [r["rows"][row][part][key] for r in results if r["rows"][row][part][key] is not None]
    return float(np.mean(v)) if v else None


def report(a, results: list[dict], out: Path, records: dict) -> None:
    parts = ["all", "stable", "transitions", "LW", "SA", "SD", "SLA", "SLD"]
    summary = {"rows": {r: {p: {"rmse_deg": mean_of(results, r, p, "rmse_deg"), "r": mean_of(results, r, p, "r")}
                            for p in parts} for r in ROWS},
               "subjects": [r["subject"] for r in results], "predictors": records}
    (out / "summary.json").write_text(json.dumps(summary, indent=1))
    fmt = lambda v, d=2: "–" if v is None else f"{v:.{d}f}"  # noqa: E731
    lines = ["# Planned against measured hip angle on held-out real walking", "",
             "Made by `training/bench/trajectory.py` (its docstring: the protocol). "
             f"Data `{a.data}`, phase models `{a.runs}`, folds `{a.folds}`. Every figure is each test "
             "subject scored once by its fold's models; nothing was chosen on test subjects. "
             "Mean over subjects of the RMSE (°) and Pearson's r over both hips, every walking sample.", "",
             "| strategy | all | r | stable | transitions | " + " | ".join(parts[3:]) + " |",
             "|---|---|---|---|---|" + "---|" * len(parts[3:])]
    for r in ROWS:
        m = summary["rows"][r]
        lines.append(f"| `{r}` | {fmt(m['all']['rmse_deg'])} | {fmt(m['all']['r'], 3)} | "
                     f"{fmt(m['stable']['rmse_deg'])} | {fmt(m['transitions']['rmse_deg'])} | "
                     + " | ".join(fmt(m[p]['rmse_deg']) for p in parts[3:]) + " |")
    lines += ["", "Per subject (all walking, RMSE ° / r):", "",
              "| subject | fold | " + " | ".join(f"`{r}`" for r in ROWS) + " |", "|---|---|" + "---|" * len(ROWS)]
    for res in results:
        lines.append(f"| {res['subject']} | {res['fold']} | " + " | ".join(
            f"{fmt(res['rows'][r]['all']['rmse_deg'])} / {fmt(res['rows'][r]['all']['r'], 3)}" for r in ROWS) + " |")
    lines += ["", "Step-wise predictors per fold (validation: the fold's validation subject, reference phase):", ""]
    for k, rec in sorted(records.items()):
        lines.append(f"- fold {k}: {rec['train_strides']} training strides, {rec['epochs']} epochs, validation "
                     f"{rec['val_rmse_deg']:.2f}° (last stride replayed: {rec['val_last_stride_rmse_deg']:.2f}°)")
    lines += ["", "![planned and measured over a transition](transition.png)", ""]
    (out / "report.md").write_text("\n".join(lines))
    log(f"wrote {out / 'report.md'}")


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--data", required=True, help="dataset folder (exo-dataset)")
    ap.add_argument("--folds", required=True, help="folds.json of the benchmark that trained --runs")
    ap.add_argument("--runs", required=True, help="folder of the fold models (foldK/ckpt/best.pt)")
    ap.add_argument("--out", required=True)
    ap.add_argument("--history", type=int, default=3, help="strides the predictor reads (K)")
    ap.add_argument("--harmonics", type=int, default=8)
    ap.add_argument("--hidden", type=int, default=128)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--blend-ticks", type=int, default=0,
                    help="blend the switch to a new curve over this many ticks (0: switch at once)")
    ap.add_argument("--adapt-minutes", type=float, default=0.0,
                    help="per-wearer adaptation: fine-tune each fold's predictor on the first M minutes of the "
                         "wearer's own strides (cut by the edge's phase, no labels) and score base and adapted on "
                         "the wearer's held-out trials (OUT/results-adapt-M)")
    ap.add_argument("--adapt-lr", type=float, default=5e-4)
    ap.add_argument("--on", choices=["test", "val"], default="test",
                    help="score each fold's test subjects (the report) or its validation subject (for "
                         "choosing planner settings without looking at a test subject)")
    ap.add_argument("--phase", choices=["edge", "reference"], default="edge",
                    help="plan at the fold model's estimate (what the edge has) or at the reference labels "
                         "(a diagnostic: what a perfect estimator would give)")
    ap.add_argument("--threads", type=int, default=2)
    a = ap.parse_args(argv)
    torch.set_num_threads(a.threads)
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    folds = json.loads(Path(a.folds).read_text())
    ds = D.load([a.data])
    results, records = [], {}
    for k, f in enumerate(folds):
        fleet = fleet_templates(ds.select(f["train"] + f["val"]))
        model = predictor(a, ds, f, k, out)
        records[k + 1] = json.loads((out / "predictors" / f"fold{k}.json").read_text())
        if a.adapt_minutes:
            for s in f[a.on]:
                res = adapted_result(a, ds, s, f, k, out, fleet, model)
                log(f"fold {k + 1} {s}: {res['strides']} own strides; " + ", ".join(
                    f"{r} {v['rmse_deg']:.2f}°" for r, v in res["rows"].items()))
                results.append(res)
            continue
        for s in f[a.on]:
            res = subject_result(a, ds, s, f, k, out, fleet, model)
            log(f"fold {k + 1} {s}: " + ", ".join(f"{r} {res['rows'][r]['all']['rmse_deg']:.2f}°" for r in ROWS))
            results.append(res)
        if k == 0 and a.on == "test" and not (out / "transition.png").exists():
            figure(a, ds, f["test"][0], f, k, out, fleet, model)
    if a.adapt_minutes:
        summary = {r: float(np.mean([x["rows"][r]["rmse_deg"] for x in results])) for r in results[0]["rows"]}
        rel = [x["rows"]["stepwise-adapted"]["rmse_deg"] / x["rows"]["stepwise"]["rmse_deg"] - 1 for x in results]
        summary["adapted_vs_stepwise_pct"] = {"mean": 100 * float(np.mean(rel)), "worst": 100 * float(np.max(rel)),
                                              "better": int(sum(r < 0 for r in rel)), "subjects": len(rel)}
        (out / f"summary-adapt-{a.adapt_minutes:g}{'-val' if a.on == 'val' else ''}.json").write_text(
            json.dumps(summary, indent=1))
        log(f"after {a.adapt_minutes:g} min of the wearer's own strides: {summary}")
        return
    if a.on == "val":
        summary = {r: {p: mean_of(results, r, p, "rmse_deg") for p in ("all", "stable", "transitions")}
                   for r in ROWS}
        (out / "summary-val.json").write_text(json.dumps(summary, indent=1))
        log("validation subjects: " + ", ".join(f"{r} {v['all']:.2f}°" for r, v in summary.items()))
        return
    report(a, results, out, records)


if __name__ == "__main__":
    main()
