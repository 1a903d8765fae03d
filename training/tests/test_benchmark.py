"""The benchmark protocol: metric and t-test functions on hand-made numbers, parameter counts
from the configurations, the non-learned baselines on clean signals, and a `ci`-budget benchmark
of every method end to end on a tiny simulated dataset."""
import json

import numpy as np
import pytest

from exo_train import baselines as B
from exo_train import data as D
from exo_train.bench_report import marks, mean_std, paired_t, summary
from exo_train.benchmark import run_benchmark
from exo_train.methods import LABELS, METHODS
from exo_train.models import build, preset


def test_paired_t_and_marks_on_hand_made_numbers():
    a = [1.0, 2.0, 3.0, 4.0]
    b = [1.5, 2.4, 3.6, 4.3]
    # differences -0.5 -0.4 -0.6 -0.3: mean -0.45, sd 0.1291, t = -0.45 / (0.1291 / 2) = -6.971
    t, p = paired_t(a, b)
    assert t == pytest.approx(-6.9714, rel=1e-3)
    assert p == pytest.approx(0.00606, rel=2e-2)
    assert marks(p) == "**" and marks(0.0004) == "***" and marks(0.03) == "*" and marks(0.2) == "n.s."
    assert mean_std([1.0, 2.0, 3.0]) == (2.0, 1.0, 3)
    assert np.isnan(paired_t([1.0], [2.0])[1])


def test_error_shares_on_hand_made_numbers():
    from exo_train.bench_report import error_shares

    # A: 80 LW samples at 2 %, 20 SD at 8 %: squared error 320 + 1280 = 1600 over 100 samples (4 %).
    # B: 100 LW samples at 3 %: 900.
    by = {"A": {"samples": 100, "phase_rmse_pct": 4.0, "LW_samples": 80, "LW_phase_rmse_pct": 2.0,
                "SD_samples": 20, "SD_phase_rmse_pct": 8.0},
          "B": {"samples": 100, "phase_rmse_pct": 3.0, "LW_samples": 100, "LW_phase_rmse_pct": 3.0}}
    sh = error_shares(by)
    assert sh["LW"]["error_share"] == pytest.approx((320 + 900) / 2500)
    assert sh["SD"]["error_share"] == pytest.approx(1280 / 2500)
    assert sh["SD"]["sample_share"] == pytest.approx(0.1) and sh["LW"]["sample_share"] == pytest.approx(0.9)
    assert sh["SA"]["error_share"] == 0.0
    m, sd, n = sh["without_SD_phase_rmse_pct"]  # A: sqrt(320 / 80) = 2, B: 3
    assert (m, n) == (pytest.approx(2.5), 2) and sd == pytest.approx(np.std([2.0, 3.0], ddof=1))


def test_the_bar_compares_a_method_on_the_subjects_both_have():
    from exo_train.bench_report import bar_lines, summary

    res = {"tctst-pre": {100: {"A": {"phase_rmse_pct": 4.0, "rate_mae_pct": 0.1}, "B": {"phase_rmse_pct": 6.0, "rate_mae_pct": 0.1}}},
           "tcn": {100: {"A": {"phase_rmse_pct": 4.5, "rate_mae_pct": 0.1}}}}  # TCN has only A so far
    lines = bar_lines(summary(res)["aggregate"], "100", "tctst-pre", 4.5, results=res)
    row = next(line for line in lines if line.startswith("| TCN |"))
    assert row == "| TCN | 4.50 | 4.00 | 1 | yes |"  # 4.0 on A, not the 5.0 over A and B
    assert next(line for line in lines if "absolute bar" in line) == "| absolute bar | 4.50 | 5.00 | 2 | no (short by 0.50 points) |"


def test_lookback_figure_pairs_each_look_back_with_the_reference_on_the_same_subjects(tmp_path):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from exo_train.bench_report import (_lookback_plot, lookback_deltas, lookback_lines, lookback_summary,
                                        reference_window)

    def r(x):
        return {"phase_rmse_pct": x, "rate_mae_pct": 0.05}

    res = {"tcn": {100: {"A": r(4.0), "B": r(6.0), "C": r(5.0)}, 50: {"B": r(6.5)}, 200: {"A": r(3.5), "C": r(5.0)}},
           "tbe": {100: {"A": r(9.0), "B": r(9.0)}, 150: {"A": r(8.0), "B": r(10.0)}},
           "patchtst": {100: {"A": r(1.0)}}}  # one look-back only: not in the figure nor the count
    assert reference_window(res, list(res)) == 100  # 5 results at 100 against 2 at 150 and 200
    d = lookback_deltas(res, "tcn", 100)
    assert d[50] == pytest.approx([0.5]) and d[200] == pytest.approx([-0.5, 0.0]) and d[100] == [0.0] * 3
    # 6.5 at 50 is 1.5 above the mean at 100, but only 0.5 above the same subject at 100.
    assert lookback_deltas(res, "tbe", 100)[150] == pytest.approx([-1.0, 1.0])
    assert reference_window({"tcn": {100: {"A": r(1.0)}}}, ["tcn"]) is None
    # A tie among the multi-look-back methods goes to the look-back the other methods were run at.
    tied = {"tcn": {50: {"A": r(1.0)}, 100: {"A": r(1.0)}}, "patchtst": {100: {"A": r(1.0)}}}
    assert reference_window(tied, list(tied)) == 100
    assert reference_window({"tcn": tied["tcn"]}, ["tcn"]) == 50
    lb = lookback_summary(res)
    assert lb["reference"] == 100 and set(lb["methods"]) == {"tcn", "tbe"}
    c = lb["methods"]["tcn"]["200"]
    assert (c["mean"], c["n"]) == (pytest.approx(-0.25), 2) and c["std"] == pytest.approx(np.std([-0.5, 0.0], ddof=1))
    assert c["t"] == pytest.approx(paired_t([3.5, 5.0], [4.0, 5.0])[0])
    assert lb["methods"]["tcn"]["50"]["n"] == 1 and "100" not in lb["methods"]["tcn"]
    table = lookback_lines(lb, [50, 100, 150, 200], {"tcn": "TCN"})
    assert "| TCN | +0.50 (1) | – | -0.25 ± 0.35 (2, n.s.) |" in table
    assert _lookback_plot(tmp_path / "f.png", res, list(res), plt) and (tmp_path / "f.png").stat().st_size > 0
    assert not _lookback_plot(tmp_path / "g.png", {"patchtst": res["patchtst"]}, ["patchtst"], plt)
    assert not (tmp_path / "g.png").exists()
    # The per-subject figures: the look-back where the proposed method has the most subjects; of
    # ties, the one with the most results of all methods.
    from exo_train.bench_report import proposed_window

    tie = {"tcn": {50: {"A": r(1.0), "B": r(1.0)}, 100: {"A": r(1.0), "B": r(1.0)}},
           "tbe": {100: {"A": r(1.0), "B": r(1.0)}}}
    assert proposed_window(tie, [50, 100], "tcn") == 100
    assert proposed_window(res, [50, 100, 200], "tcn") == 100 and proposed_window(res, [50], "ao") == 50


def test_each_pretraining_variant_has_its_own_folder():
    from pathlib import Path

    from exo_train.methods import METHODS
    from exo_train.results import pretrain_dir

    pre = {m: pretrain_dir(Path("R"), over, 100, 2) for m, (_, over) in METHODS.items() if over.get("pretrain")}
    assert pre["tctst-pre"] == Path("R/runs/pretrain-tcn-w100/fold2")
    assert pre["tctst-pre-mid"] == Path("R/runs/pretrain-tcn-mid-w100/fold2")
    assert pre["tctst-pre-vpos"] == Path("R/runs/pretrain-tcn-vpos-w100/fold2")
    # A fit-only option (the weight average) shares its recipe's pre-training; anything that
    # changes the pre-trained model gets its own folder.
    assert pre["tctst-pre-vpos-ema"] == pre["tctst-pre-vpos"] == pre["tctst-pre-vpos-avg-warp"]
    assert pre["tctst-prew-vpos-avg-warp"] == Path("R/runs/pretrain-tcn-vpos-warp20-w100/fold2")
    # peak channels in the fit only share the recipe's pre-training; in the pre-training too, their own
    assert pre["tctst-pre-vpos-avg-warp-peak"] == pre["tctst-pre-vpos"]
    assert pre["tctst-prepk-vpos-avg-warp-peak"] == Path("R/runs/pretrain-tcn-vpos-peak100angle-w100/fold2")
    model_keys = lambda m: tuple(str(METHODS[m][1].get(k)) for k in ("embedding", "preset", "channel_pos",
                                                                      "pretrain_warp", "pretrain_peaks"))
    assert len(set(pre.values())) == len({model_keys(m) for m in pre})


def test_the_size_table_appears_with_a_second_model_size_only():
    from exo_train.bench_report import size_lines

    def a(rmse):
        return {"phase_rmse_pct": (rmse, 0.5, 8), "stable_phase_rmse_pct": (rmse - 1, 0.4, 8),
                "transition_phase_rmse_pct": (rmse + 1, 0.6, 8)}
    agg = {"tctst": {"100": a(5.3)}, "tctst-pre": {"100": a(5.2)}}
    assert size_lines(agg, "100") == []
    agg["tctst-mid"] = {"100": a(4.9)}
    rows = [r for r in size_lines(agg, "100") if r.startswith("| TCTST")]
    assert rows == ["| TCTST, no pre-training | 96 | 4 | 4 | 5.30 ± 0.50 | 4.30 ± 0.40 | 6.30 ± 0.60 | 8 |",
                    "| TCTST, no pre-training, E 192 (Table II row 2) | 192 | 6 | 6 | 4.90 ± 0.50 | 3.90 ± 0.40 | "
                    "5.90 ± 0.60 | 8 |",
                    "| TCTST + pre-training (proposed) | 96 | 4 | 4 | 5.20 ± 0.50 | 4.20 ± 0.40 | 6.20 ± 0.60 | 8 |"]


def test_summary_aggregates_over_subjects_and_tests_against_the_proposed():
    res = {
        "tctst-pre": {100: {"A": {"phase_rmse_pct": 2.0, "rate_mae_pct": 0.1},
                            "B": {"phase_rmse_pct": 3.0, "rate_mae_pct": 0.2},
                            "C": {"phase_rmse_pct": 2.5, "rate_mae_pct": 0.1}}},
        "tbe": {100: {"A": {"phase_rmse_pct": 6.0, "rate_mae_pct": 0.3},
                      "B": {"phase_rmse_pct": 7.5, "rate_mae_pct": 0.4},
                      "C": {"phase_rmse_pct": 6.4, "rate_mae_pct": 0.35}}},
    }
    s = summary(res)
    m, sd, n = s["aggregate"]["tctst-pre"]["100"]["phase_rmse_pct"]
    assert (m, n) == (2.5, 3) and sd == pytest.approx(0.5)
    tt = s["t_tests"]["100"]["tbe"]["phase_rmse_pct"]
    assert tt["n"] == 3 and tt["t"] < 0 and tt["p"] < 0.05


def test_parameter_counts_match_the_configurations():
    c = preset("paper", arch="bilstm", n_channels=21, window=100)
    H, C = c.lstm_hidden, 21
    lstm = 2 * (4 * H * (C + H) + 8 * H) + (c.lstm_layers - 1) * 2 * (4 * H * (2 * H + H) + 8 * H)
    ffn = (2 * H * 128 + 128) + (128 * 3 + 3)
    assert sum(p.numel() for p in build(c).parameters()) == lstm + ffn
    t = preset("paper", arch="tcn", n_channels=21, window=100)
    conv = (21 * 32 * 3 + 32) + (32 * 64 * 3 + 64) + (64 * 25 * 384 + 384)
    assert sum(p.numel() for p in build(t).parameters()) == conv + (384 * 128 + 128) + (128 * 3 + 3)


def test_time_based_estimation_is_exact_on_a_steady_rhythm():
    ev = np.arange(0, 1000, 100)
    phi, rate = B.tbe(1000, ev)
    assert np.isnan(phi[:100]).all()
    i = np.arange(150, 900)
    assert np.allclose(phi[i], (i % 100) / 100) and np.allclose(rate[i], 0.01)
    # The causal detector finds the peaks of a sinusoidal hip angle, each reported 3 samples late.
    x = np.sin(2 * np.pi * np.arange(2000) / 110.0)
    found = B.peak_events(x, 100.0)
    peaks = np.arange(27, 2000, 110)  # sin peaks at 110/4 = 27.5
    assert len(found) >= len(peaks) - 1
    assert np.all(np.abs(found[: len(peaks) - 1] - peaks[: len(found)][: len(peaks) - 1] - 3) <= 2)


def test_ci_benchmark_runs_every_method_and_writes_the_report(tmp_path, sim_hipexo):
    out = tmp_path / "bench"
    methods = ["tctst-pre", "tctst", "bilstm", "tcn", "patchtst", "tbe", "tbe-oracle", "ao"]
    res = run_benchmark([str(sim_hipexo)], out, budget="ci", methods=methods, windows=[50], folds=2,
                        log=lambda m: None, epochs=1, bar_pct=4.0)
    for m in methods:
        assert set(res[m][50]) == set(D.load([str(sim_hipexo)]).subjects), m  # every subject tested once
        for s, r in res[m][50].items():
            assert 0 <= r["phase_rmse_pct"] <= 50 and np.isfinite(r["rate_mae_pct"]), (m, s, r)
    # Oracle heel strikes beat the real-time detector; both are real estimates.
    mean = lambda m: np.mean([r["phase_rmse_pct"] for r in res[m][50].values()])
    assert mean("tbe-oracle") <= mean("tbe") + 1e-9
    report = (out / "report.md").read_text()
    for needle in ("Tables II–III", "Per terrain", "Table IV", "TCTST + pre-training (proposed)", "fig8_heatmap.png"):
        assert needle in report, needle
    assert (out / "fig8_heatmap.png").exists()
    s = json.loads((out / "summary.json").read_text())
    assert "t_tests" in s and "tbe" in s["t_tests"]["50"]
    # Each learned fold's cost is kept with its result (the cost table outlives the runs).
    c = s["costs"]["tctst-pre"]["50"]["0"]
    assert c["params"] > 0 and c["epochs"] >= 1 and c["train_seconds"] > 0 and c["pretrain_seconds"] > 0
    # CPU time as well (what a pause does not inflate), shown beside the wall time.
    assert c["train_cpu_seconds"] > 0 and c["pretrain_cpu_seconds"] > 0
    assert "CPU min per fold" in report
    assert "tbe" not in s["costs"] and "### Cost" in report
    # The epoch cap of this call is recorded with every learned fold and shown in the cost table.
    assert c["epochs_cap"] == 1 and "(capped at 1 in 2 of 2 folds)" in report
    # The bar: against the oracle, every learned baseline and the absolute figure.
    assert "### The bar" in report and "absolute bar | 4.00" in report
    for m in ("tbe-oracle", "tctst", "bilstm", "tcn", "patchtst"):
        assert f"| {LABELS[m]} |" in report.split("### The bar")[1], m
    # Every per-subject number also as Parquet, equal to the JSON.
    import pyarrow.parquet as pq

    t = pq.read_table(out / "results.parquet").to_pylist()
    assert len(t) == len(methods) * len(D.load([str(sim_hipexo)]).subjects)
    row = next(r for r in t if r["method"] == "tcn")
    assert row["phase_rmse_pct"] == res["tcn"][50][row["subject"]]["phase_rmse_pct"] and row["fold"] in (0, 1)
    # Resumable: a second call finds every result on disk and does no work.
    before = {p.name: p.stat().st_mtime for p in (out / "results").glob("*.json")}
    run_benchmark([str(sim_hipexo)], out, budget="ci", methods=methods, windows=[50], folds=2, log=lambda m: None,
                  epochs=1)
    assert {p.name: p.stat().st_mtime for p in (out / "results").glob("*.json")} == before
    assert set(METHODS) >= set(methods)
    # A second report against another method stands beside the main one; the results are the same.
    main_report = (out / "report.md").read_text()
    vs = tmp_path / "vs-tctst"
    run_benchmark([str(sim_hipexo)], out, budget="ci", methods=methods, windows=[50], folds=2, log=lambda m: None,
                  report_only=True, proposed="tctst", report_dir=vs, bar_pct=4.0)
    assert (out / "report.md").read_text() == main_report
    other = (vs / "report.md").read_text()
    assert "TCTST, no pre-training (proposed)" in other and "the paper's proposed method" in other
    assert "Paired t-tests, TCTST, no pre-training (proposed) vs each" in other
    t2 = json.loads((vs / "summary.json").read_text())["t_tests"]["50"]
    assert "tctst-pre" in t2 and "tctst" not in t2
    assert (vs / "fig8_heatmap.png").exists() and (vs / "results.parquet").exists()
    with pytest.raises(ValueError, match="unknown method 'nope'"):
        run_benchmark([str(sim_hipexo)], out, budget="ci", methods=methods, windows=[50], folds=2,
                      log=lambda m: None, report_only=True, proposed="nope")


def test_only_folds_runs_the_given_folds_and_the_report_covers_every_result(tmp_path, sim_hipexo):
    out = tmp_path / "bench"
    subjects = D.load([str(sim_hipexo)]).subjects
    res = run_benchmark([str(sim_hipexo)], out, budget="ci", methods=["tbe"], windows=[50], folds=2,
                        log=lambda m: None, only_folds=[1])
    assert sorted(p.name for p in (out / "results").glob("*.json")) == ["tbe-w50-fold1.json"]
    fold1 = json.loads((out / "folds.json").read_text())[1]["test"]
    assert set(res["tbe"][50]) == set(fold1) and len(fold1) < len(subjects)
    # Another process's fold lands in the same folder; the report then has every subject.
    res = run_benchmark([str(sim_hipexo)], out, budget="ci", methods=["tbe"], windows=[50], folds=2,
                        log=lambda m: None, only_folds=[0])
    assert set(res["tbe"][50]) == set(subjects)
    with pytest.raises(ValueError, match="folds 1–2"):
        run_benchmark([str(sim_hipexo)], out, budget="ci", methods=["tbe"], windows=[50], folds=2,
                      log=lambda m: None, only_folds=[2])
    # More folds than subjects would leave a fold with no test subject: refused, with the range.
    n = len(subjects)
    with pytest.raises(ValueError, match=f"{n + 1} folds of {n} subjects: choose 2–{n}"):
        run_benchmark([str(sim_hipexo)], out, budget="ci", methods=["tbe"], windows=[50], folds=n + 1,
                      log=lambda m: None)


def test_learned_runs_log_a_line_per_epoch(tmp_path, sim_hipexo, capsys):
    # The benchmark's output usually goes to a log file: each epoch of a learned run is a line.
    out = tmp_path / "bench"
    run_benchmark([str(sim_hipexo)], out, budget="ci", methods=["tcn"], windows=[50], folds=2,
                  log=lambda m: None, only_folds=[0])
    err = capsys.readouterr().err
    history = json.loads((out / "runs" / "tcn-w50" / "fold0" / "history.json").read_text())
    lines = [ln for ln in err.splitlines() if ln.startswith("[tcn-w50/fold0] fit epoch ")]
    assert len(lines) == len(history) >= 1
    assert f"val RMSE {history[-1]['val_phase_rmse_pct']:.2f} %" in lines[-1]


def test_a_lost_run_folder_is_restored_from_its_report_whole_folds_only(tmp_path):
    from exo_train.benchmark import restore

    cv = [(["A", "B"], ["C"], ["D", "E"]), (["D", "E"], ["C"], ["A", "B"])]
    src = tmp_path / "report"
    src.mkdir()
    (src / "folds.json").write_text(json.dumps([{"train": a, "val": b, "test": c} for a, b, c in cv]))
    m = {"phase_rmse_pct": 5.0}
    (src / "summary.json").write_text(json.dumps({"results": {
        "tcn": {"100": {"A": m, "B": m, "D": m, "E": m}},
        "tctst": {"100": {"D": m, "E": m, "A": m}},  # fold 1 lacks B: not restored
    }, "costs": {"tcn": {"100": {"0": {"params": 350000, "epochs": 13, "train_seconds": 60.0},
                                 "1": {"params": 350000, "epochs": 15, "train_seconds": 84.0}}}}}))
    out = tmp_path / "run"
    (out / "results").mkdir(parents=True)
    assert restore(src, out, cv) == 3
    names = sorted(p.name for p in (out / "results").glob("*.json"))
    assert names == ["tcn-w100-fold0.json", "tcn-w100-fold1.json", "tctst-w100-fold0.json"]
    r = json.loads((out / "results" / "tcn-w100-fold1.json").read_text())
    assert r["window"] == 100 and r["fold"] == 1 and sorted(r["subjects"]) == ["A", "B"]
    assert r["cost"]["epochs"] == 15
    # The cost table outlives the run folders: it is read from the result files.
    from exo_train.bench_report import cost_lines
    from exo_train.results import costs

    row = [x for x in cost_lines(costs(out), ["tcn", "tctst", "tbe"], 100) if x.startswith("| TCN")]
    assert row == ["| TCN | 0.35 M | 1.2 | 14 | — | — | 2 |"]  # results older than the CPU figure
    assert restore(src, out, cv) == 0  # never over an existing result
    with pytest.raises(ValueError, match="other folds"):
        restore(src, out, [cv[1], cv[0]])
    with pytest.raises(ValueError, match="not a benchmark report"):
        restore(tmp_path / "nowhere", out, cv)


def test_training_subjects_study_averages_seeds_and_pairs_by_subject(tmp_path):
    """`training/bench/training_subjects.py` on hand-made benchmark folders: two runs of 3
    training subjects averaged per subject, paired against the one run of 4."""
    import subprocess
    import sys
    from pathlib import Path

    def folder(name, n_train, rmse):
        d = tmp_path / name
        d.mkdir()
        subjects = sorted(rmse)
        train = [f"T{i}" for i in range(n_train)]
        (d / "folds.json").write_text(json.dumps([{"train": train, "val": ["V"], "test": [s]} for s in subjects]))
        res = {"tcn": {"100": {s: {"phase_rmse_pct": v} for s, v in rmse.items()}}}
        (d / "summary.json").write_text(json.dumps({"results": res}))
        return d

    a = folder("f3-s0", 3, {"A": 5.0, "B": 6.0, "C": 4.0})
    b = folder("f3-s1", 3, {"A": 6.0, "B": 6.0, "C": 5.0})
    c = folder("f4", 4, {"A": 5.0, "B": 5.0, "C": 4.0})
    script = Path(__file__).resolve().parents[1] / "bench" / "training_subjects.py"
    out = tmp_path / "ts"
    r = subprocess.run([sys.executable, str(script), str(c), str(a), str(b), "--methods", "tcn", "--out", str(out)],
                       capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    rows = json.loads((tmp_path / "ts.json").read_text())["methods"]["tcn"]
    assert [x["train_subjects"] for x in rows] == [3, 4]
    # 3 subjects: per subject 5.5, 6.0, 4.5 (mean of the two seeds) → mean 5.333; minus 4's 5, 5, 4.
    assert rows[0]["by_subject"] == {"A": 5.5, "B": 6.0, "C": 4.5}
    assert rows[0]["mean"] == pytest.approx(16 / 3)
    assert rows[0]["minus_4_mean"] == pytest.approx((0.5 + 1.0 + 0.5) / 3)
    assert rows[0]["t"] == pytest.approx(paired_t([5.5, 6.0, 4.5], [5.0, 5.0, 4.0])[0])
    assert rows[1]["t"] is None and rows[1]["minus_4_mean"] == 0.0
    assert (tmp_path / "ts.png").stat().st_size > 0
    # Folds of different training-set sizes in one folder are refused with the folder named.
    bad = folder("mixed", 3, {"A": 5.0})
    (bad / "folds.json").write_text(json.dumps([{"train": ["x"], "val": [], "test": ["A"]},
                                                {"train": ["x", "y"], "val": [], "test": ["B"]}]))
    r = subprocess.run([sys.executable, str(script), str(bad), "--out", str(out)], capture_output=True, text=True)
    assert r.returncode != 0 and "mixed" in r.stderr and "different training-set sizes" in r.stderr


def test_an_ensemble_method_averages_its_members_fold_models(tmp_path, sim_hipexo):
    """`ens-recipe-tcn2`: its members' fold runs are made first (TCN twice with the run's seed
    + 1 and + 2), then each fold's ensemble scores its test subjects — what the members' own
    fold models give with G averaged by hand."""
    from exo_train.api import metrics_of
    from exo_train.train import evaluate_model, load_checkpoint, model_from_checkpoint

    out = tmp_path / "bench"
    res = run_benchmark([str(sim_hipexo)], out, budget="ci", methods=["ens-recipe-tcn2"], windows=[100], folds=2,
                        log=lambda m: None, epochs=1, bar_pct=4.0, proposed="ens-recipe-tcn2")
    subjects = D.load([str(sim_hipexo)]).subjects
    assert set(res["ens-recipe-tcn2"][100]) == set(subjects)
    members = ["tctst-pre-vpos-avg", "tcn-s1", "tcn-s2"]
    for k in (0, 1):
        for m in members:
            assert (out / "runs" / f"{m}-w100" / f"fold{k}" / "ckpt" / "best.pt").exists(), (m, k)
    seeds = [json.loads((out / "runs" / f"{m}-w100" / "fold0" / "config.json").read_text())["run"]["seed"]
             for m in members]
    assert seeds == [0, 1, 2]
    folds = json.loads((out / "folds.json").read_text())
    s = folds[1]["test"][0]
    w = D.windows(D.load([str(sim_hipexo)], [s]), 100, 1)
    gs = [evaluate_model(model_from_checkpoint(load_checkpoint(out / "runs" / f"{m}-w100" / "fold1" / "ckpt" /
                                                               "best.pt")), w)[1] for m in members]
    want = metrics_of(w, np.mean(gs, axis=0))
    got = res["ens-recipe-tcn2"][100][s]
    assert abs(got["phase_rmse_pct"] - want["phase_rmse_pct"]) < 1e-6
    assert abs(got["rate_mae_pct"] - want["rate_mae_pct"]) < 1e-6
    report = (out / "report.md").read_text()
    assert LABELS["ens-recipe-tcn2"] + " (proposed)" in report and "### The bar" in report
    # Resumable: a second call finds the result files and makes nothing again.
    before = {p.name: p.stat().st_mtime for p in (out / "results").glob("*.json")}
    run_benchmark([str(sim_hipexo)], out, budget="ci", methods=["ens-recipe-tcn2"], windows=[100], folds=2,
                  log=lambda m: None, epochs=1)
    assert {p.name: p.stat().st_mtime for p in (out / "results").glob("*.json")} == before


def test_a_nested_method_chooses_each_fold_on_its_validation_subject_only(tmp_path, sim_hipexo):
    """`nested-ci` (TCN or TCTST): both candidates' fold runs are made (and are their methods'
    own results), each candidate's fold model is scored on the fold's validation subject, the
    lower one is chosen, and the test subjects get that candidate's figures — whatever the
    candidates score on the test subjects."""
    from exo_train.api import evaluate_run
    from exo_train.results import nested_choices

    out = tmp_path / "bench"
    res = run_benchmark([str(sim_hipexo)], out, budget="ci", methods=["nested-ci"], windows=[100], folds=2,
                        log=lambda m: None, epochs=1)
    folds = json.loads((out / "folds.json").read_text())
    choices = nested_choices(out)["nested-ci"]["100"]
    for k, f in enumerate(folds):
        c = choices[str(k)]
        assert c["validation_subjects"] == f["val"] and c["test"] == sorted(f["test"])
        val = {m: evaluate_run(out / "runs" / f"{m}-w100" / f"fold{k}", [str(sim_hipexo)], f["val"])["phase_rmse_pct"]
               for m in ("tcn", "tctst")}
        assert c["validation_phase_rmse_pct"] == pytest.approx({f"{m}@100": v for m, v in val.items()})
        chosen = min(val, key=val.get)
        assert c["choice"] == f"{chosen}@100"
        own = json.loads((out / "results" / f"{chosen}-w100-fold{k}.json").read_text())["subjects"]
        for s in f["test"]:
            assert res["nested-ci"][100][s] == own[s]
    report = (out / "report.md").read_text()
    assert "## How each figure was selected" in report and "the choice per fold" in report
