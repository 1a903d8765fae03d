"""A dataset written by the Rust simulator (`exo-data simulate`) reads with pyarrow and polars
and has the documented columns."""
import json
import os
import subprocess
from pathlib import Path

import numpy as np
import polars as pl
import pyarrow.dataset as ds
import pytest
from conftest import exo_data

ROOT = Path(__file__).resolve().parents[2]
HIPEXO10 = [
    "hip_l_pos_rad", "hip_r_pos_rad", "hip_l_vel_rad_s", "hip_r_vel_rad_s",
    "pelvis_gyro_x", "pelvis_gyro_y", "pelvis_gyro_z",
    "pelvis_acc_x", "pelvis_acc_y", "pelvis_acc_z",
]
LABELS = ["phase", "phase_rate", "phase_other", "terrain", "transition", "heel_strike", "toe_off"]


@pytest.fixture(scope="module")
def simulated(tmp_path_factory):
    out = tmp_path_factory.mktemp("sim")
    subprocess.run(
        [str(exo_data()), "simulate", "--layout", "hipexo10", "--subjects", "2",
         "--minutes", "0.5", "--seed", "7", "--rate", "100", "--out", str(out)],
        check=True, capture_output=True,
    )
    return out


def test_pyarrow_reads_hive_partitions(simulated):
    info = json.loads((simulated / "dataset.json").read_text())
    assert info["layout"] == "hipexo10" and info["rate_hz"] == 100 and info["seed"] == 7
    table = ds.dataset(simulated, format="parquet", partitioning="hive", exclude_invalid_files=True).to_table()
    names = table.column_names
    assert names[0] == "t_s"
    assert names[1:11] == HIPEXO10
    from exo_train.baselines import ANGLE_CHANNEL, OTHER_ANGLE_CHANNEL
    from exo_train.data import JOINT_CHANNELS, LAYOUTS

    assert LAYOUTS["hipexo10"] == HIPEXO10  # the layouts the schemas crate wrote (layouts.json)
    assert JOINT_CHANNELS == {"hipexo10": ["hip_l_pos_rad", "hip_r_pos_rad"],
                              "paper21": ["thigh_l_pitch", "thigh_r_pitch"]}
    assert ANGLE_CHANNEL["hipexo10"] == "hip_l_pos_rad" and OTHER_ANGLE_CHANNEL["paper21"] == "thigh_r_pitch"
    for c in LABELS + ["subject", "session"]:
        assert c in names
    assert set(table.column("subject").to_pylist()) == {"SIM001", "SIM002"}
    phase = table.column("phase").to_numpy()
    assert phase.min() >= 0.0 and phase.max() < 1.0
    assert set(table.column("terrain").to_pylist()) <= {"LW", "SA", "SD", "SLA", "SLD", "ST"}


def test_polars_reads_and_labels_are_consistent(simulated):
    df = pl.scan_parquet(simulated / "**" / "*.parquet", hive_partitioning=True).collect()
    assert df.height == 2 * 30 * 100
    one = df.filter(pl.col("subject") == "SIM001").sort("t_s")
    t = one["t_s"].to_numpy()
    np.testing.assert_allclose(np.diff(t), 0.01, atol=1e-9)
    # Heel strikes are exactly where the phase wraps.
    phase = one["phase"].to_numpy()
    hs = np.flatnonzero(one["heel_strike"].to_numpy())
    wraps = np.flatnonzero(phase[1:] + 0.5 < phase[:-1]) + 1
    assert len(hs) > 10
    assert set(wraps) <= set(hs)


@pytest.mark.parametrize("layout", ["hipexo10", "paper21"])
def test_mirror_image_walks_like_the_other_leg(tmp_path, layout):
    """`data.mirrored`: the mirrored channels over the other leg's gait cycle look like the
    channels over this leg's cycle (the simulator's walking is left-right symmetric), every sign
    in the map matters, and mirroring twice gives the data back."""
    from conftest import simulate
    from exo_train import data as D

    d = D.load(simulate(tmp_path / layout, layout, 2, 1.0, 5))
    m = D.mirrored(d)
    assert [s.session for s in m.sessions] == [s.session + "~mirror" for s in d.sessions]
    src, sign = D.MIRROR[layout]

    def profile(x, phase, ok, bins=25):
        b = (phase[ok] * bins).astype(int) % bins
        return np.stack([x[:, ok][:, b == i].mean(axis=1) for i in range(bins)], axis=1)

    x = np.concatenate([s.x for s in d.sessions], axis=1)
    xm = np.concatenate([s.x for s in m.sessions], axis=1)
    ph = np.concatenate([s.phase for s in d.sessions])
    phm = np.concatenate([s.phase for s in m.sessions])
    walk = np.concatenate([s.walking & (s.terrain == D.TERRAINS.index("LW")) for s in d.sessions])
    walk_m = np.concatenate([s.walking & (s.terrain == D.TERRAINS.index("LW")) for s in m.sessions])
    a, b = profile(x, ph, walk), profile(xm, phm, walk_m)
    swapped_only = profile(x[src], phm, walk_m)
    for c, name in enumerate(D.LAYOUTS[layout]):
        r = np.corrcoef(a[c], b[c])[0, 1]
        assert r > 0.8, (name, r)
        if sign[c] < 0:  # without the sign the mirrored channel runs against the original
            assert np.corrcoef(a[c], swapped_only[c])[0, 1] < -0.8, name
    # The other leg's rate is the stride rate from its heel strikes, like the labelled leg's.
    rate, rate_m = (np.concatenate([s.rate for s in e.sessions]) for e in (d, m))
    ok = walk & walk_m
    assert np.median(np.abs(rate_m[ok] / rate[ok] - 1)) < 0.1
    twice = D.mirrored(m)
    for s, t in zip(d.sessions, twice.sessions):
        np.testing.assert_array_equal(s.x, t.x)
        np.testing.assert_array_equal(s.phase, t.phase)


def test_mirror_needs_a_known_layout():
    from exo_train import data as D

    with pytest.raises(D.DataError, match="no mirror map"):
        D.mirrored(D.Dataset("other", 100.0, []))
