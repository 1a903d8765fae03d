"""The benchmark's folders on disk: where a method's runs live and what its result files hold —
read by the benchmark (`benchmark.py`, which writes them) and by its report (`bench_report.py`),
so that neither imports the other for it."""
from __future__ import annotations

import json
from pathlib import Path

from .methods import METHODS


def pretrain_dir(root: Path, over: dict, window: int, k: int) -> Path:
    """The pre-training run of fold `k` shared by the methods with these overrides (one per
    embedding, model size and channel positional encoding)."""
    size = f"-{over['preset']}" if over.get("preset") else ""
    pos = "-vpos" if over.get("channel_pos", "scalar") != "scalar" else ""
    warp = f"-warp{round(100 * over['pretrain_warp'])}" if over.get("pretrain_warp") else ""
    peaks = (f"-peak{over.get('peak_window', 100)}" + "-".join(over["peak_features"])
             if over.get("pretrain_peaks") else "")
    return root / "runs" / f"pretrain-{over.get('embedding', 'tcn')}{size}{pos}{warp}{peaks}-w{window}" / f"fold{k}"


def run_cost(out: Path, m: str, w: int, k: int) -> dict | None:
    """Parameters, epochs and training (and pre-training) seconds of a learned method's fold,
    from its run folders; kept in the result file so the cost table outlives the runs."""
    try:
        mt = json.loads((Path(out) / "runs" / f"{m}-w{w}" / f"fold{k}" / "metrics.json").read_text())
    except (OSError, ValueError):
        return None
    cost = {"params": mt.get("params"), "epochs": mt.get("epochs"),
            "train_seconds": mt.get("train_seconds"), "train_cpu_seconds": mt.get("train_cpu_seconds")}
    if METHODS.get(m, ("", {}))[1].get("pretrain"):
        try:
            pre = json.loads((pretrain_dir(Path(out), METHODS[m][1], w, k) / "metrics.json").read_text())
            cost["pretrain_seconds"] = pre.get("train_seconds")
            cost["pretrain_cpu_seconds"] = pre.get("train_cpu_seconds")
        except (OSError, ValueError):
            pass
    return cost


def costs(out: Path) -> dict:
    """method → window → fold → cost, from the result files (a learned result without one gets
    it from its run folder when that is still on disk, written back into the file)."""
    res: dict = {}
    for p in sorted((Path(out) / "results").glob("*.json")):
        r = json.loads(p.read_text())
        if not r.get("cost") and METHODS.get(r["method"], ("",))[0] == "learned":
            if c := run_cost(out, r["method"], int(r["window"]), int(r["fold"])):
                r["cost"] = c
                p.write_text(json.dumps(r, default=float, indent=1))
        if r.get("cost"):
            res.setdefault(r["method"], {}).setdefault(str(r["window"]), {})[str(r["fold"])] = r["cost"]
    return res


def nested_choices(out: Path) -> dict:
    """method → window → fold → {choice, validation figures}, from the nested result files."""
    res: dict = {}
    for p in sorted((Path(out) / "results").glob("*.json")):
        r = json.loads(p.read_text())
        if "choice" in r:
            res.setdefault(r["method"], {}).setdefault(str(r["window"]), {})[str(r["fold"])] = {
                "choice": r["choice"], "validation_subjects": r.get("validation_subjects", []),
                "validation_phase_rmse_pct": r.get("validation_phase_rmse_pct", {}), "test": sorted(r["subjects"])}
    return res
