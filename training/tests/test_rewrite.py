"""The edge rewrites of exported graphs keep the outputs and remove the slow ops."""
from pathlib import Path

import numpy as np
import onnx
import onnxruntime as ort
from onnx import TensorProto, helper, numpy_helper

from exo_train.onnx_rewrite import rewrite_for_edge

FIXTURE = Path(__file__).resolve().parents[2] / "edge/tests/fixtures/tiny-hipexo10/model.onnx"


def run(data: bytes, x: np.ndarray, name: str = "imu"):
    s = ort.InferenceSession(data, providers=["CPUExecutionProvider"])
    return s.run(None, {name: x})


def ops(data: bytes) -> list[str]:
    return [n.op_type for n in onnx.load_from_string(data).graph.node]


def test_the_exported_model_keeps_its_outputs():
    data = FIXTURE.read_bytes()
    assert "MaxPool" in ops(data)
    new, counts = rewrite_for_edge(data)
    # The TCN embedding's Conv → Relu → MaxPool pairs become two stride-2 convolutions where
    # the length is even (window 50: the first), strided slices elsewhere (25: the second).
    assert counts["Conv+Relu+MaxPool"] == 1 and counts["MaxPool"] == 1
    assert "MaxPool" not in ops(new)
    assert ops(new).count("Conv") == ops(data).count("Conv") + 1
    rng = np.random.default_rng(0)
    for _ in range(5):
        x = rng.standard_normal((1, 10, 50)).astype(np.float32)
        for a, b in zip(run(data, x), run(new, x)):
            np.testing.assert_allclose(a, b, rtol=0, atol=1e-5)
    # Rewriting a rewritten file changes nothing and keeps names unique.
    again, counts2 = rewrite_for_edge(new)
    assert sum(counts2.values()) == 0
    onnx.checker.check_model(onnx.load_from_string(again))


def graph(nodes, inits, shape_in, shape_out) -> bytes:
    g = helper.make_graph(nodes, "g", [helper.make_tensor_value_info("x", TensorProto.FLOAT, shape_in)],
                          [helper.make_tensor_value_info("y", TensorProto.FLOAT, shape_out)],
                          [numpy_helper.from_array(v, k) for k, v in inits.items()])
    return helper.make_model(g, opset_imports=[helper.make_opsetid("", 18)]).SerializeToString()


def test_a_lone_maxpool_becomes_two_strided_slices_and_an_odd_length_is_trimmed():
    for length in (10, 11):
        data = graph([helper.make_node("MaxPool", ["x"], ["y"], kernel_shape=[2], strides=[2])], {},
                     [2, 3, length], [2, 3, length // 2])
        new, counts = rewrite_for_edge(data)
        assert counts["MaxPool"] == 1 and "MaxPool" not in ops(new)
        x = np.random.default_rng(length).standard_normal((2, 3, length)).astype(np.float32)
        np.testing.assert_array_equal(run(data, x, "x")[0], run(new, x, "x")[0])


def test_softmax_rows_are_padded_to_a_multiple_of_four_with_exactly_zero_weight():
    data = graph([helper.make_node("Softmax", ["x"], ["y"], axis=-1)], {}, [1, 4, 13, 13], [1, 4, 13, 13])
    new, counts = rewrite_for_edge(data)
    assert counts["Softmax"] == 1 and "Pad" in ops(new)
    x = (8 * np.random.default_rng(1).standard_normal((1, 4, 13, 13))).astype(np.float32)
    a, b = run(data, x, "x")[0], run(new, x, "x")[0]
    assert b.shape == a.shape
    np.testing.assert_allclose(a, b, rtol=1e-6, atol=1e-7)
    # Rows already a multiple of 4 are left alone.
    data16 = graph([helper.make_node("Softmax", ["x"], ["y"], axis=-1)], {}, [1, 4, 13, 16], [1, 4, 13, 16])
    assert rewrite_for_edge(data16)[1]["Softmax"] == 0


def test_conv_relu_maxpool_with_its_padding_is_exact():
    rng = np.random.default_rng(2)
    w, bias = rng.standard_normal((5, 3, 3)).astype(np.float32), rng.standard_normal(5).astype(np.float32)
    nodes = [helper.make_node("Conv", ["x", "w", "b"], ["c"], pads=[1, 1], kernel_shape=[3]),
             helper.make_node("Relu", ["c"], ["r"]),
             helper.make_node("MaxPool", ["r"], ["y"], kernel_shape=[2], strides=[2])]
    data = graph(nodes, {"w": w, "b": bias}, [4, 3, 20], [4, 5, 10])
    new, counts = rewrite_for_edge(data)
    assert counts["Conv+Relu+MaxPool"] == 1 and "MaxPool" not in ops(new)
    x = rng.standard_normal((4, 3, 20)).astype(np.float32)
    np.testing.assert_allclose(run(data, x, "x")[0], run(new, x, "x")[0], rtol=0, atol=1e-6)


def test_the_folded_tctst_keeps_the_outputs_and_embeds_only_the_sensor_channels():
    import torch

    from exo_train.export import FoldedTCTST, deployable
    from exo_train.models import TCTST, preset

    torch.manual_seed(0)
    for terrain in (False, True):
        model = TCTST(preset("tiny", n_channels=10, window=40, terrain_head=terrain)).eval()
        model.norm.set(np.linspace(-1, 1, 10), np.linspace(0.5, 2, 10))
        folded = deployable(model)
        assert isinstance(folded, FoldedTCTST)
        x = torch.randn(4, 10, 40) * 3
        calls = []
        hook = model.backbone.embed.register_forward_hook(lambda m, i, o: calls.append(i[0].shape[0]))
        with torch.no_grad():
            ref, new = model(x), folded(x)
        hook.remove()
        # The model embeds the C = 10 sensor tokens of every window and the 3 G tokens once per
        # batch; the folded module only the sensor tokens (the G tokens' embedding is a constant).
        assert calls == [4 * 10, 3, 4 * 10]
        for a, b in zip(ref if terrain else (ref,), new if terrain else (new,)):
            torch.testing.assert_close(a, b, rtol=0, atol=1e-6)
    # Nothing to fold without the G channels: the model itself is traced.
    plain = TCTST(preset("tiny", n_channels=10, window=40, phase_channels=False))
    assert deployable(plain) is plain
