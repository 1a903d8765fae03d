"""Graph rewrites that keep the outputs equal and make the exported model faster in tract
(the edge's engine), measured with tract's profiler on the `edge` preset (1×10×100):

* `Conv` (1-D, stride 1, left padding ≥ 1) → `Relu` → `MaxPool` (kernel 2, stride 2) on an even
  length → two stride-2 convolutions (the pool's even and odd positions: the same weights with
  the left padding reduced by one for the odd ones), their `Max`, then `Relu`
  (max(relu(a), relu(b)) = relu(max(a, b))). This removes the pool and its strided copies:
  the two convolutions do the original's multiply-adds. `edge` preset: 1107 → 954 µs per
  inference in tract's profiler, together with the next rewrite.
* any other `MaxPool` (kernel 2, stride 2, no padding) on [N, C, L] → `Max` of the two strided
  slices `x[..., 0::2]` and `x[..., 1::2]` (tract's generic pooling kernel spent ~85 µs per
  pool on this shape, the slices and the maximum ~55 µs).
* `Softmax` over a last axis whose length is not a multiple of 4 (the attention's 13 tokens)
  → `Pad` the rows to a multiple of 4 with a logit of −10⁹ (weight exactly 0 in f32), softmax,
  `Slice` the padding off: tract takes its per-row fast path only for such row lengths;
  ~43 → ~22 µs per attention softmax on [1, 4, 13, 13].

Not used: a `Reshape` to [N, C, L/2, 2] with a `ReduceMax` over the pairs (5 ms in tract
0.23), and `Softmax` as max/exp/sum/div (no faster than tract's own).

Every rewrite is exact up to float rounding; the export's parity check (onnxruntime and tract
against torch to 1e-4) runs on the rewritten file. `python -m exo_train.onnx_rewrite IN OUT`
rewrites an existing file (a file rewritten before keeps its rewrites).
"""
from __future__ import annotations

import sys

import numpy as np


def _shape_of(m, name: str):
    for vi in list(m.graph.value_info) + list(m.graph.input) + list(m.graph.output):
        if vi.name == name:
            dims = [d.dim_value if d.HasField("dim_value") else None for d in vi.type.tensor_type.shape.dim]
            return dims
    return None


def rewrite_for_edge(data: bytes) -> tuple[bytes, dict]:
    """Returns the rewritten ONNX bytes and a count of the rewrites per kind."""
    import onnx
    from onnx import helper, numpy_helper, shape_inference

    m = onnx.load_from_string(data)
    m = shape_inference.infer_shapes(m)
    g = m.graph
    new_nodes, inits = [], []
    counts = {"MaxPool": 0, "Softmax": 0}
    uid = [0]
    # Names already in the graph (a file rewritten before keeps its rewrites' names).
    taken = {i.name for i in g.initializer} | {o for n in g.node for o in n.output} | {i.name for i in g.input}

    def name(base: str) -> str:
        while True:
            uid[0] += 1
            n = f"edge_rw_{base}_{uid[0]}"
            if n not in taken:
                taken.add(n)
                return n

    def const(vals, dtype=np.int64) -> str:
        n = name("c")
        inits.append(numpy_helper.from_array(np.asarray(vals, dtype=dtype), n))
        return n

    # Conv (1-D, stride 1) → Relu → MaxPool (2, 2): the pool's two phases computed directly
    # by two stride-2 convolutions, max(relu(a), relu(b)) = relu(max(a, b)).
    producer = {o: n for n in g.node for o in n.output}
    uses: dict[str, int] = {}
    for n in g.node:
        for i in n.input:
            uses[i] = uses.get(i, 0) + 1
    for o in g.output:
        uses[o.name] = uses.get(o.name, 0) + 1
    fused: dict[str, tuple] = {}  # MaxPool output → (conv, relu, left pad)
    for node in g.node:
        if node.op_type != "MaxPool" or len(node.output) != 1:
            continue
        attrs = {a.name: helper.get_attribute_value(a) for a in node.attribute}
        relu = producer.get(node.input[0])
        conv = producer.get(relu.input[0]) if relu is not None and relu.op_type == "Relu" else None
        if conv is None or conv.op_type != "Conv" or uses.get(relu.output[0]) != 1 or uses.get(conv.output[0]) != 1:
            continue
        ca = {a.name: helper.get_attribute_value(a) for a in conv.attribute}
        shape = _shape_of(m, conv.output[0])
        pads = list(ca.get("pads", [0, 0]))
        ks = list(ca.get("kernel_shape", []))
        ok = (shape is not None and len(shape) == 3 and all(d is not None for d in shape) and shape[2] % 2 == 0
              and list(attrs.get("kernel_shape", [])) == [2] and list(attrs.get("strides", [1])) == [2]
              and not any(attrs.get("pads", [0, 0])) and attrs.get("ceil_mode", 0) == 0
              and list(ca.get("strides", [1])) == [1] and list(ca.get("dilations", [1])) == [1]
              and ca.get("group", 1) == 1 and ca.get("auto_pad", b"NOTSET") in (b"NOTSET", "NOTSET")
              and len(ks) == 1 and len(pads) == 2 and pads[0] >= 1)
        if ok:
            # Output lengths of the two stride-2 convolutions: both must be L/2.
            l_in = shape[2] + ks[0] - 1 - pads[0] - pads[1]
            even = (l_in + pads[0] + pads[1] - ks[0]) // 2 + 1
            odd = (l_in + pads[0] - 1 + pads[1] - ks[0]) // 2 + 1
            if even == odd == shape[2] // 2:
                fused[node.output[0]] = (conv, relu, pads, ca)
    dropped = {n.output[0] for c, r, _, _ in fused.values() for n in (c, r)}
    counts["Conv+Relu+MaxPool"] = 0

    for node in g.node:
        if node.output and node.output[0] in dropped:
            continue
        attrs = {a.name: helper.get_attribute_value(a) for a in node.attribute}
        if node.op_type == "MaxPool" and node.output[0] in fused:
            conv, relu, pads, ca = fused[node.output[0]]
            keep = {k: v for k, v in ca.items() if k not in ("pads", "strides")}
            ev, od, mx = name("conv_even"), name("conv_odd"), name("max")
            new_nodes.append(helper.make_node("Conv", list(conv.input), [ev], pads=pads, strides=[2], **keep))
            new_nodes.append(helper.make_node("Conv", list(conv.input), [od], pads=[pads[0] - 1, pads[1]],
                                              strides=[2], **keep))
            new_nodes.append(helper.make_node("Max", [ev, od], [mx]))
            new_nodes.append(helper.make_node("Relu", [mx], [node.output[0]]))
            counts["Conv+Relu+MaxPool"] += 1
            continue
        if node.op_type == "MaxPool" and len(node.output) == 1:
            shape = _shape_of(m, node.input[0])
            ks, st = list(attrs.get("kernel_shape", [])), list(attrs.get("strides", [1]))
            pads = list(attrs.get("pads", [0, 0]))
            ok = (shape is not None and len(shape) == 3 and all(d is not None for d in shape)
                  and ks == [2] and st == [2] and not any(pads) and attrs.get("ceil_mode", 0) == 0
                  and attrs.get("dilations", [1]) == [1] and shape[2] >= 2)
            if ok:
                n_, c_, l_ = shape
                src = node.input[0]
                if l_ % 2:
                    sl = name("slice")
                    new_nodes.append(helper.make_node("Slice", [src, const([0]), const([l_ - 1]), const([2])], [sl]))
                    src = sl
                # max(x[..., 0::2], x[..., 1::2]): two strided slices and an elementwise Max.
                ev, od = name("even"), name("odd")
                half = (l_ // 2) * 2
                new_nodes.append(helper.make_node("Slice", [src, const([0]), const([half]), const([2]), const([2])], [ev]))
                new_nodes.append(helper.make_node("Slice", [src, const([1]), const([half]), const([2]), const([2])], [od]))
                new_nodes.append(helper.make_node("Max", [ev, od], [node.output[0]]))
                counts["MaxPool"] += 1
                continue
        if node.op_type == "Softmax" and len(node.output) == 1:
            shape = _shape_of(m, node.input[0])
            rank = len(shape) if shape else 0
            axis = attrs.get("axis", -1)
            axis = axis + rank if axis < 0 else axis
            rows = int(np.prod(shape[:-1])) if shape and all(d is not None for d in shape) else 0
            if rank >= 2 and axis == rank - 1 and rows > 1 and shape[-1] % 4:
                # Rows padded to a multiple of 4 with a large negative logit (its weight is
                # exactly 0 in f32), the padding sliced off after.
                n_ = shape[-1]
                pad_to = -(-n_ // 4) * 4
                pads = [0] * rank + [0] * (rank - 1) + [pad_to - n_]
                padded, soft = name("pad"), name("softmax")
                new_nodes.append(helper.make_node(
                    "Pad", [node.input[0], const(pads), const(np.float32(-1e9), dtype=np.float32)], [padded],
                    mode="constant"))
                new_nodes.append(helper.make_node("Softmax", [padded], [soft], axis=-1))
                new_nodes.append(helper.make_node(
                    "Slice", [soft, const([0]), const([n_]), const([rank - 1])], [node.output[0]]))
                counts["Softmax"] += 1
                continue
        new_nodes.append(node)
    del g.node[:]
    g.node.extend(new_nodes)
    g.initializer.extend(inits)
    del g.value_info[:]
    onnx.checker.check_model(m)
    return m.SerializeToString(), counts


def main(argv=None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    if len(argv) != 2:
        print("usage: python -m exo_train.onnx_rewrite IN.onnx OUT.onnx", file=sys.stderr)
        return 2
    data, counts = rewrite_for_edge(open(argv[0], "rb").read())
    open(argv[1], "wb").write(data)
    print(f"{argv[1]}: rewrote {counts}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
