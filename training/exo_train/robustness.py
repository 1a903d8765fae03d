"""Wearer-shift robustness: how much a model's phase error grows when the recordings of its
test wearers are shifted the way real wearers differ from the training wearers.

Each shift is applied alone to every session of the scored subjects, and every model (and the
time-based reference estimators) is scored on the shifted data over the same samples:

- hip encoder offset (donning, posture, calibration: offsets of several degrees up to 10–15°
  are normal), both hips and the reference (left) hip alone;
- hip angle gain (range of motion, encoder scale): angle and joint velocity scaled together;
- pelvis IMU mounting rotation about each sensor axis, accelerometer and gyroscope rotated
  together;
- gyroscope bias on every axis, accelerometer bias on every axis;
- cadence ±15 %: the recording time-warped as the same motion done faster or slower (joint
  velocities and gyroscopes scale with the speed, the accelerometers' motion part with its
  square, about a 1 s moving mean that carries gravity), the labels warped with it;
- sensor noise ×2: white noise added so that each channel's noise standard deviation doubles
  (the noise level is estimated from the residual of a 5-sample moving average, an upper bound
  since it holds some signal curvature);
- one channel dead: each channel in turn reads 0.

`run_robustness` is resumable: every (model, shift) result is a JSON file in `OUT/results/`.
"""
from __future__ import annotations

import json
import math
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from . import data as D


@dataclass(frozen=True)
class Shift:
    """One perturbation of the recordings."""

    key: str  # file-safe id, e.g. "offset-both-0.2"
    group: str  # the table's row group, e.g. "hip encoder offset, both hips"
    size: float
    label: str  # the size as printed, e.g. "0.2 rad"
    headline: bool  # a size the acceptance bar is stated at (0.2 rad, 10°, ±15 %, every single-size shift)


def _angles(layout: str) -> tuple[list[int], list[int], int]:
    """Indices of the hip/thigh angle channels, their velocity channels, and the reference
    (left) angle."""
    names = D.LAYOUTS[layout]
    ang = [i for i, n in enumerate(names) if n.endswith("_pos_rad") or n.endswith("_pitch")]
    vel = [i for i, n in enumerate(names) if "_vel_" in n]
    from .baselines import ANGLE_CHANNEL

    return ang, vel, names.index(ANGLE_CHANNEL[layout])


def _imu(layout: str, segment: str = "pelvis") -> tuple[list[int], list[int]]:
    names = D.LAYOUTS[layout]
    acc = [names.index(f"{segment}_acc_{a}") for a in "xyz"]
    gyro = [names.index(f"{segment}_gyro_{a}") for a in "xyz"]
    return acc, gyro


def shifts(layout: str) -> list[Shift]:
    """Every shift of the table for a layout, in the order of the report."""
    out = []
    for both, grp in ((True, "hip encoder offset, both hips"), (False, "hip encoder offset, left hip alone")):
        for a in (0.05, 0.1, 0.2, 0.3):
            out.append(Shift(f"offset-{'both' if both else 'left'}-{a}", grp, a, f"{a} rad", a == 0.2))
    for g in (-20, -10, 10, 20):
        out.append(Shift(f"gain{g:+d}", "hip angle gain (both hips)", g / 100, f"{g:+d} %", abs(g) == 20))
    for axis in "xyz":
        for deg in (5, 10, 20):
            out.append(Shift(f"rot-{axis}-{deg}", f"pelvis IMU mounting rotation about {axis}", deg,
                             f"{deg}°", deg == 10))
    out.append(Shift("gyro-bias-0.05", "gyroscope bias (every axis)", 0.05, "0.05 rad/s", True))
    out.append(Shift("acc-bias-0.3", "accelerometer bias (every axis)", 0.3, "0.3 m/s²", True))
    for c in (-15, 15):
        out.append(Shift(f"cadence{c:+d}", "cadence", c / 100, f"{c:+d} %", True))
    out.append(Shift("noise-x2", "sensor noise", 2.0, "×2", True))
    for i, n in enumerate(D.LAYOUTS[layout]):
        out.append(Shift(f"dead-{n}", "one channel dead (reads 0)", float(i), n, True))
    return out


def rotation(axis: str, deg: float) -> np.ndarray:
    """The rotation matrix of `deg` degrees about a sensor axis."""
    a = math.radians(deg)
    c, s = math.cos(a), math.sin(a)
    i = "xyz".index(axis)
    j, k = [m for m in range(3) if m != i]
    r = np.eye(3)
    r[j, j], r[j, k], r[k, j], r[k, k] = c, -s, s, c
    return r


def _moving_mean(x: np.ndarray, n: int) -> np.ndarray:
    """Centred moving mean over `n` samples, NaN-tolerant, edges over what there is."""
    ok = np.isfinite(x)
    k = np.ones(max(n, 1))
    num = np.convolve(np.where(ok, x, 0.0), k, mode="same")
    den = np.convolve(ok.astype(np.float64), k, mode="same")
    return num / np.maximum(den, 1.0)


def noise_std(x: np.ndarray) -> float:
    """A channel's white-noise level: the residual of a 5-sample moving average, whose variance
    is 0.8 σ² for white noise (an upper bound: it keeps some signal curvature)."""
    r = x - _moving_mean(x, 5)
    r = r[np.isfinite(r)]
    return float(np.std(r) / math.sqrt(0.8)) if r.size else 0.0


def warp(s: D.Session, f: float, layout: str, rate_hz: float) -> D.Session:
    """The session as the same motion done `f` times faster (f = 1.15: cadence +15 %)."""
    n = len(s)
    m = int((n - 1) / f) + 1
    pos = np.arange(m) * f
    lo = np.floor(pos).astype(np.int64)
    hi = np.minimum(lo + 1, n - 1)
    fr = (pos - lo).astype(np.float64)

    def lerp(a):
        a = a.astype(np.float64)
        return a[..., lo] * (1 - fr) + a[..., hi] * fr

    x = lerp(s.x)
    order = D.derivative_order(layout)
    for c, o in enumerate(order):
        if o == 1:
            x[c] *= f
        elif o == 2:
            mean = _moving_mean(x[c], int(rate_hz))
            x[c] = mean + f * f * (x[c] - mean)
    near = np.where(fr < 0.5, lo, hi)

    def phase_lerp(p):
        if p is None:
            return None
        a = 2 * np.pi * p.astype(np.float64)
        c, sn = lerp(np.cos(a)), lerp(np.sin(a))
        return ((np.arctan2(sn, c) / (2 * np.pi)) % 1.0).astype(np.float32)

    def rate_lerp(r):
        return None if r is None else (lerp(r) * f).astype(np.float32)

    return D.Session(s.subject, s.session, x.astype(np.float32), phase_lerp(s.phase), rate_lerp(s.rate),
                     s.terrain[near], s.transition[near], phase_lerp(s.phase_other), rate_lerp(s.rate_other))


def apply(shift: Shift, s: D.Session, layout: str, rate_hz: float, rng: np.random.Generator) -> D.Session:
    """The session with `shift` applied (labels unchanged except for the cadence warp)."""
    if shift.key.startswith("cadence"):
        return warp(s, 1.0 + shift.size, layout, rate_hz)
    x = s.x.astype(np.float64).copy()
    ang, vel, ref = _angles(layout)
    if shift.key.startswith("offset-"):
        for i in (ang if "-both-" in shift.key else [ref]):
            x[i] += shift.size
    elif shift.key.startswith("gain"):
        for i in ang + vel:
            x[i] *= 1.0 + shift.size
    elif shift.key.startswith("rot-"):
        r = rotation(shift.key.split("-")[1], shift.size)
        for tri in _imu(layout):
            x[tri] = r @ x[tri]
    elif shift.key.startswith("gyro-bias"):
        x[_imu(layout)[1]] += shift.size
    elif shift.key.startswith("acc-bias"):
        x[_imu(layout)[0]] += shift.size
    elif shift.key == "noise-x2":
        # σ_total = 2 σ: add independent noise of √3 σ.
        for c in range(x.shape[0]):
            x[c] += math.sqrt(3.0) * noise_std(x[c]) * rng.standard_normal(x.shape[1])
    elif shift.key.startswith("dead-"):
        x[int(shift.size)] = 0.0
    else:
        raise ValueError(f"unknown shift {shift.key!r}")
    return D.Session(s.subject, s.session, x.astype(np.float32), s.phase, s.rate, s.terrain, s.transition,
                     s.phase_other, s.rate_other)


def shifted(ds: D.Dataset, shift: Shift | None, seed: int = 0) -> D.Dataset:
    if shift is None:
        return ds
    rng = np.random.default_rng(seed)
    return D.Dataset(ds.layout, ds.rate_hz, [apply(shift, s, ds.layout, ds.rate_hz, rng) for s in ds.sessions],
                     ds.sources)


def random_shifts(x, layout: str, a: float, gen):
    """Training augmentation: the shifts above drawn at random per window of a batch `x`
    [B, C, L] (raw SI units), scaled by `a` (`train.RunConfig.shift_aug`): hip offsets common
    to both hips U(±0.3·a) rad plus U(±0.1·a) per hip, a gain U(1 ± 0.2·a) on the angles and
    joint velocities, the pelvis IMU rotated by U(±20·a)° about each axis (accelerometer and
    gyroscope together) with biases N(0, 0.05·a) rad/s and N(0, 0.3·a) m/s² per axis."""
    import torch

    B = x.shape[0]
    dt = x.dtype
    u = lambda *shape: 2 * torch.rand(*shape, generator=gen, dtype=dt) - 1  # noqa: E731
    x = x.clone()
    ang, vel, _ = _angles(layout)
    if ang:
        common = 0.3 * a * u(B, 1)
        x[:, ang, :] += (common + 0.1 * a * u(B, len(ang)))[:, :, None]
        gain = 1 + 0.2 * a * u(B, 1, 1)
        x[:, ang + vel, :] *= gain
    try:
        acc, gyro = _imu(layout)
    except ValueError:  # a layout without a pelvis IMU
        return x
    ang3 = torch.deg2rad(20 * a * u(B, 3))
    c, s = torch.cos(ang3), torch.sin(ang3)
    one, zero = torch.ones(B, dtype=dt), torch.zeros(B, dtype=dt)
    rx = torch.stack([one, zero, zero, zero, c[:, 0], -s[:, 0], zero, s[:, 0], c[:, 0]], 1).view(B, 3, 3)
    ry = torch.stack([c[:, 1], zero, s[:, 1], zero, one, zero, -s[:, 1], zero, c[:, 1]], 1).view(B, 3, 3)
    rz = torch.stack([c[:, 2], -s[:, 2], zero, s[:, 2], c[:, 2], zero, zero, zero, one], 1).view(B, 3, 3)
    r = rz @ ry @ rx
    for tri, bias in ((acc, 0.3), (gyro, 0.05)):
        v = r @ x[:, tri, :]
        x[:, tri, :] = v + bias * a * torch.randn(B, 3, 1, generator=gen, dtype=dt)
    return x


def random_dead(x, p: float, gen):
    """Training augmentation against a dead sensor channel (`train.RunConfig.dead_aug`): in each
    window of a batch `x` [B, C, L] (raw SI units), with probability `p`, one channel drawn
    uniformly dies — for the whole window or from a random sample on (half each), reading 0 or
    stuck at its last live value (half each): a broken wire, an encoder that stops counting, a
    bus that keeps its last frame."""
    import torch

    B, C, L = x.shape
    hit = torch.rand(B, generator=gen) < p
    if not bool(hit.any()):
        return x
    x = x.clone()
    chan = torch.randint(0, C, (B,), generator=gen)
    whole = torch.rand(B, generator=gen) < 0.5
    start = torch.where(whole, torch.zeros(B, dtype=torch.long), torch.randint(0, L, (B,), generator=gen))
    stuck = torch.rand(B, generator=gen) < 0.5
    for b in torch.nonzero(hit).flatten().tolist():
        c, t0 = int(chan[b]), int(start[b])
        held = x[b, c, t0 - 1] if (bool(stuck[b]) and t0 > 0) else 0.0
        x[b, c, t0:] = held
    return x


# ---------------------------------------------------------------------------------------------
# Scoring


@dataclass
class Scored:
    """A row of the table: a model (one checkpoint for every subject, or one per fold) or a
    reference estimator."""

    name: str
    kind: str  # "model" | "tbe-oracle" | "tbe"
    # subject → checkpoint, "*" for every subject (None: a reference estimator)
    checkpoints: dict[str, Path] | None = None
    in_sample: bool = False  # the scored subjects were among its training subjects


def resolve_checkpoint(path: Path) -> Path:
    """An exported model folder (its `checkpoint.pt`), a fit run folder (`ckpt/best.pt`) or a
    checkpoint file."""
    path = Path(path)
    for c in (path / "checkpoint.pt", path / "ckpt" / "best.pt", path):
        if c.is_file():
            return c
    raise FileNotFoundError(f"{path}: no checkpoint.pt, ckpt/best.pt or checkpoint file")


def _score_model(ck_by_subject: dict[str, Path], ds: D.Dataset, stride: int, lmax: int, threads: int) -> dict:
    import torch

    from .api import metrics_of
    from .train import evaluate_model, load_checkpoint, model_from_checkpoint

    torch.set_num_threads(threads)
    per: dict[str, dict] = {}
    by_ck: dict[Path, list[str]] = {}
    for subj, ck in ck_by_subject.items():
        by_ck.setdefault(ck, []).append(subj)
    for ck_path, subjects in by_ck.items():
        ck = load_checkpoint(ck_path)
        sub = ds.select(subjects)
        if (sub.layout, sub.rate_hz) != (ck["layout"], float(ck["rate_hz"])):
            raise D.DataError(f"{ck_path}: model is {ck['layout']} at {ck['rate_hz']} Hz; data are "
                              f"{sub.layout} at {sub.rate_hz} Hz")
        w = D.windows(sub, ck["window"], stride)
        # Like for like: every model scored from the longest look-back's first window on.
        w.ends = w.ends[(w.ends - w.start[w.ends]) >= lmax - 1]
        _, g, t = evaluate_model(model_from_checkpoint(ck), w)
        m = metrics_of(w, g, t, by_subject=True)
        per.update(m["by_subject"])
    return per


def _score_reference(kind: str, ds: D.Dataset, lmax: int, event_phase: float) -> dict:
    from . import baselines as B
    from .benchmark import _metrics_on

    per = {}
    for subj in ds.subjects:
        ss = ds.select([subj]).sessions
        phis, rates = [], []
        for s in ss:
            if kind == "tbe-oracle":
                p, r = B.tbe(len(s), B.true_events(s), rate_hz=ds.rate_hz)
            else:
                p, r = B.tbe(len(s), B.peak_events(B.angle_of(s, ds.layout), ds.rate_hz), event_phase,
                             rate_hz=ds.rate_hz)
            phis.append(p)
            rates.append(r)
        per[subj] = _metrics_on(ss, phis, rates, lmax)
    return per


def _mean(per: dict, key: str) -> float:
    v = [m[key] for m in per.values() if key in m]
    return float(np.mean(v)) if v else float("nan")


KEYS = ["phase_rmse_pct", "stable_phase_rmse_pct", "transition_phase_rmse_pct", "SD_phase_rmse_pct",
        "LW_phase_rmse_pct"]


def run_robustness(rows: list[Scored], data_dirs, subjects: list[str] | None, out: Path, stride: int = 4,
                   threads: int = 1, seed: int = 0, only: list[str] | None = None, progress: bool = True) -> dict:
    """Scores every row on the clean and on each shifted copy of the data; writes
    `OUT/results/<row>/<shift>.json` (skipped when present), `OUT/robustness.json` and
    `OUT/report.md` (with `OUT/robustness.png`)."""
    from tqdm import tqdm

    from . import baselines as B
    from .train import load_checkpoint

    out = Path(out)
    ds = D.load(data_dirs, subjects)
    subjects = ds.subjects
    lmax = 1
    for ck in {c for r in rows for c in (r.checkpoints or {}).values()}:  # each file read once
        lmax = max(lmax, int(load_checkpoint(ck)["window"]))
    todo = [None] + [s for s in shifts(ds.layout) if only is None or s.key in only or s.group in only]
    # The causal detector's event phase, calibrated on the scored subjects' clean recordings
    # (only when that row is scored: the detector runs over every sample in Python).
    event_phase = B.calibrate_event_phase(ds.sessions, ds.layout, ds.rate_hz) \
        if any(r.kind == "tbe" for r in rows) else 0.0
    res: dict[str, dict[str, dict]] = {}
    jobs = [(r, s) for s in todo for r in rows]
    bar = tqdm(total=len(jobs), desc="robustness", unit="run", disable=not progress)
    cache: tuple[str | None, D.Dataset] | None = None
    for r, s in jobs:
        key = "clean" if s is None else s.key
        p = out / "results" / r.name / f"{key}.json"
        if p.exists():
            per = json.loads(p.read_text())["by_subject"]
        else:
            if cache is None or cache[0] != key:
                cache = (key, shifted(ds, s, seed))
            t0 = time.time()
            dss = cache[1]
            if r.kind == "model":
                cks = {k: r.checkpoints.get(k, r.checkpoints.get("*")) for k in subjects}
                per = _score_model({k: v for k, v in cks.items() if v is not None}, dss, stride, lmax,
                                   threads)
            else:
                per = _score_reference(r.kind, dss, lmax, event_phase)
            p.parent.mkdir(parents=True, exist_ok=True)
            p.write_text(json.dumps({"row": r.name, "shift": key, "stride": stride, "window_from": lmax,
                                     "seconds": time.time() - t0, "by_subject": per}, indent=1))
        res.setdefault(r.name, {})[key] = per
        bar.update(1)
    bar.close()
    summary = summarise(rows, todo, res, subjects, stride, lmax)
    (out / "robustness.json").write_text(json.dumps(summary, indent=1))
    write_report(summary, out)
    return summary


def summarise(rows: list[Scored], todo: list, res: dict, subjects: list[str], stride: int, lmax: int) -> dict:
    table = []
    for s in todo:
        key = "clean" if s is None else s.key
        line = {"shift": key, "group": "none" if s is None else s.group, "size": "" if s is None else s.label,
                "headline": s is not None and s.headline, "rows": {}}
        for r in rows:
            per = res[r.name][key]
            clean = res[r.name]["clean"]
            d = {k: _mean(per, k) for k in KEYS}
            base = _mean(clean, "phase_rmse_pct")
            d["relative_pct"] = 100.0 * (d["phase_rmse_pct"] / base - 1.0) if base > 0 else float("nan")
            d["by_subject"] = {subj: per[subj]["phase_rmse_pct"] for subj in per if "phase_rmse_pct" in per[subj]}
            line["rows"][r.name] = d
        table.append(line)
    return {"subjects": subjects, "stride": stride, "window_from": lmax,
            "rows": [{"name": r.name, "kind": r.kind, "in_sample": r.in_sample} for r in rows], "table": table,
            "bar_relative_pct": 10.0}


def write_report(summary: dict, out: Path) -> None:
    rows = summary["rows"]
    names = [r["name"] for r in rows]
    lines = ["# Wearer-shift robustness", "",
             f"Subjects: {', '.join(summary['subjects'])}; every {summary['stride']}th sample from the "
             f"{summary['window_from']}th of each session on (the same samples for every row). Phase RMSE in % "
             "of the gait cycle over all walking, mean over subjects; in brackets the change relative to the same "
             "row on the clean recordings. **Bold**: a headline size (0.2 rad, 10°, ±15 %, and every single-size "
             f"shift) that costs more than +{summary['bar_relative_pct']:.0f} % relative.", ""]
    for r in rows:
        if r["in_sample"]:
            lines.append(f"- `{r['name']}` was trained on these subjects: its figures are **in-sample** (its "
                         "relative changes still measure what each shift costs it).")
        elif r["kind"] == "model":
            lines.append(f"- `{r['name']}`: each subject scored by a model that never saw it.")
        else:
            lines.append(f"- `{r['name']}`: " + ("time-based estimation from the true heel strikes (labels, so "
                                                "only the cadence warp moves it)" if r["kind"] == "tbe-oracle"
                                                else "time-based estimation from a causal hip-angle peak detector "
                                                     "(its event phase calibrated on these subjects' clean "
                                                     "recordings)"))
    lines += ["", "| shift | size | " + " | ".join(names) + " |", "|---|---|" + "---|" * len(names)]
    worst: dict[str, tuple[float, str]] = {}
    for line in summary["table"]:
        cells = []
        for n in names:
            d = line["rows"][n]
            rel = d["relative_pct"]
            if not np.isfinite(d["phase_rmse_pct"]):
                # No estimate at all (a time-based estimator whose angle channel is dead).
                txt, rel = "no estimate", float("inf")
            else:
                txt = f"{d['phase_rmse_pct']:.2f}" + ("" if line["shift"] == "clean" else f" ({rel:+.0f} %)")
            if line["headline"] and not rel <= summary["bar_relative_pct"]:
                txt = f"**{txt}**"
            if line["headline"] and (n not in worst or rel > worst[n][0]):
                worst[n] = (rel, f"{line['group']} {line['size']}")
            cells.append(txt)
        lines.append(f"| {line['group']} | {line['size']} | " + " | ".join(cells) + " |")
    lines += ["", "Headline shifts within the bar (≤ +{:.0f} % relative), per row:".format(summary["bar_relative_pct"]), ""]
    for n in names:
        hs = [ln for ln in summary["table"] if ln["headline"]]
        ok = sum(ln["rows"][n]["relative_pct"] <= summary["bar_relative_pct"] for ln in hs)
        w = worst.get(n)
        worst_txt = "" if not w else f"; worst {w[1]} (" + ("no estimate" if not np.isfinite(w[0]) else
                                                             f"{w[0]:+.0f} %") + ")"
        lines.append(f"- `{n}`: {ok} of {len(hs)}{worst_txt}")
    lines += ["", "![relative change per shift](robustness.png)", "",
              "Made by `exo-train robustness` (numbers in `robustness.json`, per subject and shift in `results/`)."]
    (out / "report.md").write_text("\n".join(lines) + "\n")
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt

        tab = [ln for ln in summary["table"] if ln["shift"] != "clean"]
        fig, ax = plt.subplots(figsize=(10, 0.22 * len(tab) + 1.5))
        y = np.arange(len(tab))
        h = 0.8 / max(len(names), 1)
        for i, n in enumerate(names):
            ax.barh(y + i * h, [ln["rows"][n]["relative_pct"] for ln in tab], height=h, label=n)
        ax.axvline(summary["bar_relative_pct"], color="k", lw=0.8, ls="--")
        ax.set_yticks(y + 0.4 - h / 2)
        ax.set_yticklabels([f"{ln['group']} {ln['size']}" for ln in tab], fontsize=6)
        ax.invert_yaxis()
        ax.set_xlabel("phase RMSE change relative to clean recordings (%)")
        ax.legend(fontsize=7)
        fig.tight_layout()
        fig.savefig(out / "robustness.png", dpi=110)
        plt.close(fig)
    except ImportError:
        pass
