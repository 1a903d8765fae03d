"""Non-learned gait-phase estimators the paper compares against, on the project's sessions.

- Time-based estimation (TBE): φ(t) = (t − t_last event) / T̄, T̄ the mean of the last three
  stride durations, φ' = 1/T̄; causal. Events either from a real-time detector (the hip/thigh
  angle's flexion peak, confirmed once the angle has fallen for a few samples, with a refractory
  period; the phase at which that peak occurs is calibrated on the training subjects) or the
  true heel strikes (the oracle; reported as the paper's upper bound of TBE).
- Adaptive oscillator (AO): the published `adaptive-oscillator` package's `GaitPhaseEstimator`
  (Ronsse et al.'s adaptive-frequency oscillators with event-based phase correction), fed the
  hip/thigh angle and its velocity, wrapped and not rewritten; its phase origin (the angle's
  own rhythm, not heel strike) is offset by the circular mean error on the training subjects.

Every estimator returns (φ in [0, 1), φ' in the dataset's unit: 1/L per sample) for every
sample of a session, NaN where it has no estimate yet (before two strides).
"""
from __future__ import annotations

import numpy as np

from . import data as D

# The channel each layout's estimators read: the left hip/thigh sagittal angle.
ANGLE_CHANNEL = {"hipexo10": "hip_l_pos_rad", "paper21": "thigh_l_pitch"}


def angle_of(s: D.Session, layout: str) -> np.ndarray:
    return s.x[D.LAYOUTS[layout].index(ANGLE_CHANNEL[layout])].astype(np.float64)


def true_events(s: D.Session) -> np.ndarray:
    """Sample indices of the true heel strikes (phase wraps from near 1 to near 0)."""
    p = np.nan_to_num(s.phase.astype(np.float64), nan=-1.0)
    return np.flatnonzero((p[1:] < 0.2) & (p[:-1] > 0.8)) + 1


def peak_events(angle: np.ndarray, rate_hz: float, confirm: int = 3, refractory_s: float = 0.5,
                min_range: float = 0.1) -> np.ndarray:
    """Causal flexion-peak detector: sample i is reported at i + `confirm` once the angle has
    fallen for `confirm` samples after a local maximum above the running midpoint of the recent
    range; returns the indices at which each peak is *reported* (what a real-time system knows)."""
    n = len(angle)
    out = []
    last = -10**9
    win = int(2.0 * rate_hz)
    ref = int(refractory_s * rate_hz)
    for i in range(confirm + 1, n):
        j = i - confirm
        if not np.isfinite(angle[j]):
            continue
        seg = angle[max(0, i - win):i + 1]
        lo, hi = np.nanmin(seg), np.nanmax(seg)
        if hi - lo < min_range or angle[j] < (lo + hi) / 2:
            continue
        if angle[j] >= angle[j - 1] and all(angle[j + k] < angle[j + k - 1] for k in range(1, confirm + 1)):
            if i - last >= ref:
                out.append(i)
                last = i
    return np.asarray(out, dtype=np.int64)


STRIDE_S = (0.4, 3.0)
"""Stride durations a time-based estimator averages (a longer interval is a pause or a turn:
the cloud's analytics use the same range)."""


def tbe(n: int, events: np.ndarray, event_phase: float = 0.0, history: int = 3,
        rate_hz: float = 100.0) -> tuple[np.ndarray, np.ndarray]:
    """Time-based estimation from event indices: φ = event_phase + (i − e_last) / T̄ (capped
    below 1 stride), T̄ the mean of the last `history` plausible stride durations, φ' = 1/T̄ per
    sample; NaN before two events."""
    phi = np.full(n, np.nan)
    rate = np.full(n, np.nan)
    ev = np.asarray(events)
    lo, hi = STRIDE_S[0] * rate_hz, STRIDE_S[1] * rate_hz
    for k in range(1, len(ev)):
        durs = np.diff(ev[:k + 1])
        durs = durs[(durs >= lo) & (durs <= hi)][-history:]
        if len(durs) == 0:
            continue
        T = float(np.mean(durs))
        a, b = ev[k], ev[k + 1] if k + 1 < len(ev) else n
        i = np.arange(a, b)
        phi[i] = (event_phase + np.minimum((i - a) / T, 0.999)) % 1.0
        rate[i] = 1.0 / T
    return phi, rate


def calibrate_event_phase(sessions: list[D.Session], layout: str, rate_hz: float) -> float:
    """Circular mean of the true phase at the detector's reported events (training subjects)."""
    angles = []
    for s in sessions:
        ev = peak_events(angle_of(s, layout), rate_hz)
        p = s.phase[ev] if len(ev) else np.array([])
        p = p[np.isfinite(p)]
        angles.append(2 * np.pi * p)
    a = np.concatenate(angles) if angles else np.array([])
    if a.size == 0:
        return 0.0
    return float((np.arctan2(np.sin(a).mean(), np.cos(a).mean()) / (2 * np.pi)) % 1.0)


def ao_raw(s: D.Session, layout: str, rate_hz: float) -> tuple[np.ndarray, np.ndarray]:
    """The adaptive oscillator's own phase (cycles, arbitrary origin) and rate (1/L per sample)."""
    from adaptive_oscillator.oscillator import GaitPhaseEstimator
    from loguru import logger

    logger.remove()  # the package logs every step at debug level
    est = GaitPhaseEstimator()
    x = np.nan_to_num(angle_of(s, layout))
    xd = np.gradient(x) * rate_hz
    n = len(x)
    phi = np.empty(n)
    rate = np.empty(n)
    for i in range(n):
        p = est.update(t=(i + 1) / rate_hz, theta_il=float(x[i]), theta_il_dot=float(xd[i]))
        phi[i] = (p / (2 * np.pi)) % 1.0
        rate[i] = est.ao.omega / (2 * np.pi) / rate_hz
    return phi, rate


def circular_offset(est: np.ndarray, true: np.ndarray) -> float:
    m = np.isfinite(est) & np.isfinite(true)
    d = 2 * np.pi * (true[m] - est[m])
    return float((np.arctan2(np.sin(d).mean(), np.cos(d).mean()) / (2 * np.pi)) % 1.0) if m.any() else 0.0
