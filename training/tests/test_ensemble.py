"""Ensembles: fitted models of any architecture and look-back as one model (G = the members'
mean), as a checkpoint that evaluates and fine-tunes like any other and as one exported ONNX
graph the edge runs; members that do not combine are refused with the reason."""
import io
import json
import subprocess

import numpy as np
import pytest
import torch

from conftest import exo_edge
from exo_train.export import ExportError, export_ensemble
from exo_train.models import Ensemble
from exo_train.train import (EnsembleError, RunConfig, ensemble_checkpoint, load_checkpoint,
                             model_from_checkpoint, run)


@pytest.fixture(scope="module")
def members(sim_hipexo, tmp_path_factory):
    """A TCN at look-back 30 and a TCTST at look-back 50, two epochs each of the `ci` budget."""
    out = {}
    for name, arch, window in (("tcn", "tcn", 30), ("tctst", "tctst", 50)):
        d = tmp_path_factory.mktemp(name)
        run(RunConfig(data=[str(sim_hipexo)], out=str(d), budget="ci", arch=arch, window=window, epochs=2,
                      train_subjects=["SIM001", "SIM002", "SIM003"], val_subjects=["SIM004"],
                      test_subjects=["SIM005"], progress=False, log_epochs=False))
        out[name] = d
    return out


def _x(n: int, window: int, seed: int = 0) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    return torch.randn(n, 10, window, generator=g)


def test_the_ensemble_is_the_mean_of_its_members_on_their_own_look_backs(members):
    cks = [load_checkpoint(members[k] / "ckpt" / "best.pt") for k in ("tcn", "tctst")]
    ck = ensemble_checkpoint(cks, ["tcn", "tctst"])
    assert ck["window"] == ck["model_config"]["window"] == 50
    assert [m["window"] for m in ck["model_config"]["members"]] == [30, 50]
    model = model_from_checkpoint(ck)
    assert isinstance(model, Ensemble) and model.windows == [30, 50]
    a, b = (model_from_checkpoint(c) for c in cks)
    x = _x(4, 50)
    with torch.no_grad():
        want = (a(x[:, :, -30:]) + b(x)) / 2
        got = model(x)
    assert got.shape == (4, 3)
    assert torch.allclose(got, want, atol=1e-6)
    # The checkpoint survives a save and a load (what the cloud stores and fine-tunes from).
    buf = io.BytesIO()
    torch.save(ck, buf)
    again = model_from_checkpoint(torch.load(io.BytesIO(buf.getvalue()), weights_only=False))
    with torch.no_grad():
        assert torch.equal(again(x), got)


def test_members_that_do_not_combine_are_refused_with_the_reason(members, tmp_path, capsys):
    ck = load_checkpoint(members["tcn"] / "ckpt" / "best.pt")
    with pytest.raises(EnsembleError, match="at least 2"):
        ensemble_checkpoint([ck])
    other = {**ck, "layout": "paper21"}
    with pytest.raises(EnsembleError, match="b: layout 'paper21'"):
        ensemble_checkpoint([ck, other], ["a", "b"])
    head = {**ck, "model_config": {**ck["model_config"], "terrain_head": True}}
    with pytest.raises(EnsembleError, match="terrain head"):
        ensemble_checkpoint([ck, head], ["a", "b"])
    pre = {**ck, "mode": "pretrain"}
    with pytest.raises(EnsembleError, match="pretrain checkpoint"):
        ensemble_checkpoint([ck, pre], ["a", "b"])
    nested = ensemble_checkpoint([ck, ck])
    with pytest.raises(EnsembleError, match="ensemble already"):
        ensemble_checkpoint([ck, nested], ["a", "b"])
    # From the command line: a usage error (exit code 2) that names the member, not a traceback.
    from exo_train.cli import main

    with pytest.raises(ExportError, match="neither a fit run"):
        export_ensemble([members["tcn"], tmp_path], tmp_path / "x")
    rc = main(["ensemble", "--members", str(members["tcn"]), str(tmp_path / "nothing-here"), "--out",
               str(tmp_path / "ens")])
    assert rc == 2
    assert "nothing-here: neither a fit run" in capsys.readouterr().err


def test_the_exported_ensemble_matches_torch_and_runs_on_the_edge(members, sim_hipexo, tmp_path):
    from exo_train.api import evaluate_exported

    out = tmp_path / "ens"
    man = export_ensemble([members["tcn"], members["tctst"]], out, [str(sim_hipexo)], "ens-test", 3)
    par = man["training_data"]["export_parity"]
    assert par["onnxruntime_max_abs_err"] <= 1e-4 and par["tract_max_abs_err"] <= 1e-4
    assert man["architecture"].startswith("ensemble[tcn-") and "@30+tctst-tcn-" in man["architecture"]
    assert man["window"] == 50 and man["inputs"][0]["shape"] == [1, 10, 50]
    assert [o["name"] for o in man["outputs"]] == ["g"] and man["version"] == 3
    assert [m["source"] for m in man["training_data"]["members"]] == [str(members["tcn"]), str(members["tctst"])]
    # onnxruntime on every window of a subject scores as the torch ensemble does: a member of a
    # shorter look-back reads the last samples of the longer window.
    ck = load_checkpoint(out / "checkpoint.pt")
    model = model_from_checkpoint(ck)
    from exo_train import data as D
    from exo_train.train import evaluate_model

    w = D.windows(D.load([str(sim_hipexo)], ["SIM006"]), 50, 1)
    want, _, _ = evaluate_model(model, w)
    got = evaluate_exported(out, [str(sim_hipexo)], ["SIM006"])
    assert got["samples"] > 0
    assert abs(got["phase_rmse_pct"] - want["phase_rmse_pct"]) < 1e-3
    # The edge loads it with tract and runs it every tick (its whole graph: the streaming
    # embedding recognises a single TCTST embedding only, and says why not).
    r = subprocess.run([str(exo_edge()), "bench", "--model", str(out), "--iters", "30", "--warmup", "5", "--json"],
                       check=True, capture_output=True, text=True)
    b = json.loads(r.stdout.strip().splitlines()[-1])
    assert b["input"] == [1, 10, 50] and b["model_id"] == "ens-test"
    assert b["streaming_embedding"] is False and b["streaming_note"]
    assert b["iters"] == 30 and 0 < b["p50_us"] <= b["max_us"]


def test_an_ensemble_fine_tunes_as_one_model(members, sim005_table):
    """The cloud's per-wearer fine-tuning (`api.fine_tune`) starts from an ensemble checkpoint as
    from any other, trains every member through the mean, and returns an ensemble checkpoint."""
    from exo_train.api import fine_tune

    cks = [load_checkpoint(members[k] / "ckpt" / "best.pt") for k in ("tcn", "tctst")]
    ck = ensemble_checkpoint(cks)
    r = fine_tune(ck, sim005_table, "hipexo10", 100.0, seconds=2, holdout=0.25, select=False)
    assert r["steps"] > 0 and r["windows_train"] > 0
    assert np.isfinite(r["before"]["phase_rmse_pct"]) and np.isfinite(r["after"]["phase_rmse_pct"])
    tuned = torch.load(io.BytesIO(r["checkpoint"]), weights_only=False)
    assert tuned["model_config"]["arch"] == "ensemble"
    changed = {k.split(".")[1] for k, v in tuned["model"].items() if not torch.equal(v, ck["model"][k])}
    assert changed == {"0", "1"}  # both members moved
    assert isinstance(model_from_checkpoint(tuned), Ensemble)
