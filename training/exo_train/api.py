"""Plain functions for in-process callers (the cloud embeds CPython and calls these): Arrow
tables in, bytes and metrics out. No global state; torch threads are capped by the caller's
`threads` argument."""
from __future__ import annotations

import io
import json
import time
from pathlib import Path

import numpy as np
import pyarrow as pa
import torch
from torch import nn

from . import data as D
from .robustness import random_shifts
from .train import batches, evaluate_model, load_checkpoint, model_from_checkpoint, terrain_weights


def _run_predictions(run: Path, ds: D.Dataset) -> tuple[D.Windows, np.ndarray, np.ndarray | None]:
    return _checkpoint_predictions(load_checkpoint(Path(run) / "ckpt" / "best.pt"), ds)


def _checkpoint_predictions(ck: dict, ds: D.Dataset) -> tuple[D.Windows, np.ndarray, np.ndarray | None]:
    if (ds.layout, ds.rate_hz) != (ck["layout"], float(ck["rate_hz"])):
        raise D.DataError(f"model is {ck['layout']} at {ck['rate_hz']} Hz; data are {ds.layout} at {ds.rate_hz} Hz")
    w = D.windows(ds, ck["window"], 1)
    _, g, terrain = evaluate_model(model_from_checkpoint(ck), w)
    return w, g, terrain


def _exported_predictions(model_dir: Path, ds: D.Dataset,
                          progress: bool = False) -> tuple[D.Windows, np.ndarray, None]:
    import onnxruntime as ort
    from tqdm import tqdm

    model_dir = Path(model_dir)
    man = json.loads((model_dir / "manifest.json").read_text())
    if (ds.layout, ds.rate_hz) != (man["layout"], float(man["sample_rate_hz"])):
        raise D.DataError(f"{model_dir}: model is {man['layout']} at {man['sample_rate_hz']} Hz; "
                          f"data are {ds.layout} at {ds.rate_hz} Hz")
    so = ort.SessionOptions()
    so.intra_op_num_threads = 1
    sess = ort.InferenceSession(str(model_dir / "model.onnx"), so, providers=["CPUExecutionProvider"])
    name = sess.get_inputs()[0].name
    L = int(man["window"])
    w = D.windows(ds, L, 1)
    g = np.empty((len(w.ends), 3), np.float32)
    for i, e in enumerate(tqdm(w.ends, desc="windows", unit="win", disable=not progress, leave=False,
                               mininterval=1.0)):
        g[i] = sess.run(None, {name: np.ascontiguousarray(w.x[None, :, e - L + 1:e + 1])})[0][0]
    return w, g, None


def metrics_of(w: D.Windows, g: np.ndarray, terrain: np.ndarray | None = None, by_subject: bool = False) -> dict:
    """The metrics of predictions `g` [N, 3] (and terrain classes, when the model has the head)
    at the window ends of `w`: pooled over every window, or with `by_subject` as
    {"pooled", "by_subject": {subject: metrics}, "mean", "std"} where mean and std (ddof 1) are
    over subjects, the benchmark's aggregation."""
    from .metrics import summarise

    def over(sel):
        e = w.ends[sel]
        return summarise(g[sel], w.g[:, e].T, w.terrain[e], w.transition[e], w.walking[e],
                         None if terrain is None else terrain[sel])

    pooled = over(np.ones(len(w.ends), bool))
    if not by_subject:
        return pooled
    si = w.subject_idx[w.ends]
    per = {s: over(si == i) for i, s in enumerate(w.subjects) if (si == i).any()}
    keys = [k for k, v in pooled.items() if isinstance(v, float)]
    agg = {k: np.array([m[k] for m in per.values() if k in m]) for k in keys}
    return {"pooled": pooled, "by_subject": per,
            "mean": {k: float(v.mean()) for k, v in agg.items() if len(v)},
            "std": {k: float(v.std(ddof=1)) if len(v) > 1 else 0.0 for k, v in agg.items() if len(v)}}


def evaluate_run(run: Path, data_dirs, subjects=None, by_subject: bool = False) -> dict:
    """Metrics of a fit run's best checkpoint (torch) on every window of the data."""
    return metrics_of(*_run_predictions(run, D.load(data_dirs, subjects)), by_subject=by_subject)


def evaluate_checkpoint(ck: dict, ds: D.Dataset, by_subject: bool = False) -> dict:
    """Metrics of a checkpoint (torch; e.g. an ensemble's, `train.ensemble_checkpoint`) on every
    window of a loaded dataset."""
    return metrics_of(*_checkpoint_predictions(ck, ds), by_subject=by_subject)


def evaluate_exported(model_dir: Path, data_dirs, subjects=None, by_subject: bool = False,
                      progress: bool = False) -> dict:
    """Metrics of an exported model (`model.onnx` + `manifest.json`) run by onnxruntime on
    every window of the data, as a device would run it: one window at a time, raw units."""
    ds = D.load(data_dirs, subjects)
    return metrics_of(*_exported_predictions(model_dir, ds, progress), by_subject=by_subject)


def sessions_from_table(table: pa.Table, layout: str) -> list[D.Session]:
    """Splits a table of one user's samples (columns: optional `session`, `t_s`, the layout's
    channels, labels) into sessions in time order."""
    if "session" in table.column_names:
        out = []
        col = table.column("session").to_pylist()
        for s in sorted(set(col)):
            idx = np.flatnonzero(np.array(col) == s)
            sub = table.take(pa.array(idx))
            out.append(D.session_from_table(sub, layout, "user", str(s), f"session {s}"))
        return out
    return [D.session_from_table(table, layout, "user", "S01", "table")]


def _split_recent(sessions: list[D.Session], holdout: float):
    """The last `holdout` fraction of each session (the user's most recent walking) for
    evaluation; the rest for training."""
    train, test = [], []
    for s in sessions:
        n = len(s)
        k = int(round(n * (1 - holdout)))
        cut = lambda a, sl: a[..., sl]
        for dst, sl in ((train, slice(0, k)), (test, slice(k, n))):
            dst.append(D.Session(s.subject, s.session, cut(s.x, sl), s.phase[sl], s.rate[sl], s.terrain[sl],
                                 s.transition[sl]))
    return train, test


def fine_tune(base_ckpt: bytes | dict, table: pa.Table, layout: str, rate_hz: float, seconds: float = 60.0,
              holdout: float = 0.25, threads: int = 1, lr: float = 5e-5, seed: int = 0,
              progress=None, l2sp: float = 1e-3, select: bool = True, inner_val: float = 0.15,
              eval_every_s: float = 5.0, eval_stride: int = 2, adapt: str = "all",
              label_gate: float = 0.0, time_warp: float = 0.0, shift_aug: float = 0.0,
              balance: float = 0.0, label_gate_max_drop: float = 0.5, wise: float = 1.0,
              reference_ckpt: bytes | dict | None = None, anchor_dirs=None, anchor_windows: int = 3000) -> dict:
    """Fine-tunes a base model on one user's labelled samples within `seconds`.

    `adapt` is what the wearer's data may change (`ADAPT`): "all" the weights; "head" the output
    head only; "norm-bias" the normalisation layers and every bias; "input" a per-wearer input
    calibration only — an offset and a gain per sensor channel (encoder zeros, ranges of motion,
    IMU biases), folded into the model's input normalisation when done, so the model's graph,
    size and cost are the base's; "input+head" both of the last two.

    `label_gate` (cycles, 0: off) drops the training and inner-validation windows whose label
    the base model contradicts by more than that much phase: a retrospective label that is
    wrong by a whole stride (a missed or extra heel strike) is far from any plausible estimate,
    while the base's ordinary errors (a few % of the cycle) stay to be learned. The base's
    pass over the windows counts in the budget. When the base contradicts more than
    `label_gate_max_drop` of the training windows, it is the model that is off (an untrained or
    foreign base), not the labels: the gate is then skipped (`gate_skipped` in the result).

    `time_warp`, `shift_aug` and `balance` are the training recipe's own augmentations
    (`train.RunConfig`: each window resampled in time by U(1 ± time_warp), random wearer shifts
    scaled by `shift_aug`, windows drawn ∝ terrain share^−balance by the labels' terrain), so
    that a few minutes of one wearer's walking can be gone over many times without the model
    learning those exact strides by heart.

    Guards against forgetting what the base model knows (a wearer's few minutes of walking
    cover some terrains thinly): an L2-SP penalty `l2sp · Σ‖θ − θ_base‖²` keeps the weights near
    the base (Li et al., "Explicit inductive bias for transfer learning with convolutional
    networks", ICML 2018), and with `select` the last `inner_val` of the training part is an
    inner validation set scored every `eval_every_s` seconds, or after twice the last scoring's
    time when that is longer (so scoring takes at most about a third of the budget, however
    slow the model, e.g. an ensemble): the best weights on it are kept,
    the base's own included, so the candidate is never worse than the base there. The held-out
    part (`holdout`, the most recent walking) is only used for the before/after figures, scored at
    every `eval_stride`-th sample; with `holdout` 0 every sample trains and before/after are None
    (the caller scores the model on data of its own).

    `wise` < 1 interpolates the result's weights back towards the base's, θ_base + wise ·
    (θ − θ_base) (WiSE-FT: Wortsman et al., "Robust fine-tuning of zero-shot models", CVPR 2022:
    the interpolation keeps most of a fine-tune's gain on the new data and much of the base's
    accuracy on what the new data do not cover; here, the terrains and conditions a wearer's
    first minutes miss). Same graph, same cost.

    `reference_ckpt` is the fleet's base model when `base_ckpt` is the wearer's deployed one: it
    is scored on the same held-out walking (`reference` in the result), and with `select` the
    round starts from whichever of the two scores better on the inner validation set (`start`:
    "init" or "reference"; never chosen on the held-out part that decides the deployment).

    `anchor_dirs` are labelled recordings of other wearers (dataset folders, `data.load`), at most
    `anchor_windows` windows of them scored before (with the reference, else the starting model)
    and after (`anchor_before`, `anchor_after`, per terrain): what the deployment rule checks the
    terrains a wearer's own held-out walking covers too thinly against, so that a fine-tune on
    level walking cannot quietly unlearn the stairs.

    Returns `{"checkpoint": bytes, "before": metrics, "after": metrics, "windows_train": n,
    "seconds": s, "steps": k, "selected": "base" | "step <k>", "eval_seconds": time spent scoring
    the inner validation set within the budget, "start", "reference", "anchor_before",
    "anchor_after"}`.
    """
    if not 0.0 <= wise <= 1.0:
        raise ValueError(f"wise {wise}: expected a fraction in [0, 1]")
    torch.set_num_threads(max(1, threads))
    torch.manual_seed(seed)
    ck = _checkpoint(base_ckpt)
    if (ck["layout"], float(ck["rate_hz"])) != (layout, float(rate_hz)):
        raise D.DataError(f"base model is {ck['layout']} at {ck['rate_hz']} Hz; data are {layout} at {rate_hz} Hz")
    sessions = sessions_from_table(table, layout)
    tr, te = _split_recent(sessions, holdout) if holdout > 0 else (sessions, [])
    iv = []
    if select:
        tr, iv = _split_recent(tr, inner_val)
    L = ck["window"]
    wt = D.windows(D.Dataset(layout, rate_hz, tr), L, stride=2)
    we = D.windows(D.Dataset(layout, rate_hz, te), L, stride=max(1, eval_stride)) if te else None
    if len(wt.ends) < 64 or (we is not None and len(we.ends) == 0):
        raise D.DataError(f"too little labelled data to fine-tune ({len(wt.ends)} training windows of {L})")
    wv = D.windows(D.Dataset(layout, rate_hz, iv), L, stride=4) if iv else None
    if wv is not None and len(wv.ends) < 32:
        wv = None
    model = model_from_checkpoint(ck)
    before = evaluate_model(model, we)[0] if we is not None else None
    start, reference, rmodel = "init", None, None
    if reference_ckpt is not None:
        rck = _checkpoint(reference_ckpt)
        if (rck["layout"], float(rck["rate_hz"])) != (layout, float(rate_hz)):
            raise D.DataError(f"reference model is {rck['layout']} at {rck['rate_hz']} Hz; data are {layout} "
                              f"at {rate_hz} Hz")
        rmodel = model_from_checkpoint(rck)
        rwe = we if rck["window"] == L or not te else D.windows(D.Dataset(layout, rate_hz, te), rck["window"],
                                                                 stride=max(1, eval_stride))
        reference = evaluate_model(rmodel, rwe)[0] if rwe is not None and len(rwe.ends) else None
        if select and wv is not None and rck["window"] == L:
            if evaluate_model(rmodel, wv)[0]["phase_rmse_pct"] < evaluate_model(model, wv)[0]["phase_rmse_pct"]:
                ck, model, start = rck, model_from_checkpoint(rck), "reference"
    anchor_w = None
    if anchor_dirs:
        ads = D.load([str(d) for d in anchor_dirs])
        if (ads.layout, float(ads.rate_hz)) != (layout, float(rate_hz)):
            raise D.DataError(f"anchor data are {ads.layout} at {ads.rate_hz} Hz; the model is {layout} at {rate_hz} Hz")
        n = sum(len(x) for x in ads.sessions)
        anchor_w = D.windows(ads, L, stride=max(1, n // max(1, anchor_windows)))
    anchor_before = evaluate_model(rmodel or model, anchor_w)[0] if anchor_w is not None else None
    t_gate = time.time()
    gated, gate_skipped = 0, False
    if label_gate > 0:
        gw, dropped = gate_labels(model, wt, label_gate)
        gate_skipped = dropped > label_gate_max_drop * len(wt.ends)
    if label_gate > 0 and not gate_skipped:
        wt = gw
        gated += dropped
        if wv is not None:
            wv, dropped = gate_labels(model, wv, label_gate)
            gated += dropped
            if len(wv.ends) < 32:
                wv = None
        if len(wt.ends) < 64:
            raise D.DataError(f"too little labelled data to fine-tune after the label gate ({len(wt.ends)} windows)")
    seconds = max(0.0, seconds - (time.time() - t_gate))
    params, calib = adapted_parameters(model, adapt)
    base_params = [p.detach().clone() for p in params]
    tw = float(ck.get("model_config", {}).get("terrain_weight", 0.05) or 0.05)
    # The calibration's few parameters move in input units, not in weights' small steps.
    groups = [{"params": [p for p in params if not any(p is c for c in calib)], "lr": lr},
              {"params": calib, "lr": CALIBRATION_LR}]
    opt = torch.optim.AdamW([g for g in groups if g["params"]], weight_decay=0.0)
    mse, ce = nn.MSELoss(), nn.CrossEntropyLoss()
    rng = np.random.default_rng(seed)
    draw_p = terrain_weights(wt.terrain[wt.ends], balance)
    aug_gen = torch.Generator().manual_seed(seed * 1000 + 7)

    def inner_score() -> float:
        return evaluate_model(model, wv)[0]["phase_rmse_pct"]

    best = (inner_score(), None, "base") if wv is not None else None
    t0 = time.time()
    next_eval = t0 + eval_every_s
    steps, eval_s = 0, 0.0
    while time.time() - t0 < seconds:
        model.train()
        ends = rng.permutation(wt.ends) if draw_p is None else rng.choice(wt.ends, len(wt.ends), p=draw_p)
        warp = (time_warp, aug_gen) if time_warp > 0 else None
        for x, g, terr, _ in batches(wt, ends, 128, warp=warp):
            if shift_aug > 0:
                x = random_shifts(x, layout, shift_aug, aug_gen)
            out = model(x)
            loss = mse(out[0], g) + tw * ce(out[1], terr) if isinstance(out, tuple) else mse(out, g)
            if l2sp > 0:
                loss = loss + l2sp * sum(((p - p0) ** 2).sum() for p, p0 in zip(params, base_params))
            opt.zero_grad(set_to_none=True)
            loss.backward()
            nn.utils.clip_grad_norm_(params, 1.0)
            opt.step()
            steps += 1
            if progress:
                progress(min(1.0, (time.time() - t0) / seconds))
            done = time.time() - t0 >= seconds
            if best is not None and (time.time() >= next_eval or done):
                te = time.time()
                v = inner_score()
                if v < best[0]:
                    best = (v, {k: t.detach().clone() for k, t in model.state_dict().items()}, f"step {steps}")
                took = time.time() - te
                eval_s += took
                next_eval = time.time() + max(eval_every_s, 2.0 * took)
                model.train()
            if done:
                break
    selected = f"step {steps}"
    if best is not None:
        selected = best[2]
        if best[1] is None:
            model.load_state_dict(model_from_checkpoint(ck).state_dict(), strict=False)
            for c in calib:
                c.data.zero_()
        else:
            model.load_state_dict(best[1])
    fold_calibration(model)
    if wise < 1.0:
        model.load_state_dict(interpolate_towards(model_from_checkpoint(ck).state_dict(), model.state_dict(), wise))
    after = evaluate_model(model, we)[0] if we is not None else None
    anchor_after = evaluate_model(model, anchor_w)[0] if anchor_w is not None else None
    state = {**{k: v for k, v in ck.items() if k not in ("optim", "sched", "history", "epoch")},
             "model": model.state_dict(), "mode": "fit",
             "finetune": {"steps": steps, "seconds": time.time() - t0, "holdout": holdout, "selected": selected,
                          "adapt": adapt, "lr": lr, "l2sp": l2sp, "time_warp": time_warp,
                          "label_gate": label_gate, "gated_windows": gated, "gate_skipped": gate_skipped,
                          "shift_aug": shift_aug, "balance": balance, "wise": wise,
                          "windows_train": int(len(wt.ends)), "eval_seconds": eval_s, "start": start}}
    buf = io.BytesIO()
    torch.save(state, buf)
    return {"checkpoint": buf.getvalue(), "before": before, "after": after, "windows_train": int(len(wt.ends)),
            "steps": steps, "seconds": time.time() - t0, "selected": selected, "eval_seconds": eval_s,
            "adapt": adapt, "gated_windows": gated, "gate_skipped": gate_skipped, "start": start,
            "reference": reference, "anchor_before": anchor_before, "anchor_after": anchor_after}


def _checkpoint(c: bytes | dict) -> dict:
    return c if isinstance(c, dict) else torch.load(io.BytesIO(c), map_location="cpu", weights_only=False)


def interpolate_towards(base: dict, tuned: dict, a: float) -> dict:
    """The state dict θ_base + a · (θ_tuned − θ_base) of two state dicts with the same keys
    (`fine_tune`'s `wise`); integer tensors (counters) are the tuned model's."""
    return {k: base[k] + a * (v - base[k]) if v.is_floating_point() else v for k, v in tuned.items()}


def gate_labels(model: nn.Module, w: D.Windows, gate: float) -> tuple[D.Windows, int]:
    """`w` without the windows whose labelled phase the model contradicts by more than `gate`
    cycles (`fine_tune`'s `label_gate`), and how many were dropped."""
    from dataclasses import replace

    _, g, _ = evaluate_model(model, w)
    phi = np.arctan2(g[:, 1], g[:, 0]) / (2 * np.pi)
    lab = np.arctan2(w.g[1, w.ends], w.g[0, w.ends]) / (2 * np.pi)
    err = np.abs((phi - lab + 0.5) % 1.0 - 0.5)
    keep = err <= gate
    return replace(w, ends=w.ends[keep]), int((~keep).sum())


ADAPT = ("all", "head", "norm-bias", "input", "input+head")
"""What a fine-tune may change (`fine_tune`'s `adapt`)."""

CALIBRATION_LR = 3e-3
"""Learning rate of the input calibration's offsets and log-gains (normalised units)."""


def adapted_parameters(model: nn.Module, adapt: str) -> tuple[list, list]:
    """The parameters a fine-tune of kind `adapt` trains (the rest frozen), and among them the
    input calibration's (`calibrate_inputs`)."""
    if adapt not in ADAPT:
        raise ValueError(f"adapt {adapt!r}: expected one of {', '.join(ADAPT)}")
    named = list(model.named_parameters())
    if adapt == "all":
        return [p for _, p in named], []
    keep = []
    if adapt in ("head", "input+head"):
        keep = [p for n, p in named if n.startswith("head.") or ".head." in n]
    elif adapt == "norm-bias":
        keep = [p for n, p in named if n.endswith(".bias") or "norm" in (n.split(".")[-2:-1] or [""])[0]]
    for p in model.parameters():
        p.requires_grad_(False)
    for p in keep:
        p.requires_grad_(True)
    calib = calibrate_inputs(model) if adapt.startswith("input") else []
    return keep + calib, calib


def calibrate_inputs(model: nn.Module) -> list:
    """Gives every input normalisation of `model` (`models.Normalise`, one per ensemble member)
    a trainable offset and log-gain per channel, in normalised units, starting at the identity:
    (x − mean − off·std) / (std·e^lg). `fold_calibration` writes them into mean and std."""
    from .models import Normalise

    out = []
    for m in model.modules():
        if isinstance(m, Normalise):
            m.cal_off = nn.Parameter(torch.zeros_like(m.mean))
            m.cal_lg = nn.Parameter(torch.zeros_like(m.std))
            out += [m.cal_off, m.cal_lg]
    return out


def fold_calibration(model: nn.Module) -> None:
    """Writes each input calibration (`calibrate_inputs`) into its normalisation's mean and std
    and removes it: the same outputs, the base model's graph and state-dict keys."""
    from .models import Normalise

    for m in model.modules():
        if isinstance(m, Normalise) and hasattr(m, "cal_off"):
            with torch.no_grad():
                m.mean += m.cal_off * m.std
                m.std *= torch.exp(m.cal_lg)
            del m.cal_off, m.cal_lg


def table_of(ds: D.Dataset) -> pa.Table:
    """A dataset's sessions as one labelled table, the form `fine_tune` takes (a `session`
    column of subject/session)."""
    tables = []
    for s in ds.sessions:
        cols = {c: s.x[i] for i, c in enumerate(ds.channels)}
        cols.update(session=np.full(len(s), s.subject + "/" + s.session), phase=s.phase, phase_rate=s.rate,
                    terrain=np.array(D.TERRAINS)[s.terrain], transition=s.transition)
        tables.append(pa.table(cols))
    return pa.concat_tables(tables)


def fine_tune_dirs(init: Path, data_dirs, out: Path, seconds: float, holdout: float,
                   subjects: list[str] | None = None, adapt: str = "all", threads: int = 2,
                   label_gate: float = 0.0, wise: float = 0.5, reference: Path | None = None,
                   anchor=None) -> dict:
    """`exo-train finetune`: the user's dataset folder(s) (only `subjects` of them when given) →
    out/ckpt/best.pt, metrics.json. `reference`, `anchor`: `fine_tune`'s `reference_ckpt` (a
    checkpoint file) and `anchor_dirs`."""
    ck = load_checkpoint(init)
    ref = load_checkpoint(reference) if reference is not None else None
    ds = D.load(data_dirs)
    if subjects:
        missing = sorted(set(subjects) - set(ds.subjects))
        if missing:
            raise D.DataError(f"no subject {', '.join(missing)} in {', '.join(map(str, data_dirs))} "
                              f"(it has {', '.join(ds.subjects)})")
        ds = ds.select(subjects)
    r = fine_tune(ck, table_of(ds), ds.layout, ds.rate_hz, seconds, holdout, threads, adapt=adapt,
                  label_gate=label_gate, wise=wise, reference_ckpt=ref, anchor_dirs=anchor)
    out = Path(out)
    (out / "ckpt").mkdir(parents=True, exist_ok=True)
    (out / "ckpt" / "best.pt").write_bytes(r.pop("checkpoint"))
    (out / "metrics.json").write_text(json.dumps(r, indent=2, default=float) + "\n")
    (out / "config.json").write_text(json.dumps({"run": {"data": list(map(str, data_dirs)), "init": str(init),
                                                         "budget": "finetune", "seed": 0},
                                                 "splits": {"train": ds.subjects}}, indent=2) + "\n")
    return r


def init_checkpoint(table: pa.Table, layout: str, rate_hz: float, preset_name: str = "tiny", window: int = 100,
                    seed: int = 0) -> bytes:
    """An untrained model of `preset_name` whose normalisation is fitted on `table` (a starting
    point where no base model exists yet, and the fine-tuning tests' base)."""
    from .models import build, preset

    torch.manual_seed(seed)
    sessions = sessions_from_table(table, layout)
    ds = D.Dataset(layout, rate_hz, sessions)
    mean, std = D.norm_stats(ds)
    mcfg = preset(preset_name, n_channels=len(ds.channels), window=window)
    model = build(mcfg)
    model.norm.set(mean, std)
    state = {"model": model.state_dict(), "model_config": mcfg.to_dict(), "mode": "fit", "layout": layout,
             "rate_hz": float(rate_hz), "window": window,
             "norm": {"mean": mean.tolist(), "std": std.tolist(), "fitted_on": ["init"]}, "pretrain": None}
    buf = io.BytesIO()
    torch.save(state, buf)
    return buf.getvalue()


def fine_tune_onnx(base_ckpt: bytes, table: pa.Table | pa.RecordBatch, layout: str, rate_hz: float,
                   seconds: float = 30.0, holdout: float = 0.25, threads: int = 1, model_id: str = "user",
                   version: int = 2, parent_version: int | None = None, seed: int = 0, adapt: str = "all",
                   label_gate: float = 0.0, wise: float = 1.0, reference_ckpt: bytes | None = None,
                   reference_version: int | None = None, anchor_dirs=None) -> dict:
    """The cloud's fine-tuning entry point: a user's labelled samples (Arrow) in; the new
    model's ONNX bytes, its manifest (JSON text, unsigned), its checkpoint and the metrics
    before and after on the user's most recent held-out data out. The export is verified
    (onnxruntime and tract against torch) as `exo-train export` does. `adapt`: what the
    wearer's data may change, `label_gate` which retrospective labels it drops, `wise` how much of the
    change it keeps, `reference_ckpt` the fleet base the round may start from instead (its version
    `reference_version` is then the new model's parent), `anchor_dirs` other wearers' walking the
    terrains are checked on (`fine_tune`)."""
    import tempfile

    from .export import export_checkpoint

    if not 0.0 < holdout < 1.0:
        raise ValueError(f"holdout {holdout} is not a fraction in (0, 1): the held-out figures go into the manifest")
    if isinstance(table, pa.RecordBatch):
        table = pa.Table.from_batches([table])
    r = fine_tune(base_ckpt, table, layout, rate_hz, seconds, holdout, threads, seed=seed, adapt=adapt,
                  label_gate=label_gate, wise=wise, reference_ckpt=reference_ckpt, anchor_dirs=anchor_dirs)
    if r["start"] == "reference" and reference_version is not None:
        parent_version = reference_version
    ck = torch.load(io.BytesIO(r["checkpoint"]), map_location="cpu", weights_only=False)
    metrics = {f"after_{k}": float(v) for k, v in r["after"].items() if isinstance(v, (int, float))}
    metrics.update({f"before_{k}": float(v) for k, v in r["before"].items() if isinstance(v, (int, float))})
    with tempfile.TemporaryDirectory() as d:
        man = export_checkpoint(ck, Path(d), None, model_id, version, parent_version, metrics,
                                {"finetune": {"seconds": r["seconds"], "steps": r["steps"],
                                              "windows_train": r["windows_train"], "holdout": holdout,
                                              "adapt": adapt, "label_gate": label_gate, "wise": wise,
                                              "gated_windows": r["gated_windows"], "start": r["start"]}})
        onnx = (Path(d) / "model.onnx").read_bytes()
    return {"onnx": onnx, "manifest": json.dumps(man), "checkpoint": r["checkpoint"], "before": r["before"],
            "after": r["after"], "seconds": r["seconds"], "steps": r["steps"], "windows_train": r["windows_train"],
            "start": r["start"], "parent_version": parent_version, "reference": r["reference"],
            "anchor_before": r["anchor_before"], "anchor_after": r["anchor_after"]}
