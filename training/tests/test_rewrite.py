"""The edge rewrite of exported graphs keeps the outputs and removes the slow ops."""
from pathlib import Path

import numpy as np
import onnx
import onnxruntime as ort

from exo_train.onnx_rewrite import rewrite_for_edge

FIXTURE = Path(__file__).resolve().parents[2] / "edge/tests/fixtures/tiny-hipexo10/model.onnx"


def run(data: bytes, x: np.ndarray):
    s = ort.InferenceSession(data, providers=["CPUExecutionProvider"])
    return s.run(None, {"imu": x})


def test_maxpool_rewrite_is_exact():
    data = FIXTURE.read_bytes()
    assert any(n.op_type == "MaxPool" for n in onnx.load_from_string(data).graph.node)
    new, counts = rewrite_for_edge(data)
    assert counts["MaxPool"] == 2
    assert not any(n.op_type == "MaxPool" for n in onnx.load_from_string(new).graph.node)
    rng = np.random.default_rng(0)
    for _ in range(5):
        x = rng.standard_normal((1, 10, 50)).astype(np.float32)
        for a, b in zip(run(data, x), run(new, x)):
            np.testing.assert_allclose(a, b, rtol=0, atol=1e-6)
