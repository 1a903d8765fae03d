"""A `ci`-budget fit on simulated data learns; normalisation comes from the training subjects
only; the export matches torch in onnxruntime and tract; pre-training feeds fine-tuning."""
import json
from pathlib import Path

import numpy as np
import pytest
import torch

from exo_train import data as D
from exo_train.export import export_run
from exo_train.train import RunConfig, load_checkpoint, model_from_checkpoint, run


@pytest.fixture(scope="module")
def fitted(sim_hipexo, tmp_path_factory):
    out = tmp_path_factory.mktemp("fit")
    cfg = RunConfig(data=[str(sim_hipexo)], out=str(out), budget="ci", window=50, terrain_head=True,
                    train_subjects=["SIM001", "SIM002", "SIM003"], val_subjects=["SIM004"],
                    test_subjects=["SIM005", "SIM006"], progress=False)
    return out, run(cfg)


def test_ci_fit_validation_loss_falls(fitted):
    out, metrics = fitted
    hist = json.loads((out / "history.json").read_text())
    assert len(hist) >= 2
    assert min(h["val_loss"] for h in hist[1:]) < hist[0]["val_loss"]
    assert metrics["val"]["phase_rmse_pct"] < 28.0  # uniform guessing gives 28.9 %
    assert (out / "curves.png").stat().st_size > 1000
    by = metrics["test_by_subject"]
    assert set(by) == {"SIM005", "SIM006"}
    # The pooled test figure comes from the same predictions as the per-subject ones.
    assert metrics["test"]["samples"] == sum(m["samples"] for m in by.values())
    pooled = sum(m["phase_rmse_pct"] ** 2 * m["samples"] for m in by.values()) / metrics["test"]["samples"]
    assert np.isclose(metrics["test"]["phase_rmse_pct"], pooled ** 0.5, rtol=1e-5)


def test_evaluate_by_subject_matches_one_subject_at_a_time(fitted, sim_hipexo, capsys):
    from exo_train.api import evaluate_run
    from exo_train.cli import main

    out, _ = fitted
    subjects = ["SIM005", "SIM006"]
    m = evaluate_run(out, [str(sim_hipexo)], subjects, by_subject=True)
    assert list(m["by_subject"]) == subjects
    alone = {s: evaluate_run(out, [str(sim_hipexo)], [s]) for s in subjects}
    for s in subjects:
        assert m["by_subject"][s]["samples"] == alone[s]["samples"] > 0
        assert np.isclose(m["by_subject"][s]["phase_rmse_pct"], alone[s]["phase_rmse_pct"], rtol=1e-5)
    rmse = [alone[s]["phase_rmse_pct"] for s in subjects]
    assert np.isclose(m["mean"]["phase_rmse_pct"], np.mean(rmse), rtol=1e-5)
    assert np.isclose(m["std"]["phase_rmse_pct"], np.std(rmse, ddof=1), rtol=1e-5)
    assert m["pooled"] == evaluate_run(out, [str(sim_hipexo)], subjects)
    assert "terrain_accuracy" in m["pooled"]  # the run has the terrain head
    assert main(["evaluate", "--run", str(out), "--data", str(sim_hipexo), "--subjects", *subjects,
                 "--by-subject"]) == 0
    table = capsys.readouterr().out.splitlines()
    assert table[0].startswith("| subject | phase RMSE % |")
    assert [r.split(" | ")[0] for r in table[2:]] == ["| SIM005", "| SIM006", "| mean ± std (2)", "| pooled"]
    assert f"{m['mean']['phase_rmse_pct']:.2f} ± {m['std']['phase_rmse_pct']:.2f}" in table[4]


def test_normalisation_is_fitted_on_training_subjects_only(fitted, sim_hipexo):
    out, _ = fitted
    ck = load_checkpoint(out / "ckpt" / "best.pt")
    assert ck["norm"]["fitted_on"] == ["SIM001", "SIM002", "SIM003"]
    ds = D.load([sim_hipexo])
    mean, std = D.norm_stats(ds.select(["SIM001", "SIM002", "SIM003"]))
    np.testing.assert_allclose(ck["norm"]["mean"], mean, rtol=1e-6)
    np.testing.assert_allclose(ck["model"]["backbone.norm.std"].numpy(), std, rtol=1e-6)
    all_mean, _ = D.norm_stats(ds)
    assert not np.allclose(all_mean, mean)


def test_export_parity_and_manifest(fitted, tmp_path, sim_hipexo):
    out, _ = fitted
    man = export_run(out, tmp_path / "model")
    par = man["training_data"]["export_parity"]
    assert par["onnxruntime_max_abs_err"] <= 1e-4 and par["tract_max_abs_err"] <= 1e-4
    onnx_bytes = (tmp_path / "model" / "model.onnx").read_bytes()
    import hashlib

    assert man["onnx_sha256"] == hashlib.sha256(onnx_bytes).hexdigest()
    assert man["inputs"] == [{"name": "imu", "shape": [1, 10, 50], "dtype": "float32"}]
    assert [o["name"] for o in man["outputs"]] == ["g", "terrain"]
    assert man["terrain_classes"] == ["LW", "SA", "SD", "SLA", "SLD", "ST"]
    assert man["phase_rate_unit"] == "pct_per_sample" and man["sample_rate_hz"] == 100.0
    import onnx

    m = onnx.load_from_string(onnx_bytes)
    assert m.functions == [] or len(m.functions) == 0
    assert max(o.version for o in m.opset_import if o.domain in ("", "ai.onnx")) == 18
    # `exo-train evaluate --model`: the exported file in onnxruntime scores as the torch run.
    from exo_train.api import evaluate_exported, evaluate_run

    a = evaluate_exported(tmp_path / "model", [str(sim_hipexo)], ["SIM006"])
    b = evaluate_run(out, [str(sim_hipexo)], ["SIM006"])
    assert a["samples"] == b["samples"] > 0
    assert abs(a["phase_rmse_pct"] - b["phase_rmse_pct"]) < 1e-3
    with pytest.raises(D.DataError):  # a subject the data do not hold is a typed error
        evaluate_exported(tmp_path / "model", [str(sim_hipexo)], ["NOPE"])
    # `exo-train export --model`: exported again from its checkpoint, same identity and outputs.
    import shutil

    from exo_train.export import ExportError, export_model_dir

    with pytest.raises(ExportError):  # no checkpoint.pt to export from
        export_model_dir(tmp_path / "model", tmp_path / "again")
    shutil.copyfile(out / "ckpt" / "best.pt", tmp_path / "model" / "checkpoint.pt")
    man2 = export_model_dir(tmp_path / "model", tmp_path / "again")
    for k in ("id", "version", "parent_version", "metrics", "inputs", "outputs", "normalisation"):
        assert man2[k] == man[k], k
    assert (tmp_path / "again" / "checkpoint.pt").exists()
    c = evaluate_exported(tmp_path / "again", [str(sim_hipexo)], ["SIM006"])
    assert abs(c["phase_rmse_pct"] - a["phase_rmse_pct"]) < 1e-6


def test_pretrain_then_finetune_loads_the_backbone(sim_hipexo, tmp_path):
    pre = tmp_path / "pre"
    common = dict(data=[str(sim_hipexo)], budget="ci", window=50, epochs=2, progress=False,
                  train_subjects=["SIM001", "SIM002", "SIM003", "SIM004"], val_subjects=["SIM005"])
    m = run(RunConfig(out=str(pre), mode="pretrain", **common))
    assert m["mode"] == "pretrain" and np.isfinite(m["best_val_loss"])
    ft = tmp_path / "ft"
    run(RunConfig(out=str(ft), pretrain=str(pre), epochs=1, **{k: v for k, v in common.items() if k != "epochs"}))
    a = load_checkpoint(pre / "ckpt" / "best.pt")["model"]
    # The fine-tuned model started from the pre-trained encoder (weights moved, but far less
    # than the distance to a fresh initialisation).
    b = load_checkpoint(ft / "ckpt" / "best.pt")["model"]
    k = "backbone.encoder.layers.0.linear1.weight"
    assert a[k].shape == b[k].shape
    torch.manual_seed(123)
    fresh = torch.nn.Linear(a[k].shape[1], a[k].shape[0]).weight.detach()
    assert float((a[k] - b[k]).norm()) < float((fresh - b[k]).norm())
    # A fit with another channel positional encoding than its pre-training is a clear error.
    with pytest.raises(ValueError, match="--channel-pos scalar"):
        run(RunConfig(out=str(tmp_path / "ft-vector"), pretrain=str(pre), epochs=1, channel_pos="vector",
                      **{k: v for k, v in common.items() if k != "epochs"}))


def test_resuming_a_finished_run_does_not_retrain(fitted):
    out, metrics = fitted
    cfg = json.loads((out / "config.json").read_text())["run"]
    again = run(RunConfig(**{**cfg, "progress": False}))
    assert again["epochs"] == metrics["epochs"]


def test_unknown_subject_is_a_clear_error(sim_hipexo, tmp_path):
    with pytest.raises(D.DataError, match="not in the data"):
        run(RunConfig(data=[str(sim_hipexo)], out=str(tmp_path / "x"), train_subjects=["NOPE"], progress=False))


def test_a_run_made_before_an_option_existed_resumes(fitted, sim_hipexo):
    out, metrics = fitted
    cfg_p = out / "config.json"
    c = json.loads(cfg_p.read_text())
    c["run"].pop("augment")  # as written before the options existed
    c["run"].pop("channel_pos")
    c["model"].pop("channel_pos")
    cfg_p.write_text(json.dumps(c))
    again = run(RunConfig(data=[str(sim_hipexo)], out=str(out), budget="ci", window=50, terrain_head=True,
                          train_subjects=["SIM001", "SIM002", "SIM003"], val_subjects=["SIM004"],
                          test_subjects=["SIM005", "SIM006"], progress=False))
    assert again["epochs"] == metrics["epochs"]
    with pytest.raises(ValueError, match="another configuration"):
        run(RunConfig(data=[str(sim_hipexo)], out=str(out), budget="ci", window=50, terrain_head=True,
                      augment=0.1, train_subjects=["SIM001", "SIM002", "SIM003"], val_subjects=["SIM004"],
                      test_subjects=["SIM005", "SIM006"], progress=False))
    with pytest.raises(ValueError, match="another configuration"):
        run(RunConfig(data=[str(sim_hipexo)], out=str(out), budget="ci", window=50, terrain_head=True,
                      channel_pos="vector", train_subjects=["SIM001", "SIM002", "SIM003"],
                      val_subjects=["SIM004"], test_subjects=["SIM005", "SIM006"], progress=False))


def test_augmentation_changes_training_but_not_the_data(sim_hipexo, tmp_path):
    common = dict(data=[str(sim_hipexo)], budget="ci", window=50, epochs=1, progress=False,
                  train_subjects=["SIM001", "SIM002"], val_subjects=["SIM003"])
    a = run(RunConfig(out=str(tmp_path / "a"), **common))
    b = run(RunConfig(out=str(tmp_path / "b"), augment=0.1, **common))
    assert a["val"]["phase_rmse_pct"] != b["val"]["phase_rmse_pct"]
    assert a["train_windows"] == b["train_windows"]
    # Terrain-balanced drawing trains on other windows of the same data.
    t = run(RunConfig(out=str(tmp_path / "t"), balance=1.0, **common))
    assert t["val"]["phase_rmse_pct"] != a["val"]["phase_rmse_pct"]
    assert t["train_windows"] == a["train_windows"]
    assert json.loads((tmp_path / "t" / "config.json").read_text())["run"]["balance"] == 1.0
    # Mirror images double the training windows, never the validation data.
    m = run(RunConfig(out=str(tmp_path / "m"), mirror=True, **common))
    assert m["train_windows"] == 2 * a["train_windows"]
    assert m["val_windows"] == a["val_windows"]
    assert json.loads((tmp_path / "m" / "config.json").read_text())["run"]["mirror"] is True


def _ramp_windows(n_per_session=(40, 60), window=10):
    """Two sessions whose channel 0 is the sample's time within its session."""
    xs, starts, ends, off = [], [], [], 0
    for n in n_per_session:
        xs.append(np.arange(n, dtype=np.float32))
        starts.append(np.full(n, off, dtype=np.int64))
        ends.append(np.arange(window - 1, n) + off)
        off += n
    x = np.concatenate(xs)[None, :].repeat(2, axis=0)
    n = x.shape[1]
    g = np.stack([np.ones(n), np.zeros(n), np.full(n, 0.9)]).astype(np.float32)
    z = np.zeros(n, dtype=bool)
    return D.Windows(x, g, np.zeros(n, np.int8), z, ~z, np.zeros(n, np.int16), ["S"], np.concatenate(ends),
                     window, np.concatenate(starts))


def test_time_warp_resamples_windows_inside_their_session_and_scales_the_rate():
    from exo_train.train import batches

    w = _ramp_windows()
    plain = list(batches(w, w.ends, 16))
    same = list(batches(w, w.ends, 16, warp=(0.0, torch.Generator().manual_seed(0))))
    for (xa, ga, _, _), (xb, gb, _, _) in zip(plain, same):
        assert torch.equal(xa, xb) and torch.equal(ga, gb)
    warped = list(batches(w, w.ends, 1000, warp=(0.3, torch.Generator().manual_seed(1))))
    x, g, _, _ = warped[0]
    ramp = x[:, 0, :].double()  # time within the session at each window sample
    steps = ramp[:, 1:] - ramp[:, :-1]  # = s, constant along each window
    s = steps[:, 0]
    assert torch.allclose(steps, s[:, None].expand_as(steps), atol=1e-4)
    assert float(s.min()) >= 0.7 - 1e-6 and float(s.max()) <= 1.3 + 1e-6 and float(s.std()) > 0.05
    assert torch.all(ramp[:, 0] >= -1e-5)  # never before the session's first sample
    end_t = torch.from_numpy((w.ends - w.start[w.ends]).astype(np.float64))
    assert torch.allclose(ramp[:, -1], end_t)  # the window still ends at its sample
    assert torch.allclose(g[:, 2].double(), 0.9 * s, atol=1e-5)  # rate in window samples
    assert torch.equal(g[:, :2], torch.from_numpy(w.g[:2, w.ends].T.copy()))  # phase unchanged


def test_time_warp_in_pretraining_warps_the_phase_state_window_with_the_signals(sim_hipexo, tmp_path):
    from exo_train.train import batches

    # A phase that advances 0.01 cycle per sample: the warped window's phase advances s × 0.01.
    n, L = 400, 50
    phi = (np.arange(n) * 0.01) % 1.0
    x = np.stack([np.arange(n, dtype=np.float32)] * 2)
    g = np.stack([np.cos(2 * np.pi * phi), np.sin(2 * np.pi * phi), np.full(n, 0.01)]).astype(np.float32)
    z = np.zeros(n, dtype=bool)
    ends = np.arange(L - 1 + 100, n)
    w = D.Windows(x, g, np.zeros(n, np.int8), z, ~z, np.zeros(n, np.int16), ["S"], ends, L, np.zeros(n, np.int64))
    (xw, ge, _, gw), = batches(w, ends, len(ends), with_g_window=True, warp=(0.3, torch.Generator().manual_seed(2)))
    s = (xw[:, 0, 1:] - xw[:, 0, :-1]).double().mean(dim=1)  # the recorded samples per window sample
    assert float(s.std()) > 0.05
    assert gw.shape == (len(ends), 3, L)
    assert torch.allclose(gw[:, :, -1], ge, atol=1e-6)  # the window's last sample is its target
    assert torch.allclose(gw[:, 2].double(), 0.01 * s[:, None].expand(-1, L), atol=1e-6)
    ph = torch.atan2(gw[:, 1], gw[:, 0]).double() / (2 * np.pi)
    step = (ph[:, 1:] - ph[:, :-1] + 0.5) % 1.0 - 0.5
    assert torch.allclose(step, 0.01 * s[:, None].expand_as(step), atol=2e-4)
    # A pre-training run with it (the phase-state window is one of its observed signals).
    m = run(RunConfig(data=[str(sim_hipexo)], out=str(tmp_path / "pre"), mode="pretrain", budget="ci", window=50,
                      progress=False, train_subjects=["SIM001", "SIM002"], val_subjects=["SIM003"], epochs=1,
                      time_warp=0.2))
    assert m["epochs"] == 1 and np.isfinite(m["best_val_loss"])


def test_physical_time_warp_scales_rates_by_s_and_motion_acceleration_by_s_squared():
    from exo_train.data import derivative_order
    from exo_train.train import batches

    assert derivative_order("hipexo10").tolist() == [0, 0, 1, 1, 1, 1, 1, 2, 2, 2]
    assert derivative_order("paper21").tolist() == [2, 2, 2, 1, 1, 1, 0] * 3
    # One session of a sinusoidal motion at 1 Hz, 100 Hz: angle, its rate, and a specific force
    # (gravity 9.81 plus the motion's acceleration).
    n, L, f = 3000, 100, 1.0
    t = np.arange(n) / 100.0
    w0 = 2 * np.pi * f
    x = np.stack([np.sin(w0 * t), w0 * np.cos(w0 * t), 9.81 - w0 ** 2 * np.sin(w0 * t)]).astype(np.float32)
    g = np.stack([np.ones(n), np.zeros(n), np.full(n, 1.0)]).astype(np.float32)
    z = np.zeros(n, dtype=bool)
    ends = np.arange(L - 1 + 200, n)
    w = D.Windows(x, g, np.zeros(n, np.int8), z, ~z, np.zeros(n, np.int16), ["S"], ends, L, np.zeros(n, np.int64))
    order = np.array([0, 1, 2])
    (xr, gr, _, _), = batches(w, ends[:500], 500, warp=(0.3, torch.Generator().manual_seed(3)))
    (xp, gp, _, _), = batches(w, ends[:500], 500, warp=(0.3, torch.Generator().manual_seed(3)), warp_order=order)
    assert torch.equal(gr, gp)  # same draws of s, same targets
    s = gp[:, 2].double()  # the target rate is s × 1.0
    assert float(s.std()) > 0.05
    assert torch.equal(xp[:, 0], xr[:, 0])  # an angle is only resampled
    assert torch.allclose(xp[:, 1].double(), s[:, None] * xr[:, 1].double(), atol=1e-4)
    # The warped window is the motion at s Hz: its rate and acceleration are those of sin(s·w0·t).
    ang = xp[:, 0].double()
    d_ang = (ang[:, 2:] - ang[:, :-2]) / 0.02  # central difference, per second
    assert torch.allclose(d_ang, xp[:, 1, 1:-1].double(), atol=0.05 * w0 * 1.3)
    acc_motion = xp[:, 2].double() - xp[:, 2].double().mean(dim=1, keepdim=True)
    raw_motion = xr[:, 2].double() - xr[:, 2].double().mean(dim=1, keepdim=True)
    assert torch.allclose(acc_motion, s[:, None] ** 2 * raw_motion, atol=1e-3)
    assert torch.allclose(xp[:, 2].double().mean(dim=1), xr[:, 2].double().mean(dim=1), atol=1e-4)  # gravity kept


def test_terrain_balance_evens_out_an_epochs_terrains():
    from exo_train.train import draw, terrain_weights

    # 90 % level walking (0), 8 % stair descent (2), 2 % of terrain 4; terrain 1 absent.
    terr = np.array([0] * 900 + [2] * 80 + [4] * 20, dtype=np.int8)
    ends = np.arange(len(terr))
    assert terrain_weights(terr, 0.0) is None
    with pytest.raises(ValueError, match="balance"):
        terrain_weights(terr, 1.5)
    for beta, want in ((1.0, [1 / 3, 1 / 3, 1 / 3]), (0.5, None)):
        p = terrain_weights(terr, beta)
        assert p.shape == (1000,) and np.isclose(p.sum(), 1.0) and (p > 0).all()
        share = [p[terr == t].sum() for t in (0, 2, 4)]
        if want is not None:
            assert np.allclose(share, want)
        else:  # share^(1-β) normalised: 0.9^0.5 : 0.08^0.5 : 0.02^0.5
            r = np.sqrt([0.9, 0.08, 0.02])
            assert np.allclose(share, r / r.sum())
    got = draw(ends, 300, np.random.default_rng(0), terrain_weights(terr, 1.0))
    assert len(np.unique(got)) == 300  # without replacement
    frac_sd = np.mean(terr[got] == 2)
    # Against 0.08 drawn uniformly. Without replacement terrain 4 runs out (all 20 drawn, 0.24
    # expected otherwise), so the draw is ~0.25 stair descent (0.24-0.25 for seeds 0-4).
    assert 0.2 < frac_sd < 0.3
    # Uniform drawing is unchanged by the option (old runs resume on the same windows).
    a = draw(ends, 300, np.random.default_rng(3))
    b = draw(ends, 300, np.random.default_rng(3), None)
    assert np.array_equal(a, b)


def test_finetune_on_one_held_out_subject_of_a_folder(fitted, sim_hipexo, tmp_path, capsys):
    """`exo-train finetune --subjects`: one wearer of a multi-subject folder (a test subject
    of the run), its before/after figures on that wearer's most recent walking only."""
    from exo_train.cli import main

    out, _ = fitted
    rc = main(["finetune", "--init", str(out / "ckpt" / "best.pt"), "--data", str(sim_hipexo),
               "--out", str(tmp_path / "ft"), "--seconds", "3", "--subjects", "SIM005"])
    assert rc == 0
    m = json.loads((tmp_path / "ft" / "metrics.json").read_text())
    one = json.loads((tmp_path / "ft" / "config.json").read_text())["splits"]["train"]
    assert one == ["SIM005"]
    ds = D.load([str(sim_hipexo)]).select(["SIM005"])
    # 3 of every 4 samples of each session before the inner split, stride-2 windows of 50.
    n = sum(len(s) for s in ds.sessions)
    assert 0 < m["windows_train"] < n * 0.75 / 2
    assert np.isfinite(m["before"]["phase_rmse_pct"]) and np.isfinite(m["after"]["phase_rmse_pct"])
    assert "held-out phase RMSE" in capsys.readouterr().out
    # With the fleet base as the reference and other wearers' walking as the anchor.
    rc = main(["finetune", "--init", str(out / "ckpt" / "best.pt"), "--data", str(sim_hipexo),
               "--out", str(tmp_path / "ft3"), "--seconds", "1", "--subjects", "SIM006",
               "--reference", str(out / "ckpt" / "best.pt"), "--anchor", str(sim_hipexo)])
    assert rc == 0
    m = json.loads((tmp_path / "ft3" / "metrics.json").read_text())
    assert m["start"] == "init"  # the same model: the wearer's is kept on a tie
    assert m["reference"]["phase_rmse_pct"] == m["before"]["phase_rmse_pct"]
    assert m["anchor_before"]["samples"] > 0 and np.isfinite(m["anchor_after"]["phase_rmse_pct"])
    assert "anchor:" in capsys.readouterr().out
    rc = main(["finetune", "--init", str(out / "ckpt" / "best.pt"), "--data", str(sim_hipexo),
               "--out", str(tmp_path / "ft2"), "--seconds", "1", "--subjects", "AB99"])
    assert rc == 2
    assert "no subject AB99" in capsys.readouterr().err


def test_finetune_without_holdout_trains_on_everything(fitted, sim005_table):
    """`api.fine_tune(holdout=0)`: every sample trains (the caller scores on data of its own),
    no before/after figures."""
    import io

    from exo_train.api import fine_tune
    out, _ = fitted
    ck = load_checkpoint(out / "ckpt" / "best.pt")
    r0 = fine_tune(ck, sim005_table, "hipexo10", 100.0, seconds=1, holdout=0.0, select=False)
    r1 = fine_tune(ck, sim005_table, "hipexo10", 100.0, seconds=1, holdout=0.25, select=False)
    assert r0["before"] is None and r0["after"] is None
    assert r0["windows_train"] > r1["windows_train"] > 0
    tuned = torch.load(io.BytesIO(r0["checkpoint"]), weights_only=False)["model"]
    assert r0["steps"] > 0
    assert any(not torch.equal(tuned[k], v) for k, v in ck["model"].items())
    assert r0["eval_seconds"] == 0.0  # no inner validation without `select`


def test_finetune_selection_reports_its_scoring_time_within_the_budget(fitted, sim005_table):
    """With the inner validation scored as often as allowed (`eval_every_s` 0), the steps go on
    between scorings and the time spent scoring is reported as part of the budget."""
    import io

    from exo_train.api import fine_tune
    out, _ = fitted
    ck = load_checkpoint(out / "ckpt" / "best.pt")
    r = fine_tune(ck, sim005_table, "hipexo10", 100.0, seconds=2, holdout=0.25, eval_every_s=0.0)
    assert r["steps"] > 0
    assert r["selected"] == "base" or r["selected"].startswith("step ")
    assert 0.0 < r["eval_seconds"] <= r["seconds"]
    rec = torch.load(io.BytesIO(r["checkpoint"]), weights_only=False)["finetune"]
    assert rec["eval_seconds"] == r["eval_seconds"]


@pytest.mark.parametrize("adapt", ["head", "norm-bias", "input", "input+head"])
def test_finetune_adapts_only_what_it_is_told(fitted, sim005_table, adapt):
    """`fine_tune(adapt=…)`: the parts outside the adapted set keep the base's weights; the input
    calibration is folded into the normalisation (same state-dict keys, the base's graph)."""
    import io

    from exo_train.api import fine_tune
    out, _ = fitted
    ck = load_checkpoint(out / "ckpt" / "best.pt")
    r = fine_tune(ck, sim005_table, "hipexo10", 100.0, seconds=1.5, holdout=0.0, select=False, adapt=adapt)
    tuned = torch.load(io.BytesIO(r["checkpoint"]), weights_only=False)
    assert set(tuned["model"]) == set(ck["model"]) and tuned["finetune"]["adapt"] == adapt
    changed = {k for k, v in ck["model"].items() if not torch.equal(tuned["model"][k], v)}
    assert changed and r["steps"] > 0
    head = {k for k in changed if k.startswith("head.")}
    norm = {k for k in changed if k.endswith(("norm.mean", "norm.std"))}
    if adapt == "head":
        assert changed == head
    elif adapt == "input":
        assert changed == norm
    elif adapt == "input+head":
        assert changed == head | norm and norm
    else:  # norm-bias: biases and normalisation layers only
        assert all(k.endswith(".bias") or "norm" in k for k in changed)
    # The folded model is the calibrated one: it runs as a plain model of the base's kind.
    y = model_from_checkpoint(tuned).eval()(torch.randn(2, 10, ck["window"]))
    assert torch.isfinite(y[0] if isinstance(y, tuple) else y).all()


def test_the_label_gate_drops_windows_the_base_contradicts(fitted, sim005_table):
    """A stride labelled half a cycle off (a missed heel strike) is gated out; the rest trains."""
    from dataclasses import replace

    from exo_train.api import fine_tune, gate_labels, sessions_from_table

    out, _ = fitted
    ck = load_checkpoint(out / "ckpt" / "best.pt")
    model = model_from_checkpoint(ck)
    ds = D.Dataset("hipexo10", 100.0, sessions_from_table(sim005_table, "hipexo10"))
    w = D.windows(ds, ck["window"], 4)
    kept, dropped = gate_labels(model, w, 0.5)  # nothing is more than half a cycle off
    assert dropped == 0 and len(kept.ends) == len(w.ends)
    # Shift the labels of the last third by half a cycle: the model contradicts them.
    g = w.g.copy()
    bad = w.ends[2 * len(w.ends) // 3:]
    g[0, bad], g[1, bad] = -g[0, bad], -g[1, bad]
    kept, dropped = gate_labels(model, replace(w, g=g), 0.25)
    # (The fixture model is a one-epoch tiny one, often off itself: compare rates.)
    k = set(kept.ends.tolist())
    good = w.ends[: 2 * len(w.ends) // 3]
    bad_rate = 1 - sum(e in k for e in bad.tolist()) / len(bad)
    good_rate = 1 - sum(e in k for e in good.tolist()) / len(good)
    assert dropped == len(w.ends) - len(kept.ends)
    assert bad_rate > good_rate + 0.2, (bad_rate, good_rate)
    r = fine_tune(ck, sim005_table, "hipexo10", 100.0, seconds=1.5, holdout=0.0, select=False, label_gate=0.25,
                  label_gate_max_drop=1.0)
    assert r["gated_windows"] > 0 and r["windows_train"] > 0  # the budget includes the base's pass
    assert not r["gate_skipped"]
    # A base that contradicts more than the allowed share of the labels is what is off: no gate.
    r = fine_tune(ck, sim005_table, "hipexo10", 100.0, seconds=1.0, holdout=0.0, select=False, label_gate=0.25,
                  label_gate_max_drop=0.0)
    assert r["gate_skipped"] and r["gated_windows"] == 0


def test_finetune_with_the_recipes_augmentations_records_them(fitted, sim005_table):
    """`fine_tune(time_warp=…, shift_aug=…, balance=…)` trains with the training recipe's own
    augmentations and records the settings in the checkpoint; a bad balance is refused."""
    import io

    from exo_train.api import fine_tune
    out, _ = fitted
    ck = load_checkpoint(out / "ckpt" / "best.pt")
    r = fine_tune(ck, sim005_table, "hipexo10", 100.0, seconds=1.5, holdout=0.0, select=False, lr=5e-4,
                  l2sp=0.0, time_warp=0.2, shift_aug=1.0, balance=0.5)
    rec = torch.load(io.BytesIO(r["checkpoint"]), weights_only=False)["finetune"]
    assert r["steps"] > 0
    assert (rec["lr"], rec["l2sp"], rec["time_warp"], rec["shift_aug"], rec["balance"]) == (5e-4, 0.0, 0.2, 1.0, 0.5)
    tuned = torch.load(io.BytesIO(r["checkpoint"]), weights_only=False)
    assert any(not torch.equal(tuned["model"][k], v) for k, v in ck["model"].items())
    with pytest.raises(ValueError, match="balance"):
        fine_tune(ck, sim005_table, "hipexo10", 100.0, seconds=0.5, holdout=0.0, select=False, balance=2.0)


def test_wise_interpolates_the_weights_back_towards_the_base(fitted, sim005_table):
    """`fine_tune(wise=a)`: every weight is θ_base + a·(θ_ft − θ_base) of the fine-tune the same
    seed makes with wise=1 (WiSE-FT); 0 gives the base back; outside [0, 1] is refused."""
    import io

    from exo_train.api import fine_tune
    out, _ = fitted
    ck = load_checkpoint(out / "ckpt" / "best.pt")
    # Step-limited runs are not reproducible under a wall-clock budget: interpolate one result.
    r1 = fine_tune(ck, sim005_table, "hipexo10", 100.0, seconds=1.0, holdout=0.0, select=False)
    ft = torch.load(io.BytesIO(r1["checkpoint"]), weights_only=False)
    r = fine_tune(ft, sim005_table, "hipexo10", 100.0, seconds=0.0, holdout=0.0, select=False, wise=0.5)
    # With no training time the result is its own base (the fine-tuned model) whatever `wise`.
    half = torch.load(io.BytesIO(r["checkpoint"]), weights_only=False)
    assert half["finetune"]["wise"] == 0.5 and r["steps"] <= 1
    from exo_train.api import interpolate_towards
    mixed = interpolate_towards(ck["model"], ft["model"], 0.25)
    for k, v in ck["model"].items():
        if v.is_floating_point():
            assert torch.allclose(mixed[k], v + 0.25 * (ft["model"][k] - v), atol=1e-6), k
    assert all(torch.equal(interpolate_towards(ck["model"], ft["model"], 0.0)[k], v)
               for k, v in ck["model"].items())
    # Inside fine_tune: wise=0 trains (steps > 0) and then gives the base's weights back.
    r0 = fine_tune(ck, sim005_table, "hipexo10", 100.0, seconds=0.5, holdout=0.0, select=False, wise=0.0)
    back = torch.load(io.BytesIO(r0["checkpoint"]), weights_only=False)["model"]
    assert r0["steps"] > 0
    assert all(torch.allclose(back[k].float(), v.float(), atol=1e-6) for k, v in ck["model"].items())
    with pytest.raises(ValueError, match="wise"):
        fine_tune(ck, sim005_table, "hipexo10", 100.0, seconds=0.5, holdout=0.0, select=False, wise=1.5)


def test_input_calibration_folds_exactly():
    from exo_train.api import calibrate_inputs, fold_calibration
    from exo_train.models import Normalise

    n = Normalise(3)
    n.set([1.0, -2.0, 0.5], [2.0, 0.5, 1.0])
    off, lg = calibrate_inputs(n)
    with torch.no_grad():
        off.copy_(torch.tensor([0.3, -0.1, 0.0]))
        lg.copy_(torch.tensor([0.2, 0.0, -0.4]))
    x = torch.randn(4, 3, 7)
    y = n(x)
    fold_calibration(n)
    assert not hasattr(n, "cal_off") and set(n.state_dict()) == {"mean", "std"}
    assert torch.allclose(n(x), y, atol=1e-6)
    with pytest.raises(ValueError, match="adapt"):
        from exo_train.api import adapted_parameters
        adapted_parameters(n, "everything")


def test_train_seconds_sum_over_the_sessions_of_a_resumed_run():
    from exo_train.train import train_seconds

    assert train_seconds([]) == 0.0
    assert train_seconds([{"seconds": 10.0}, {"seconds": 25.0}]) == 25.0  # one session
    # Written before resumes went on counting: the third epoch's session started again from 0.
    assert train_seconds([{"seconds": 10.0}, {"seconds": 25.0}, {"seconds": 12.0}, {"seconds": 30.0}]) == 55.0
    # Written since: a resumed session goes on from the last figure.
    assert train_seconds([{"seconds": 10.0}, {"seconds": 25.0}, {"seconds": 37.0}]) == 37.0


def test_weight_ema_on_hand_made_numbers():
    from torch import nn

    from exo_train.train import WeightEma

    lin = nn.Linear(1, 1, bias=False)
    with torch.no_grad():
        lin.weight.fill_(0.0)
    ema = WeightEma(lin, 0.9)
    with torch.no_grad():
        lin.weight.fill_(1.0)
    ema.update(lin)  # step 1: decay min(0.9, 2/11) → 0.1818·0 + 0.8182·1
    assert float(ema.model.weight) == pytest.approx(9 / 11)
    ema.update(lin)  # step 2: decay min(0.9, 3/12) = 0.25
    assert float(ema.model.weight) == pytest.approx(0.25 * 9 / 11 + 0.75)
    for _ in range(200):
        ema.update(lin)
    assert float(ema.model.weight) == pytest.approx(1.0, abs=1e-6)
    assert not any(q.requires_grad for q in ema.model.parameters())
    with pytest.raises(ValueError, match="ema decay 1.0"):
        WeightEma(lin, 1.0)


def test_fit_with_ema_keeps_and_resumes_the_average(sim_hipexo, tmp_path, monkeypatch):
    import exo_train.train as T

    common = dict(data=[str(sim_hipexo)], budget="ci", window=50, progress=False, arch="tcn",
                  train_subjects=["SIM001", "SIM002"], val_subjects=["SIM003"], ema=0.9)
    out = tmp_path / "ema"
    # A simulated kill (a fault no timing can place reliably): the process dies right after
    # the first epoch's checkpoint, when the run writes its history; then the run is resumed.
    real_save = T.save_json

    def killed_after_first_epoch(p, obj):
        real_save(p, obj)
        if Path(p).name == "history.json":
            raise KeyboardInterrupt

    monkeypatch.setattr(T, "save_json", killed_after_first_epoch)
    with pytest.raises(KeyboardInterrupt):
        run(RunConfig(out=str(out), **common))
    monkeypatch.setattr(T, "save_json", real_save)
    first = torch.load(out / "ckpt" / "last.pt", weights_only=False)
    assert first["epoch"] == 0 and first["ema"]["steps"] >= 1
    m = run(RunConfig(out=str(out), **common))
    last = torch.load(out / "ckpt" / "last.pt", weights_only=False)
    assert last["ema"]["steps"] > first["ema"]["steps"]  # the average went on from where it was
    # The kept weights are the average, not the optimiser's last step.
    best = torch.load(out / "ckpt" / "best.pt", weights_only=False)
    w = next(k for k, v in best["model"].items() if v.is_floating_point() and v.numel() > 1)
    if m["best_epoch"] == m["epochs"]:
        assert torch.equal(best["model"][w], last["ema"]["model"][w])
    assert not torch.equal(last["ema"]["model"][w], last["model"][w])
    # The recorded validation figure is the kept (averaged) model's.
    assert m["val"]["phase_rmse_pct"] == pytest.approx(min(h["val_phase_rmse_pct"] for h in last["history"]), rel=1e-4)


def test_fit_with_average_last_keeps_the_mean_of_the_best_and_last_epochs(sim_hipexo, tmp_path):
    from exo_train.train import SELECTED, average_best_and_last

    common = dict(data=[str(sim_hipexo)], budget="ci", window=50, progress=False, arch="tcn",
                  train_subjects=["SIM001", "SIM002"], val_subjects=["SIM003"])
    out = tmp_path / "avg"
    m = run(RunConfig(out=str(out), average_last=True, **common))
    ck = out / "ckpt"
    sel, last = (torch.load(ck / n, weights_only=False) for n in (SELECTED, "last.pt"))
    best = torch.load(ck / "best.pt", weights_only=False)
    assert sel["epoch"] + 1 == m["best_epoch"] and last["epoch"] + 1 == m["epochs"]
    assert m["averaged"]["epochs"] == [m["best_epoch"], m["epochs"]] == best["averaged"]["epochs"]
    for n, v in best["model"].items():
        if v.is_floating_point():
            assert torch.allclose(v, (sel["model"][n] + last["model"][n]) / 2), n
        else:
            assert torch.equal(v, sel["model"][n]), n
    # The validation figures of both are recorded; the run's is the average's.
    assert set(m["averaged"]["val_selected"]) >= {"phase_rmse_pct"}
    if m["best_epoch"] == m["epochs"]:
        assert m["val"]["phase_rmse_pct"] == pytest.approx(m["averaged"]["val_selected"]["phase_rmse_pct"])
    # Averaging again (a run stopped and started again) starts from the selected weights, not
    # from the average.
    average_best_and_last(ck)
    again = torch.load(ck / "best.pt", weights_only=False)
    assert all(torch.equal(again["model"][n], best["model"][n]) for n in best["model"])
    with pytest.raises(ValueError, match="choose one"):
        run(RunConfig(out=str(tmp_path / "both"), average_last=True, ema=0.9, **common))


def test_keep_epochs_keeps_every_epoch_and_averages_the_tail_or_the_best_k(sim_hipexo, tmp_path):
    from exo_train.train import EPOCHS, SELECTED, epoch_average

    out = tmp_path / "keep"
    m = run(RunConfig(data=[str(sim_hipexo)], out=str(out), budget="ci", window=50, progress=False, arch="tcn",
                      train_subjects=["SIM001", "SIM002"], val_subjects=["SIM003"], average_last=True,
                      keep_epochs=True, epochs=4))
    ck = out / "ckpt"
    kept = sorted(p.name for p in (ck / EPOCHS).iterdir())
    assert kept == [f"e{e:03d}.pt" for e in range(1, m["epochs"] + 1)]
    last = torch.load(ck / "last.pt", weights_only=False)
    sel = torch.load(ck / SELECTED, weights_only=False)
    # Each kept epoch holds the weights that epoch validated: the last one is last.pt's.
    final = torch.load(ck / EPOCHS / kept[-1], weights_only=False)
    assert all(torch.equal(final["model"][n], v) for n, v in last["model"].items())
    tail = epoch_average(ck, "tail")
    assert tail["averaged"]["epochs"] == list(range(m["best_epoch"], m["epochs"] + 1))
    states = [torch.load(ck / EPOCHS / f"e{e:03d}.pt", weights_only=False)["model"] for e in tail["averaged"]["epochs"]]
    w = next(n for n, v in tail["model"].items() if v.is_floating_point())
    assert torch.allclose(tail["model"][w], sum(s[w] for s in states) / len(states))
    assert tail["epoch"] == sel["epoch"]
    # topK: the K epochs of lowest validation loss, in epoch order.
    losses = {h["epoch"]: h["val_loss"] for h in last["history"]}
    top2 = epoch_average(ck, "top2")["averaged"]["epochs"]
    assert top2 == sorted(sorted(losses, key=losses.get)[:2])
    assert epoch_average(ck, "top1")["averaged"]["epochs"] == [m["best_epoch"]]
    for bad in ("top0", "median", "topx"):
        with pytest.raises(ValueError, match="tail"):
            epoch_average(ck, bad)
    with pytest.raises(ValueError, match="without --keep-epochs"):
        plain = tmp_path / "plain"
        run(RunConfig(data=[str(sim_hipexo)], out=str(plain), budget="ci", window=50, progress=False, arch="tcn",
                      train_subjects=["SIM001", "SIM002"], val_subjects=["SIM003"], epochs=1))
        epoch_average(plain / "ckpt", "tail")


@pytest.mark.parametrize("cmd", ["fit", "pretrain", "export", "ensemble", "evaluate", "benchmark", "finetune"])
def test_every_subcommand_prints_its_help(cmd, capsys):
    from exo_train.cli import main

    with pytest.raises(SystemExit) as e:
        main([cmd, "--help"])
    assert e.value.code == 0
    out = capsys.readouterr().out
    assert out.startswith("usage: ") and "--help" in out


def test_finetune_starts_from_the_fleet_base_when_it_scores_better_and_checks_the_anchor(fitted, sim005_table,
                                                                                        sim_hipexo):
    """`fine_tune(reference_ckpt=…)`: the reference (the fleet base) is scored on the same held-out
    walking, and the round starts from it when it beats the wearer's model on the inner
    validation set; `anchor_dirs` are scored before and after, per terrain."""
    import copy
    import io

    from exo_train.api import fine_tune
    out, _ = fitted
    good = load_checkpoint(out / "ckpt" / "best.pt")
    # A wearer's model that estimates the phase half a cycle off: the G head's rows negated.
    bad = copy.deepcopy(good)
    heads = [k for k, v in bad["model"].items() if v.ndim >= 1 and v.shape[0] == 3]
    assert heads, "no output head of G found"
    for k in heads:
        bad["model"][k] = -bad["model"][k]
    r = fine_tune(bad, sim005_table, "hipexo10", 100.0, seconds=0.5, holdout=0.25, reference_ckpt=good,
                  anchor_dirs=[sim_hipexo], anchor_windows=500)
    assert r["start"] == "reference"
    assert r["reference"]["phase_rmse_pct"] < r["before"]["phase_rmse_pct"] - 10
    assert r["after"]["phase_rmse_pct"] < r["before"]["phase_rmse_pct"] - 10
    assert torch.load(io.BytesIO(r["checkpoint"]), weights_only=False)["finetune"]["start"] == "reference"
    for m in (r["anchor_before"], r["anchor_after"]):
        assert np.isfinite(m["phase_rmse_pct"]) and m["samples"] > 0
        assert any(k.endswith("_phase_rmse_pct") and k != "phase_rmse_pct" for k in m)
    # The other way round: the wearer's own model is kept as the start.
    r = fine_tune(good, sim005_table, "hipexo10", 100.0, seconds=0.5, holdout=0.25, reference_ckpt=bad)
    assert r["start"] == "init" and r["anchor_before"] is None
    assert r["reference"]["phase_rmse_pct"] > r["before"]["phase_rmse_pct"] + 10
