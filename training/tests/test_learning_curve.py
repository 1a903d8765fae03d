"""`training/bench/learning_curve.py`: the wearer's trial order, the minute budgets and the report."""
import json
import sys
from pathlib import Path

import numpy as np
import pytest

from exo_train import data as D

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "bench"))
import learning_curve as LC  # noqa: E402


def _s(name: str, n: int) -> D.Session:
    z = np.zeros(n, dtype=np.float32)
    return D.Session("AB", name, np.zeros((10, n), np.float32), z, z, np.zeros(n, np.int8), np.zeros(n, bool))


def test_the_last_repetition_of_every_circuit_is_held_out_and_clips_stay_together():
    ss = [_s(n, 100 * 60) for n in ("ZI_CW_1", "ZI_CW_2", "ZI_CW_3", "BT_CCW_1_clip1", "BT_CCW_1_clip2",
                                    "BT_CCW_2", "BT_CCW_3_clip1", "BT_CCW_3_clip2", "warmup")]
    order, held = LC.walking_order(ss)
    assert sorted(held) == ["BT_CCW_3", "ZI_CW_3"]
    # Round-robin by repetition; a trial without a number is its own circuit (nothing held out).
    assert order == ["BT_CCW_1", "ZI_CW_1", "warmup", "BT_CCW_2", "ZI_CW_2"]
    # BT_CCW_1 is two 1-minute clips: one trial of 2 minutes.
    assert LC.first_minutes(ss, order, 1, 100.0) == ["BT_CCW_1"]
    assert LC.first_minutes(ss, order, 2, 100.0) == ["BT_CCW_1"]
    assert LC.first_minutes(ss, order, 2.5, 100.0) == ["BT_CCW_1", "ZI_CW_1"]
    assert LC.first_minutes(ss, order, float("inf"), 100.0) == order


def test_the_report_is_relative_to_each_subjects_base(tmp_path):
    rows = [{"subject": s, "base": {"phase_rmse_pct": b},
             "adapted": {"all@1": {"phase_rmse_pct": b * f1, "minutes_used": 1.2},
                         "all@5": {"phase_rmse_pct": b * f5, "minutes_used": 5.1}}}
            for s, b, f1, f5 in (("A", 4.0, 0.9, 0.6), ("B", 5.0, 1.1, 0.8))]
    summary = LC.report(rows, ["all"], [1, 5], tmp_path, 60.0)
    c = summary["curve"]["all"]
    assert c["1"]["relative_pct"] == pytest.approx(0.0)  # −10 % and +10 %
    assert c["1"]["worst_relative_pct"] == pytest.approx(10.0)
    assert c["5"]["relative_pct"] == pytest.approx(-30.0)
    text = (tmp_path / "report.md").read_text()
    assert "| all | 5 | 3.20 ± 1.13 | -30.0 % | -20.0 % | 2 / 2 | 5.1 |" in text
    assert json.loads((tmp_path / "summary.json").read_text())["base"] == {"A": 4.0, "B": 5.0}


def test_method_specs_set_fine_tune_arguments_and_bad_ones_are_refused():
    assert LC.parse_method("all") == ("all", {})
    assert LC.parse_method("input:select=0") == ("input", {"select": False})
    assert LC.parse_method("all:wise=0.5") == ("all", {"wise": 0.5})
    assert LC.parse_method("all:lr=5e-4,l2sp=0,warp=0.2,shift=1,balance=0.5,gate=0.15") == (
        "all", {"lr": 5e-4, "l2sp": 0.0, "time_warp": 0.2, "shift_aug": 1.0, "balance": 0.5, "label_gate": 0.15})
    for bad, msg in (("every", "kind"), ("all:lr", "key=value"), ("all:speed=2", "key=value"),
                     ("all:lr=fast", "not a number")):
        with pytest.raises(ValueError, match=msg):
            LC.parse_method(bad)


def test_the_nested_choice_uses_only_the_folds_validation_rows():
    def row(s, fold, base, a1, b1):
        return {"subject": s, "fold": fold, "base": {"phase_rmse_pct": base},
                "adapted": {"a@1": {"phase_rmse_pct": a1}, "b@1": {"phase_rmse_pct": b1}}}
    val = [row("V0", 0, 4.0, 3.6, 3.8), row("V1", 1, 5.0, 5.5, 4.5)]
    assert LC.nested_choice(val, 0, ["a", "b"], "1") == ("a", pytest.approx(-10.0))
    assert LC.nested_choice(val, 1, ["a", "b"], "1") == ("b", pytest.approx(-10.0))
    assert LC.nested_choice(val, 2, ["a", "b"], "1") is None  # no validation subject: no choice
    assert LC.nested_choice(val, 0, ["a", "c"], "1") is None  # a method not run on validation
    for r in val:
        r["adapted"]["base@1"] = {"phase_rmse_pct": r["base"]["phase_rmse_pct"]}
    val[0]["adapted"]["a@1"]["phase_rmse_pct"] = 4.4  # every method worse than the model
    val[0]["adapted"]["b@1"]["phase_rmse_pct"] = 4.0  # a tie with it
    assert LC.nested_choice(val, 0, ["base", "a", "b"], "1") == ("base", pytest.approx(0.0))
    assert LC.nested_choice(val, 1, ["base", "a", "b"], "1") == ("b", pytest.approx(-10.0))
    assert LC.parse_method("base") == ("base", {})


def test_the_report_lists_the_nested_picks_and_skips_partial_methods(tmp_path):
    rows = [{"subject": s, "base": {"phase_rmse_pct": 4.0},
             "adapted": {"nested@1": {"phase_rmse_pct": 3.0, "minutes_used": 1.0, "chosen": "a"},
                         **({"a@1": {"phase_rmse_pct": 3.0, "minutes_used": 1.0}} if s == "A" else {})}}
            for s in ("A", "B")]
    summary = LC.report(rows, ["nested", "a"], [1], tmp_path, 60.0, {"fold 0 @ 1 min": ("a", -12.5)})
    assert summary["curve"]["nested"]["1"]["relative_pct"] == pytest.approx(-25.0)
    assert "a" not in summary["curve"]  # run for one subject of two: no mean
    text = (tmp_path / "report.md").read_text()
    assert "| fold 0 @ 1 min | `a` | -12.5 % |" in text
