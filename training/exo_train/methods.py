"""The benchmark's method table: every method `exo-train benchmark` runs, by name — its kind
(`learned`, `ensemble`, `nested`, or a training-free estimator) and its `train.RunConfig`
overrides —, the seed families the report spreads over, and the report's method names. Data
only: the benchmark (`benchmark.py`) runs these, the report (`bench_report.py`) names them, and
neither imports the other for it."""
from __future__ import annotations

PROPOSED = "tctst-pre"
"""The paper's proposed method, what the report compares against unless told otherwise."""


# The shipped model's architecture and pre-training (`tctst-pre-vpos`), which its variants extend.
_RECIPE = {"arch": "tctst", "embedding": "tcn", "pretrain": True, "channel_pos": "vector"}

# name → (kind, RunConfig overrides)
METHODS: dict[str, tuple[str, dict]] = {
    "tctst-pre": ("learned", {"arch": "tctst", "embedding": "tcn", "pretrain": True}),
    "tctst": ("learned", {"arch": "tctst", "embedding": "tcn"}),
    # The same two at Table II's second size (E 192, 6 heads, 6 layers; `--budget cpu` runs `edge`).
    "tctst-pre-mid": ("learned", {"arch": "tctst", "embedding": "tcn", "pretrain": True, "preset": "mid"}),
    "tctst-mid": ("learned", {"arch": "tctst", "embedding": "tcn", "preset": "mid"}),
    # The same two with an E-vector per channel token as the positional encoding instead of the
    # paper's one value per token broadcast over E (`ModelConfig.channel_pos`).
    "tctst-pre-vpos": ("learned", _RECIPE),
    "tctst-vpos": ("learned", {"arch": "tctst", "embedding": "tcn", "channel_pos": "vector"}),
    # The shipped recipe, and TCN, keeping an average of the weights (`RunConfig.ema`); the
    # pre-training is the recipe's own (same folder).
    "tctst-pre-vpos-ema": ("learned", {**_RECIPE, "ema": 0.995}),
    "tcn-ema": ("learned", {"arch": "tcn", "ema": 0.995}),
    # The shipped recipe, its model the average of the best and the last epoch's weights
    # (`RunConfig.average_last`); the recipe's own pre-training.
    "tctst-pre-vpos-avg": ("learned", {**_RECIPE, "average_last": True}),
    # TCN and the shipped recipe with terrain-balanced training windows (`RunConfig.balance`):
    # each terrain's share of an epoch ∝ share^(1 − β), against the stair-descent error.
    "tcn-bal25": ("learned", {"arch": "tcn", "balance": 0.25}),
    "tcn-bal": ("learned", {"arch": "tcn", "balance": 0.5}),
    "tcn-bal1": ("learned", {"arch": "tcn", "balance": 1.0}),
    "tctst-pre-vpos-bal25": ("learned", {**_RECIPE, "balance": 0.25}),
    "tctst-pre-vpos-bal": ("learned", {**_RECIPE, "balance": 0.5}),
    # Time-warped training windows (`RunConfig.time_warp`, s ~ U(0.8, 1.2)): resampled only, or
    # as the same motion done s times faster (`warp_signals` "physical": rates × s, the
    # accelerometers' motion part × s²) — against the cadence of a wearer slower or faster than
    # every training subject (AB08's level-walking stride, 1.37 s, is 0.13 s longer than any
    # other's; `../shared/data/gt-hipexo/README.md`).
    "tcn-warp": ("learned", {"arch": "tcn", "time_warp": 0.2}),
    "tcn-warp3": ("learned", {"arch": "tcn", "time_warp": 0.3}),
    # Peak channels (`models.PeakFeatures`) of the labelled leg's angle: below its running
    # maximum over 1 s, samples since it. The TCTST recipe's pre-training is the one without them
    # (their tokens start from a zero position vector, `train.pretrained_backbone`).
    "tcn-warp-peak": ("learned", {"arch": "tcn", "time_warp": 0.2, "peak_features": ["angle"]}),
    "tcn-warp-peak50": ("learned", {"arch": "tcn", "time_warp": 0.2, "peak_features": ["angle"], "peak_window": 50}),
    "tctst-pre-vpos-avg-warp-peak": ("learned", {**_RECIPE, "average_last": True, "time_warp": 0.2,
                                                 "peak_features": ["angle"]}),
    # The same pre-trained with the peak channels as well (`pretrain_peaks`: its own pre-training
    # folders, `pretrain-tcn-vpos-peak100angle-wL`).
    "tctst-prepk-vpos-avg-warp-peak": ("learned", {**_RECIPE, "average_last": True, "time_warp": 0.2,
                                                   "peak_features": ["angle"], "pretrain_peaks": True}),
    "tcn-warp-s1": ("learned", {"arch": "tcn", "time_warp": 0.2, "seed_offset": 1}),
    "tcn-pwarp": ("learned", {"arch": "tcn", "time_warp": 0.2, "warp_signals": "physical"}),
    "tctst-pre-vpos-avg-warp": ("learned", {**_RECIPE, "average_last": True, "time_warp": 0.2}),
    "tctst-pre-vpos-avg-pwarp": ("learned", {**_RECIPE, "average_last": True, "time_warp": 0.2,
                                             "warp_signals": "physical"}),
    # The warp in pre-training as well (`pretrain_warp`: its own pre-training folders,
    # `pretrain-tcn-vpos-warp20-wL`).
    "tctst-prew-vpos-avg-warp": ("learned", {**_RECIPE, "pretrain_warp": 0.2, "average_last": True,
                                             "time_warp": 0.2}),
    # The warp with terrain-balanced windows (β 0.25), every epoch's weights kept for studies of
    # weight averages over the run (`train.epoch_average`).
    "tctst-pre-vpos-avg-warp-bal25": ("learned", {**_RECIPE, "average_last": True, "time_warp": 0.2,
                                                  "balance": 0.25, "keep_epochs": True}),
    # TCN again with other initialisations (the run's seed + 1, + 2; same folds): ensemble members.
    "tcn-s1": ("learned", {"arch": "tcn", "seed_offset": 1}),
    "tcn-s2": ("learned", {"arch": "tcn", "seed_offset": 2}),
    # Ensembles (`models.Ensemble`, `exo-train ensemble`): the members' fold models, G averaged,
    # scored on the same windows; a member's look-back is the ensemble's (None) or its own. Each
    # member's fold run is made first when it is missing (and shared with that method's results).
    "ens-recipe-tcn2": ("ensemble", {"members": [("tctst-pre-vpos-avg", None), ("tcn-s1", 100), ("tcn-s2", 100)]}),
    "ens-bal25-tcn2": ("ensemble", {"members": [("tctst-pre-vpos-bal25", None), ("tcn-s1", 100), ("tcn-s2", 100)]}),
    # The shipped model (`models/hipexo10`): the time-warp recipe with and without peak channels.
    "ens-warp-peak": ("ensemble", {"members": [("tctst-pre-vpos-avg-warp", None),
                                               ("tctst-pre-vpos-avg-warp-peak", None)]}),
    # The shipped recipe again with other initialisations (seed + 1, + 2; same folds and
    # pre-training): the spread over seeds beside the spread over subjects (`seed_families`).
    "tctst-pre-vpos-avg-warp-s1": ("learned", {**_RECIPE, "average_last": True, "time_warp": 0.2, "seed_offset": 1}),
    "tctst-pre-vpos-avg-warp-s2": ("learned", {**_RECIPE, "average_last": True, "time_warp": 0.2, "seed_offset": 2}),
    # Wearer-shift augmentation of the training windows (`RunConfig.shift_aug`: hip offsets and
    # gains, pelvis IMU mounting rotations and biases; the recipe's own pre-training), against
    # the wearer differences 8 subjects do not span (`exo-train robustness`).
    "tctst-pre-vpos-avg-warp-shift": ("learned", {**_RECIPE, "average_last": True, "time_warp": 0.2, "shift_aug": 1.0}),
    "tcn-warp-shift": ("learned", {"arch": "tcn", "time_warp": 0.2, "shift_aug": 1.0}),
    "tcn-warp-shift-s1": ("learned", {"arch": "tcn", "time_warp": 0.2, "shift_aug": 1.0, "seed_offset": 1}),
    "tcn-warp-shift-s2": ("learned", {"arch": "tcn", "time_warp": 0.2, "shift_aug": 1.0, "seed_offset": 2}),
    # The same with a dead channel in a quarter of the training windows (`RunConfig.dead_aug`).
    "tcn-warp-shift-dead": ("learned", {"arch": "tcn", "time_warp": 0.2, "shift_aug": 1.0, "dead_aug": 0.25}),
    "tcn-warp-shift-dead-s1": ("learned", {"arch": "tcn", "time_warp": 0.2, "shift_aug": 1.0, "dead_aug": 0.25,
                                            "seed_offset": 1}),
    "tcn-warp-shift-dead-s2": ("learned", {"arch": "tcn", "time_warp": 0.2, "shift_aug": 1.0, "dead_aug": 0.25,
                                            "seed_offset": 2}),
    # And with peak channels of the leg angle over half a second (offset-free by construction:
    # how far below its recent maximum the angle is, and how long ago that maximum was).
    "tcn-warp-peak50-shift-dead": ("learned", {"arch": "tcn", "time_warp": 0.2, "shift_aug": 1.0, "dead_aug": 0.25,
                                               "peak_features": ["angle"], "peak_window": 50}),
    "tcn-warp-peak50-shift-dead-s1": ("learned", {"arch": "tcn", "time_warp": 0.2, "shift_aug": 1.0,
                                                  "dead_aug": 0.25, "peak_features": ["angle"], "peak_window": 50,
                                                  "seed_offset": 1}),
    "tcn-warp-peak50-shift-dead-s2": ("learned", {"arch": "tcn", "time_warp": 0.2, "shift_aug": 1.0,
                                                  "dead_aug": 0.25, "peak_features": ["angle"], "peak_window": 50,
                                                  "seed_offset": 2}),
    "tctst-pre-vpos-avg-warp-shift-dead": ("learned", {**_RECIPE, "average_last": True, "time_warp": 0.2,
                                                        "shift_aug": 1.0, "dead_aug": 0.25}),
    "tcn-warp-s2": ("learned", {"arch": "tcn", "time_warp": 0.2, "seed_offset": 2}),
    "tctst-pre-vpos-avg-warp-shift-s1": ("learned", {**_RECIPE, "average_last": True, "time_warp": 0.2, "shift_aug": 1.0,
                                                      "seed_offset": 1}),
    "tctst-pre-vpos-avg-warp-shift-s2": ("learned", {**_RECIPE, "average_last": True, "time_warp": 0.2, "shift_aug": 1.0,
                                                      "seed_offset": 2}),
    # Nested selection (`_nested`): a method that is a set of candidates (recipes, look-backs,
    # ensembles, settings). In each outer fold the candidate with the lowest phase RMSE on that
    # fold's validation subject(s) is chosen — never on its test subjects — and the test subjects
    # are scored once, with it; the result records each fold's choice and validation figures.
    # What v5 was chosen among: the time-warp recipe with and without peak channels and their
    # ensemble.
    "nested-v5": ("nested", {"candidates": [("tctst-pre-vpos-avg-warp", None), ("tctst-pre-vpos-avg-warp-peak", None),
                                            ("ens-warp-peak", None)]}),
    # What v6 is chosen among: TCN and the shipped recipe trained with wearer-shift augmentation,
    # and TCN with dead channels as well (all at the benchmark's look-back).
    "nested-v6": ("nested", {"candidates": [("tcn-warp-shift", None), ("tcn-warp-shift-dead", None),
                                            ("tcn-warp-peak50-shift-dead", None),
                                            ("tctst-pre-vpos-avg-warp-shift", None)]}),
    # What shipped as v6: the candidates of `nested-v6` whose tick fitted the edge's budget (p50 no
    # slower than onnxruntime on the same file). Peak channels depend on where the window
    # starts, so their convolutions cannot stream and the whole graph runs every tick (then 1.17×
    # onnxruntime's time in release, before the edge's sliding-maximum op); the TCTST recipe was
    # last on validation in every fold of `nested-v6`. Three seeds: each seed's candidates chosen
    # among on their own validation figures.
    "nested-v6-tick": ("nested", {"candidates": [("tcn-warp-shift", None), ("tcn-warp-shift-dead", None)]}),
    "nested-v6-tick-s1": ("nested", {"candidates": [("tcn-warp-shift-s1", None), ("tcn-warp-shift-dead-s1", None)]}),
    "nested-v6-tick-s2": ("nested", {"candidates": [("tcn-warp-shift-s2", None), ("tcn-warp-shift-dead-s2", None)]}),
    # What ships as v7: `nested-v6-tick` and TCN with peak channels. The edge runs the peak
    # channels' sliding maximum as one op (`edge/src/slidingmax.rs`), so the peak-channel TCN's
    # whole graph fits the tick budget although its convolutions do not stream. Three seeds.
    "nested-v7-tick": ("nested", {"candidates": [("tcn-warp-shift", None), ("tcn-warp-shift-dead", None),
                                                 ("tcn-warp-peak50-shift-dead", None)]}),
    "nested-v7-tick-s1": ("nested", {"candidates": [("tcn-warp-shift-s1", None), ("tcn-warp-shift-dead-s1", None),
                                                    ("tcn-warp-peak50-shift-dead-s1", None)]}),
    "nested-v7-tick-s2": ("nested", {"candidates": [("tcn-warp-shift-s2", None), ("tcn-warp-shift-dead-s2", None),
                                                    ("tcn-warp-peak50-shift-dead-s2", None)]}),
    # The small set the `ci` tests use (TCN and TCTST at the benchmark's look-back).
    "nested-ci": ("nested", {"candidates": [("tcn", None), ("tctst", None)]}),
    "tctst-rnn": ("learned", {"arch": "tctst", "embedding": "rnn"}),
    "tctst-mlp": ("learned", {"arch": "tctst", "embedding": "mlp"}),
    "tctst-patch": ("learned", {"arch": "tctst", "embedding": "patch"}),
    "bilstm": ("learned", {"arch": "bilstm"}),
    "tcn": ("learned", {"arch": "tcn"}),
    "patchtst": ("learned", {"arch": "patchtst"}),
    "tbe": ("tbe", {}),
    "tbe-oracle": ("tbe-oracle", {}),
    "ao": ("ao", {}),
}
LEARNED = ("learned", "ensemble", "nested")
"""The kinds of method that learn from the training subjects (an ensemble's members and a nested
method's candidates do)."""

SEED_FAMILIES = {"tctst-pre-vpos-avg-warp": ["tctst-pre-vpos-avg-warp", "tctst-pre-vpos-avg-warp-s1",
                                             "tctst-pre-vpos-avg-warp-s2"],
                 "tcn": ["tcn", "tcn-s1", "tcn-s2"],
                 "tcn-warp": ["tcn-warp", "tcn-warp-s1", "tcn-warp-s2"],
                 "tcn-warp-shift": ["tcn-warp-shift", "tcn-warp-shift-s1", "tcn-warp-shift-s2"],
                 "tcn-warp-shift-dead": ["tcn-warp-shift-dead", "tcn-warp-shift-dead-s1", "tcn-warp-shift-dead-s2"],
                 "tcn-warp-peak50-shift-dead": ["tcn-warp-peak50-shift-dead", "tcn-warp-peak50-shift-dead-s1",
                                                "tcn-warp-peak50-shift-dead-s2"],
                 "tctst-pre-vpos-avg-warp-shift": ["tctst-pre-vpos-avg-warp-shift", "tctst-pre-vpos-avg-warp-shift-s1",
                                                   "tctst-pre-vpos-avg-warp-shift-s2"],
                 "nested-v6-tick": ["nested-v6-tick", "nested-v6-tick-s1", "nested-v6-tick-s2"],
                 "nested-v7-tick": ["nested-v7-tick", "nested-v7-tick-s1", "nested-v7-tick-s2"]}
"""A recipe → its runs with other seeds (the report's spread over seeds)."""
DEFAULT_METHODS = ["tctst-pre", "tctst", "bilstm", "tcn", "patchtst", "tbe", "tbe-oracle", "ao"]
LABELS = {
    "tctst-pre": "TCTST + pre-training (proposed)", "tctst": "TCTST, no pre-training",
    "tctst-pre-mid": "TCTST + pre-training, E 192 (Table II row 2)",
    "tctst-mid": "TCTST, no pre-training, E 192 (Table II row 2)",
    "tctst-pre-vpos": "TCTST + pre-training, a vector per channel token",
    "tctst-vpos": "TCTST, no pre-training, a vector per channel token",
    "tctst-pre-vpos-ema": "TCTST + pre-training, a vector per channel token, weight average",
    "tcn-ema": "TCN, weight average",
    "tctst-pre-vpos-avg": "TCTST + pre-training, a vector per channel token, best + last epoch averaged",
    "tcn-bal25": "TCN, terrain-balanced windows (β 0.25)",
    "tcn-bal": "TCN, terrain-balanced windows (β 0.5)",
    "tcn-bal1": "TCN, terrain-balanced windows (β 1)",
    "tctst-pre-vpos-bal25": "TCTST + pre-training, a vector per channel token, terrain-balanced windows (β 0.25)",
    "tctst-pre-vpos-bal": "TCTST + pre-training, a vector per channel token, terrain-balanced windows (β 0.5)",
    "tcn-warp": "TCN, time-warped windows (resampled)",
    "tcn-warp3": "TCN, time-warped windows (resampled, ±30 %)",
    "tcn-warp-peak": "TCN, time-warped windows (resampled), peak channels of the leg angle",
    "tcn-warp-peak50": "TCN, time-warped windows (resampled), peak channels of the leg angle over 0.5 s",
    "tctst-prepk-vpos-avg-warp-peak": "TCTST + pre-training with the peak channels, a vector per channel token, best + "
                                      "last epoch averaged, time-warped windows (resampled), peak channels of the leg "
                                      "angle",
    "tctst-pre-vpos-avg-warp-peak": "TCTST + pre-training, a vector per channel token, best + last epoch averaged, "
                                    "time-warped windows (resampled), peak channels of the leg angle",
    "tcn-warp-s1": "TCN, time-warped windows (resampled), initialisation seed + 1",
    "tcn-pwarp": "TCN, time-warped windows (as faster or slower motion)",
    "tctst-pre-vpos-avg-warp": "TCTST + pre-training, a vector per channel token, best + last epoch averaged, "
                               "time-warped windows (resampled)",
    "tctst-pre-vpos-avg-pwarp": "TCTST + pre-training, a vector per channel token, best + last epoch averaged, "
                                "time-warped windows (as faster or slower motion)",
    "tctst-prew-vpos-avg-warp": "TCTST + time-warped pre-training, a vector per channel token, best + last epoch "
                                "averaged, time-warped windows (resampled)",
    "tctst-pre-vpos-avg-warp-bal25": "TCTST + pre-training, a vector per channel token, best + last epoch averaged, "
                                     "time-warped (resampled) and terrain-balanced (β 0.25) windows",
    "tcn-s1": "TCN, initialisation seed + 1", "tcn-s2": "TCN, initialisation seed + 2",
    "ens-recipe-tcn2": "ensemble: TCTST + pre-training, a vector per channel token, best + last averaged, "
                       "and two TCNs (look-back 100)",
    "ens-bal25-tcn2": "ensemble: TCTST + pre-training, a vector per channel token, β 0.25, "
                      "and two TCNs (look-back 100)",
    "ens-warp-peak": "ensemble: TCTST + pre-training, a vector per channel token, best + last averaged, "
                     "time-warped windows, without and with peak channels of the leg angle",
    "tctst-pre-vpos-avg-warp-s1": "TCTST + pre-training, a vector per channel token, best + last epoch averaged, "
                                  "time-warped windows (resampled), initialisation seed + 1",
    "tctst-pre-vpos-avg-warp-s2": "TCTST + pre-training, a vector per channel token, best + last epoch averaged, "
                                  "time-warped windows (resampled), initialisation seed + 2",
    "tctst-pre-vpos-avg-warp-shift": "TCTST + pre-training, a vector per channel token, best + last epoch averaged, "
                                     "time-warped windows (resampled), wearer-shift augmentation",
    "tcn-warp-shift": "TCN, time-warped windows (resampled), wearer-shift augmentation",
    "tcn-warp-shift-s1": "TCN, time-warped windows (resampled), wearer-shift augmentation, initialisation seed + 1",
    "tcn-warp-shift-s2": "TCN, time-warped windows (resampled), wearer-shift augmentation, initialisation seed + 2",
    "tcn-warp-s2": "TCN, time-warped windows (resampled), initialisation seed + 2",
    "tcn-warp-shift-dead": "TCN, time-warped windows (resampled), wearer-shift augmentation, a dead channel in a "
                           "quarter of the windows",
    "tcn-warp-shift-dead-s1": "TCN, time-warped windows (resampled), wearer-shift augmentation, a dead channel in a "
                              "quarter of the windows, initialisation seed + 1",
    "tcn-warp-shift-dead-s2": "TCN, time-warped windows (resampled), wearer-shift augmentation, a dead channel in a "
                              "quarter of the windows, initialisation seed + 2",
    "tcn-warp-peak50-shift-dead": "TCN, time-warped windows (resampled), peak channels of the leg angle (0.5 s), "
                                  "wearer-shift augmentation, a dead channel in a quarter of the windows",
    "tcn-warp-peak50-shift-dead-s1": "TCN, time-warped windows (resampled), peak channels of the leg angle (0.5 s), "
                                     "wearer-shift augmentation, a dead channel in a quarter of the windows, "
                                     "initialisation seed + 1",
    "tcn-warp-peak50-shift-dead-s2": "TCN, time-warped windows (resampled), peak channels of the leg angle (0.5 s), "
                                     "wearer-shift augmentation, a dead channel in a quarter of the windows, "
                                     "initialisation seed + 2",
    "tctst-pre-vpos-avg-warp-shift-dead": "TCTST + pre-training, a vector per channel token, best + last epoch "
                                          "averaged, time-warped windows (resampled), wearer-shift augmentation, a "
                                          "dead channel in a quarter of the windows",
    "tctst-pre-vpos-avg-warp-shift-s1": "TCTST + pre-training, a vector per channel token, best + last epoch averaged, "
                                        "time-warped windows (resampled), wearer-shift augmentation, initialisation "
                                        "seed + 1",
    "tctst-pre-vpos-avg-warp-shift-s2": "TCTST + pre-training, a vector per channel token, best + last epoch averaged, "
                                        "time-warped windows (resampled), wearer-shift augmentation, initialisation "
                                        "seed + 2",
    "nested-v5": "nested: the time-warp recipe without or with peak channels, or both as an ensemble, chosen per "
                 "fold on its validation subject",
    "nested-v6": "nested: TCN (with or without dead-channel augmentation, with or without peak channels) or the TCTST "
                 "recipe, all with wearer-shift augmentation, chosen per fold on its validation subject",
    "nested-v6-tick": "nested, the v6 set: TCN with wearer-shift augmentation, with or without dead-channel "
                      "augmentation, chosen per fold on its validation subject",
    "nested-v6-tick-s1": "nested, the v6 set, initialisation seed + 1",
    "nested-v6-tick-s2": "nested, the v6 set, initialisation seed + 2",
    "nested-v7-tick": "nested: TCN with wearer-shift augmentation, with or without dead-channel augmentation, with "
                      "or without peak channels, chosen per fold on its validation subject",
    "nested-v7-tick-s1": "nested, the v7 set, initialisation seed + 1",
    "nested-v7-tick-s2": "nested, the v7 set, initialisation seed + 2",
    "nested-ci": "nested: TCN or TCTST, chosen per fold on its validation subject",
    "tctst-rnn": "TCTST, RNN embedding", "tctst-mlp": "TCTST, MLP embedding",
    "tctst-patch": "TCTST, Patch embedding", "bilstm": "biLSTM", "tcn": "TCN", "patchtst": "PatchTST",
    "tbe": "time-based (real-time detector)", "tbe-oracle": "time-based (oracle heel strikes)",
    "ao": "adaptive oscillator",
}


def labels_for(proposed: str = "tctst-pre") -> dict:
    """The report's method names, with "(proposed)" on the method the report is against."""
    out = dict(LABELS)
    if proposed != "tctst-pre":
        out["tctst-pre"] = "TCTST + pre-training (the paper's proposed method)"
        out[proposed] = f"{out.get(proposed, proposed)} (proposed)"
    return out
