"""The models a user gets out of the box (`models/hipexo10`, `edge/models/base-hipexo10`) hold
the export contract: the manifest's digest is the file's, the input is [1, C, L] of the
manifest's layout and window, and onnxruntime reproduces the torch outputs kept in
`parity.json` at the export tolerance."""
import hashlib
import json
from pathlib import Path

import numpy as np
import onnxruntime as ort
import pytest

from exo_train import data as D

ROOT = Path(__file__).resolve().parents[2]
SHIPPED = [ROOT / "models" / "hipexo10", ROOT / "edge" / "models" / "base-hipexo10"]


@pytest.mark.parametrize("model_dir", SHIPPED, ids=lambda p: p.name)
def test_shipped_model_holds_the_export_contract(model_dir):
    man = json.loads((model_dir / "manifest.json").read_text())
    onnx = (model_dir / "model.onnx").read_bytes()
    assert man["kind"] == "ModelManifest" and man["phase_rate_unit"] == "pct_per_sample"
    assert hashlib.sha256(onnx).hexdigest() == man["onnx_sha256"]
    channels = len(D.LAYOUTS[man["layout"]])
    assert man["inputs"][0]["shape"] == [1, channels, man["window"]]
    assert man["outputs"][0]["shape"] == [1, 3]

    parity = json.loads((model_dir / "parity.json").read_text())
    sess = ort.InferenceSession(onnx, providers=["CPUExecutionProvider"])
    name = sess.get_inputs()[0].name
    assert parity["inputs"], "no parity windows"
    for x, want in zip(parity["inputs"], parity["outputs"]):
        x = np.asarray(x, dtype=np.float32).reshape(1, channels, man["window"])
        got = sess.run(None, {name: x})
        np.testing.assert_allclose(got[0][0], np.asarray(want[0], dtype=np.float32), atol=parity["tolerance"])


def test_shipped_stride_predictor_holds_its_contract():
    """`models/stride-hipexo10`: the manifest's digest is the graph's, its checkpoint loads, and
    torch, onnxruntime and tract agree on it (`stride.parity` re-run)."""
    import torch

    from exo_train import stride as S

    d = ROOT / "models" / "stride-hipexo10"
    man = json.loads((d / "stride.json").read_text())
    assert man["kind"] == S.STRIDE_MANIFEST and man["layout"] == "hipexo10" and man["grid"] == S.GRID
    assert man["joints"] == D.JOINT_CHANNELS["hipexo10"]
    assert hashlib.sha256((d / "stride.onnx").read_bytes()).hexdigest() == man["sha256"]
    assert "AB05" not in man["fitted_on"] and man["metrics"]["val_subjects"] == ["AB05"]
    m = S.predictor_from_checkpoint(torch.load(d / "checkpoint.pt", weights_only=False))
    assert m.cfg.history == man["history"]
    rep = S.parity(d / "stride.onnx", m)
    assert rep["onnxruntime_max_abs_err_deg"] <= S.TOL and rep["tract_max_abs_err_deg"] <= S.TOL
