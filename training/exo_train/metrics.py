"""Accuracy figures in the paper's units: phase RMSE in % of the gait cycle with circular
error, phase-rate MAE in % of the gait cycle per sample."""
from __future__ import annotations

import numpy as np

from .models import TERRAINS


def circ_err(est, true):
    """Circular phase error in cycles, in [-0.5, 0.5): 0.99 vs 0.01 is -0.02, not 0.98."""
    return (np.asarray(est, dtype=np.float64) - np.asarray(true, dtype=np.float64) + 0.5) % 1.0 - 0.5


def phase_rmse_pct(est, true) -> float:
    e = circ_err(est, true)
    return float(100.0 * np.sqrt(np.mean(e * e))) if e.size else float("nan")


def g_to_phase(g: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """[N, 3] G → (φ in [0, 1), φ' as given), normalising the (cos, sin) pair by its angle."""
    phi = (np.arctan2(g[:, 1], g[:, 0]) / (2 * np.pi)) % 1.0
    return phi, g[:, 2]


def summarise(pred_g, true_g, terrain, transition, walking, terrain_pred=None) -> dict:
    """Metrics over walking samples: overall, stable, transition and per terrain."""
    phi, rate = g_to_phase(pred_g)
    tphi, trate = g_to_phase(true_g)
    out = {}

    def fill(prefix, m):
        if m.sum() == 0:
            return
        out[f"{prefix}phase_rmse_pct"] = phase_rmse_pct(phi[m], tphi[m])
        out[f"{prefix}rate_mae_pct"] = float(np.mean(np.abs(rate[m] - trate[m])))
        out[f"{prefix}samples"] = int(m.sum())

    w = walking.astype(bool)
    fill("", w)
    fill("stable_", w & ~transition)
    fill("transition_", w & transition)
    for i, t in enumerate(TERRAINS):
        if t != "ST":
            fill(f"{t}_", w & (terrain == i))
    if terrain_pred is not None:
        cm = np.zeros((len(TERRAINS), len(TERRAINS)), dtype=np.int64)
        np.add.at(cm, (terrain.astype(int), terrain_pred.astype(int)), 1)
        out["terrain_accuracy"] = float(np.trace(cm) / max(cm.sum(), 1))
        out["terrain_confusion"] = cm.tolist()
    return out
