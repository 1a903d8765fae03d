"""Peak channels (`models.PeakFeatures`): the running-maximum drop and age of a sensor channel,
computed inside the model from the window — values on hand-made series, causality, every
architecture, the pre-training a fit without them starts from, and the export the edge runs."""
import json
import subprocess

import numpy as np
import pytest
import torch

from conftest import exo_edge
from exo_train.models import PeakFeatures, build, preset
from exo_train.train import (RunConfig, load_checkpoint, model_from_checkpoint, peak_channel_indices,
                             pretrained_backbone, run)


def _reference(s: np.ndarray, w: int) -> tuple[np.ndarray, np.ndarray]:
    """drop and age (in samples) of a 1-D series, the maximum over what the series holds of the
    last w samples, the latest sample reaching it."""
    drop, age = np.empty_like(s), np.empty_like(s)
    for t in range(len(s)):
        seg = s[max(0, t - w + 1): t + 1]
        m = seg.max()
        drop[t] = m - s[t]
        age[t] = len(seg) - 1 - np.flatnonzero(seg == m).max()
    return drop, age


def test_drop_and_age_on_a_hand_made_series():
    cfg = preset("tiny", n_channels=2, window=8, peak_channels=[1], peak_window=3)
    z = torch.tensor([[[0, 0, 0, 0, 0, 0, 0, 0],
                       [1, 3, 2, 2, 5, 5, 4, 0]]], dtype=torch.float32)
    out = PeakFeatures(cfg)(z)
    assert out.shape == (1, 4, 8)
    assert torch.equal(out[:, :2], z)  # the sensors pass through unchanged
    # running max over 3 samples: 1 3 3 3 5 5 5 5; drop = max − x; age = samples since the max
    # (a tie counts as the newer sample)
    assert out[0, 2].tolist() == [0, 0, 1, 1, 0, 0, 1, 5]
    assert (out[0, 3] * 3).round().tolist() == [0, 0, 1, 2, 0, 0, 1, 2]


def test_random_series_match_the_reference_and_the_past_does_not_see_the_future():
    cfg = preset("tiny", n_channels=3, window=60, peak_channels=[0, 2], peak_window=25)
    pf = PeakFeatures(cfg)
    g = torch.Generator().manual_seed(0)
    z = torch.randn(4, 3, 60, generator=g).cumsum(dim=2)
    out = pf(z).numpy()
    for b in range(4):
        for j, c in enumerate([0, 2]):
            drop, age = _reference(z[b, c].numpy(), 25)
            np.testing.assert_allclose(out[b, 3 + 2 * j], drop, atol=1e-5)
            np.testing.assert_allclose(out[b, 4 + 2 * j] * 25, age, atol=1e-4)
    z2 = z.clone()
    z2[:, :, 40:] += 100.0  # a change from sample 40 on leaves samples 0..39 as they were
    out2 = pf(z2).numpy()
    np.testing.assert_array_equal(out[:, :, :40], out2[:, :, :40])


@pytest.mark.parametrize("arch", ["tctst", "tcn", "bilstm", "patchtst"])
def test_every_architecture_reads_the_peak_channels(arch):
    cfg = preset("tiny", arch=arch, n_channels=10, window=40, peak_channels=[0], peak_window=20)
    assert cfg.n_inputs == 12 and cfg.tokens == 15
    m = build(cfg).eval()
    assert m(torch.randn(3, 10, 40)).shape == (3, 3)
    # without peak channels the module is the identity and the model is the paper's
    plain = preset("tiny", arch=arch, n_channels=10, window=40)
    assert plain.n_inputs == 10 and isinstance(build(plain), type(m))


def test_channels_by_name_and_the_labelled_legs_angle():
    assert peak_channel_indices(["angle"], "hipexo10") == [0]
    assert peak_channel_indices(["hip_r_pos_rad"], "hipexo10") == [1]
    assert peak_channel_indices(["angle"], "paper21") == [6]  # thigh_l_pitch
    assert peak_channel_indices(None, "hipexo10") == []
    with pytest.raises(ValueError, match="not a channel of layout hipexo10"):
        peak_channel_indices(["knee"], "hipexo10")
    with pytest.raises(ValueError, match="given twice"):
        peak_channel_indices(["angle", "hip_l_pos_rad"], "hipexo10")
    with pytest.raises(ValueError, match="outside the 10 sensor channels"):
        PeakFeatures(preset("tiny", n_channels=10, window=40, peak_channels=[12]))


def test_a_pretraining_without_peak_channels_gives_their_tokens_zero_positions(sim_hipexo, tmp_path):
    common = dict(data=[str(sim_hipexo)], budget="ci", window=40, progress=False, channel_pos="vector",
                  train_subjects=["SIM001", "SIM002", "SIM003"], val_subjects=["SIM004"])
    pre = tmp_path / "pre"
    run(RunConfig(out=str(pre), mode="pretrain", epochs=1, **common))
    ck = load_checkpoint(pre / "ckpt" / "best.pt")
    fit = tmp_path / "fit"
    run(RunConfig(out=str(fit), pretrain=str(pre), epochs=1, peak_features=["angle"], peak_window=20, **common))
    mc = load_checkpoint(fit / "ckpt" / "best.pt")["model_config"]
    assert mc["peak_channels"] == [0] and mc["peak_window"] == 20
    from exo_train.models import ModelConfig

    bb = pretrained_backbone(ck, ModelConfig(**mc))
    pos = ck["model"]["backbone.pos"]
    assert bb["pos"].shape[0] == pos.shape[0] + 2
    assert torch.equal(bb["pos"][:10], pos[:10]) and torch.equal(bb["pos"][12:], pos[10:])
    assert float(bb["pos"][10:12].abs().sum()) == 0.0
    # the encoder comes over unchanged
    k = "encoder.layers.0.linear1.weight"
    assert torch.equal(bb[k], ck["model"]["backbone." + k])


def test_the_exported_peak_model_matches_torch_and_runs_on_the_edge(sim_hipexo, tmp_path):
    from exo_train.api import evaluate_exported, evaluate_run
    from exo_train.export import export_run

    run_dir = tmp_path / "fit"
    run(RunConfig(data=[str(sim_hipexo)], out=str(run_dir), budget="ci", arch="tctst", window=40, epochs=1,
                  peak_features=["angle"], peak_window=20, train_subjects=["SIM001", "SIM002", "SIM003"],
                  val_subjects=["SIM004"], test_subjects=["SIM005"], progress=False))
    out = tmp_path / "model"
    man = export_run(run_dir, out)
    par = man["training_data"]["export_parity"]
    assert par["onnxruntime_max_abs_err"] <= 1e-4 and par["tract_max_abs_err"] <= 1e-4
    # the device's contract is still the layout's sensor channels
    assert man["inputs"][0]["shape"] == [1, 10, 40] and man["architecture"].endswith("-peak20c0")
    want = evaluate_run(run_dir, [str(sim_hipexo)], ["SIM005"])
    got = evaluate_exported(out, [str(sim_hipexo)], ["SIM005"])
    assert abs(got["phase_rmse_pct"] - want["phase_rmse_pct"]) < 1e-3
    model = model_from_checkpoint(load_checkpoint(run_dir / "ckpt" / "best.pt"))
    assert model.backbone.peaks.channels == [0]
    r = subprocess.run([str(exo_edge()), "bench", "--model", str(out), "--iters", "30", "--warmup", "5", "--json"],
                       check=True, capture_output=True, text=True)
    b = json.loads(r.stdout.strip().splitlines()[-1])
    assert b["input"] == [1, 10, 40] and b["iters"] == 30 and 0 < b["p50_us"] <= b["max_us"]
    # the streaming embedding reads the sensor channels only, so the whole graph runs, and says why
    assert b["streaming_embedding"] is False and b["streaming_note"]
