"""Training: supervised fitting of G (from scratch or from a pre-trained backbone), channel-wise
masked pre-training, evaluation, and the paper's optimisation schedule.

A run folder holds `config.json` (the resolved configuration), `ckpt/last.pt` (written every
epoch; a run started again with the same folder resumes from it), `ckpt/best.pt`,
`history.json`, `curves.png` and `metrics.json`.
"""
from __future__ import annotations

import json
import math
import sys
import time
from dataclasses import MISSING, asdict, dataclass, field, fields, replace
from pathlib import Path

import numpy as np
import torch
from torch import nn
from tqdm import tqdm

from . import data as D
from .metrics import summarise
from .models import TERRAINS, ModelConfig, Pretrainer, build, build_ensemble, n_params, preset
from .robustness import random_dead, random_shifts


@dataclass
class Budget:
    """How much compute a run may use."""
    preset: str
    epochs: int
    batch: int
    train_stride: int  # window stride of supervised training
    pre_stride: int  # S_pre of pre-training
    eval_stride: int
    max_train_windows: int | None  # windows drawn per epoch (None: all)
    max_eval_windows: int | None
    warmup_epochs: int  # cosine warm-up of the lr scale 0.2 → 1
    plateau: int  # epochs without improvement before the lr is halved
    patience: int  # early stopping, supervised
    pre_patience: int  # early stopping, pre-training
    pre_epochs: int | None = None  # pre-training epochs (None: `epochs`)


BUDGETS = {
    # A few minutes on 2 cores with the tiny model (tests, CI).
    "ci": Budget("tiny", 4, 128, 5, 20, 5, 6_000, 3_000, 1, 2, 3, 2),
    # The edge preset, subsampled windows (20 k per epoch), up to 30 supervised epochs with early
    # stopping and 10 of pre-training: one fold of the proposed method in about 50 min on one core.
    # TCTST still improves after 10 epochs on the real data (fold 0: validation phase RMSE 5.16 %
    # at 10, 4.70 % at 17) while the baselines stop early.
    "cpu": Budget("edge", 30, 256, 2, 10, 1, 20_000, 8_000, 2, 3, 4, 3, pre_epochs=10),
    # The paper's schedule (Section III-B): batch 1024, 100 epochs, warm-up 20, plateau 10,
    # patience 20 (10 for pre-training).
    "paper": Budget("paper", 100, 1024, 1, 10, 1, None, None, 20, 10, 20, 10),
}

LR = 6e-4  # the paper's initial learning rate


@dataclass
class RunConfig:
    data: list[str]
    out: str
    mode: str = "fit"  # fit | pretrain
    budget: str = "ci"
    preset: str | None = None  # default: the budget's
    arch: str = "tctst"
    embedding: str = "tcn"
    channel_pos: str = "scalar"  # TCTST's channel positional encoding (models.CHANNEL_POS)
    window: int = 100
    phase_channels: bool = True
    terrain_head: bool = False
    terrain_weight: float = 0.05
    terrain_detach: bool = False
    train_subjects: list[str] | None = None
    val_subjects: list[str] | None = None
    test_subjects: list[str] | None = None
    pretrain: str | None = None  # run folder of a pre-training run (fit only)
    init: str | None = None  # checkpoint to start from (per-user fine-tuning)
    mask_ratio: float = 0.3
    decoder: bool = True
    recon_target: str = "series"
    masking: str = "channel"
    seed: int = 0
    epochs: int | None = None  # override the budget's
    max_seconds: float | None = None  # wall-clock cap on training
    threads: int = 2
    lr: float = LR
    progress: bool = True
    # One line per epoch on stderr even without progress bars (the benchmark's runs, whose
    # output usually goes to a log file).
    log_epochs: bool = False
    # Supervised training only: each window's channels get a random gain 1 + a·N(0, 1) and a
    # random offset a·σ_c·N(0, 1) (σ_c the channel's training std): sensor placement and
    # calibration differ between wearers. 0 disables it.
    augment: float = 0.0
    # Wearer-shift augmentation (`robustness.random_shifts`), training windows only, in
    # pre-training and fitting: each window's hip angles get an offset (common to both hips up
    # to ±0.3·A rad, plus up to ±0.1·A rad per hip) and a gain (1 ± 0.2·A, the joint velocities
    # with them); the pelvis IMU a mounting rotation (up to ±20·A° about each axis, accelerometer
    # and gyroscope together) and biases (N(0, 0.05·A) rad/s, N(0, 0.3·A) m/s² per axis): the
    # ways real wearers differ that 8 subjects do not span. 0 disables it.
    shift_aug: float = 0.0
    # Supervised training only: in each training window, with this probability, one channel
    # drawn at random dies (reads 0 or sticks at its last value, over the whole window or from a
    # random sample on: `robustness.random_dead`), so that a broken sensor degrades the estimate
    # instead of breaking it. 0 disables it.
    dead_aug: float = 0.0
    # Random time scaling of each training window by s ~ U(1 − a, 1 + a), the target rate scaled
    # with it (`batches`); in pre-training the phase-state channels are warped with the signals.
    # 0 disables it.
    time_warp: float = 0.0
    # How a time-warped window's channels change (`batches`): "resample" resamples them only;
    # "physical" also scales each by s^(its derivative order) — rates by s, the accelerometers'
    # motion part by s² — so the window is the same motion done s times faster.
    warp_signals: str = "resample"
    # Training windows from each training session and from its mirror image (legs swapped, the
    # pelvis IMU reflected, the other leg's phase as the label: `data.mirrored`): twice the
    # strides per wearer. Validation and test data are never mirrored.
    mirror: bool = False
    # Supervised training only: validate, keep and export an exponential moving average of the
    # weights (decay per step; 0 disables it) instead of the last step's weights — the average
    # of the nearby weights the last epochs visit, which generalises better than any one of them.
    ema: float = 0.0
    # Supervised training only: when training ends, the run's model (`ckpt/best.pt`) becomes the
    # average of the selected (best-validation) epoch's weights and the last epoch's, a few
    # epochs of plateau later; the selected epoch's own weights stay in `ckpt/selected.pt`. The
    # same model size and inference cost (`average_best_and_last`).
    average_last: bool = False
    # Supervised training only: terrain-balanced drawing of the training windows. Each window is
    # drawn with probability ∝ (share of its terrain among the training windows)^−β, the
    # terrain being the one at the window's end; 0 draws uniformly (the paper's), 1 gives every
    # terrain the same share of an epoch. Stair descent is 5 % of the real walking and the
    # terrain with the largest error (`terrain_weights`).
    balance: float = 0.0
    # Also keep each epoch's weights (the weights the run validates) as `ckpt/epochs/eNNN.pt`,
    # NNN the 1-based epoch: what a study of weight averages over a run's epochs reads
    # (`epoch_average`). A few MB per epoch; the run's own model is unchanged.
    keep_epochs: bool = False
    # Sensor channels (layout names; "angle" is the labelled leg's hip or thigh angle of the
    # layout) that get the model's derived peak channels (`models.PeakFeatures`: below the
    # running maximum, samples since it), over the last `peak_window` samples. None: none.
    peak_features: list[str] | None = None
    peak_window: int = 100

    def budget_(self) -> Budget:
        if self.budget not in BUDGETS:
            raise ValueError(f"unknown budget {self.budget!r}; choose one of {sorted(BUDGETS)}")
        b = BUDGETS[self.budget]
        return replace(b, epochs=self.epochs) if self.epochs else b


class WeightEma:
    """An exponential moving average of a model's parameters and buffers, updated after every
    optimiser step: decay min(`decay`, (1 + t) / (10 + t)) at step t, so the first steps are not
    held to the initial weights. Integer buffers (counters) are copied, not averaged."""

    def __init__(self, model: nn.Module, decay: float):
        import copy

        if not 0.0 < decay < 1.0:
            raise ValueError(f"ema decay {decay}: must be in (0, 1)")
        self.decay, self.steps = decay, 0
        self.model = copy.deepcopy(model).eval()
        for q in self.model.parameters():
            q.requires_grad_(False)
        # The two models' tensors, paired once: optimiser steps and load_state_dict work in place.
        self._pairs = list(zip(self.model.state_dict().values(), model.state_dict().values()))

    @torch.no_grad()
    def update(self, model: nn.Module) -> None:
        """One step; `model` is the model this average was made from."""
        self.steps += 1
        d = min(self.decay, (1.0 + self.steps) / (10.0 + self.steps))
        for e, v in self._pairs:
            if e.is_floating_point():
                e.mul_(d).add_(v.detach(), alpha=1.0 - d)
            else:
                e.copy_(v)

    def state(self) -> dict:
        return {"model": self.model.state_dict(), "steps": self.steps}

    def load(self, s: dict) -> None:
        self.model.load_state_dict(s["model"])
        self.steps = int(s["steps"])


def train_cpu_seconds(history: list[dict]) -> float | None:
    """CPU time of the epochs in a run's `history` (all the process's threads; a run paused or
    sharing its core with others costs the same), or None when an epoch was trained before the
    figure was recorded."""
    cpu = [h.get("cpu_seconds") for h in history]
    return float(sum(cpu)) if cpu and all(c is not None for c in cpu) else None


def train_seconds(history: list[dict]) -> float:
    """Wall time of the epochs in a run's `history`, summed over the sessions that ran them (in
    histories written before `seconds` went on across a resume, each resumed part starts again
    from 0; an epoch whose figure is below the one before it is counted from 0)."""
    total, prev = 0.0, 0.0
    for h in history:
        s = float(h.get("seconds", 0.0))
        total += s - prev if s >= prev else s
        prev = s
    return total


def lr_scale_warmup(epoch: int, warmup: int) -> float:
    """Cosine warm-up of the lr scale from 0.2 to 1.0 over the first `warmup` epochs."""
    if epoch >= warmup:
        return 1.0
    return 0.2 + 0.8 * 0.5 * (1 - math.cos(math.pi * epoch / max(warmup, 1)))


class Schedule:
    """The paper's schedule: warm-up, then halve the scale after `plateau` epochs without
    validation improvement (floor 0.1); early stopping after `patience` epochs."""

    def __init__(self, warmup: int, plateau: int, patience: int):
        self.warmup, self.plateau, self.patience = warmup, plateau, patience
        self.best = float("inf")
        self.best_epoch = -1
        self.since_best = 0
        self.since_cut = 0
        self.decay = 1.0

    def scale(self, epoch: int) -> float:
        return lr_scale_warmup(epoch, self.warmup) * self.decay

    def step(self, epoch: int, val: float) -> bool:
        """Records the epoch's validation loss; returns True when training should stop."""
        if val < self.best:
            self.best, self.best_epoch, self.since_best, self.since_cut = val, epoch, 0, 0
        else:
            self.since_best += 1
            self.since_cut += 1
            if epoch >= self.warmup and self.since_cut >= self.plateau:
                self.decay = max(self.decay * 0.5, 0.1)
                self.since_cut = 0
        return self.since_best >= self.patience

    def state(self):
        return dict(self.__dict__)

    def load(self, s):
        self.__dict__.update(s)


def batches(w: D.Windows, ends: np.ndarray, batch: int, with_g_window: bool = False,
            warp: tuple[float, torch.Generator] | None = None, warp_order: np.ndarray | None = None):
    """Yields (x [B, C, L], g_end [B, 3], terrain [B], g_win [B, 3, L] or None).

    `warp = (a, generator)`: each window is resampled in time by a factor s ~ U(1 − a, 1 + a)
    (s recorded samples per window sample, linear interpolation, never before the window's
    session start), so the walking in it is s times faster: the phase at the window's end is
    unchanged and the target rate is s·φ' (cadence differs between wearers and strides).

    `warp_order` (per channel, `data.derivative_order`) makes the warped window the signals of
    the same motion done s times faster, not only resampled: a rate channel (rad/s) is scaled by
    s, and an accelerometer's motion part — the channel less its mean over the window, which
    carries gravity — by s² (d/dt x(s·t) = s·x'(s·t)). Without it the channels are resampled
    only (a slower stride then keeps the joint velocities of a faster one)."""
    L = w.window
    off = np.arange(-L + 1, 1)
    x_all = torch.from_numpy(w.x)
    g_all = torch.from_numpy(w.g)
    t_all = torch.from_numpy(w.terrain.astype(np.int64))
    off_t = torch.from_numpy(off.astype(np.float64))
    start_all = torch.from_numpy(w.start) if warp is not None and w.start is not None else None
    order_t = torch.from_numpy(np.asarray(warp_order)).to(x_all.dtype) if warp is not None and warp_order is not None \
        else None
    for i in range(0, len(ends), batch):
        e = torch.from_numpy(ends[i:i + batch].astype(np.int64))
        g_end = g_all[:, e].T.contiguous()
        if warp is not None:
            a, gen = warp
            s = 1.0 + a * (2.0 * torch.rand(len(e), generator=gen, dtype=torch.float64) - 1.0)
            if start_all is not None:
                # Longest stretch that stays inside the session.
                room = (e - start_all[e]).to(torch.float64) / max(L - 1, 1)
                s = torch.minimum(s, torch.clamp(room, min=0.0))
            pos = e[:, None].to(torch.float64) + s[:, None] * off_t[None, :]  # [B, L]
            lo = torch.floor(pos)
            frac = (pos - lo).to(x_all.dtype)
            lo = lo.to(torch.int64)
            hi = torch.minimum(lo + 1, e[:, None])
            def lerp(a: torch.Tensor) -> torch.Tensor:  # [C, N] at the warped positions → [B, C, L]
                return (a[:, lo] * (1 - frac) + a[:, hi] * frac).permute(1, 0, 2).contiguous()

            x = lerp(x_all)
            if order_t is not None:
                sc = s.to(x.dtype)[:, None] ** order_t[None, :]  # [B, C]: s^order
                m = x.mean(dim=2, keepdim=True) * (order_t == 2).to(x.dtype)[None, :, None]
                x = m + sc[:, :, None] * (x - m)
            g_end = g_end.clone()
            g_end[:, 2] *= s.to(g_end.dtype)
            gw = None
            if with_g_window:
                # The phase-state channels as observed signals (pre-training): resampled with
                # the window, the rate scaled by s.
                gw = lerp(g_all)
                gw[:, 2] *= s.to(gw.dtype)[:, None]
        else:
            idx = e[:, None] + torch.from_numpy(off)[None, :]  # [B, L]
            x = x_all[:, idx].permute(1, 0, 2).contiguous()  # [B, C, L]
            gw = g_all[:, idx].permute(1, 0, 2).contiguous() if with_g_window else None
        yield x, g_end, t_all[e], gw


def terrain_weights(terrain: np.ndarray, beta: float) -> np.ndarray | None:
    """Drawing probabilities ∝ share(terrain)^−β for windows whose end has terrain `terrain`
    (one entry per window); None for β = 0 (uniform). Every terrain present keeps a non-zero
    probability, so β = 1 gives each the same expected share of an epoch."""
    if not beta:
        return None
    if not 0.0 < beta <= 1.0:
        raise ValueError(f"terrain balance β must be in (0, 1], got {beta}")
    t = terrain.astype(np.int64)
    p = np.bincount(t)[t].astype(np.float64) ** -beta  # share ∝ count; the scale cancels
    return p / p.sum()


def draw(ends: np.ndarray, k: int | None, rng: np.random.Generator, p: np.ndarray | None = None) -> np.ndarray:
    """An epoch's window ends: all of them shuffled, or `k` drawn without replacement (with
    probabilities `p` if given, e.g. `terrain_weights`)."""
    if p is None and (k is None or len(ends) <= k):
        return rng.permutation(ends)
    return rng.choice(ends, size=min(k or len(ends), len(ends)), replace=False, p=p)


def evaluate_model(model: nn.Module, w: D.Windows, stride_ends: np.ndarray | None = None,
                   batch: int = 1024) -> tuple[dict, np.ndarray, np.ndarray | None]:
    """Predicts G (and terrain) at the window ends; returns (metrics, G [N, 3], terrain [N])."""
    ends = w.ends if stride_ends is None else stride_ends
    model.eval()
    gs, ts = [], []
    with torch.no_grad():
        for x, _, _, _ in batches(w, ends, batch):
            out = model(x)
            if isinstance(out, tuple):
                gs.append(out[0].numpy())
                ts.append(out[1].argmax(dim=1).numpy())
            else:
                gs.append(out.numpy())
    g = np.concatenate(gs) if gs else np.zeros((0, 3), np.float32)
    tp = np.concatenate(ts) if ts else None
    m = summarise(g, w.g[:, ends].T, w.terrain[ends], w.transition[ends], w.walking[ends], tp)
    return m, g, tp


def subsample_eval(w: D.Windows, stride: int, cap: int | None, seed: int) -> np.ndarray:
    ends = w.ends[::stride] if stride > 1 else w.ends
    if cap is not None and len(ends) > cap:
        ends = np.sort(np.random.default_rng(seed).choice(ends, cap, replace=False))
    return ends


def resolve_splits(cfg: RunConfig, ds: D.Dataset):
    subs = ds.subjects
    if cfg.train_subjects:
        train = cfg.train_subjects
        val = cfg.val_subjects or []
        test = cfg.test_subjects or []
    else:
        n_test = 2 if len(subs) >= 5 else (1 if len(subs) >= 3 else 0)
        n_val = 1 if len(subs) >= 2 else 0
        if n_val == 0:
            train, val, test = subs, [], []
        else:
            train, val, test = D.split_subjects(subs, n_val, n_test, cfg.seed)
    for name, part in (("train", train), ("val", val), ("test", test)):
        unknown = sorted(set(part) - set(subs))
        if unknown:
            raise D.DataError(f"{name} subjects {unknown} are not in the data (subjects: {subs})")
    if set(train) & set(val) or set(train) & set(test) or set(val) & set(test):
        raise D.DataError("a subject appears in two splits")
    if not train:
        raise D.DataError("no training subjects")
    return sorted(train), sorted(val), sorted(test)


def save_json(p: Path, obj):
    p.write_text(json.dumps(obj, indent=2, default=float) + "\n")


def plot_curves(history: list[dict], path: Path, title: str):
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    ep = [h["epoch"] for h in history]
    fig, ax = plt.subplots(1, 2, figsize=(10, 3.6))
    ax[0].plot(ep, [h["train_loss"] for h in history], label="train")
    ax[0].plot(ep, [h["val_loss"] for h in history], label="validation")
    ax[0].set_xlabel("epoch"), ax[0].set_ylabel("loss (MSE)"), ax[0].set_yscale("log"), ax[0].legend()
    if "val_phase_rmse_pct" in history[0]:
        ax[1].plot(ep, [h["val_phase_rmse_pct"] for h in history], color="C2")
        ax[1].set_ylabel("validation phase RMSE (%)")
    else:
        ax[1].plot(ep, [h["lr"] for h in history], color="C3")
        ax[1].set_ylabel("learning rate")
    ax[1].set_xlabel("epoch")
    fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def peak_channel_indices(names: list[str] | None, layout: str) -> list[int]:
    """The layout indices of `RunConfig.peak_features` ("angle": the labelled leg's angle)."""
    from .baselines import ANGLE_CHANNEL

    chans = D.LAYOUTS[layout]
    out = []
    for n in names or []:
        c = ANGLE_CHANNEL.get(layout) if n == "angle" else n
        if c not in chans:
            raise ValueError(f"peak feature channel {n!r} is not a channel of layout {layout} ({', '.join(chans)})")
        if chans.index(c) in out:
            raise ValueError(f"peak feature channel {n!r} given twice")
        out.append(chans.index(c))
    return out


def _model_config(cfg: RunConfig, ds: D.Dataset) -> ModelConfig:
    b = cfg.budget_()
    return preset(cfg.preset or b.preset, arch=cfg.arch, embedding=cfg.embedding,
                  n_channels=len(ds.channels), window=cfg.window, phase_channels=cfg.phase_channels,
                  terrain_head=cfg.terrain_head and cfg.arch == "tctst",
                  terrain_detach=cfg.terrain_detach, channel_pos=cfg.channel_pos,
                  peak_channels=peak_channel_indices(cfg.peak_features, ds.layout), peak_window=cfg.peak_window)


def pretrained_backbone(ck: dict, mcfg: ModelConfig) -> dict:
    """The backbone weights of a pre-training checkpoint for a fit of `mcfg` (normalisation
    excluded). A pre-training without the fit's peak channels gives their tokens a zero
    position vector, the sensor and phase-state tokens keeping theirs (the channel-wise
    embedding and the encoder do not depend on the number of tokens)."""
    pmc = ck.get("model_config", {})
    bb = {k[len("backbone."):]: v for k, v in ck["model"].items()
          if k.startswith("backbone.") and not k.startswith("backbone.norm.")}
    have, want = list(pmc.get("peak_channels", [])), list(mcfg.peak_channels)
    if have == want:
        return bb
    if have:
        raise ValueError(f"the pre-training has peak channels {have}, this fit {want}: pre-train with the fit's")
    pos = bb["pos"]
    n = mcfg.n_channels
    if pos.shape[0] != n + (mcfg.tokens - mcfg.n_inputs):
        raise ValueError(f"pre-trained position encoding of {pos.shape[0]} tokens for {n} sensor channels")
    bb["pos"] = torch.cat([pos[:n], pos.new_zeros(2 * len(want), pos.shape[1]), pos[n:]], dim=0)
    return bb


def load_checkpoint(path) -> dict:
    return torch.load(path, map_location="cpu", weights_only=False)


def model_from_checkpoint(ck: dict) -> nn.Module:
    """The model of a checkpoint (in eval mode); an ensemble checkpoint (`ensemble_checkpoint`)
    gives a `models.Ensemble`."""
    mc = ck["model_config"]
    m = build_ensemble(mc["members"]) if mc.get("arch") == "ensemble" else build(ModelConfig(**mc))
    m.load_state_dict(ck["model"])
    m.eval()
    return m


def _with_defaults(old: dict, new: dict, defaults: dict) -> dict:
    """A stored configuration `old` with each key that `new` has and `old` lacks (an option added
    after the run was made) at its default."""
    return {**{k: defaults[k] for k in new if k not in old and k in defaults}, **old}


class EnsembleError(ValueError):
    """Checkpoints that cannot be combined into one ensemble (and which one, and why)."""


def ensemble_checkpoint(cks: list[dict], names: list[str] | None = None) -> dict:
    """One checkpoint of several fitted models' checkpoints (`models.Ensemble`): the same layout,
    sample rate and channels, no terrain heads, no nested ensembles. The ensemble's window is the
    longest member's; its `norm` record is the first member's (each member's normalisation is in
    its own weights); `members_from` names the sources. It loads, evaluates, fine-tunes and
    exports as any other checkpoint."""
    names = names or [f"member {i}" for i in range(len(cks))]
    if len(cks) < 2:
        raise EnsembleError(f"an ensemble needs at least 2 checkpoints, got {len(cks)}")
    first = cks[0]
    for ck, name in zip(cks, names):
        mc = ck.get("model_config", {})
        if ck.get("mode") != "fit":
            raise EnsembleError(f"{name}: a {ck.get('mode')} checkpoint; members must be fitted (supervised) runs")
        if mc.get("arch") == "ensemble":
            raise EnsembleError(f"{name}: is an ensemble already; list its members instead")
        if mc.get("terrain_head"):
            raise EnsembleError(f"{name}: has a terrain head; ensemble members must not")
        for key in ("layout", "rate_hz"):
            if ck[key] != first[key]:
                raise EnsembleError(f"{name}: {key} {ck[key]!r}, the first member's is {first[key]!r}")
        if mc["n_channels"] != first["model_config"]["n_channels"]:
            raise EnsembleError(f"{name}: {mc['n_channels']} channels, the first member's "
                                f"{first['model_config']['n_channels']}")
    mcs = [dict(ck["model_config"]) for ck in cks]
    model = build_ensemble(mcs)
    for m, ck in zip(model.members, cks):
        m.load_state_dict(ck["model"])
    window = model.window
    fitted = sorted({s for ck in cks for s in ck["norm"]["fitted_on"]})
    return {"model": model.state_dict(), "mode": "fit", "layout": first["layout"], "rate_hz": first["rate_hz"],
            "window": window, "norm": {**first["norm"], "fitted_on": fitted},
            "model_config": {"arch": "ensemble", "n_channels": mcs[0]["n_channels"], "window": window,
                             "terrain_head": False, "members": mcs},
            "members_from": list(names), "pretrain": None}


SELECTED = "selected.pt"
EPOCHS = "epochs"


def mean_weights(states: list[dict]) -> dict:
    """The mean of state dicts of one model; integer buffers are the first's."""
    return {n: sum(s[n] for s in states) / len(states) if v.is_floating_point() else v
            for n, v in states[0].items()}


def average_weights(a: dict, b: dict) -> dict:
    """The mean of two state dicts of one model; integer buffers are `a`'s."""
    return mean_weights([a, b])


def epoch_average(ckpt: Path, how: str) -> dict:
    """The average of a run's kept epochs (`RunConfig.keep_epochs`) as a checkpoint, metadata
    from the selected epoch's: `how` is "tail" (every epoch from the selected one to the last,
    the stretch at the lowered learning rate that `--average-last` samples at its two ends) or
    "topK" (the K epochs of lowest validation loss). The averaged epochs (1-based) are under
    "averaged"."""
    d = ckpt / EPOCHS
    kept = {int(p.stem[1:]): p for p in sorted(d.glob("e[0-9][0-9][0-9].pt"))}
    if not kept:
        raise ValueError(f"{d}: no kept epochs (a run made without --keep-epochs)")
    sel = load_checkpoint(ckpt / SELECTED if (ckpt / SELECTED).exists() else ckpt / "best.pt")
    history = load_checkpoint(ckpt / "last.pt")["history"]
    if how == "tail":
        first = int(sel["epoch"]) + 1
        epochs = [e for e in kept if e >= first]
    elif how.startswith("top") and how[3:].isdigit() and int(how[3:]) > 0:
        by_loss = sorted((h["val_loss"], h["epoch"]) for h in history if h["epoch"] in kept)
        epochs = sorted(e for _, e in by_loss[: int(how[3:])])
    else:
        raise ValueError(f"epoch average {how!r}: use 'tail' or 'topK' (K a positive integer)")
    avg = mean_weights([load_checkpoint(kept[e])["model"] for e in epochs])
    return {**sel, "model": avg, "averaged": {"epochs": epochs, "how": how}}


def average_best_and_last(ckpt: Path) -> dict:
    """Writes the average of the selected epoch's weights (`best.pt`, kept as `selected.pt`) and
    the last epoch's (`last.pt`) as the run's model, `best.pt`. Idempotent: a run stopped and
    started again averages `selected.pt` again, never an average. Integer buffers are the
    selected epoch's. Returns the two epochs averaged (1-based)."""
    sel_p, best_p = ckpt / SELECTED, ckpt / "best.pt"
    if not sel_p.exists():
        tmp = ckpt / (SELECTED + ".tmp")
        tmp.write_bytes(best_p.read_bytes())
        tmp.replace(sel_p)
    sel, last = load_checkpoint(sel_p), load_checkpoint(ckpt / "last.pt")
    if set(sel["model"]) != set(last["model"]):
        raise ValueError(f"{ckpt}: best and last checkpoints hold different models")
    avg = average_weights(sel["model"], last["model"])
    epochs = [int(sel["epoch"]) + 1 if "epoch" in sel else None, int(last["epoch"]) + 1]
    tmp = ckpt / "best.pt.tmp"
    torch.save({**sel, "model": avg, "averaged": {"epochs": epochs}}, tmp)
    tmp.replace(best_p)
    return {"epochs": epochs}


def run(cfg: RunConfig, ds: D.Dataset | None = None) -> dict:
    """Trains (fit or pretrain) as configured; resumable; returns the final metrics."""
    torch.set_num_threads(max(1, cfg.threads))
    out = Path(cfg.out)
    (out / "ckpt").mkdir(parents=True, exist_ok=True)
    if ds is None:
        ds = D.load(cfg.data)
    b = cfg.budget_()
    train_s, val_s, test_s = resolve_splits(cfg, ds)
    mcfg = _model_config(cfg, ds)
    init_ck = None
    if cfg.init:
        init_ck = load_checkpoint(cfg.init)
        if (init_ck["layout"], float(init_ck["rate_hz"])) != (ds.layout, ds.rate_hz):
            raise D.DataError(f"--init {cfg.init} is a {init_ck['layout']} model at {init_ck['rate_hz']} Hz; "
                              f"the data are {ds.layout} at {ds.rate_hz} Hz")
        mcfg = ModelConfig(**init_ck["model_config"])
        cfg = replace(cfg, window=mcfg.window, arch=mcfg.arch, embedding=mcfg.embedding,
                      terrain_head=mcfg.terrain_head, channel_pos=mcfg.channel_pos)
    resolved = {"run": asdict(cfg), "budget": asdict(b), "model": mcfg.to_dict(), "layout": ds.layout,
                "rate_hz": ds.rate_hz, "splits": {"train": train_s, "val": val_s, "test": test_s}}
    cfg_p = out / "config.json"
    last_p = out / "ckpt" / "last.pt"
    if cfg_p.exists() and last_p.exists():
        old = json.loads(cfg_p.read_text())
        keep = lambda r: {k: v for k, v in r.items() if k not in ("progress", "log_epochs", "out", "threads", "max_seconds")}
        # Options added after a run was made hold their defaults in it.
        run_defaults = {f.name: f.default for f in fields(RunConfig) if f.default is not MISSING}
        old_run = _with_defaults(old["run"], resolved["run"], run_defaults)
        old_model = _with_defaults(old["model"], resolved["model"], asdict(ModelConfig()))
        if keep(old_run) != keep(resolved["run"]) or old_model != resolved["model"]:
            raise ValueError(f"{out} holds a run with another configuration; use a new --out")
    save_json(cfg_p, resolved)

    torch.manual_seed(cfg.seed)
    train_ds, val_ds = ds.select(train_s), ds.select(val_s or train_s)
    mean, std = D.norm_stats(train_ds)  # training subjects only
    std_t = torch.as_tensor(np.asarray(std, dtype=np.float32)).reshape(1, -1, 1)
    if cfg.warp_signals not in D.WARP_SIGNALS:
        raise ValueError(f"unknown warp_signals {cfg.warp_signals!r}; choose one of {D.WARP_SIGNALS}")
    warp_order = D.derivative_order(ds.layout) if cfg.warp_signals == "physical" else None
    pre = cfg.mode == "pretrain"
    stride = b.pre_stride if pre else b.train_stride
    if cfg.mirror:
        train_ds = D.Dataset(ds.layout, ds.rate_hz, train_ds.sessions + D.mirrored(train_ds).sessions, ds.sources)
    wt = D.windows(train_ds, cfg.window, stride)
    wv = D.windows(val_ds, cfg.window, 1)
    val_ends = subsample_eval(wv, b.eval_stride, b.max_eval_windows, cfg.seed)
    if len(wt.ends) == 0 or len(val_ends) == 0:
        raise D.DataError(f"no windows of {cfg.window} samples (sessions too short or unlabelled)")
    draw_p = None if pre else terrain_weights(wt.terrain[wt.ends], cfg.balance)

    if pre:
        model = Pretrainer(mcfg, decoder=cfg.decoder, target=cfg.recon_target, masking=cfg.masking,
                           mask_ratio=cfg.mask_ratio)
        model.backbone.norm.set(mean, std)
    else:
        model = build(mcfg)
        model.norm.set(mean, std)
        if cfg.init:
            # Per-user fine-tuning keeps the base model's normalisation: its weights were
            # learned on those statistics.
            model.load_state_dict(init_ck["model"])
            mean, std = model.norm.mean.numpy().copy(), model.norm.std.numpy().copy()
            train_s_norm = init_ck["norm"]["fitted_on"]
        elif cfg.pretrain:
            if mcfg.arch != "tctst":
                raise ValueError("--pretrain needs --arch tctst")
            ck = load_checkpoint(Path(cfg.pretrain) / "ckpt" / "best.pt")
            pre_pos = ck.get("model_config", {}).get("channel_pos", "scalar")
            if pre_pos != mcfg.channel_pos:
                raise ValueError(f"--pretrain {cfg.pretrain} was made with --channel-pos {pre_pos}; "
                                 f"this fit has --channel-pos {mcfg.channel_pos}")
            bb = pretrained_backbone(ck, mcfg)
            missing, unexpected = model.backbone.load_state_dict(bb, strict=False)
            if unexpected or [k for k in missing if not k.startswith("norm.")]:
                raise ValueError(f"pre-trained backbone does not fit: missing {missing}, unexpected {unexpected}")
    opt = torch.optim.AdamW(model.parameters(), lr=cfg.lr, weight_decay=1e-4)
    if cfg.average_last and cfg.ema > 0:
        raise ValueError("--average-last and --ema are two ways of averaging weights: choose one")
    ema = WeightEma(model, cfg.ema) if cfg.ema > 0 and not pre else None
    sched = Schedule(b.warmup_epochs, b.plateau, b.pre_patience if pre else b.patience)
    history: list[dict] = []
    start_epoch = 0
    if last_p.exists():
        ck = load_checkpoint(last_p)
        model.load_state_dict(ck["model"])
        opt.load_state_dict(ck["optim"])
        sched.load(ck["sched"])
        history = ck["history"]
        start_epoch = ck["epoch"] + 1
        if ema is not None:
            if "ema" not in ck:
                raise ValueError(f"{last_p} has no weight average to resume (a run made without --ema)")
            ema.load(ck["ema"])
    norm_fitted_on = train_s_norm if cfg.init else train_s
    tw = cfg.terrain_weight if mcfg.terrain_head else 0.0
    mse = nn.MSELoss()
    ce = nn.CrossEntropyLoss()
    # `--max-seconds` caps this invocation; `seconds` in the history is the wall time since the
    # run started, over every session that ran a part of it (a resumed run goes on from its last
    # epoch's figure).
    t_start = time.time()
    t_run0 = t_start - (float(history[-1].get("seconds", 0.0)) if history else 0.0)
    stopped = sched.since_best >= sched.patience
    epoch = start_epoch - 1
    n_epochs = (b.pre_epochs or b.epochs) if pre and not cfg.epochs else b.epochs
    for epoch in range(start_epoch, n_epochs):
        if stopped:
            break
        if cfg.max_seconds is not None and time.time() - t_start > cfg.max_seconds:
            break
        c_epoch0 = time.process_time()  # CPU time: what a paused or shared machine does not inflate
        lr = cfg.lr * sched.scale(epoch)
        for gr in opt.param_groups:
            gr["lr"] = lr
        rng = np.random.default_rng(cfg.seed * 1000 + epoch)
        ends = draw(wt.ends, b.max_train_windows, rng, draw_p)
        model.train()
        tot, cnt = 0.0, 0
        bar = tqdm(total=len(ends), desc=f"{cfg.mode} epoch {epoch + 1}/{n_epochs}", unit="win",
                   disable=not cfg.progress, leave=False)
        aug_gen = torch.Generator().manual_seed(cfg.seed * 1000 + epoch)
        shift_gen = torch.Generator().manual_seed(cfg.seed * 1000 + epoch + 13)
        warp = (cfg.time_warp, torch.Generator().manual_seed(cfg.seed * 1000 + epoch + 7)) \
            if cfg.time_warp > 0 else None
        for x, g, terr, gw in batches(wt, ends, b.batch, with_g_window=pre, warp=warp, warp_order=warp_order):
            if cfg.shift_aug > 0:
                x = random_shifts(x, ds.layout, cfg.shift_aug, shift_gen)
            if cfg.dead_aug > 0 and not pre:
                x = random_dead(x, cfg.dead_aug, shift_gen)
            if cfg.augment > 0 and not pre:
                shape = (x.shape[0], x.shape[1], 1)
                gain = 1.0 + cfg.augment * torch.randn(shape, generator=aug_gen)
                x = x * gain + cfg.augment * std_t * torch.randn(shape, generator=aug_gen)
            if pre:
                loss, _ = model(x, gw)
            else:
                outp = model(x)
                if isinstance(outp, tuple):
                    loss = mse(outp[0], g) + tw * ce(outp[1], terr)
                else:
                    loss = mse(outp, g)
            opt.zero_grad(set_to_none=True)
            loss.backward()
            if mcfg.terrain_head and mcfg.terrain_detach:
                # Clip the head apart, so that its gradients leave the phase path's untouched.
                nn.utils.clip_grad_norm_([p for n, p in model.named_parameters() if not n.startswith("terrain.")], 1.0)
                nn.utils.clip_grad_norm_(model.terrain.parameters(), 1.0)
            else:
                nn.utils.clip_grad_norm_(model.parameters(), 1.0)
            opt.step()
            if ema is not None:
                ema.update(model)
            tot += loss.item() * len(x)
            cnt += len(x)
            bar.update(len(x))
            bar.set_postfix(loss=f"{tot / cnt:.4f}")
            if cfg.max_seconds is not None and time.time() - t_start > cfg.max_seconds:
                break
        bar.close()
        # Validation, of the weights the run keeps: the average with --ema.
        model.eval()
        kept = ema.model if ema is not None else model
        h = {"epoch": epoch + 1, "lr": lr, "train_loss": tot / max(cnt, 1)}
        if pre:
            gen = torch.Generator().manual_seed(cfg.seed + 17)
            vl, vn = 0.0, 0
            with torch.no_grad():
                for x, _, _, gw in batches(wv, val_ends, 1024, with_g_window=True):
                    mask = model.make_mask(len(x), generator=gen)
                    loss, _ = model(x, gw, mask)
                    vl += float(loss) * len(x)
                    vn += len(x)
            h["val_loss"] = vl / max(vn, 1)
        else:
            m, gpred, _ = evaluate_model(kept, wv, val_ends)
            gtrue = torch.from_numpy(wv.g[:, val_ends].T.copy())
            h["val_loss"] = float(mse(torch.from_numpy(gpred), gtrue))
            h["val_phase_rmse_pct"] = m.get("phase_rmse_pct", float("nan"))
            h["val_rate_mae_pct"] = m.get("rate_mae_pct", float("nan"))
            if "terrain_accuracy" in m:
                h["val_terrain_accuracy"] = m["terrain_accuracy"]
        h["seconds"] = time.time() - t_run0
        h["cpu_seconds"] = time.process_time() - c_epoch0
        history.append(h)
        stopped = sched.step(epoch, h["val_loss"])
        state = {"model": kept.state_dict(), "model_config": mcfg.to_dict(), "mode": cfg.mode,
                 "layout": ds.layout, "rate_hz": ds.rate_hz, "window": cfg.window, "epoch": epoch,
                 "norm": {"mean": mean.tolist(), "std": std.tolist(), "fitted_on": norm_fitted_on},
                 "pretrain": {"decoder": cfg.decoder, "target": cfg.recon_target, "masking": cfg.masking,
                              "mask_ratio": cfg.mask_ratio} if pre else None}
        if cfg.keep_epochs:
            (out / "ckpt" / EPOCHS).mkdir(exist_ok=True)
            torch.save(state, out / "ckpt" / EPOCHS / f"e{epoch + 1:03d}.pt")
        if sched.best_epoch == epoch:
            torch.save(state, out / "ckpt" / "best.pt")
            (out / "ckpt" / SELECTED).unlink(missing_ok=True)  # a newer selection than an average made
        # last.pt resumes the optimiser's own weights; the average rides along.
        torch.save({**state, "model": model.state_dict(), "optim": opt.state_dict(), "sched": sched.state(),
                    "history": history, "epoch": epoch, **({"ema": ema.state()} if ema is not None else {})},
                   last_p)
        save_json(out / "history.json", history)
        if cfg.progress or cfg.log_epochs:
            extra = f" val RMSE {h['val_phase_rmse_pct']:.2f} %" if "val_phase_rmse_pct" in h else ""
            line = f"{cfg.mode} epoch {epoch + 1}: train {h['train_loss']:.4f} val {h['val_loss']:.4f}{extra}"
            if cfg.progress:
                tqdm.write(line)
            else:
                print(f"[{out.parent.name}/{out.name}] {line} ({h['cpu_seconds'] / 60:.1f} min)",
                      file=sys.stderr, flush=True)
    if history:
        plot_curves(history, out / "curves.png", f"{cfg.mode} {mcfg.arch}/{mcfg.embedding} {cfg.budget}")
    metrics = {"mode": cfg.mode, "epochs": len(history), "best_epoch": sched.best_epoch + 1,
               "best_val_loss": sched.best, "params": n_params(model), "train_windows": int(len(wt.ends)),
               "val_windows": int(len(val_ends)),
               "train_seconds": train_seconds(history), "train_cpu_seconds": train_cpu_seconds(history)}
    if not pre:
        if cfg.average_last and history:
            avg = average_best_and_last(out / "ckpt")
            sel = model_from_checkpoint(load_checkpoint(out / "ckpt" / SELECTED))
            metrics["averaged"] = {**avg, "val_selected": evaluate_model(sel, wv, val_ends)[0]}
        best = model_from_checkpoint(load_checkpoint(out / "ckpt" / "best.pt"))
        metrics["val"] = evaluate_model(best, wv, val_ends)[0]
        if test_s:
            # One pass over each test subject; the pooled figure from the same predictions.
            metrics["test_by_subject"], parts = {}, []
            for s in test_s:
                ws = D.windows(ds.select([s]), cfg.window, 1)
                e = subsample_eval(ws, b.eval_stride, None, 0)
                m, g, tp = evaluate_model(best, ws, e)
                metrics["test_by_subject"][s] = m
                parts.append((g, ws.g[:, e].T, ws.terrain[e], ws.transition[e], ws.walking[e], tp))
            cols = list(zip(*parts))
            pooled = [np.concatenate(c) for c in cols[:5]]
            tp_all = None if cols[5][0] is None else np.concatenate(cols[5])
            metrics["test"] = summarise(*pooled, tp_all)
    save_json(out / "metrics.json", metrics)
    return metrics
