"""Benchmark: the edge's full tick with tract (`exo-edge bench`) against onnxruntime's
per-inference time on the same ONNX file, one core, several runs, medians.

    .venv/bin/python edge/bench/tick_vs_onnxruntime.py MODEL [MODEL ...] [--runs 5] [--iters 2000]
        [--exo-edge target/debug/exo-edge] [--out out/bench/edge.json] [--full-graph-too]
        [--tract-matmul-too] [--peak-as-exported-too]

MODEL: an ONNX file or a folder with model.onnx (+ manifest.json). Both engines are pinned to
one core (`taskset -c 0` when available; onnxruntime with one intra-op thread). Results per
run are written to --out (resumable: finished runs are kept and skipped) and a Markdown table
is printed.
"""
from __future__ import annotations

import argparse
import json
import os
import shutil
import statistics
import subprocess
import sys
import time
from pathlib import Path

import numpy as np


def onnx_path(m: Path) -> Path:
    return m / "model.onnx" if m.is_dir() else m


def ort_times(path: Path, iters: int, warmup: int) -> dict:
    import onnxruntime as ort

    so = ort.SessionOptions()
    so.intra_op_num_threads = 1
    so.inter_op_num_threads = 1
    so.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
    s = ort.InferenceSession(str(path), so, providers=["CPUExecutionProvider"])
    inp = s.get_inputs()[0]
    shape = [d if isinstance(d, int) else 1 for d in inp.shape]
    rng = np.random.default_rng(0)
    x = (0.3 * rng.standard_normal(shape)).astype(np.float32)
    for _ in range(warmup):
        s.run(None, {inp.name: x})
    ts = []
    for _ in range(iters):
        t0 = time.perf_counter()
        s.run(None, {inp.name: x})
        ts.append((time.perf_counter() - t0) * 1e6)
    ts.sort()
    return {"p50_us": ts[len(ts) // 2], "p99_us": ts[int(0.99 * (len(ts) - 1))], "max_us": ts[-1],
            "engine": f"onnxruntime {ort.__version__}", "input": shape}


def tract_times(exe: str, model: Path, iters: int, warmup: int, flags: tuple = ()) -> dict:
    cmd = [exe, "bench", "--model", str(model), "--iters", str(iters), "--warmup", str(warmup), "--json",
           *flags]
    if shutil.which("taskset"):
        cmd = ["taskset", "-c", "0"] + cmd
    out = subprocess.run(cmd, check=True, capture_output=True, text=True).stdout
    return json.loads(out.strip().splitlines()[-1])


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("models", nargs="+", type=Path)
    p.add_argument("--runs", type=int, default=5)
    p.add_argument("--iters", type=int, default=2000)
    p.add_argument("--warmup", type=int, default=200)
    p.add_argument("--exo-edge", default="target/debug/exo-edge")
    p.add_argument("--out", type=Path, default=Path("out/bench/edge.json"))
    p.add_argument("--full-graph-too", action="store_true",
                   help="also time tract running the whole graph every tick (no streaming embedding)")
    p.add_argument("--tract-matmul-too", action="store_true",
                   help="also time the tick with tract's own matrix kernels for the linear layers "
                        "(`exo-edge bench --linear-kernels tract`) instead of the edge's packed tiles")
    p.add_argument("--peak-as-exported-too", action="store_true",
                   help="also time the tick with a peak-channel model's sliding maximum as exported "
                        "(`exo-edge bench --peak-as-exported`) instead of the edge's one op")
    a = p.parse_args(argv)
    if shutil.which("taskset"):
        os.sched_setaffinity(0, {0})
    a.out.parent.mkdir(parents=True, exist_ok=True)
    res = json.loads(a.out.read_text()) if a.out.exists() else {}
    rows = []
    for m in a.models:
        key = str(m)
        r = res.setdefault(key, {"tract": [], "onnxruntime": []})
        # Variants beside the agent's own tick: list name, exo-edge flags.
        variants = [("tract", ())]
        if a.full_graph_too:
            variants.append(("tract_full", ("--full-graph",)))
        if a.tract_matmul_too:
            variants.append(("tract_own_matmul", ("--linear-kernels", "tract")))
        if a.peak_as_exported_too:
            variants.append(("tract_peak_as_exported", ("--peak-as-exported",)))
        for name, _ in variants:
            r.setdefault(name, [])
        todo = lambda: [v for v in variants if len(r[v[0]]) < a.runs] + (
            [("onnxruntime", None)] if len(r["onnxruntime"]) < a.runs else [])
        while todo():
            # Interleave the engines so that machine noise hits all alike.
            for name, flags in todo():
                if flags is None:
                    r[name].append(ort_times(onnx_path(m), a.iters, a.warmup))
                else:
                    r[name].append(tract_times(a.exo_edge, m, a.iters, a.warmup, flags))
            a.out.write_text(json.dumps(res, indent=2) + "\n")
            print(f"{m}: run {len(r['tract'])}/{a.runs}", file=sys.stderr)
        med = lambda eng, k: statistics.median(x[k] for x in r[eng][: a.runs])
        ratios = [t["p50_us"] / o["p50_us"] for t, o in zip(r["tract"][: a.runs], r["onnxruntime"][: a.runs])]
        best = min(x["p50_us"] for x in r["tract"][: a.runs]) / min(x["p50_us"] for x in r["onnxruntime"][: a.runs])
        full = ""
        if a.full_graph_too:
            full = f"{med('tract_full', 'p50_us'):.0f} / {med('tract_full', 'p99_us'):.0f}"
        own = ""
        if a.tract_matmul_too:
            own = f"{med('tract_own_matmul', 'p50_us'):.0f} / {med('tract_own_matmul', 'p99_us'):.0f}"
        peak = ""
        if a.peak_as_exported_too:
            peak = f"{med('tract_peak_as_exported', 'p50_us'):.0f} / {med('tract_peak_as_exported', 'p99_us'):.0f}"
        rows.append((m, r["tract"][0].get("input"), med("tract", "p50_us"), med("tract", "p99_us"),
                     med("tract", "max_us"), med("onnxruntime", "p50_us"), med("onnxruntime", "p99_us"),
                     statistics.median(ratios), r["tract"][0].get("engine"), r["onnxruntime"][0]["engine"],
                     r["tract"][0].get("streaming_embedding"), full, best, own, peak,
                     r["tract"][0].get("sliding_max_ops", 0)))
    print("| model | input | streaming embedding | sliding maxima as one op | tract tick p50 / p99 / max µs "
          "| tract full graph p50 / p99 µs | tract's own matmul p50 / p99 µs "
          "| peak channels as exported p50 / p99 µs | onnxruntime inference p50 / p99 µs "
          "| tract ÷ ort (median of per-run p50 ratios) | tract ÷ ort (fastest run's p50 each) |")
    print("|---|---|---|---|---|---|---|---|---|---|---|")
    for m, inp, tp50, tp99, tmax, op50, op99, ratio, te, oe, st, full, best, own, peak, smax in rows:
        print(f"| {m} | {inp} | {'yes' if st else 'no'} | {smax} | {tp50:.0f} / {tp99:.0f} / {tmax:.0f} "
              f"| {full or '–'} | {own or '–'} | {peak or '–'} | {op50:.0f} / {op99:.0f} | {ratio:.2f} | {best:.2f} |")
    print(f"\n{rows[0][8]}, {rows[0][9]}, linear layers {r['tract'][0].get('linear_kernels', '?')}; "
          f"{a.runs} runs × {a.iters} iterations, one core.")
    return 0


if __name__ == "__main__":
    sys.exit(main())
