"""The wearer shifts do what they say on synthetic signals, and `exo-train robustness` scores a
model and the reference estimators on every shift, resumably."""
import json
import math

import numpy as np
import pytest

from exo_train import data as D
from exo_train import robustness as R


def _session(n=2000, rate_hz=100.0, seed=0):
    """A hipexo10 session of sinusoidal walking at 1 stride/s with white noise."""
    rng = np.random.default_rng(seed)
    t = np.arange(n) / rate_hz
    phase = (t % 1.0).astype(np.float32)
    names = D.LAYOUTS["hipexo10"]
    x = np.zeros((len(names), n))
    x[names.index("hip_l_pos_rad")] = 0.4 * np.sin(2 * np.pi * t)
    x[names.index("hip_r_pos_rad")] = 0.4 * np.sin(2 * np.pi * t + np.pi)
    x[names.index("hip_l_vel_rad_s")] = 0.4 * 2 * np.pi * np.cos(2 * np.pi * t)
    x[names.index("hip_r_vel_rad_s")] = -0.4 * 2 * np.pi * np.cos(2 * np.pi * t)
    x[names.index("pelvis_acc_y")] = -9.81 + 1.5 * np.sin(4 * np.pi * t)
    x[names.index("pelvis_gyro_z")] = 0.3 * np.sin(2 * np.pi * t)
    x += 0.01 * rng.standard_normal(x.shape)
    rate = np.full(n, 1.0 / rate_hz, np.float32)
    return D.Session("S1", "a", x.astype(np.float32), phase, rate, np.zeros(n, np.int8), np.zeros(n, bool))


def _shift(key):
    return next(s for s in R.shifts("hipexo10") if s.key == key)


def test_offsets_gains_biases_and_dead_channels():
    s = _session()
    names = D.LAYOUTS["hipexo10"]
    hl, hr, vl = names.index("hip_l_pos_rad"), names.index("hip_r_pos_rad"), names.index("hip_l_vel_rad_s")
    rng = np.random.default_rng(0)
    both = R.apply(_shift("offset-both-0.2"), s, "hipexo10", 100.0, rng)
    np.testing.assert_allclose(both.x[[hl, hr]] - s.x[[hl, hr]], 0.2, atol=1e-6)
    left = R.apply(_shift("offset-left-0.2"), s, "hipexo10", 100.0, rng)
    np.testing.assert_allclose(left.x[hl] - s.x[hl], 0.2, atol=1e-6)
    np.testing.assert_array_equal(left.x[hr], s.x[hr])
    g = R.apply(_shift("gain+20"), s, "hipexo10", 100.0, rng)
    np.testing.assert_allclose(g.x[[hl, vl]], 1.2 * s.x[[hl, vl]], rtol=1e-6)
    gb = R.apply(_shift("gyro-bias-0.05"), s, "hipexo10", 100.0, rng)
    gyro = [names.index(f"pelvis_gyro_{a}") for a in "xyz"]
    np.testing.assert_allclose(gb.x[gyro] - s.x[gyro], 0.05, atol=1e-6)
    dead = R.apply(_shift("dead-pelvis_acc_y"), s, "hipexo10", 100.0, rng)
    assert (dead.x[names.index("pelvis_acc_y")] == 0).all()
    # Labels untouched by every sensor shift.
    for d in (both, left, g, gb, dead):
        assert d.phase is s.phase and d.rate is s.rate


def test_a_mounting_rotation_turns_both_imu_vectors_and_keeps_their_norm():
    s = _session()
    names = D.LAYOUTS["hipexo10"]
    acc = [names.index(f"pelvis_acc_{a}") for a in "xyz"]
    r = R.apply(_shift("rot-z-10"), s, "hipexo10", 100.0, np.random.default_rng(0))
    np.testing.assert_allclose(np.linalg.norm(r.x[acc], axis=0), np.linalg.norm(s.x[acc], axis=0), rtol=1e-5)
    # Gravity on −y, 10° about z: part of it moves to x.
    ratio = np.mean(r.x[acc[0]]) / np.mean(s.x[acc[1]])
    assert ratio == pytest.approx(-math.sin(math.radians(10)), abs=0.01)
    np.testing.assert_allclose(R.rotation("x", 90) @ [0, 1, 0], [0, 0, 1], atol=1e-12)


def test_noise_x2_doubles_the_noise_level():
    s = _session(n=20000)
    names = D.LAYOUTS["hipexo10"]
    c = names.index("pelvis_acc_x")  # pure white noise of 0.01
    before = R.noise_std(s.x[c].astype(np.float64))
    assert before == pytest.approx(0.01, rel=0.1)
    n = R.apply(_shift("noise-x2"), s, "hipexo10", 100.0, np.random.default_rng(1))
    assert np.std(n.x[c]) == pytest.approx(0.02, rel=0.1)


def test_a_cadence_warp_is_the_same_walking_faster():
    s = _session(n=3000)
    f = R.apply(_shift("cadence+15"), s, "hipexo10", 100.0, np.random.default_rng(0))
    assert len(f) == pytest.approx(len(s) / 1.15, abs=1)
    # 1.15 strides per second now: the phase advances 1.15× as fast, the rate label with it.
    np.testing.assert_allclose(f.rate, 1.15 / 100.0, rtol=1e-5)
    dphi = np.diff(f.phase.astype(np.float64)) % 1.0
    assert np.median(dphi) == pytest.approx(1.15 / 100.0, rel=1e-3)
    names = D.LAYOUTS["hipexo10"]
    vl = names.index("hip_l_vel_rad_s")
    assert np.max(np.abs(f.x[vl])) == pytest.approx(1.15 * np.max(np.abs(s.x[vl])), rel=0.03)
    # The accelerometer keeps gravity and scales its motion part by 1.15².
    ay = names.index("pelvis_acc_y")
    assert np.mean(f.x[ay]) == pytest.approx(-9.81, abs=0.05)
    amp = lambda v: np.percentile(v, 99) - np.percentile(v, 1)  # noqa: E731
    assert amp(f.x[ay][200:-200]) == pytest.approx(1.15 ** 2 * amp(s.x[ay][200:-200]), rel=0.05)


def test_robustness_scores_every_row_and_resumes(sim_hipexo, tmp_path):
    from exo_train.cli import main
    from exo_train.train import RunConfig, run

    fit = tmp_path / "fit"
    run(RunConfig(data=[str(sim_hipexo)], out=str(fit), budget="ci", window=50, epochs=1, progress=False,
                  train_subjects=["SIM001", "SIM002", "SIM003"], val_subjects=["SIM004"],
                  test_subjects=["SIM005", "SIM006"]))
    out = tmp_path / "rob"
    argv = ["robustness", "--data", str(sim_hipexo), "--subjects", "SIM005", "SIM006", "--model", f"tiny={fit}",
            "--only", "offset-both-0.2", "cadence+15", "one channel dead (reads 0)", "--stride", "5",
            "--out", str(out)]
    assert main(argv) == 0
    summary = json.loads((out / "robustness.json").read_text())
    keys = [ln["shift"] for ln in summary["table"]]
    assert keys[:3] == ["clean", "offset-both-0.2", "cadence+15"] and len(keys) == 3 + 10
    for ln in summary["table"]:
        assert set(ln["rows"]) == {"tiny", "tbe-oracle", "tbe"}
        for name, d in ln["rows"].items():
            if name == "tbe" and ln["shift"] == "dead-hip_l_pos_rad":
                # The detector reads that channel: no estimate at all.
                assert not np.isfinite(d["phase_rmse_pct"])
                continue
            assert np.isfinite(d["phase_rmse_pct"]) and set(d["by_subject"]) == {"SIM005", "SIM006"}, (name, ln["shift"])
    clean = summary["table"][0]["rows"]
    assert all(d["relative_pct"] == 0 for d in clean.values())
    # The oracle reads the labels: a sensor offset does not move it, the cadence warp does.
    assert summary["table"][1]["rows"]["tbe-oracle"]["relative_pct"] == pytest.approx(0, abs=1e-9)
    assert summary["table"][2]["rows"]["tbe-oracle"]["relative_pct"] != 0
    report = (out / "report.md").read_text()
    assert "no estimate" in report
    assert "| hip encoder offset, both hips | 0.2 rad |" in report and (out / "robustness.png").exists()
    # Resumed: every result is read back, nothing is scored again.
    stamps = {p: p.stat().st_mtime_ns for p in (out / "results").rglob("*.json")}
    assert len(stamps) == 3 * 13
    assert main(argv) == 0
    assert {p: p.stat().st_mtime_ns for p in (out / "results").rglob("*.json")} == stamps


def test_random_shifts_change_only_what_they_say():
    import torch

    names = D.LAYOUTS["hipexo10"]
    s = _session(n=400)
    x = torch.from_numpy(np.stack([s.x[:, i:i + 100] for i in range(0, 300, 50)])).to(torch.float32)
    gen = torch.Generator().manual_seed(0)
    y = R.random_shifts(x, "hipexo10", 1.0, gen)
    assert y.shape == x.shape and not torch.equal(x, y)
    acc = [names.index(f"pelvis_acc_{a}") for a in "xyz"]
    # The rotation keeps each accelerometer vector's length up to the bias (≤ a few 0.3 m/s²).
    d = (y[:, acc].norm(dim=1) - x[:, acc].norm(dim=1)).abs()
    assert float(d.max()) < 1.5
    # Offsets within ±0.4 rad, the same offset and gain over a window.
    hl = names.index("hip_l_pos_rad")
    off = (y[:, hl] - x[:, hl])
    assert float(off.abs().max()) < 0.4 * 1.2 + 0.5
    assert R.random_shifts(x, "hipexo10", 0.0, gen).allclose(x, atol=1e-6)


def test_random_dead_kills_one_channel_per_hit_window_and_nothing_else():
    import torch

    gen = torch.Generator().manual_seed(1)
    x = torch.randn(400, 10, 50) + 5.0  # no sample of a live channel reads 0 or repeats
    y = R.random_dead(x, 0.5, gen)
    changed = (y != x).any(dim=2)  # [B, C]
    per_window = changed.sum(dim=1)
    assert int(per_window.max()) == 1  # one channel at most
    hit = per_window == 1
    assert 140 < int(hit.sum()) < 260  # about half of the windows
    for b in torch.nonzero(hit).flatten().tolist()[:60]:
        c = int(torch.nonzero(changed[b]).flatten()[0])
        d = torch.nonzero(y[b, c] != x[b, c]).flatten()
        t0 = int(d[0])
        tail = y[b, c, t0:]
        # Dead from t0 to the window's end: all zero, or stuck at the last live value.
        assert bool((tail == tail[0]).all())
        assert float(tail[0]) == 0.0 or (t0 > 0 and float(tail[0]) == float(x[b, c, t0 - 1]))
    assert torch.equal(R.random_dead(x, 0.0, gen), x)


def test_a_fit_with_dead_channel_augmentation_records_it(sim_hipexo, tmp_path):
    from exo_train.train import RunConfig, run

    out = tmp_path / "fit"
    run(RunConfig(data=[str(sim_hipexo)], out=str(out), budget="ci", window=50, epochs=1, progress=False,
                  train_subjects=["SIM001", "SIM002", "SIM003"], val_subjects=["SIM004"],
                  test_subjects=["SIM005"], dead_aug=0.5))
    assert json.loads((out / "config.json").read_text())["run"]["dead_aug"] == 0.5


def test_a_fit_with_wearer_shift_augmentation_runs_and_records_it(sim_hipexo, tmp_path):
    from exo_train.train import RunConfig, load_checkpoint, run

    out = tmp_path / "fit"
    run(RunConfig(data=[str(sim_hipexo)], out=str(out), budget="ci", window=50, epochs=1, progress=False,
                  train_subjects=["SIM001", "SIM002", "SIM003"], val_subjects=["SIM004"],
                  test_subjects=["SIM005"], shift_aug=1.0))
    cfg = json.loads((out / "config.json").read_text())
    assert cfg["run"]["shift_aug"] == 1.0
    assert load_checkpoint(out / "ckpt" / "best.pt")["model"]


def test_fold_models_score_each_subject_with_the_model_that_never_saw_it(sim_hipexo, tmp_path):
    """`--fold-model` over a benchmark's run folders: on the clean recordings, every sample, each
    subject's figure is the benchmark's own held-out figure for it."""
    from exo_train.benchmark import run_benchmark
    from exo_train.cli import main

    bench = tmp_path / "bench"
    res = run_benchmark([str(sim_hipexo)], bench, budget="ci", methods=["tcn"], windows=[100], folds=2,
                        log=lambda m: None, epochs=1)
    out = tmp_path / "rob"
    assert main(["robustness", "--data", str(sim_hipexo), "--fold-model", f"tcn={bench / 'runs' / 'tcn-w100'}",
                 "--folds", str(bench / "folds.json"), "--no-reference", "--only", "gyro-bias-0.05", "--stride", "1",
                 "--out", str(out)]) == 0
    clean = json.loads((out / "robustness.json").read_text())["table"][0]["rows"]["tcn"]["by_subject"]
    want = {s: m["phase_rmse_pct"] for s, m in res["tcn"][100].items()}
    assert clean == pytest.approx(want, rel=1e-6)
