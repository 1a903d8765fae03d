"""Scores exported models (model.onnx + manifest.json folders) on one stored session of a fleet
store against its retrospective labels, with onnxruntime: the same windows for every model, so
that a base and a personal model are compared on walking neither was trained on.

    python deploy/fleet/replay_eval.py STORE FLEET DEVICE SESSION MODEL_DIR [MODEL_DIR ...]

Prints one JSON object: {"samples": n, "models": {dir: metrics}} (exo_train's metric names).
"""
import glob
import json
import sys
from pathlib import Path

import numpy as np
import onnxruntime as ort
import polars as pl

from exo_train import data as D
from exo_train.metrics import summarise

STRIDE = 3  # every third sample: ~3000 windows per 2-minute walk per model


def main(store: str, fleet: str, device: str, session: str, *models: str) -> dict:
    man0 = json.loads((Path(models[0]) / "manifest.json").read_text())
    layout, rate = man0["layout"], float(man0["sample_rate_hz"])
    files = sorted(glob.glob(f"{store}/tables/samples_{layout}/fleet={fleet}/device={device}/*/session={session}/*.parquet"))
    if not files:
        raise SystemExit(f"no stored samples of {fleet}/{device} session {session} in {store}")
    df = pl.concat([pl.read_parquet(f) for f in files]).sort("t_s")
    # Samples the labeller left unlabelled (before the first and after the last stride) are
    # kept for the windows but not scored.
    df = df.with_columns(pl.col("terrain").fill_null("ST"), pl.col("transition").fill_null(False))
    tab = df.to_arrow()
    s = D.session_from_table(tab, layout, device, session, f"{device}/{session}")
    ds = D.Dataset(layout, rate, [s])
    out = {"samples": 0, "models": {}}
    for m in models:
        man = json.loads((Path(m) / "manifest.json").read_text())
        L = int(man["window"])
        w = D.windows(ds, L, stride=STRIDE)
        sess = ort.InferenceSession(str(Path(m) / "model.onnx"), providers=["CPUExecutionProvider"])
        sess_opts_name = sess.get_inputs()[0].name
        g = np.empty((len(w.ends), 3), np.float32)
        for i, e in enumerate(w.ends):
            x = w.x[:, e - L + 1:e + 1][None].astype(np.float32)
            g[i] = sess.run(None, {sess_opts_name: x})[0].reshape(-1)[:3]
        e = w.ends
        out["models"][m] = summarise(g, w.g[:, e].T, w.terrain[e], w.transition[e], w.walking[e])
        out["samples"] = int(len(e))
    return out


if __name__ == "__main__":
    if len(sys.argv) < 6:
        raise SystemExit(__doc__)
    print(json.dumps(main(*sys.argv[1:]), default=float))
