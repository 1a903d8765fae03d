"""Non-learned gait-phase estimators the paper compares against, on the project's sessions.

- Time-based estimation (TBE): φ(t) = (t − t_last event) / T̄, T̄ the mean of the last three
  stride durations, φ' = 1/T̄; causal. Events either from a real-time detector (the hip/thigh
  angle's flexion peak, confirmed once the angle has fallen for a few samples, with a refractory
  period; the phase at which that peak occurs is calibrated on the training subjects) or the
  true heel strikes (the oracle; reported as the paper's upper bound of TBE).
- Adaptive oscillator (AO): the published `adaptive-oscillator` package's `AdaptiveOscillator`
  (Ronsse et al.'s adaptive-frequency oscillators, 3 harmonics), wrapped and not rewritten, fed
  the inter-limb hip/thigh angle θ_L − θ_R; its phase origin (the angle's own rhythm, not heel
  strike) is offset by the circular mean error on training subjects, and its learning gain is
  chosen there among three. The package's `GaitPhaseEstimator` event correction is not used: on
  these data it pulls the phase off (one AB03 session: 21.5 % phase RMSE with it, 7.0–14.7 %
  without at the three gains, offsets fitted on that session).

Every estimator returns (φ in [0, 1), φ' in the dataset's unit: 1/L per sample) for every
sample of a session, NaN where it has no estimate yet (before two strides).
"""
from __future__ import annotations

import numpy as np

from . import data as D

# The channel each layout's estimators read: the left hip/thigh sagittal angle.
ANGLE_CHANNEL = {k: v[0] for k, v in D.JOINT_CHANNELS.items()}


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


# The other leg's angle channel: the oscillator tracks the inter-limb angle θ_L − θ_R, the
# signal the package is designed for (near-sinusoidal at the stride frequency).
OTHER_ANGLE_CHANNEL = {k: v[1] for k, v in D.JOINT_CHANNELS.items()}
# Oscillator start frequency: 0.9 strides/s, typical of level walking (stride ≈ 1.1 s; Perry &
# Burnfield, Gait Analysis, 2nd ed., 2010). The package's default (1e-3 rad/s) takes most of a
# session to lock.
AO_OMEGA_INIT = 2 * np.pi * 0.9
# Learning gains tried on the training subjects (the package's default is 10).
AO_GAINS = (5.0, 10.0, 20.0)


def interlimb_angle_of(s: D.Session, layout: str) -> np.ndarray:
    names = D.LAYOUTS[layout]
    return (s.x[names.index(ANGLE_CHANNEL[layout])].astype(np.float64)
            - s.x[names.index(OTHER_ANGLE_CHANNEL[layout])].astype(np.float64))


def ao_raw(s: D.Session, layout: str, rate_hz: float, gain: float = 10.0) -> tuple[np.ndarray, np.ndarray]:
    """The adaptive oscillator's own phase (cycles, arbitrary origin) and rate (1/L per sample),
    from the package's `AdaptiveOscillator` fed the inter-limb angle sample by sample."""
    from adaptive_oscillator.definitions import AOParameters
    from adaptive_oscillator.oscillator import AdaptiveOscillator
    from loguru import logger

    logger.remove()  # the package logs every step at debug level
    ao = AdaptiveOscillator(AOParameters(omega_init=AO_OMEGA_INIT, nu_phi=gain, nu_omega=gain))
    x = np.nan_to_num(interlimb_angle_of(s, layout))
    n = len(x)
    phi = np.empty(n)
    rate = np.empty(n)
    for i in range(n):
        ao.update(t=(i + 1) / rate_hz, theta_il=float(x[i]))
        phi[i] = (ao.phi[0] / (2 * np.pi)) % 1.0
        rate[i] = ao.omega / (2 * np.pi) / rate_hz
    return phi, rate


def ao_calibrate(sessions: list[D.Session], layout: str, rate_hz: float) -> tuple[float, float]:
    """(gain, phase offset) of the oscillator chosen on training sessions: the gain of
    `AO_GAINS` with the lowest circular phase RMSE after the best constant offset."""
    best = None
    for gain in AO_GAINS:
        est, true = [], []
        for s in sessions:
            p, _ = ao_raw(s, layout, rate_hz, gain)
            est.append(p)
            true.append(s.phase)
        e, t = np.concatenate(est), np.concatenate(true)
        off = circular_offset(e, t)
        d = (e + off - t + 0.5) % 1.0 - 0.5
        rmse = float(np.sqrt(np.nanmean(d ** 2)))
        if best is None or rmse < best[0]:
            best = (rmse, gain, off)
    return best[1], best[2]


def circular_offset(est: np.ndarray, true: np.ndarray) -> float:
    m = np.isfinite(est) & np.isfinite(true)
    d = 2 * np.pi * (true[m] - est[m])
    return float((np.arctan2(np.sin(d).mean(), np.cos(d).mean()) / (2 * np.pi)) % 1.0) if m.any() else 0.0
