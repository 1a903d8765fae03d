"""Graph rewrites that keep the outputs equal and make the exported model faster in tract
(the edge's engine), measured with tract's profiler on the `edge` preset (1×10×100):

* `MaxPool` (kernel 2, stride 2, no padding) on [N, C, L] → `Max` of the two strided slices
  `x[..., 0::2]` and `x[..., 1::2]`. tract's generic pooling kernel spent ~85 µs per pool on
  this shape, the two slices and the maximum ~55 µs. (A `Reshape` to [N, C, L/2, 2] with a
  `ReduceMax` over the pairs took 5 ms in tract 0.23, and rewriting `Softmax` as
  max/exp/sum/div was no faster than tract's own: neither is used.)

The rewrite is exact (a maximum of the same two values);
the export's parity check (onnxruntime and tract against torch to 1e-4) runs on the rewritten
file. `python -m exo_train.onnx_rewrite IN OUT` rewrites an existing file.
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
    counts = {"MaxPool": 0}
    uid = [0]

    def name(base: str) -> str:
        uid[0] += 1
        return f"edge_rw_{base}_{uid[0]}"

    def const(vals, dtype=np.int64) -> str:
        n = name("c")
        inits.append(numpy_helper.from_array(np.asarray(vals, dtype=dtype), n))
        return n

    for node in g.node:
        attrs = {a.name: helper.get_attribute_value(a) for a in node.attribute}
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
