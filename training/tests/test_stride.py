"""The step-wise joint-angle predictor: the stride rule the edge shares, training, export parity
(torch, onnxruntime, tract) and the trajectory benchmark on simulated wearers."""
import json
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from exo_train import cli
from exo_train import stride as S

ROOT = Path(__file__).resolve().parents[2]


def test_events_follow_the_edge_rule_for_both_legs():
    n = 1000
    phase = (np.arange(n) / 100.0) % 1.0  # one stride per second at 100 Hz
    ev = S.events(phase, 100.0)
    assert list(ev) == [100 * k for k in range(1, 10)]
    other = S.events(phase, 100.0, offset=0.5)
    assert list(other) == [50 + 100 * k for k in range(0, 10)]
    # a NaN (no estimate) resets the rule: no event across it
    p = phase.copy()
    p[299:301] = np.nan
    assert 300 not in S.events(p, 100.0)
    # the refractory period: a wrap 0.3 s after an event is not one
    p = phase.copy()
    p[130] = 0.99
    p[131] = 0.01
    assert 131 not in S.events(p, 100.0)


def test_a_stride_curve_fills_gaps_around_the_cycle_and_refuses_sparse_strides():
    ph = (np.arange(100) + 0.5) / 100.0  # one sample in the middle of each bin
    ang = 10 * np.cos(2 * np.pi * ph)
    keep = np.ones(100, bool)
    keep[[0, 1, 98, 99]] = False  # a gap across the wrap
    c = S.stride_curve(ang[keep], ph[keep])
    assert c is not None and c.shape == (S.GRID,)
    assert np.allclose(c[keep], ang[keep])
    # the gap is interpolated from both sides of the wrap: between 10cos(0.02π·…)
    assert 9.0 < c[0] <= 10.0 and 9.0 < c[99] <= 10.0
    assert S.stride_curve(ang[:30], ph[:30]) is None  # 30 % of the bins


def test_the_predictor_starts_as_the_last_stride_and_learns_a_trend(tmp_path):
    torch.manual_seed(0)
    cfg = S.PredictorConfig(history=2, harmonics=4, hidden=16)
    m = S.StridePredictor(cfg)
    h = torch.randn(5, 2, 2, S.GRID)
    last = h[:, -1] @ m.proj.T @ m.basis.T  # the last stride, smoothed to the harmonics
    out = m(h, torch.ones(5, 2), torch.zeros(5, 1))
    assert torch.allclose(out, last, atol=1e-4)
    # strides that grow by 2° each: the trained predictor extrapolates what replaying cannot
    rng = np.random.default_rng(0)
    ph = np.arange(S.GRID) / S.GRID

    def batch(n):
        base = rng.uniform(-20, 0, (n, 1, 1, 1)) + 20 * np.cos(2 * np.pi * ph)[None, None, None]
        hh = np.concatenate([base + 2 * k for k in range(3)], axis=1).repeat(2, axis=2)
        return hh[:, :2], np.ones((n, 2)), np.zeros((n, 1)), hh[:, 2]

    model, rec = S.fit_predictor(batch(400), batch(100), cfg, epochs=60, patience=60)
    assert rec["val_rmse_deg"] < 0.5 * rec["val_last_stride_rmse_deg"], rec
    # A per-wearer fine-tune starts from the model and never ends worse than it on its
    # validation strides; the model it started from is not modified.
    before = {k: v.clone() for k, v in model.state_dict().items()}
    tuned, rec2 = S.fit_predictor(batch(50), batch(30), init=model, epochs=5, patience=5, lr=1e-2)
    assert rec2["start"] == "model" and rec2["val_rmse_deg"] <= rec2["val_start_rmse_deg"], rec2
    assert tuned.cfg.in_mean == model.cfg.in_mean
    assert all(torch.equal(before[k], v) for k, v in model.state_dict().items())


def test_stride_cli_trains_and_exports_a_graph_torch_onnxruntime_and_tract_agree_on(sim_hipexo, tmp_path):
    out = tmp_path / "stride"
    rc = cli.main(["stride", "--data", str(sim_hipexo), "--out", str(out), "--val-subjects", "SIM006",
                   "--hidden", "16", "--threads", "1"])
    assert rc == 0
    man = json.loads((out / "stride.json").read_text())
    assert man["kind"] == "StridePredictorManifest" and man["grid"] == S.GRID and man["history"] == 3
    assert man["layout"] == "hipexo10" and man["joints"] == ["hip_l_pos_rad", "hip_r_pos_rad"]
    assert [i["name"] for i in man["inputs"]] == ["history", "durations", "offset"]
    assert man["fitted_on"] == ["SIM001", "SIM002", "SIM003", "SIM004", "SIM005"]
    par = json.loads((out / "parity.json").read_text())
    assert par["onnxruntime_max_abs_err_deg"] <= S.TOL and par["tract_max_abs_err_deg"] <= S.TOL
    # the manifest's digest is the graph's
    import hashlib
    assert man["sha256"] == hashlib.sha256((out / "stride.onnx").read_bytes()).hexdigest()
    # a subject that is not in the data is an error that names it
    assert cli.main(["stride", "--data", str(sim_hipexo), "--out", str(tmp_path / "x"),
                     "--val-subjects", "AB99"]) == 2


def test_the_trajectory_benchmark_scores_every_strategy_per_subject(sim_hipexo, tmp_path):
    """The benchmark end to end on simulated wearers: a fold model trained in seconds, its
    estimated phase, every row scored, the report written; a second run resumes from disk."""
    sys.path.insert(0, str(ROOT / "training" / "bench"))
    import trajectory as T

    from exo_train.train import RunConfig, run

    runs = tmp_path / "runs"
    run(RunConfig(data=[str(sim_hipexo)], out=str(runs / "fold0"), budget="ci", arch="tcn", window=48,
                  train_subjects=["SIM001", "SIM002", "SIM003", "SIM004"], val_subjects=["SIM005"],
                  test_subjects=["SIM006"]))
    folds = tmp_path / "folds.json"
    folds.write_text(json.dumps([{"train": ["SIM001", "SIM002", "SIM003", "SIM004"], "val": ["SIM005"],
                                  "test": ["SIM006"]}]))
    out = tmp_path / "traj"
    args = ["--data", str(sim_hipexo), "--folds", str(folds), "--runs", str(runs), "--out", str(out),
            "--hidden", "16", "--threads", "1"]
    T.main(args)
    res = json.loads((out / "results" / "SIM006.json").read_text())
    assert set(res["rows"]) == set(T.ROWS)
    for r in T.ROWS:
        a = res["rows"][r]["all"]
        assert a["samples"] > 1000 and 0 < a["rmse_deg"] < 30 and -1 <= a["r"] <= 1, (r, a)
    # the planner sees the same samples in every row
    assert len({res["rows"][r]["all"]["samples"] for r in T.ROWS}) == 1
    report = (out / "report.md").read_text()
    assert "`stepwise`" in report and "SIM006" in report
    assert (out / "transition.png").exists() or "transition" not in report
    t0 = (out / "results" / "SIM006.json").stat().st_mtime
    T.main(args)
    assert (out / "results" / "SIM006.json").stat().st_mtime == t0  # resumed, not recomputed


@pytest.mark.parametrize("k", [1, 4])
def test_history_ok_matches_the_device_rule(k):
    curves = np.zeros((6, 2, S.GRID))
    st = S.Strides(np.arange(6) * 100, np.arange(1, 7) * 100, curves, np.ones(6))
    assert S.history_ok(st, 5, k)
    st.duration_s[4] = 1.7  # longer than 1.6 × the shortest
    assert S.history_ok(st, 5, k) == (k == 1)
    st.duration_s[4] = 1.0
    st.curves[5, 0, 3] = np.nan  # not binned
    assert not S.history_ok(st, 5, k)
