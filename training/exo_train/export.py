"""The ONNX export contract the edge loads.

`model.onnx`: input `imu` float32 [1, C, L_B] of raw SI samples in the layout's channel
order, oldest sample first (normalisation is baked into the graph); output `g` float32 [1, 3]
= (cos 2πφ, sin 2πφ, φ' in % of the gait cycle per sample); with the terrain head a second
output `terrain` float32 [1, 6] of probabilities in `models.TERRAINS` order. Opset 18, one
self-contained file, no model-local functions.

`manifest.json`: the schemas crate's `ModelManifest` (unsigned: the cloud signs it).
`parity.json`: two input windows and torch's outputs for them.

The export verifies the file: onnxruntime and tract outputs must equal torch's to 1e-4 on
real windows, or the export fails.
"""
from __future__ import annotations

import datetime as _dt
import hashlib
import tempfile
import json
import shutil
from pathlib import Path

import numpy as np
import torch
from torch import nn

from .models import TCTST, TERRAINS, Ensemble
from .train import load_checkpoint, model_from_checkpoint

OPSET = 18
TOL = 1e-4


class ExportError(RuntimeError):
    """The exported graph does not satisfy the contract."""


class Exported(nn.Module):
    """The deployed graph: raw [1, C, L] → g [1, 3] (, terrain probabilities [1, 6])."""

    def __init__(self, model: nn.Module):
        super().__init__()
        self.model = model

    def forward(self, imu):
        out = self.model(imu)
        if isinstance(out, tuple):
            return out[0], torch.softmax(out[1], dim=1)
        return out


class FoldedTCTST(nn.Module):
    """TCTST for deployment, outputs unchanged: outside pre-training the G tokens are zeros,
    so their channel-wise embedding is the same on every window; it is computed once here and
    the deployed graph embeds only the C sensor channels (3 of the 13 tokens' convolutions
    and linear maps of the `hipexo10` layout are gone from every tick)."""

    def __init__(self, model: nn.Module):
        super().__init__()
        self.model = model
        bb = model.backbone
        with torch.no_grad():
            self.register_buffer("g_emb", bb.zero_g_tokens().clone())

    def forward(self, x):  # [B, C, L] -> as TCTST.forward in eval mode
        m, bb = self.model, self.model.backbone
        e = bb.sensor_tokens(x)
        e = torch.cat([e, self.g_emb.expand(e.shape[0], -1, -1)], dim=1) + bb.pos
        h = bb.encoder(e).mean(dim=1)
        g = m.head(h)
        return g if m.terrain is None else (g, m.terrain(h))


def deployable(model: nn.Module) -> nn.Module:
    """The module the export traces: `FoldedTCTST` where it applies, else the model itself."""
    model = model.eval()
    if isinstance(model, Ensemble):
        return Ensemble([deployable(m) for m in model.members], model.windows).eval()
    if isinstance(model, TCTST) and model.cfg.phase_channels:
        return FoldedTCTST(model).eval()
    return model


def onnx_bytes(model: nn.Module, n_channels: int, window: int) -> bytes:
    torch.backends.mha.set_fastpath_enabled(False)  # fused MHA ops do not export
    wrapped = Exported(deployable(model)).eval()
    has_terrain = getattr(model, "terrain", None) is not None
    names = ["g", "terrain"] if has_terrain else ["g"]
    x = torch.zeros(1, n_channels, window)
    with tempfile.TemporaryDirectory() as d:
        p = Path(d) / "model.onnx"
        torch.onnx.export(wrapped, (x,), str(p), input_names=["imu"], output_names=names,
                          opset_version=OPSET, dynamo=True, external_data=False, verbose=False)
        data = p.read_bytes()
        if (Path(d) / "model.onnx.data").exists():
            raise ExportError("the exporter wrote external data; expected one self-contained file")
    if not data:
        raise ExportError("the exporter produced no bytes")
    return data


def check_graph(data: bytes, n_channels: int, window: int, has_terrain: bool):
    import onnx

    m = onnx.load_from_string(data)
    onnx.checker.check_model(m)
    if m.functions:
        raise ExportError(f"model-local functions {[f.name for f in m.functions]} (tract cannot expand them)")
    opset = max(o.version for o in m.opset_import if o.domain in ("", "ai.onnx"))
    if opset != OPSET:
        raise ExportError(f"opset {opset}, expected {OPSET}")
    ins = [(i.name, [d.dim_value for d in i.type.tensor_type.shape.dim]) for i in m.graph.input]
    if ins != [("imu", [1, n_channels, window])]:
        raise ExportError(f"inputs {ins}, expected imu [1, {n_channels}, {window}]")
    outs = [(o.name, [d.dim_value for d in o.type.tensor_type.shape.dim]) for o in m.graph.output]
    want = [("g", [1, 3])] + ([("terrain", [1, len(TERRAINS)])] if has_terrain else [])
    if outs != want:
        raise ExportError(f"outputs {outs}, expected {want}")
    return sorted({n.op_type for n in m.graph.node})


def run_onnxruntime(path: Path, xs: np.ndarray) -> list[np.ndarray]:
    import onnxruntime as ort

    so = ort.SessionOptions()
    so.intra_op_num_threads = 1
    s = ort.InferenceSession(str(path), so, providers=["CPUExecutionProvider"])
    outs = [s.run(None, {"imu": x[None]}) for x in xs]
    return [np.concatenate([o[k] for o in outs]) for k in range(len(outs[0]))]


def run_tract(path: Path, xs: np.ndarray) -> list[np.ndarray]:
    import tract

    m = tract.onnx().load(str(path))
    m.set_input_fact(0, f"1,{xs.shape[1]},{xs.shape[2]},f32")
    r = m.into_model().into_runnable()
    state = r.spawn_state()
    outs = [[t.to_numpy() for t in state.run([x[None].astype(np.float32)])] for x in xs]
    return [np.concatenate([o[k] for o in outs]) for k in range(len(outs[0]))]


def torch_outputs(model: nn.Module, xs: np.ndarray) -> list[np.ndarray]:
    with torch.no_grad():
        out = Exported(model).eval()(torch.from_numpy(xs))
    out = out if isinstance(out, tuple) else (out,)
    return [o.numpy() for o in out]


def verify(path: Path, model: nn.Module, xs: np.ndarray) -> dict:
    """Outputs of onnxruntime and tract against torch on `xs` [N, C, L]; raises when any
    differs by more than TOL."""
    ref = torch_outputs(model, xs)
    report = {}
    for name, fn in (("onnxruntime", run_onnxruntime), ("tract", run_tract)):
        got = fn(path, xs)
        if len(got) != len(ref):
            raise ExportError(f"{name}: {len(got)} outputs, torch gives {len(ref)}")
        err = max(float(np.max(np.abs(g - r))) for g, r in zip(got, ref))
        report[f"{name}_max_abs_err"] = err
        if not err <= TOL:
            raise ExportError(f"{name} differs from torch by {err:.2e} > {TOL:.0e}")
    report["windows"] = int(len(xs))
    return report


def architecture(mc: dict) -> str:
    """The manifest's architecture string of a model configuration; an ensemble lists its members
    with their look-backs: `ensemble[tctst-tcn-e96h4n4@200+tcn-tcn-e96h4n4@100]`."""
    if mc.get("arch") == "ensemble":
        return "ensemble[" + "+".join(f"{architecture(m)}@{m['window']}" for m in mc["members"]) + "]"
    peaks = mc.get("peak_channels") or []
    return (f"{mc['arch']}-{mc['embedding']}-e{mc['emb_dim']}h{mc['n_heads']}n{mc['n_layers']}"
            + ("-terrain" if mc.get("terrain_head") else "")
            + (f"-peak{mc.get('peak_window', 100)}c" + ".".join(map(str, peaks)) if peaks else ""))


def manifest(ck: dict, sha: str, metrics: dict, training_data: dict, model_id: str, version: int,
             parent_version: int | None = None) -> dict:
    """The `ModelManifest` JSON (kind/v envelope) of the schemas crate, unsigned."""
    mc = ck["model_config"]
    c, L = mc["n_channels"], mc["window"]
    outputs = [{"name": "g", "shape": [1, 3], "dtype": "float32"}]
    if mc.get("terrain_head"):
        outputs.append({"name": "terrain", "shape": [1, len(TERRAINS)], "dtype": "float32"})
    return {
        "kind": "ModelManifest", "v": 1,
        "id": model_id, "version": int(version), "parent_version": parent_version,
        "architecture": architecture(mc),
        "layout": ck["layout"], "sample_rate_hz": float(ck["rate_hz"]), "window": int(L),
        "inputs": [{"name": "imu", "shape": [1, c, L], "dtype": "float32"}],
        "outputs": outputs,
        "phase_rate_unit": "pct_per_sample",
        "terrain_classes": TERRAINS if mc.get("terrain_head") else [],
        "normalisation": {"mode": "baked", "fitted_on": list(ck["norm"]["fitted_on"]),
                          "mean": [float(v) for v in ck["norm"]["mean"]],
                          "std": [float(v) for v in ck["norm"]["std"]]},
        "onnx_sha256": sha,
        "training_data": training_data,
        "metrics": {k: float(v) for k, v in metrics.items() if isinstance(v, (int, float)) and np.isfinite(v)},
        "created_at": _dt.datetime.now(_dt.timezone.utc).replace(microsecond=0).isoformat().replace("+00:00", "Z"),
        "key_id": "",
        "signature": None,
    }


def sample_windows(ck: dict, data_dirs, n: int = 16, seed: int = 0) -> np.ndarray:
    """Real windows for the parity check: from the run's data when available, else synthetic
    samples around the training statistics."""
    from . import data as D

    L, c = ck["model_config"]["window"], ck["model_config"]["n_channels"]
    if data_dirs:
        try:
            ds = D.load(data_dirs)
            w = D.windows(ds, L, stride=max(1, L // 2))
            ends = np.random.default_rng(seed).choice(w.ends, size=min(n, len(w.ends)), replace=False)
            return np.stack([w.x[:, e - L + 1:e + 1] for e in ends]).astype(np.float32)
        except (D.DataError, FileNotFoundError, ValueError):
            pass
    rng = np.random.default_rng(seed)
    mean, std = np.array(ck["norm"]["mean"]), np.array(ck["norm"]["std"])
    return (mean[None, :, None] + std[None, :, None] * rng.standard_normal((n, c, L))).astype(np.float32)


def export_checkpoint(ck: dict, out: Path, data_dirs=None, model_id: str = "base", version: int = 1,
                      parent_version: int | None = None, metrics: dict | None = None,
                      training_data: dict | None = None) -> dict:
    """Exports a checkpoint to `out/model.onnx` + `out/manifest.json`, verified; returns the
    manifest."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    model = model_from_checkpoint(ck)
    mc = ck["model_config"]
    data = onnx_bytes(model, mc["n_channels"], mc["window"])
    # Output-preserving rewrites for the edge's engine (see onnx_rewrite); the parity check
    # below runs on the rewritten file.
    from .onnx_rewrite import rewrite_for_edge

    data, rewrites = rewrite_for_edge(data)
    ops = check_graph(data, mc["n_channels"], mc["window"], bool(mc.get("terrain_head")))
    p = out / "model.onnx"
    p.write_bytes(data)
    xs = sample_windows(ck, data_dirs)
    parity = verify(p, model, xs)
    sha = hashlib.sha256(data).hexdigest()
    td = dict(training_data or {})
    td.setdefault("layout", ck["layout"])
    td.setdefault("subjects", list(ck["norm"]["fitted_on"]))
    td["export_parity"] = parity
    td["onnx_ops"] = ops
    td["edge_rewrites"] = rewrites
    man = manifest(ck, sha, metrics or {}, td, model_id, version, parent_version)
    (out / "manifest.json").write_text(json.dumps(man, indent=2) + "\n")
    # Two windows with torch's outputs, so that any runtime (the edge's tract) can check itself.
    ref = torch_outputs(model, xs[:2])
    (out / "parity.json").write_text(json.dumps({
        "inputs": [x.reshape(-1).tolist() for x in xs[:2]], "shape": list(xs.shape[1:]),
        "outputs": [[o[i].tolist() for o in ref] for i in range(min(2, len(xs)))], "tolerance": TOL,
    }) + "\n")
    return man


def export_model_dir(model: Path, out: Path) -> dict:
    """Exports an exported model folder again from its `checkpoint.pt` (after an update of the
    export or its edge rewrites), keeping its manifest's id, version, parent, metrics and
    training record; `out` may be the folder itself. Returns the new manifest."""
    model, out = Path(model), Path(out)
    ckp = model / "checkpoint.pt"
    if not ckp.exists():
        raise ExportError(f"{model} has no checkpoint.pt to export from")
    old = json.loads((model / "manifest.json").read_text())
    ck = load_checkpoint(ckp)
    td = {k: v for k, v in old.get("training_data", {}).items()
          if k not in ("export_parity", "onnx_ops", "edge_rewrites")}
    data = [d for d in td.get("datasets", []) if Path(d).exists()] or None
    man = export_checkpoint(ck, out, data, old["id"], old["version"], old.get("parent_version"),
                            metrics=old.get("metrics", {}), training_data=td)
    if out.resolve() != model.resolve():
        shutil.copyfile(ckp, out / "checkpoint.pt")
    return man


def export_run(run: Path, out: Path, model_id: str | None = None, version: int = 1) -> dict:
    run = Path(run)
    ck = load_checkpoint(run / "ckpt" / "best.pt")
    if ck.get("mode") != "fit":
        raise ExportError(f"{run} is a {ck.get('mode')} run; export a fitted (supervised) run")
    cfg = json.loads((run / "config.json").read_text())
    mp = run / "metrics.json"
    metrics = {}
    if mp.exists():
        mj = json.loads(mp.read_text())
        for split in ("val", "test"):
            for k in ("phase_rmse_pct", "rate_mae_pct", "stable_phase_rmse_pct", "transition_phase_rmse_pct",
                      "terrain_accuracy"):
                if k in mj.get(split, {}):
                    metrics[f"{split}_{k}"] = mj[split][k]
    td = {"datasets": cfg["run"]["data"], "splits": cfg["splits"], "budget": cfg["run"]["budget"],
          "seed": cfg["run"]["seed"]}
    return export_checkpoint(ck, out, cfg["run"]["data"], model_id or f"base-{ck['layout']}", version,
                             metrics=metrics, training_data=td)


def member_checkpoint(src: Path) -> tuple[dict, dict]:
    """A checkpoint from a fit run folder (`ckpt/best.pt`), an exported model folder
    (`checkpoint.pt`) or a checkpoint file; returns (checkpoint, its training record)."""
    src = Path(src)
    if src.is_file():
        return load_checkpoint(src), {"source": str(src)}
    if (src / "ckpt" / "best.pt").exists():
        ck = load_checkpoint(src / "ckpt" / "best.pt")
        cfg = json.loads((src / "config.json").read_text()) if (src / "config.json").exists() else {}
        return ck, {"source": str(src), "datasets": cfg.get("run", {}).get("data", []),
                    "splits": cfg.get("splits"), "seed": cfg.get("run", {}).get("seed")}
    if (src / "checkpoint.pt").exists():
        man = json.loads((src / "manifest.json").read_text()) if (src / "manifest.json").exists() else {}
        return load_checkpoint(src / "checkpoint.pt"), {"source": str(src), "id": man.get("id"),
                                                        "version": man.get("version")}
    raise ExportError(f"{src}: neither a fit run (ckpt/best.pt), an exported model folder (checkpoint.pt) "
                      "nor a checkpoint file")


def export_ensemble(sources: list[Path], out: Path, data_dirs=None, model_id: str | None = None,
                    version: int = 1) -> dict:
    """Combines fitted models into one ensemble model folder: `model.onnx` (one graph, G = the
    members' mean), `manifest.json`, `parity.json` and `checkpoint.pt` (the ensemble's torch
    weights, what the cloud's per-wearer fine-tuning starts from). Returns the manifest."""
    from .train import EnsembleError, ensemble_checkpoint

    got = [member_checkpoint(Path(s)) for s in sources]
    try:
        ck = ensemble_checkpoint([c for c, _ in got], [str(s) for s in sources])
    except EnsembleError as e:
        raise ExportError(str(e)) from e
    data = list(data_dirs or [])
    if not data:
        data = [d for _, rec in got for d in rec.get("datasets", []) or [] if Path(d).exists()][:1]
    td = {"members": [rec for _, rec in got], "datasets": data}
    man = export_checkpoint(ck, out, data or None, model_id or f"ensemble-{ck['layout']}", version,
                            training_data=td)
    torch.save(ck, Path(out) / "checkpoint.pt")
    return man
