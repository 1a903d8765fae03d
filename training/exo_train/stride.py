"""Step-wise joint-angle prediction (the paper's second planning strategy, Section IV): at each
gait event the next stride's hip-angle curves θ(φ) on the template grid, predicted from the
recent strides' measured curves and durations.

The edge plans θ(φ_{n+1}) with φ_{n+1} = φ_n + φ'_n from whichever curve is current: a terrain
template (strategy 1) or the curve predicted at the latest heel strike (strategy 2). This module
holds what both the training and the evaluation need:

- `events` — the edge's gait-event rule (`exo_edge::tbe::GaitEventRule`: the phase wraps from
  above 0.97 to below 0.03, with a refractory period);
- `stride_curve` — one stride's angle binned by phase on the grid, gaps filled circularly;
- `strides` — the strides of a session, segmented and binned by a given phase (the reference
  labels for training, the edge's own estimate for evaluation);
- `StridePredictor` — a small MLP on the Fourier coefficients of the last K strides of both
  hips and their durations, predicting the next stride's coefficients as a residual to the last
  stride's; its output is the curve on the grid, so the exported graph is what the edge runs;
- `fit_predictor` — supervised training with early stopping on validation subjects' strides.

The grid is `exo_gait::templates::GRID` (100 points, φ_k = k / 100): a predicted curve has the
shape of a `TrajectoryTemplate`'s `angles_deg`.
"""
from __future__ import annotations

import math
import time
from dataclasses import asdict, dataclass, field

import numpy as np
import torch
from torch import nn

GRID = 100
"""Points of the phase grid (`exo_gait::templates::GRID`)."""

EVENT_HI, EVENT_LO = 0.97, 0.03
"""The edge's gait-event rule: the phase goes from above `EVENT_HI` to below `EVENT_LO`."""


def events(phase: np.ndarray, rate_hz: float, refractory_s: float = 0.5, offset: float = 0.0) -> np.ndarray:
    """Sample indices of the heel strikes the edge's rule reports on `phase` (NaN: no estimate,
    which resets the rule as a gap does); with `offset` 0.5 the other leg's, the rule on
    φ − 0.5 (its heel strike is half a cycle later)."""
    phase = (phase - offset) % 1.0 if offset else phase
    out = []
    last = -10 ** 9
    ref = int(round(refractory_s * rate_hz))
    prev = np.nan
    for i, p in enumerate(phase):
        if np.isfinite(prev) and np.isfinite(p) and prev > EVENT_HI and p < EVENT_LO and i - last >= ref:
            out.append(i)
            last = i
        prev = p
    return np.asarray(out, dtype=np.int64)


def stride_curve(angle: np.ndarray, phase: np.ndarray, min_filled: float = 0.6) -> np.ndarray | None:
    """Mean angle per phase bin over one stride ([GRID]), empty bins filled by linear
    interpolation around the cycle; None when fewer than `min_filled` of the bins have a sample
    or any value is not finite."""
    ok = np.isfinite(angle) & np.isfinite(phase)
    if ok.sum() < 2:
        return None
    b = np.clip((phase[ok] * GRID).astype(np.int64), 0, GRID - 1)
    s = np.bincount(b, weights=angle[ok], minlength=GRID)
    n = np.bincount(b, minlength=GRID)
    have = n > 0
    if have.mean() < min_filled:
        return None
    k = np.arange(GRID)
    xs = k[have]
    ys = s[have] / n[have]
    return np.interp(k, np.concatenate([xs - GRID, xs, xs + GRID]), np.concatenate([ys, ys, ys]))


@dataclass
class Strides:
    """The strides of one session between the events of one leg: `start`/`end` sample indices
    (an event each), `curves` [S, 2, GRID] (degrees, both joints, against the reference leg's
    phase whichever leg's events cut them; NaN rows for strides that could not be binned),
    `duration_s` [S], `offset` (0: the reference leg's heel strikes, 0.5: the other leg's)."""
    start: np.ndarray
    end: np.ndarray
    curves: np.ndarray
    duration_s: np.ndarray
    offset: float = 0.0


def strides(angles_deg: np.ndarray, phase: np.ndarray, rate_hz: float, max_stride_s: float = 3.0,
            offset: float = 0.0) -> Strides:
    """Segments one session at the events of `phase` (of the leg `offset` names) and bins both
    joints' angles (`angles_deg` [2, N]) against it. A stride longer than `max_stride_s` (a
    stop) gets a NaN curve."""
    ev = events(phase, rate_hz, offset=offset)
    st, en = ev[:-1], ev[1:]
    curves = np.full((len(st), 2, GRID), np.nan)
    for j, (a, b) in enumerate(zip(st, en)):
        if (b - a) / rate_hz > max_stride_s:
            continue
        cs = [stride_curve(angles_deg[c, a:b], phase[a:b]) for c in range(2)]
        if all(c is not None for c in cs):
            curves[j] = np.stack(cs)
    return Strides(st, en, curves, (en - st) / rate_hz, offset)


# ---------------------------------------------------------------------------------------------
# The predictor


@dataclass
class PredictorConfig:
    """Shape of the step-wise predictor."""
    history: int = 3  # K: strides it reads
    harmonics: int = 8  # Fourier harmonics per curve (2H + 1 coefficients)
    hidden: int = 128
    layers: int = 2
    # Input standardisation, fitted on the training strides ([D] each).
    in_mean: list[float] = field(default_factory=list)
    in_std: list[float] = field(default_factory=list)

    @property
    def n_coef(self) -> int:
        return 2 * self.harmonics + 1

    @property
    def n_in(self) -> int:
        return self.history * (2 * self.n_coef + 1) + 2


def fourier_matrix(harmonics: int) -> np.ndarray:
    """[GRID, 2H + 1]: a0, cos 2πkφ, sin 2πkφ, … at φ_i = i / GRID (`exo_gait::templates`)."""
    ph = np.arange(GRID) / GRID
    cols = [np.ones(GRID)]
    for k in range(1, harmonics + 1):
        cols += [np.cos(2 * np.pi * k * ph), np.sin(2 * np.pi * k * ph)]
    return np.stack(cols, axis=1)


class StridePredictor(nn.Module):
    """History [B, K, 2, GRID] (the last K strides' curves, oldest first, degrees, against the
    reference leg's phase), durations [B, K] (s) and the event's leg `offset` [B, 1] (0: the
    reference leg's heel strike, 0.5: the other leg's) → the curves [B, 2, GRID] of the stride
    that starts at the event: Fourier coefficients of the history, standardised, through an MLP
    that predicts the change from the last stride's coefficients."""

    def __init__(self, cfg: PredictorConfig):
        super().__init__()
        self.cfg = cfg
        f = torch.tensor(fourier_matrix(cfg.harmonics), dtype=torch.float32)
        self.register_buffer("basis", f)  # [GRID, P]
        self.register_buffer("proj", torch.linalg.pinv(f))  # [P, GRID]: least-squares coefficients
        d = cfg.n_in
        self.register_buffer("in_mean", torch.tensor(cfg.in_mean or [0.0] * d, dtype=torch.float32))
        self.register_buffer("in_std", torch.tensor(cfg.in_std or [1.0] * d, dtype=torch.float32))
        dims = [d] + [cfg.hidden] * cfg.layers
        mods: list[nn.Module] = []
        for a, b in zip(dims[:-1], dims[1:]):
            mods += [nn.Linear(a, b), nn.GELU()]
        self.mlp = nn.Sequential(*mods)
        self.out = nn.Linear(dims[-1], 2 * cfg.n_coef)
        nn.init.zeros_(self.out.weight)  # starts as "the next stride is the last one"
        nn.init.zeros_(self.out.bias)

    def features(self, history, durations, offset):  # -> ([B, D], last coefficients [B, 2, P])
        c = torch.matmul(history, self.proj.T)  # [B, K, 2, P]
        b = c.shape[0]
        a = 2 * math.pi * offset
        z = torch.cat([c.reshape(b, -1), durations, torch.cos(a), torch.sin(a)], dim=1)
        return z, c[:, -1]

    def forward(self, history, durations, offset):
        z, last = self.features(history, durations, offset)
        z = (z - self.in_mean) / self.in_std
        d = self.out(self.mlp(z)).reshape(-1, 2, self.cfg.n_coef)
        return torch.matmul(last + d, self.basis.T)  # [B, 2, GRID]


def history_ok(s: Strides, j: int, history: int, max_ratio: float = 1.6) -> bool:
    """Strides j − K + 1 … j make a history: all binned, each starting where the one before
    ended, none longer than `max_ratio` × the shortest (no stop inside)."""
    if j + 1 < history:
        return False
    r = slice(j + 1 - history, j + 1)
    if not np.isfinite(s.curves[r]).all() or (s.start[j + 2 - history: j + 1] != s.end[j + 1 - history: j]).any():
        return False
    du = s.duration_s[r]
    return bool(du.max() <= max_ratio * du.min())


def samples(ss: list[Strides], history: int, max_ratio: float = 1.6) -> tuple[np.ndarray, ...]:
    """(history [M, K, 2, GRID], durations [M, K], offset [M, 1], next [M, 2, GRID]) from every
    run of K + 1 consecutive strides that `history_ok` accepts."""
    hs, ds, os_, ys = [], [], [], []
    for s in ss:
        for j in range(history, len(s.start)):
            if not history_ok(s, j, history + 1, max_ratio):
                continue
            hs.append(s.curves[j - history: j])
            ds.append(s.duration_s[j - history: j])
            os_.append([s.offset])
            ys.append(s.curves[j])
    if not hs:
        return (np.zeros((0, history, 2, GRID)), np.zeros((0, history)), np.zeros((0, 1)),
                np.zeros((0, 2, GRID)))
    return np.stack(hs), np.stack(ds), np.asarray(os_, dtype=np.float64), np.stack(ys)


def fit_predictor(train: tuple, val: tuple, cfg: PredictorConfig | None = None, epochs: int = 200,
                  lr: float = 2e-3, weight_decay: float = 1e-4, patience: int = 20, seed: int = 0,
                  batch: int = 256, log=None, init: StridePredictor | None = None) -> tuple[StridePredictor, dict]:
    """Trains on `train` = `samples(...)` with early stopping on `val`'s RMSE (degrees); returns
    the best model and a record (epochs, train/val RMSE, seconds). With `init`, continues from
    that model (its configuration and input standardisation kept): a per-wearer fine-tune, which
    keeps `init` itself when no epoch beats it on `val`."""
    torch.manual_seed(seed)
    rng = np.random.default_rng(seed)
    h, d, o, y = (torch.tensor(a, dtype=torch.float32) for a in train)
    hv, dv, ov, yv = (torch.tensor(a, dtype=torch.float32) for a in val)
    if init is not None:
        cfg = PredictorConfig(**asdict(init.cfg))
        model = StridePredictor(cfg)
        model.load_state_dict(init.state_dict())
    else:
        cfg = cfg or PredictorConfig()
        probe = StridePredictor(cfg)
        with torch.no_grad():
            z, _ = probe.features(h, d, o)
        cfg.in_mean = z.mean(0).tolist()
        cfg.in_std = (z.std(0) + 1e-3).tolist()
        model = StridePredictor(cfg)
    opt = torch.optim.AdamW(model.parameters(), lr=lr, weight_decay=weight_decay)

    def rmse(hh, dd, oo, yy) -> float:
        model.eval()
        with torch.no_grad():
            return float(((model(hh, dd, oo) - yy) ** 2).mean().sqrt())

    best, best_state, since, t0 = math.inf, None, 0, time.time()
    v0 = rmse(hv, dv, ov, yv)  # the "last stride" predictor the zero-initialised head starts as
    if init is not None:  # the starting model is the one to beat
        best, best_state = v0, {k: t.clone() for k, t in model.state_dict().items()}
    ep = 0
    for ep in range(1, epochs + 1):
        model.train()
        perm = torch.tensor(rng.permutation(len(y)))
        for i in range(0, len(y), batch):
            b = perm[i: i + batch]
            loss = ((model(h[b], d[b], o[b]) - y[b]) ** 2).mean()
            opt.zero_grad()
            loss.backward()
            opt.step()
        v = rmse(hv, dv, ov, yv)
        if v < best - 1e-4:
            best, since = v, 0
            best_state = {k: t.clone() for k, t in model.state_dict().items()}
        else:
            since += 1
        if log and (ep % 10 == 0 or since == 0):
            log(f"epoch {ep}: val {v:.3f}° (best {best:.3f}°, last stride {v0:.3f}°)")
        if since >= patience:
            break
    if best_state is not None:
        model.load_state_dict(best_state)
    rec = {"epochs": ep, "val_rmse_deg": best, "val_last_stride_rmse_deg": v0, "val_start_rmse_deg": v0,
           "start": "model" if init is not None else "last-stride", "train_rmse_deg": rmse(h, d, o, y),
           "train_strides": int(len(y)), "val_strides": int(len(yv)), "seconds": time.time() - t0,
           "config": {k: v for k, v in asdict(cfg).items() if k not in ("in_mean", "in_std")}}
    model.eval()
    return model, rec


def predictor_checkpoint(model: StridePredictor, record: dict) -> dict:
    return {"kind": "stride-predictor", "config": asdict(model.cfg), "model": model.state_dict(), "record": record}


def predictor_from_checkpoint(ck: dict) -> StridePredictor:
    if ck.get("kind") != "stride-predictor":
        raise ValueError(f"not a stride-predictor checkpoint (kind {ck.get('kind')!r})")
    m = StridePredictor(PredictorConfig(**ck["config"]))
    m.load_state_dict(ck["model"])
    m.eval()
    return m


# ---------------------------------------------------------------------------------------------
# Export: what the edge runs at each gait event


STRIDE_MANIFEST = "StridePredictorManifest"
TOL = 1e-4  # degrees: torch, onnxruntime and tract must agree to this


class _Exported(nn.Module):
    def __init__(self, m: StridePredictor):
        super().__init__()
        self.m = m

    def forward(self, history, durations, offset):
        return self.m(history, durations, offset)


def example_inputs(model: StridePredictor, n: int = 8, seed: int = 0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Plausible inputs for parity checks: hip-like curves (a flexion–extension cycle with random
    amplitude, offset and timing), durations around 1.1 s, both event legs."""
    rng = np.random.default_rng(seed)
    k = model.cfg.history
    ph = np.arange(GRID) / GRID
    h = np.zeros((n, k, 2, GRID), np.float32)
    for i in range(n):
        amp, off, sh = rng.uniform(15, 35), rng.uniform(-25, 5), rng.uniform(-0.05, 0.05)
        for j in range(k):
            for leg in range(2):
                h[i, j, leg] = off + amp * np.cos(2 * np.pi * (ph + sh + 0.5 * leg)) + rng.normal(0, 1, GRID)
    d = rng.uniform(0.9, 1.3, (n, k)).astype(np.float32)
    o = (rng.integers(0, 2, (n, 1)) * 0.5).astype(np.float32)
    return h, d, o


def onnx_bytes(model: StridePredictor) -> bytes:
    import tempfile
    from pathlib import Path

    k = model.cfg.history
    args = (torch.zeros(1, k, 2, GRID), torch.ones(1, k), torch.zeros(1, 1))
    with tempfile.TemporaryDirectory() as d:
        p = Path(d) / "stride.onnx"
        torch.onnx.export(_Exported(model).eval(), args, str(p), input_names=["history", "durations", "offset"],
                          output_names=["curve"], opset_version=18, dynamo=True, external_data=False, verbose=False)
        if (Path(d) / "stride.onnx.data").exists():
            raise ValueError("the exporter wrote external data; expected one self-contained file")
        return p.read_bytes()


def parity(path, model: StridePredictor, n: int = 8) -> dict:
    """Largest difference (degrees) of onnxruntime and tract from torch on `example_inputs`;
    raises when one exceeds `TOL`."""
    import onnxruntime as ort
    import tract

    h, d, o = example_inputs(model, n)
    with torch.no_grad():
        ref = model(torch.from_numpy(h), torch.from_numpy(d), torch.from_numpy(o)).numpy()
    so = ort.SessionOptions()
    so.intra_op_num_threads = 1
    s = ort.InferenceSession(str(path), so, providers=["CPUExecutionProvider"])
    got_ort = np.concatenate([s.run(None, {"history": h[i:i + 1], "durations": d[i:i + 1], "offset": o[i:i + 1]})[0]
                              for i in range(n)])
    tm = tract.onnx().load(str(path))
    k = model.cfg.history
    for i, fact in enumerate([f"1,{k},2,{GRID},f32", f"1,{k},f32", "1,1,f32"]):
        tm.set_input_fact(i, fact)
    r = tm.into_model().into_runnable()
    got_tr = np.concatenate([r.run([h[i:i + 1], d[i:i + 1], o[i:i + 1]])[0].to_numpy() for i in range(n)])
    rep = {"onnxruntime_max_abs_err_deg": float(np.abs(got_ort - ref).max()),
           "tract_max_abs_err_deg": float(np.abs(got_tr - ref).max()), "inputs": n}
    for name in ("onnxruntime", "tract"):
        if not rep[f"{name}_max_abs_err_deg"] <= TOL:
            raise ValueError(f"{name} differs from torch by {rep[f'{name}_max_abs_err_deg']:.2e}° > {TOL:.0e}°")
    return rep


def export_predictor(model: StridePredictor, record: dict, out, layout: str, joints: list[str],
                     fitted_on: list[str], model_id: str = "stride", version: int = 1) -> dict:
    """Writes OUT/stride.onnx, OUT/stride.json (the manifest the edge checks before it runs the
    graph), OUT/checkpoint.pt, and OUT/parity.json; returns the manifest."""
    import hashlib
    import json
    from pathlib import Path

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    data = onnx_bytes(model)
    (out / "stride.onnx").write_bytes(data)
    rep = parity(out / "stride.onnx", model)
    (out / "parity.json").write_text(json.dumps(rep, indent=1))
    torch.save(predictor_checkpoint(model, record), out / "checkpoint.pt")
    k = model.cfg.history
    man = {"kind": STRIDE_MANIFEST, "v": 1, "id": model_id, "version": version, "layout": layout,
           "joints": joints, "grid": GRID, "history": k,
           "event_rule": {"high": EVENT_HI, "low": EVENT_LO, "refractory_s": 0.5, "max_stride_s": 3.0,
                          "max_ratio": 1.6, "min_filled": 0.6},
           "inputs": [{"name": "history", "shape": [1, k, 2, GRID], "dtype": "float32", "unit": "deg"},
                      {"name": "durations", "shape": [1, k], "dtype": "float32", "unit": "s"},
                      {"name": "offset", "shape": [1, 1], "dtype": "float32", "unit": "cycle"}],
           "outputs": [{"name": "curve", "shape": [1, 2, GRID], "dtype": "float32", "unit": "deg"}],
           "sha256": hashlib.sha256(data).hexdigest(), "fitted_on": sorted(fitted_on),
           "metrics": {k_: v for k_, v in record.items() if k_ != "config"}, "config": record.get("config", {})}
    (out / "stride.json").write_text(json.dumps(man, indent=1))
    return man


def session_strides(ds, subjects) -> list[Strides]:
    """Both legs' strides of every session of `subjects`, segmented and binned by the reference
    phase labels (the joints of the layout, degrees)."""
    from . import data as D

    ch = [ds.channels.index(c) for c in D.JOINT_CHANNELS[ds.layout]]
    return [strides(np.degrees(s.x[ch].astype(np.float64)), s.phase, ds.rate_hz, offset=off)
            for s in ds.sessions if s.subject in set(subjects) for off in (0.0, 0.5)]


def fit_dirs(data, out, train_subjects=None, val_subjects=None, history: int = 3, harmonics: int = 8,
             hidden: int = 128, seed: int = 0, model_id: str = "stride", version: int = 1, log=print) -> dict:
    """`exo-train stride`: fits a step-wise predictor on labelled dataset folder(s) and exports it
    to OUT (`export_predictor`). Validation (early stopping) on `val_subjects`, by default the
    last subject; training on the others (or `train_subjects`). Returns the manifest."""
    from . import data as D

    ds = D.load(data)
    subs = ds.subjects
    val = list(val_subjects) if val_subjects else subs[-1:]
    train = list(train_subjects) if train_subjects else [s for s in subs if s not in val]
    missing = sorted(set(train + val) - set(subs))
    if missing:
        raise D.DataError(f"subjects {missing} are not in {', '.join(map(str, data))} (it has {subs})")
    if not train or set(train) & set(val):
        raise ValueError(f"training subjects {train} and validation subjects {val} must be non-empty and disjoint")
    cfg = PredictorConfig(history=history, harmonics=harmonics, hidden=hidden)
    tr = samples(session_strides(ds, train), history)
    va = samples(session_strides(ds, val), history)
    if len(tr[0]) < 50 or len(va[0]) < 5:
        raise D.DataError(f"too few labelled strides: {len(tr[0])} training (≥ 50), {len(va[0])} validation (≥ 5); "
                          "does the data have walking with phase labels?")
    log(f"{len(tr[0])} training strides ({', '.join(train)}), {len(va[0])} validation strides ({', '.join(val)})")
    model, rec = fit_predictor(tr, va, cfg, seed=seed, log=log)
    rec["train_subjects"], rec["val_subjects"] = train, val
    return export_predictor(model, rec, out, ds.layout, D.JOINT_CHANNELS[ds.layout], train, model_id, version)
