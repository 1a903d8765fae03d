"""Datasets in the project's format (docs/datasets.md): hive-partitioned Parquet sessions plus
`dataset.json`, read with pyarrow; windows of L_B samples ending at each sample; the phase-state
targets G = [cos 2πφ, sin 2πφ, φ'] with φ' in the paper's unit, % of the gait cycle per sample
(100 / L, L = samples of the stride).
"""
from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from .models import TERRAINS

_LAYOUTS_JSON = json.loads((Path(__file__).with_name("layouts.json")).read_text())
"""The schemas crate's layouts (`exo_schemas::layout`), written by `tests/tests/layouts.rs`
(`EXO_BLESS=1` regenerates it; the test fails when it is out of date)."""

LAYOUTS = {lay["id"]: [c["name"] for c in lay["channels"]] for lay in _LAYOUTS_JSON}
"""Channel order of each layout."""

JOINT_CHANNELS = {lay["id"]: [j["channel"] for j in lay["joints"]] for lay in _LAYOUTS_JSON}
"""Each layout's two joint-angle channels, the reference (left) leg first (`SensorLayout::joints`)."""

WARP_SIGNALS = ["resample", "physical"]
"""How a time-warped training window's channels change (`train.RunConfig.warp_signals`)."""


def derivative_order(layout: str) -> np.ndarray:
    """Per channel of `layout`, which time derivative of the motion it measures: 0 for an angle
    (rad), 1 for an angular rate (rad/s: joint velocities, gyroscopes), 2 for a specific force
    (m/s²: accelerometers). Read from the channel names, whose suffixes carry the schemas crate's
    units (`_pos_rad`/`_pitch` rad, `_vel_`/`_gyro_` rad/s, `_acc_` m/s²); a name matching none is
    an error. A signal recorded at a cadence s times faster scales by s^order (`train.batches`)."""
    if layout not in LAYOUTS:
        raise DataError(f"unknown layout {layout!r} (known: {sorted(LAYOUTS)})")

    def order(name: str) -> int:
        if "_acc_" in name:
            return 2
        if "_vel_" in name or "_gyro_" in name:
            return 1
        if name.endswith("_pos_rad") or name.endswith("_pitch"):
            return 0
        raise DataError(f"layout {layout!r}: no derivative order for channel {name!r}")

    return np.array([order(c) for c in LAYOUTS[layout]], dtype=np.int64)


def _mirror_map(layout: str, pairs: list[tuple[str, str]], negate: list[str]) -> tuple[np.ndarray, np.ndarray]:
    chans = LAYOUTS[layout]
    src = list(range(len(chans)))
    for a, b in pairs:
        src[chans.index(a)], src[chans.index(b)] = chans.index(b), chans.index(a)
    sign = np.array([-1.0 if c in negate else 1.0 for c in chans], dtype=np.float32)
    return np.array(src), sign


MIRROR = {
    # Reflection in the sagittal plane: the legs swap, and on the pelvis IMU the acceleration
    # along the lateral axis and the rotation rates about the two other axes change sign (an
    # angular rate is an axial vector). The back-pack IMU's lateral axis is z (gravity is on -y;
    # `../shared/data/gt-hipexo/README.md`). Checked on the real recordings: the left leg's mean
    # signals over its gait cycle and the mirrored signals over the right leg's cycle correlate at
    # 0.98-1.00 on every channel (level walking, 8 subjects), and a test checks it on simulated data.
    "hipexo10": _mirror_map("hipexo10", [("hip_l_pos_rad", "hip_r_pos_rad"), ("hip_l_vel_rad_s", "hip_r_vel_rad_s")],
                            ["pelvis_gyro_x", "pelvis_gyro_y", "pelvis_acc_z"]),
    # The thigh IMUs are mounted as mirror images of each other (y mediolateral, pointing the same
    # way relative to each leg), so their blocks swap unchanged; the pelvis IMU's lateral axis is y.
    "paper21": _mirror_map("paper21", [(f"thigh_l_{q}", f"thigh_r_{q}") for q in
                                       ("acc_x", "acc_y", "acc_z", "gyro_x", "gyro_y", "gyro_z", "pitch")],
                           ["pelvis_acc_y", "pelvis_gyro_x", "pelvis_gyro_z"]),
}
"""Per layout, the channel each mirrored channel is read from and its sign (`mirrored`)."""


class DataError(ValueError):
    """A dataset folder or table that does not have the expected format."""


@dataclass
class Session:
    subject: str
    session: str
    x: np.ndarray  # [C, N] float32, raw SI samples in layout order
    phase: np.ndarray  # [N] float32 in [0, 1), NaN when unlabelled
    rate: np.ndarray  # [N] float32, 1/L per sample (0 while standing)
    terrain: np.ndarray  # [N] int8, index into TERRAINS
    transition: np.ndarray  # [N] bool
    # The other leg's phase and rate (NaN where the file has none): what `mirrored` labels with.
    phase_other: np.ndarray | None = None
    rate_other: np.ndarray | None = None

    def __len__(self):
        return self.x.shape[1]

    @property
    def labelled(self) -> np.ndarray:
        return np.isfinite(self.phase) & np.isfinite(self.rate)

    @property
    def walking(self) -> np.ndarray:
        return self.labelled & (self.rate > 0) & (self.terrain != TERRAINS.index("ST"))


@dataclass
class Dataset:
    layout: str
    rate_hz: float
    sessions: list[Session]
    sources: list[str] = field(default_factory=list)

    @property
    def channels(self) -> list[str]:
        return LAYOUTS[self.layout]

    @property
    def subjects(self) -> list[str]:
        return sorted({s.subject for s in self.sessions})

    def select(self, subjects) -> "Dataset":
        keep = set(subjects)
        return Dataset(self.layout, self.rate_hz, [s for s in self.sessions if s.subject in keep], self.sources)


def session_from_table(table: pa.Table, layout: str, subject: str, session: str, where: str = "") -> Session:
    if layout not in LAYOUTS:
        raise DataError(f"{where}: unknown layout {layout!r} (known: {sorted(LAYOUTS)})")
    names = table.column_names
    missing = [c for c in LAYOUTS[layout] if c not in names]
    if missing:
        raise DataError(f"{where}: missing channel columns {missing}")

    def col(name, dtype, default):
        if name not in names:
            return np.full(table.num_rows, default, dtype=dtype)
        return table.column(name).to_numpy(zero_copy_only=False).astype(dtype)

    x = np.stack([col(c, np.float32, np.nan) for c in LAYOUTS[layout]])
    terr = table.column("terrain").to_pylist() if "terrain" in names else ["LW"] * table.num_rows
    lut = {t: i for i, t in enumerate(TERRAINS)}
    try:
        terrain = np.fromiter((lut[t] for t in terr), dtype=np.int8, count=len(terr))
    except KeyError as e:
        raise DataError(f"{where}: unknown terrain code {e.args[0]!r}") from None
    trans = col("transition", np.float32, 0.0)
    phase_other = col("phase_other", np.float32, np.nan)
    hs_other = np.zeros(0, dtype=np.int64)
    if "heel_strike_other" in names:
        try:
            flags = table.column("heel_strike_other").cast(pa.bool_()).fill_null(False)
        except pa.ArrowException as e:
            raise DataError(f"{where}: column `heel_strike_other` is not boolean ({e})") from None
        hs_other = np.flatnonzero(flags.to_numpy(zero_copy_only=False))
    rate_other = rate_from_strikes(table.num_rows, hs_other)
    rate_other[~np.isfinite(phase_other)] = np.nan
    return Session(subject, session, x, col("phase", np.float32, np.nan), col("phase_rate", np.float32, np.nan),
                   terrain, np.nan_to_num(trans) > 0.5, phase_other, rate_other)


def rate_from_strikes(n: int, strikes: np.ndarray) -> np.ndarray:
    """1/L per sample from heel-strike indices, L the samples of the stride the sample lies in;
    before the first and after the last strike the nearest stride's (the importer's rule, `rate_from_wraps`
    in sim/src/import.rs); NaN with fewer than two strikes."""
    out = np.full(n, np.nan, dtype=np.float32)
    if len(strikes) < 2:
        return out
    for a, b in zip(strikes[:-1], strikes[1:]):
        out[a:b] = 1.0 / (b - a)
    out[:strikes[0]] = out[strikes[0]]
    out[strikes[-1]:] = 1.0 / (strikes[-1] - strikes[-2])
    return out


def mirrored(ds: Dataset) -> Dataset:
    """The dataset reflected left for right: channels through `MIRROR[layout]`, labelled with the
    other leg's phase and rate. Each wearer's walking seen as a wearer whose legs are swapped —
    twice the strides to learn from (`--mirror`). Sessions without the other leg's labels are
    left out; the session names get a `~mirror` suffix, the subjects stay."""
    if ds.layout not in MIRROR:
        raise DataError(f"no mirror map for layout {ds.layout!r} (known: {sorted(MIRROR)})")
    src, sign = MIRROR[ds.layout]
    out = []
    for s in ds.sessions:
        if s.phase_other is None or s.rate_other is None or not np.isfinite(s.phase_other).any():
            continue
        out.append(Session(s.subject, s.session + "~mirror", s.x[src] * sign[:, None], s.phase_other, s.rate_other,
                           s.terrain, s.transition, s.phase, s.rate))
    return Dataset(ds.layout, ds.rate_hz, out, ds.sources)


def load(dirs, subjects=None) -> Dataset:
    """Reads one or more dataset folders (same layout and rate) into memory."""
    if isinstance(dirs, (str, Path)):
        dirs = [dirs]
    layout = rate = None
    sessions = []
    for d in map(Path, dirs):
        info_p = d / "dataset.json"
        if not info_p.exists():
            raise DataError(f"{d}: no dataset.json (is this a dataset folder? see docs/datasets.md)")
        info = json.loads(info_p.read_text())
        if info.get("format") != "exo-dataset":
            raise DataError(f"{info_p}: format is {info.get('format')!r}, expected 'exo-dataset'")
        if layout is None:
            layout, rate = info["layout"], float(info["rate_hz"])
        elif (info["layout"], float(info["rate_hz"])) != (layout, rate):
            raise DataError(
                f"{d}: layout {info['layout']} at {info['rate_hz']} Hz, but earlier folders are {layout} at "
                f"{rate} Hz; import or simulate every folder at the same layout and rate")
        for sub in sorted(d.glob("subject=*")):
            subject = sub.name.split("=", 1)[1]
            if subjects is not None and subject not in subjects:
                continue
            for ses in sorted(sub.glob("session=*")):
                files = sorted(ses.glob("*.parquet"))
                if not files:
                    continue
                table = pa.concat_tables([pq.read_table(f) for f in files])
                sessions.append(session_from_table(table, layout, subject, ses.name.split("=", 1)[1], str(ses)))
    if not sessions:
        raise DataError(f"no sessions found in {', '.join(map(str, dirs))}")
    return Dataset(layout, rate, sessions, [str(d) for d in dirs])


def phase_state(phase: np.ndarray, rate: np.ndarray) -> np.ndarray:
    """G = [cos 2πφ, sin 2πφ, φ'] with φ' = 100·(1/L) in % per sample; [3, N] float32."""
    a = 2 * np.pi * phase.astype(np.float64)
    return np.stack([np.cos(a), np.sin(a), 100.0 * rate]).astype(np.float32)


@dataclass
class Windows:
    """All sessions concatenated, with the end index of every usable window.

    `x` [C, N_total]; `g` [3, N_total]; `ends` global indices of window ends (the window is
    x[:, e-L+1 : e+1]); per-sample terrain, transition, walking and subject index.
    """

    x: np.ndarray
    g: np.ndarray
    terrain: np.ndarray
    transition: np.ndarray
    walking: np.ndarray
    subject_idx: np.ndarray
    subjects: list[str]
    ends: np.ndarray
    window: int
    # Global index of the first sample of each sample's session (a window never reaches before it).
    start: np.ndarray | None = None


def windows(ds: Dataset, window: int, stride: int = 1, labelled_only: bool = True,
            walking_only: bool = False) -> Windows:
    """Windows of `window` samples ending at every `stride`-th sample of every session."""
    xs, gs, ts, trs, ws, sis, ends, starts = [], [], [], [], [], [], [], []
    subjects = ds.subjects
    off = 0
    for s in ds.sessions:
        n = len(s)
        xs.append(s.x)
        gs.append(phase_state(np.nan_to_num(s.phase), np.nan_to_num(s.rate)))
        ts.append(s.terrain)
        trs.append(s.transition)
        ws.append(s.walking)
        sis.append(np.full(n, subjects.index(s.subject), dtype=np.int16))
        starts.append(np.full(n, off, dtype=np.int64))
        if n >= window:
            e = np.arange(window - 1, n, stride)
            ok = np.isfinite(s.x[:, e]).all(axis=0)
            if labelled_only:
                ok &= s.labelled[e]
            if walking_only:
                ok &= s.walking[e]
            ends.append(e[ok] + off)
        off += n
    cat = np.concatenate
    return Windows(cat(xs, axis=1), cat(gs, axis=1), cat(ts), cat(trs), cat(ws), cat(sis), subjects,
                   cat(ends) if ends else np.zeros(0, dtype=np.int64), window, cat(starts))


def norm_stats(ds: Dataset) -> tuple[np.ndarray, np.ndarray]:
    """Per-channel mean and std over every finite sample of the dataset (the training split)."""
    x = np.concatenate([s.x for s in ds.sessions], axis=1).astype(np.float64)
    mean = np.nanmean(x, axis=1)
    std = np.nanstd(x, axis=1)
    std[~(std > 1e-6)] = 1.0
    return mean.astype(np.float32), std.astype(np.float32)


def split_subjects(subjects: list[str], n_val: int = 1, n_test: int = 2, seed: int = 0):
    """A subject-wise split (train, val, test); no subject in two splits."""
    subjects = sorted(subjects)
    if len(subjects) < n_val + n_test + 1:
        raise DataError(f"{len(subjects)} subjects cannot make {n_val} validation + {n_test} test + ≥1 training")
    rng = np.random.default_rng(seed)
    order = [subjects[i] for i in rng.permutation(len(subjects))]
    test, val, train = order[:n_test], order[n_test:n_test + n_val], order[n_test + n_val:]
    return sorted(train), sorted(val), sorted(test)


def cv_folds(subjects: list[str], n_folds: int, n_val: int = 1, seed: int = 0):
    """The paper's subject-wise cross-validation: the subjects in `n_folds` test groups (each
    subject tested exactly once), the next group's first subject(s) for validation, the rest
    training. 10 subjects, 5 folds → 7/1/2; 8 subjects, 4 folds → 5/1/2."""
    subjects = sorted(subjects)
    rng = np.random.default_rng(seed)
    order = [subjects[i] for i in rng.permutation(len(subjects))]
    groups = [order[i::n_folds] for i in range(n_folds)]
    folds = []
    for k in range(n_folds):
        test = groups[k]
        val = groups[(k + 1) % n_folds][:n_val]
        train = [s for s in order if s not in test and s not in val]
        folds.append((sorted(train), sorted(val), sorted(test)))
    return folds
