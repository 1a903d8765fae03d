"""The wire format is readable from Python: an ImuBatch written by the Rust schemas crate
(its committed golden vector, checked byte-for-byte by `cargo test -p exo-schemas`) decodes
with plain pyarrow, with the layout's channel names and the exact values."""
import json
from pathlib import Path

import numpy as np
import pyarrow as pa

ROOT = Path(__file__).resolve().parents[2]
GOLDEN = ROOT / "schemas" / "tests" / "golden"

PAPER21 = [
    f"{seg}_{q}"
    for seg in ("thigh_l", "thigh_r", "pelvis")
    for q in ("acc_x", "acc_y", "acc_z", "gyro_x", "gyro_y", "gyro_z", "pitch")
]


def test_imu_batch_decodes_with_pyarrow():
    payload = (GOLDEN / "imu_batch.arrows").read_bytes()
    table = pa.ipc.open_stream(payload).read_all()
    meta = {k.decode(): v.decode() for k, v in table.schema.metadata.items()}
    assert meta["exo.kind"] == "ImuBatch"
    assert meta["exo.v"] == "1"
    assert meta["exo.layout"] == "paper21"
    assert meta["exo.device"] == "exo-001"
    assert int(meta["exo.seq"]) == 42
    assert table.column_names == ["t_s"] + PAPER21
    from exo_train.data import LAYOUTS

    assert LAYOUTS["paper21"] == PAPER21
    assert table.schema.field("t_s").type == pa.float64()
    assert all(table.schema.field(c).type == pa.float32() for c in PAPER21)
    assert table.num_rows == 10
    t = table.column("t_s").to_numpy()
    np.testing.assert_allclose(t, 4.2 + np.arange(10) * 0.01)
    # The Rust side wrote sample k (row-major N x C) as k * 0.5 - 50.
    x = np.stack([table.column(c).to_numpy() for c in PAPER21], axis=1)
    expected = (np.arange(10 * 21, dtype=np.float32) * 0.5 - 50.0).reshape(10, 21)
    np.testing.assert_array_equal(x, expected)


def test_control_messages_are_versioned_json():
    for name, kind in [
        ("ack.json", "Ack"),
        ("phase_estimate.json", "PhaseEstimate"),
        ("gait_event.json", "GaitEvent"),
        ("model_manifest.json", "ModelManifest"),
        ("trajectory_template.json", "TrajectoryTemplate"),
    ]:
        msg = json.loads((GOLDEN / name).read_text())
        assert msg["kind"] == kind and msg["v"] == 1
