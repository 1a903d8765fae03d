"""Fine-tuning variants on the wearers of a fleet store (e.g. `out/demo/store` after `make demo`):
each wearer's first stored session with its retrospective labels, held-out = its last 25 %.

    .venv/bin/python training/bench/finetune_variants.py out/demo/store exo-01,exo-02,exo-03,exo-04 \
        --base edge/models/base-hipexo10/checkpoint.pt --seconds 25

Prints base → fine-tuned held-out phase RMSE per wearer and variant (the policy's own figures).
"""
import argparse
import glob
import json
import sys
import time
from pathlib import Path

import polars as pl
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from exo_train.api import fine_tune  # noqa: E402

VARIANTS = {
    "no guard (lr 2e-4)": {"lr": 2e-4, "l2sp": 0.0, "select": False},
    "select + L2-SP, lr 1e-4": {"lr": 1e-4},
    "select, lr 1e-4": {"lr": 1e-4, "l2sp": 0.0},
    "select + L2-SP, lr 5e-5 (default)": {"lr": 5e-5},
}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("store")
    p.add_argument("devices")
    p.add_argument("--base", default="edge/models/base-hipexo10/checkpoint.pt")
    p.add_argument("--seconds", type=float, default=25.0)
    p.add_argument("--fleet", default="demo")
    a = p.parse_args()
    ck = torch.load(a.base, map_location="cpu", weights_only=False)
    rows = []
    for dev in a.devices.split(","):
        files = sorted(glob.glob(f"{a.store}/tables/samples_{ck['layout']}/fleet={a.fleet}/device={dev}/*/*/*.parquet"))
        sessions = sorted({f.split("session=")[1].split("/")[0] for f in files})
        first = [f for f in files if f"session={sessions[0]}/" in f]
        df = pl.concat([pl.read_parquet(f) for f in first]).filter(
            pl.col("phase").is_not_null() & pl.col("phase_rate").is_not_null() & pl.col("terrain").is_not_null())
        tab = df.with_columns(pl.lit(sessions[0]).alias("session")).to_arrow()
        for name, kw in VARIANTS.items():
            t0 = time.time()
            r = fine_tune(ck, tab, ck["layout"], float(ck["rate_hz"]), seconds=a.seconds, **kw)
            b, f = r["before"]["phase_rmse_pct"], r["after"]["phase_rmse_pct"]
            rows.append({"device": dev, "variant": name, "before": b, "after": f, "gain_pct": 100 * (b - f) / b,
                         "steps": r["steps"], "selected": r.get("selected"), "seconds": time.time() - t0})
            print(json.dumps(rows[-1]), flush=True)
    for name in VARIANTS:
        g = [r["gain_pct"] for r in rows if r["variant"] == name]
        print(f"{name}: mean gain {sum(g) / len(g):+.1f} %, worst {min(g):+.1f} %")


if __name__ == "__main__":
    main()
