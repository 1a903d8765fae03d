"""A Python client (eclipse-zenoh + pyarrow) subscribes to a live device stream through a real
router process and decodes its ImuBatches. Needs the workspace binaries (make edge-bin)."""
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[3]
sys.path.insert(0, str(REPO / "deploy/clients/python"))
zenoh = pytest.importorskip("zenoh")
import exo_client  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parent))
from helpers import exo_bin, free_port, wait_port  # noqa: E402


def test_python_client_decodes_a_live_imu_stream(tmp_path):
    port = free_port()
    ep = f"tcp/127.0.0.1:{port}"
    router = subprocess.Popen([exo_bin("exo-router"), "serve", "--listen", ep],
                              stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    agent = None
    try:
        wait_port(port)
        agent = subprocess.Popen(
            [exo_bin("exo-edge"), "run", "--device", "py-01", "--connect", ep, "--spool", str(tmp_path / "spool"),
             "--duration", "60", "--speed", "2", "--report", str(tmp_path / "report.json")],
            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        with exo_client.open_session([ep]) as s:
            batches = exo_client.imu_batches(s, "lab", "py-01", 20, timeout_s=60)
        assert len(batches) == 20
        seqs = [b["seq"] for b in batches]
        assert seqs == sorted(seqs) and len(set(seqs)) == 20
        for b in batches:
            t = b["table"]
            assert b["layout"] == "hipexo10" and b["sample_rate_hz"] == 100.0
            assert t.num_columns == 11 and t.schema.field(0).name == "t_s"
            ts = t.column("t_s").to_pylist()
            assert all(x < y for x, y in zip(ts, ts[1:]))
            assert t.num_rows == 10
        # consecutive batches continue in time
        by_seq = {b["seq"]: b for b in batches}
        for k in seqs:
            if k + 1 in by_seq:
                a = by_seq[k]["table"].column("t_s")[-1].as_py()
                n = by_seq[k + 1]["table"].column("t_s")[0].as_py()
                assert abs(n - a - 0.01) < 1e-6
    finally:
        for p in (agent, router):
            if p is not None:
                p.terminate()
                p.wait(timeout=20)


def test_decoder_refuses_what_is_not_an_imu_batch():
    with pytest.raises(exo_client.DecodeError):
        exo_client.decode_imu_batch(b"not arrow at all")
