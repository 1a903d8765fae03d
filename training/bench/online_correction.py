"""On-device adaptation, offline: a per-wearer correction of the model's phase learned online
from the wearer's own retrospective labels, as a device could run it.

For each fold of a benchmark and each of its test subjects (so the model never saw the wearer),
the wearer's recordings are replayed in walking order (`learning_curve.walking_order`: the
adaptation pool, then the held-out last repetitions). The fold's model estimates the phase at
every sample; a correction Δφ(φ̂) = θ · [1, cos 2πφ̂, sin 2πφ̂, …, cos 2πKφ̂, sin 2πKφ̂] is added
to it. θ is fitted by recursive least squares with forgetting on (φ̂, φ_retro) pairs, each
stride's pairs entering only when that stride has ended (a retrospective label exists only
then): φ_retro is the cloud labeller's label (`exo-cloud labels write`, calibrated on the fold's
training subjects; the device would run the same detector over its last strides). Scored
against the reference labels on the held-out trials, base and corrected, every sample from the
first full window on.

    .venv/bin/python training/bench/online_correction.py --data /tmp/data/gt-hipexo-100 \\
        --runs runs/bench-shift/runs/tcn-warp-shift-w100 --folds runs/bench-shift/folds.json \\
        --labels runs/curve/tcn-warp-shift/labels --out runs/online/tcn-warp-shift

Resumable: one JSON per subject in OUT (the predictions are cached as OUT/pred-SUBJECT.npz).
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
sys.path.insert(0, str(Path(__file__).resolve().parent))
from exo_train import data as D  # noqa: E402
from exo_train.train import evaluate_model, load_checkpoint, model_from_checkpoint  # noqa: E402
from finetune_real import retrospective  # noqa: E402
from learning_curve import trial_of, walking_order  # noqa: E402

ROOT = Path(__file__).resolve().parents[2]


def wrap(x: np.ndarray) -> np.ndarray:
    """A phase difference in cycles, into [−0.5, 0.5)."""
    return (x + 0.5) % 1.0 - 0.5


def features(phi: np.ndarray, k: int) -> np.ndarray:
    a = 2 * np.pi * np.asarray(phi, np.float64)
    cols = [np.ones_like(a)]
    for j in range(1, k + 1):
        cols += [np.cos(j * a), np.sin(j * a)]
    return np.stack(cols, -1)


class Rls:
    """Recursive least squares with exponential forgetting `lam` per pair and a prior of
    `prior` cycles on every coefficient (θ starts at 0: the correction starts as none)."""

    def __init__(self, n: int, lam: float, prior: float):
        self.theta = np.zeros(n)
        self.p = np.eye(n) * prior**2
        self.lam = lam

    def update(self, f: np.ndarray, y: float) -> None:
        pf = self.p @ f
        k = pf / (self.lam + f @ pf)
        self.theta += k * (y - f @ self.theta)
        self.p = (self.p - np.outer(k, pf)) / self.lam


def strides_ends(retro_phase: np.ndarray) -> list[tuple[int, int]]:
    """(start, end) of every stride the retrospective labels delimit (a wrap from ≈1 to ≈0)."""
    p = retro_phase
    ok = np.isfinite(p)
    wraps = [i for i in range(1, len(p)) if ok[i] and ok[i - 1] and p[i] - p[i - 1] < -0.5]
    return list(zip(wraps[:-1], wraps[1:]))


def replay(sessions, preds, retros, held: set[str], k: int, lam: float, prior: float, every: int) -> dict:
    """The replay of one wearer: base and corrected errors on the held-out sessions."""
    rls = Rls(2 * k + 1, lam, prior)
    err_base, err_corr = [], []
    for s in sessions:
        phi_hat, valid = preds[s.session]
        retro = retros.get(s.session)
        corr = phi_hat.copy()
        # Strides whose retrospective labels complete at sample b update θ from b on.
        updates = {b: (a, b) for a, b in strides_ends(retro)} if retro is not None else {}
        for i in range(len(phi_hat)):
            if valid[i]:
                corr[i] = (phi_hat[i] + features(phi_hat[i:i + 1], k)[0] @ rls.theta) % 1.0
            if i in updates:
                a, b = updates[i]
                for j in range(a, b, every):
                    if valid[j] and np.isfinite(retro[j]):
                        rls.update(features(phi_hat[j:j + 1], k)[0], float(wrap(retro[j] - phi_hat[j])))
        if trial_of(s.session) in held:
            m = valid & s.walking & np.isfinite(s.phase)
            err_base.append(wrap(phi_hat[m] - s.phase[m]))
            err_corr.append(wrap(corr[m] - s.phase[m]))
    eb, ec = np.concatenate(err_base), np.concatenate(err_corr)
    return {"base_pct": float(100 * np.sqrt(np.mean(eb**2))), "corrected_pct": float(100 * np.sqrt(np.mean(ec**2))),
            "samples": int(len(eb)), "theta": rls.theta.tolist()}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--data", type=Path, required=True)
    p.add_argument("--runs", type=Path, required=True, help="a benchmark method's run folder (fold0, fold1, …)")
    p.add_argument("--folds", type=Path, required=True)
    p.add_argument("--labels", type=Path, required=True,
                   help="folder of the relabelled folds (fold<k>/, cal-fold<k>.json; made when missing)")
    p.add_argument("--harmonics", type=int, default=2)
    p.add_argument("--forget", type=float, default=0.9995, help="RLS forgetting factor per pair")
    p.add_argument("--prior", type=float, default=0.02, help="prior std of each coefficient, cycles")
    p.add_argument("--every", type=int, default=2, help="use every N-th sample of a completed stride")
    p.add_argument("--exo-cloud", type=Path, default=ROOT / "target" / "debug" / "exo-cloud")
    p.add_argument("--out", type=Path, required=True)
    a = p.parse_args(argv)
    torch.set_num_threads(1)
    folds = json.loads(a.folds.read_text())
    a.out.mkdir(parents=True, exist_ok=True)
    rows = []
    for k, fold in enumerate(folds):
        lab = retrospective(a.data, fold, k, a.labels, a.exo_cloud)
        ck = None
        for s in fold["test"]:
            sessions = D.load(a.data, subjects=[s]).sessions
            order, held = walking_order(sessions)
            rank = {t: i for i, t in enumerate(order + held)}
            sessions = sorted([x for x in sessions if trial_of(x.session) in rank],
                              key=lambda x: (rank[trial_of(x.session)], x.session))
            cache = a.out / f"pred-{s}.npz"
            if cache.exists():
                z = np.load(cache)
                preds = {x.session: (z[f"{x.session}/phi"], z[f"{x.session}/ok"]) for x in sessions}
            else:
                ck = ck or load_checkpoint(a.runs / f"fold{k}" / "ckpt" / "best.pt")
                model = model_from_checkpoint(ck)
                preds = {}
                for x in sessions:
                    w = D.windows(D.Dataset(ck["layout"], float(ck["rate_hz"]), [x]), ck["window"], 1,
                                  labelled_only=False)
                    _, g, _ = evaluate_model(model, w)
                    phi = np.zeros(len(x), np.float64)
                    ok = np.zeros(len(x), bool)
                    local = w.ends  # one session: its window ends are its own sample indices
                    phi[local] = (np.arctan2(g[:, 1], g[:, 0]) / (2 * np.pi)) % 1.0
                    ok[local] = True
                    preds[x.session] = (phi, ok)
                np.savez(cache, **{f"{n}/phi": v[0] for n, v in preds.items()},
                         **{f"{n}/ok": v[1] for n, v in preds.items()})
            retros = {x.session: x.phase for x in D.load(lab, subjects=[s]).sessions}
            r = replay(sessions, preds, retros, set(held), a.harmonics, a.forget, a.prior, a.every)
            r.update(subject=s, fold=k)
            rows.append(r)
            print(f"{s}: {r['base_pct']:.2f} → {r['corrected_pct']:.2f} % "
                  f"({100 * (r['corrected_pct'] / r['base_pct'] - 1):+.1f} %)", flush=True)
    rel = np.array([100 * (r["corrected_pct"] / r["base_pct"] - 1) for r in rows])
    summary = {"rows": rows, "relative_mean_pct": float(rel.mean()), "worst_pct": float(rel.max()),
               "settings": {"harmonics": a.harmonics, "forget": a.forget, "prior": a.prior, "every": a.every}}
    (a.out / f"summary-k{a.harmonics}-l{a.forget}-p{a.prior}.json").write_text(json.dumps(summary, indent=1))
    print(f"mean relative {rel.mean():+.1f} %, worst {rel.max():+.1f} %")
    return 0


if __name__ == "__main__":
    sys.exit(main())
