"""A dataset written by the Rust simulator (`exo-edge simulate`) reads with pyarrow and polars
and has the documented columns."""
import json
import os
import subprocess
from pathlib import Path

import numpy as np
import polars as pl
import pyarrow.dataset as ds
import pytest
from conftest import exo_edge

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
        [str(exo_edge()), "simulate", "--layout", "hipexo10", "--subjects", "2",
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
    from exo_train.data import LAYOUTS

    assert LAYOUTS["hipexo10"] == HIPEXO10  # the training package's copy of the layout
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
