"""The `exo-train` command line: fit, pretrain, export, ensemble, evaluate, benchmark, robustness, finetune."""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from . import data as D
from .models import ARCHS, CHANNEL_POS, EMBEDDINGS, PRESETS


def _common(p: argparse.ArgumentParser, mode: str):
    p.add_argument("--data", nargs="+", required=True, metavar="DIR",
                   help="dataset folder(s) in the project's format (same layout and rate)")
    p.add_argument("--out", required=True, metavar="RUN", help="run folder (resumed when it exists)")
    p.add_argument("--budget", choices=["ci", "cpu", "paper"], default="ci",
                   help="ci: minutes with the tiny model; cpu: edge preset, up to 30 epochs (10 of "
                        "pre-training), one fold in under an hour on one core; paper: the paper's full "
                        "schedule (GPU)")
    p.add_argument("--preset", choices=sorted(PRESETS), help="model size (default: the budget's)")
    p.add_argument("--window", type=int, default=100, help="look-back window L_B in samples (default 100)")
    p.add_argument("--embedding", choices=sorted(EMBEDDINGS), default="tcn", help="TCTST channel embedding")
    p.add_argument("--no-phase-channels", action="store_true", help="without the 3 phase-state channels")
    p.add_argument("--channel-pos", choices=CHANNEL_POS, default="scalar",
                   help="TCTST's channel positional encoding: scalar (the paper's: one learnable value per "
                        "channel token, broadcast over E) or vector (one learnable E-vector per token); a "
                        "fit from a pre-training run must use the pre-training's")
    p.add_argument("--train-subjects", nargs="+", metavar="ID")
    p.add_argument("--val-subjects", nargs="+", metavar="ID")
    p.add_argument("--test-subjects", nargs="+", metavar="ID")
    p.add_argument("--mirror", action="store_true",
                   help="train also on each training session's mirror image (legs swapped, pelvis IMU "
                        "reflected, labelled with the other leg's phase): twice the strides per wearer")
    p.add_argument("--time-warp", type=float, default=0.0, metavar="A",
                   help="random per-window time scaling by U(1-A, 1+A), the target phase rate scaled with it "
                        "(cadence differences; in pre-training the phase-state channels are warped with the "
                        "signals); default 0 (off)")
    p.add_argument("--warp-signals", choices=D.WARP_SIGNALS, default="resample",
                   help="with --time-warp: 'resample' only resamples the channels; 'physical' also scales "
                        "each as the same motion done faster would be (rates by s, the accelerometers' "
                        "motion part by s^2); default resample")
    p.add_argument("--shift-aug", type=float, default=0.0, metavar="A",
                   help="wearer-shift augmentation of the training windows at strength A (1 = hip offsets up to "
                        "±0.4 rad, gains ±20 %%, pelvis IMU rotated up to ±20° about each axis, gyro and "
                        "accelerometer biases of 0.05 rad/s and 0.3 m/s²; see exo-train robustness); default 0")
    p.add_argument("--peak-features", nargs="+", metavar="CH",
                   help="derived channels computed in the model for these sensor channels (layout names, or "
                        "'angle' for the labelled leg's hip or thigh angle): how far below its maximum over "
                        "the last --peak-window samples the channel is, and how long ago that maximum was")
    p.add_argument("--peak-window", type=int, default=100, metavar="N",
                   help="samples the peak channels' running maximum spans (default 100)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--epochs", type=int, help="override the budget's epoch count")
    p.add_argument("--max-seconds", type=float, help="wall-clock cap on training")
    p.add_argument("--threads", type=int, default=2, help="torch threads (default 2)")
    p.add_argument("--quiet", action="store_true", help="no progress bars")


def _run_config(a, mode: str):
    from .train import RunConfig

    return RunConfig(
        data=a.data, out=a.out, mode=mode, budget=a.budget, preset=a.preset, window=a.window,
        embedding=a.embedding, phase_channels=not a.no_phase_channels, channel_pos=a.channel_pos,
        train_subjects=a.train_subjects, val_subjects=a.val_subjects, test_subjects=a.test_subjects,
        seed=a.seed, mirror=a.mirror, epochs=a.epochs, max_seconds=a.max_seconds, threads=a.threads,
        progress=not a.quiet, time_warp=a.time_warp, warp_signals=a.warp_signals,
        peak_features=a.peak_features, peak_window=a.peak_window, shift_aug=a.shift_aug,
        **({"arch": a.arch, "terrain_head": a.terrain_head, "terrain_weight": a.terrain_weight,
            "terrain_detach": a.terrain_detach, "augment": a.augment,
            "balance": a.balance, "dead_aug": a.dead_aug, "ema": a.ema, "average_last": a.average_last, "keep_epochs": a.keep_epochs,
            "pretrain": a.pretrain} if mode == "fit" else
           {"mask_ratio": a.mask_ratio, "decoder": not a.no_decoder, "recon_target": a.target,
            "masking": a.masking}),
    )


def _print_metrics(m: dict):
    for split in ("val", "test"):
        s = m.get(split)
        if not s:
            continue
        line = f"{split}: phase RMSE {s.get('phase_rmse_pct', float('nan')):.2f} % " \
               f"(stable {s.get('stable_phase_rmse_pct', float('nan')):.2f}, " \
               f"transition {s.get('transition_phase_rmse_pct', float('nan')):.2f}), " \
               f"rate MAE {s.get('rate_mae_pct', float('nan')):.4f} %/sample"
        if "terrain_accuracy" in s:
            line += f", terrain accuracy {100 * s['terrain_accuracy']:.1f} %"
        print(line)


SUBJECT_COLUMNS = [("phase RMSE %", "phase_rmse_pct"), ("stable", "stable_phase_rmse_pct"),
                   ("transition", "transition_phase_rmse_pct"), ("stair descent", "SD_phase_rmse_pct"),
                   ("rate MAE %/sample", "rate_mae_pct"), ("samples", "samples")]


def subject_table(m: dict) -> str:
    """`evaluate --by-subject` as a Markdown table: a row per subject, mean ± std, pooled."""
    def num(k, v):
        return f"{v}" if isinstance(v, int) else f"{v:.3f}" if "rate" in k else f"{v:.2f}"

    def cell(d, k):
        return "—" if d.get(k) is None else num(k, d[k])

    rows = ["| subject | " + " | ".join(c for c, _ in SUBJECT_COLUMNS) + " |",
            "|---" * (len(SUBJECT_COLUMNS) + 1) + "|"]
    for s, d in m["by_subject"].items():
        rows.append(f"| {s} | " + " | ".join(cell(d, k) for _, k in SUBJECT_COLUMNS) + " |")
    def mean_std(k):
        return "" if k == "samples" else "—" if k not in m["mean"] else \
            f"{num(k, m['mean'][k])} ± {num(k, m['std'][k])}"

    rows.append(f"| mean ± std ({len(m['by_subject'])}) | " + " | ".join(
        mean_std(k) for _, k in SUBJECT_COLUMNS) + " |")
    rows.append("| pooled | " + " | ".join(cell(m["pooled"], k) for _, k in SUBJECT_COLUMNS) + " |")
    return "\n".join(rows)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="exo-train", description="Gait-phase estimation: TCTST, channel-wise "
                                "masked pre-training, baselines, evaluation and ONNX export.")
    sub = p.add_subparsers(dest="cmd", required=True)

    f = sub.add_parser("fit", help="supervised training of G = [cos 2πφ, sin 2πφ, φ']")
    _common(f, "fit")
    f.add_argument("--arch", choices=sorted(ARCHS), default="tctst")
    f.add_argument("--pretrain", metavar="RUN", help="initialise embedding and encoder from a pretrain run")
    f.add_argument("--terrain-head", action="store_true", help="also classify terrain (LW SA SD SLA SLD ST)")
    f.add_argument("--terrain-weight", type=float, default=0.05, help="weight of the terrain loss (default 0.05)")
    f.add_argument("--terrain-detach", action="store_true",
                   help="the terrain head learns from the encoder's features without changing them: the "
                        "phase output is exactly that of the model trained without the head")
    f.add_argument("--augment", type=float, default=0.0, metavar="A",
                   help="random per-window channel gain 1 + A·N(0,1) and offset A·σ·N(0,1) (wearer-to-wearer "
                        "sensor differences); default 0 (off)")
    f.add_argument("--dead-aug", type=float, default=0.0, metavar="P",
                   help="in each training window, with probability P, one random channel dies (reads 0 or "
                        "sticks at its last value, for the whole window or from a random sample on), so that a "
                        "broken sensor degrades the estimate instead of breaking it; default 0 (off)")
    f.add_argument("--balance", type=float, default=0.0, metavar="BETA",
                   help="terrain-balanced training windows: each drawn with probability ∝ (its terrain's "
                        "share)^-BETA; 1 gives every terrain the same share of an epoch; default 0 (uniform)")
    f.add_argument("--ema", type=float, default=0.0, metavar="DECAY",
                   help="validate, keep and export an exponential moving average of the weights, DECAY per "
                        "step (e.g. 0.995); default 0 (off: the last step's weights)")
    f.add_argument("--average-last", action="store_true",
                   help="when training ends, keep and export the average of the best epoch's weights and the "
                        "last epoch's (the best epoch's own stay in ckpt/selected.pt); same inference cost")
    f.add_argument("--keep-epochs", action="store_true",
                   help="also keep every epoch's weights as ckpt/epochs/eNNN.pt, for studies of weight "
                        "averages over the run (training/bench/fold_predictions.py cache --epoch-average)")

    pr = sub.add_parser("pretrain", help="channel-wise masked reconstruction pre-training")
    _common(pr, "pretrain")
    pr.add_argument("--mask-ratio", type=float, default=0.3, help="M_R: fraction of channels masked")
    pr.add_argument("--no-decoder", action="store_true", help="ablation: no decoder layers")
    pr.add_argument("--target", choices=["series", "feature"], default="series",
                    help="ablation: reconstruct the series (default) or the embedding features")
    pr.add_argument("--masking", choices=["channel", "2d"], default="channel",
                    help="ablation: whole channels (default) or random (channel, time) elements")

    e = sub.add_parser("export", help="write model.onnx + manifest.json, verified with onnxruntime and tract")
    src = e.add_mutually_exclusive_group(required=True)
    src.add_argument("--run", help="a fit run folder")
    src.add_argument("--model", help="an exported model folder with checkpoint.pt: export it again (the "
                                     "current export and its edge rewrites), keeping its id, version, "
                                     "metrics and training record")
    e.add_argument("--out", required=True, help="output folder")
    e.add_argument("--id", help="model id (default base-<layout>)")
    e.add_argument("--version", type=int, default=1)
    e.add_argument("--with-checkpoint", action="store_true",
                   help="also copy the run's ckpt/best.pt as checkpoint.pt (the torch weights the cloud "
                        "fine-tunes each wearer's model from)")

    en = sub.add_parser("ensemble", help="several fitted models as one exported model (one ONNX graph, G = the "
                                         "members' mean), verified like an export")
    en.add_argument("--members", nargs="+", required=True, metavar="SRC",
                    help="two or more fit run folders, exported model folders with checkpoint.pt, or checkpoint "
                         "files; same layout and rate, any architectures and look-backs (the ensemble's window "
                         "is the longest; each member reads its own last samples), no terrain heads")
    en.add_argument("--out", required=True, help="output folder (model.onnx, manifest.json, parity.json, "
                                                 "checkpoint.pt)")
    en.add_argument("--data", nargs="+", help="dataset folder(s) for the parity windows (default: the first "
                                              "member run's data, when on disk)")
    en.add_argument("--id", help="model id (default ensemble-<layout>)")
    en.add_argument("--version", type=int, default=1)

    ev = sub.add_parser("evaluate", help="metrics of a fit run or an exported model on dataset folder(s)")
    which = ev.add_mutually_exclusive_group(required=True)
    which.add_argument("--run", help="a fit run folder (torch)")
    which.add_argument("--model", help="an exported model folder (model.onnx + manifest.json, onnxruntime)")
    ev.add_argument("--data", nargs="+", required=True)
    ev.add_argument("--subjects", nargs="+", help="only these subjects")
    ev.add_argument("--by-subject", action="store_true",
                    help="a row per subject and their mean ± std (the benchmark's aggregation) besides the "
                         "pooled figures")
    ev.add_argument("--json", action="store_true", help="print JSON")
    ev.add_argument("--no-progress", action="store_true", help="no progress bar (exported models)")

    bm = sub.add_parser("benchmark", help="the paper's protocol: every method on the same subject-wise folds, "
                                           "tables, t-tests and figures (resumable)")
    bm.add_argument("--data", nargs="+", required=True, help="dataset folder(s)")
    bm.add_argument("--out", required=True, help="benchmark folder (results/, runs/, report.md)")
    bm.add_argument("--budget", default="cpu", choices=["ci", "cpu", "paper"],
                    help="training schedule of every learned run: ci (minutes, the tiny model), cpu (default; "
                         "hours on a 2-core machine), paper (the paper's full schedule, for a GPU)")
    bm.add_argument("--methods", nargs="+", help="default: tctst-pre tctst bilstm tcn patchtst tbe tbe-oracle ao; "
                                                 "also tctst-rnn tctst-mlp tctst-patch (Table I), tctst-mid "
                                                 "tctst-pre-mid (Table II), tctst-vpos tctst-pre-vpos, and with "
                                                 "an average of the weights (--ema) tctst-pre-vpos-ema tcn-ema, "
                                                 "or of the best and last epochs (--average-last) "
                                                 "tctst-pre-vpos-avg, with terrain-balanced windows "
                                                 "(--balance) tcn-bal25 tcn-bal tcn-bal1 tctst-pre-vpos-bal25 tctst-pre-vpos-bal, TCN "
                                                 "with other initialisations tcn-s1 tcn-s2, with time-warped windows (--time-warp 0.2) "
                                                 "tcn-warp tcn-warp-s1 tctst-pre-vpos-avg-warp (±30 %%: tcn-warp3) and (--warp-signals "
                                                 "physical) tcn-pwarp "
                                                 "tctst-pre-vpos-avg-pwarp, with the warp in pre-training as "
                                                 "well tctst-prew-vpos-avg-warp, with the warp and β 0.25 "
                                                 "(every epoch kept: --keep-epochs) tctst-pre-vpos-avg-warp-bal25, "
                                                 "with peak channels of the leg angle (--peak-features angle) "
                                                 "tcn-warp-peak tcn-warp-peak50 tctst-pre-vpos-avg-warp-peak "
                                                 "tctst-prepk-vpos-avg-warp-peak, and ensembles "
                                                 "(G averaged over the members' fold models) ens-recipe-tcn2 "
                                                 "ens-bal25-tcn2 ens-warp-peak")
    bm.add_argument("--windows", nargs="+", type=int, default=[100], help="look-back windows in samples")
    bm.add_argument("--folds", type=int, help="number of folds, 2 to the number of subjects (default: 5 for 10 subjects, 4 for 8; "
                         "one validation subject per fold, so 8 folds of 8 subjects train on 6)")
    bm.add_argument("--only-folds", nargs="+", type=int, metavar="K",
                    help="run only these folds, numbered as in the log (1 = first); processes running "
                         "other folds of the same --out end in one report")
    bm.add_argument("--threads", type=int, default=1,
                    help="torch threads per run (default 1: run one benchmark process per core)")
    bm.add_argument("--seed", type=int, default=0,
                    help="draws the folds and every run's initialisation (default 0)")
    bm.add_argument("--epochs", type=int, help="cap the budget's epochs (smoke runs, or a method too slow for "
                                               "the budget: the cap is recorded and shown in the report)")
    bm.add_argument("--bar", type=float, help="absolute phase-RMSE bar (%%) the proposed method is reported against")
    bm.add_argument("--report-only", action="store_true", help="rebuild the report from the results on disk")
    bm.add_argument("--proposed", default="tctst-pre", metavar="METHOD",
                    help="the method the t-tests, the bar and the heatmap are against (default: tctst-pre, "
                         "the paper's proposed method)")
    bm.add_argument("--report-dir", metavar="DIR",
                    help="write report.md, summary.json, results.parquet and the figures here instead of --out "
                         "(e.g. a second report with another --proposed)")
    bm.add_argument("--restore-from", metavar="REPORT_DIR",
                    help="seed results/ from an earlier report folder (summary.json + folds.json, e.g. "
                         "docs/benchmark-hipexo10) when the run folder was lost; same folds only")

    rb = sub.add_parser("robustness", help="wearer-shift robustness: models and time-based estimation scored on "
                                            "recordings with hip offsets, gains, IMU rotations, biases, cadence, "
                                            "noise and dead channels (resumable; report.md + plot)")
    rb.add_argument("--data", nargs="+", required=True, help="dataset folder(s)")
    rb.add_argument("--subjects", nargs="+", help="the subjects scored (default: every subject of the data)")
    rb.add_argument("--model", nargs="+", default=[], metavar="NAME=PATH",
                    help="a model scored on every subject: an exported model folder (its checkpoint.pt), a fit "
                         "run folder or a checkpoint file")
    rb.add_argument("--fold-model", nargs="+", default=[], metavar="NAME=DIR",
                    help="a model per fold: DIR/fold0, fold1, … are fit runs (a benchmark's runs/<method>-w<L>), "
                         "fold k's scoring the test subjects of folds.json's k-th fold (needs --folds)")
    rb.add_argument("--folds", help="folds.json of the benchmark (list of {train, val, test})")
    rb.add_argument("--in-sample", nargs="+", default=[], metavar="NAME",
                    help="rows whose models were trained on the scored subjects (labelled so in the report)")
    rb.add_argument("--no-reference", action="store_true", help="leave out the time-based reference rows")
    rb.add_argument("--only", nargs="+", help="only these shifts (keys or groups; the clean row is always scored)")
    rb.add_argument("--stride", type=int, default=4, help="score every STRIDE-th sample (default 4)")
    rb.add_argument("--threads", type=int, default=1)
    rb.add_argument("--seed", type=int, default=0, help="seed of the added noise")
    rb.add_argument("--out", required=True, help="report folder (results/ per row and shift, report.md)")

    ft = sub.add_parser("finetune", help="per-user fine-tuning of a model on one user's labelled data")
    ft.add_argument("--init", required=True, help="checkpoint (a run's ckpt/best.pt) to start from")
    ft.add_argument("--data", nargs="+", required=True, help="the user's dataset folder(s)")
    ft.add_argument("--out", required=True)
    ft.add_argument("--seconds", type=float, default=60.0, help="training time budget")
    ft.add_argument("--holdout", type=float, default=0.25,
                    help="most recent fraction of each session held out for the before/after figures "
                         "(0: train on all of it, no figures)")
    ft.add_argument("--subjects", nargs="+", help="fine-tune on these subjects of the folder(s) only (default: all)")
    ft.add_argument("--adapt", choices=["all", "head", "norm-bias", "input", "input+head"], default="all",
                    help="what the wearer's data may change: every weight (default), the output head, the "
                         "normalisation layers and biases, a per-channel input calibration (offset and gain, "
                         "folded into the model's input normalisation: same graph and cost), or the last two")
    ft.add_argument("--threads", type=int, default=2, help="torch threads (default 2: the service's budget of 2 cores)")
    ft.add_argument("--label-gate", type=float, default=0.0,
                    help="drop the windows whose label the starting model contradicts by more than this many gait "
                         "cycles (default 0, the service's: keep every window)")
    ft.add_argument("--wise", type=float, default=0.5,
                    help="interpolate the fine-tuned weights back towards the starting model's: keep this fraction "
                         "of the change (WiSE-FT; default 0.5, the service's; 1: the fine-tuned weights as they are)")
    ft.add_argument("--reference", help="the fleet base checkpoint when --init is the wearer's own model: scored on "
                                        "the same held-out walking, and the start when it scores better on the "
                                        "inner validation walking")
    ft.add_argument("--anchor", nargs="+", help="other wearers' labelled dataset folder(s), scored before and after "
                                                "per terrain (what the service checks thinly held-out terrains on)")

    sp = sub.add_parser("stride", help="fit and export the step-wise joint-angle predictor (the planner's "
                                       "strategy 2: the next stride's hip curves from the last strides)")
    sp.add_argument("--data", nargs="+", required=True, help="labelled dataset folder(s)")
    sp.add_argument("--out", required=True, help="folder for stride.onnx, stride.json, checkpoint.pt, parity.json")
    sp.add_argument("--train-subjects", nargs="+", help="default: every subject but the validation ones")
    sp.add_argument("--val-subjects", nargs="+", help="early stopping on these (default: the last subject)")
    sp.add_argument("--history", type=int, default=3, help="strides the predictor reads (K, default 3)")
    sp.add_argument("--harmonics", type=int, default=8)
    sp.add_argument("--hidden", type=int, default=128)
    sp.add_argument("--seed", type=int, default=0)
    sp.add_argument("--threads", type=int, default=2)
    sp.add_argument("--id", default="stride", help="manifest id")
    sp.add_argument("--version", type=int, default=1)

    a = p.parse_args(argv)
    try:
        if a.cmd in ("fit", "pretrain"):
            from .train import run

            m = run(_run_config(a, a.cmd))
            _print_metrics(m)
            print(f"run folder: {a.out} (config.json, metrics.json, curves.png, ckpt/)")
        elif a.cmd == "export":
            from .export import export_model_dir, export_run

            if a.model:
                man = export_model_dir(Path(a.model), Path(a.out))
            else:
                man = export_run(Path(a.run), Path(a.out), a.id, a.version)
            if a.with_checkpoint and a.run:
                import hashlib
                import shutil

                dst = Path(a.out) / "checkpoint.pt"
                shutil.copyfile(Path(a.run) / "ckpt" / "best.pt", dst)
                print(f"wrote {dst} (sha256 {hashlib.sha256(dst.read_bytes()).hexdigest()[:16]}…)")
            par = man["training_data"]["export_parity"]
            print(f"wrote {a.out}/model.onnx (sha256 {man['onnx_sha256'][:16]}…) and manifest.json; "
                  f"parity on {par['windows']} windows: onnxruntime {par['onnxruntime_max_abs_err']:.1e}, "
                  f"tract {par['tract_max_abs_err']:.1e}")
        elif a.cmd == "ensemble":
            from .export import ExportError, export_ensemble

            try:
                man = export_ensemble([Path(m) for m in a.members], Path(a.out), a.data, a.id, a.version)
            except ExportError as err:  # members that do not combine: a usage error, not a crash
                raise ValueError(str(err)) from err
            par = man["training_data"]["export_parity"]
            print(f"wrote {a.out}/model.onnx ({man['architecture']}, window {man['window']}, sha256 "
                  f"{man['onnx_sha256'][:16]}…), manifest.json and checkpoint.pt; parity on {par['windows']} "
                  f"windows: onnxruntime {par['onnxruntime_max_abs_err']:.1e}, tract {par['tract_max_abs_err']:.1e}")
        elif a.cmd == "benchmark":
            from .benchmark import run_benchmark

            run_benchmark(a.data, Path(a.out), a.budget, a.methods, a.windows, a.threads, a.seed, a.folds,
                          epochs=a.epochs, bar_pct=a.bar, report_only=a.report_only,
                          restore_from=a.restore_from,
                          only_folds=[k - 1 for k in a.only_folds] if a.only_folds else None,
                          proposed=a.proposed, report_dir=Path(a.report_dir) if a.report_dir else None)
            print(f"report: {a.report_dir or a.out}/report.md (numbers in summary.json, per fold in {a.out}/results/)")
        elif a.cmd == "evaluate":
            from .api import evaluate_exported, evaluate_run

            m = evaluate_run(Path(a.run), a.data, a.subjects, a.by_subject) if a.run else \
                evaluate_exported(Path(a.model), a.data, a.subjects, a.by_subject,
                                  progress=not a.no_progress and sys.stderr.isatty())
            if a.json:
                print(json.dumps(m, indent=2))
            elif a.by_subject:
                print(subject_table(m))
            else:
                print("\n".join(f"{k}: {v:.4f}" for k, v in m.items() if isinstance(v, float)))
        elif a.cmd == "robustness":
            from .robustness import Scored, resolve_checkpoint, run_robustness

            rows = []
            for spec in a.model:
                name, _, path = spec.partition("=")
                if not path:
                    raise ValueError(f"--model {spec!r}: expected NAME=PATH")
                rows.append(Scored(name, "model", {"*": resolve_checkpoint(Path(path))}, name in a.in_sample))
            for spec in a.fold_model:
                name, _, path = spec.partition("=")
                if not path or not a.folds:
                    raise ValueError(f"--fold-model {spec!r}: expected NAME=DIR, with --folds")
                folds = json.loads(Path(a.folds).read_text())
                # The benchmark's run folders: `runs/<method>-w<L>/fold<k>`, k from 0 as in
                # folds.json's order.
                missing = [f"fold{k}" for k in range(len(folds)) if not (Path(path) / f"fold{k}").exists()]
                if missing:
                    raise ValueError(f"--fold-model {spec!r}: {path} has no {', '.join(missing)}")
                cks = {t: resolve_checkpoint(Path(path) / f"fold{k}") for k, f in enumerate(folds) for t in f["test"]}
                rows.append(Scored(name, "model", cks, name in a.in_sample))
            if not a.no_reference:
                rows += [Scored("tbe-oracle", "tbe-oracle"), Scored("tbe", "tbe")]
            if not rows:
                raise ValueError("nothing to score: give --model, --fold-model or leave the reference rows on")
            summary = run_robustness(rows, a.data, a.subjects, Path(a.out), a.stride, a.threads, a.seed, a.only,
                                     progress=sys.stderr.isatty())
            heads = [ln for ln in summary["table"] if ln["headline"]]
            for r in rows:
                ok = sum(ln["rows"][r.name]["relative_pct"] <= summary["bar_relative_pct"] for ln in heads)
                print(f"{r.name}: clean {summary['table'][0]['rows'][r.name]['phase_rmse_pct']:.2f} %, "
                      f"{ok}/{len(heads)} headline shifts within +{summary['bar_relative_pct']:.0f} %")
            print(f"report: {a.out}/report.md")
        elif a.cmd == "stride":
            import torch

            from .stride import fit_dirs

            torch.set_num_threads(a.threads)
            m = fit_dirs(a.data, Path(a.out), a.train_subjects, a.val_subjects, a.history, a.harmonics, a.hidden,
                         a.seed, a.id, a.version)
            mt = m["metrics"]
            print(f"validation {mt['val_rmse_deg']:.2f}° per stride (the last stride replayed: "
                  f"{mt['val_last_stride_rmse_deg']:.2f}°); exported to {a.out} (stride.onnx, stride.json)")
        elif a.cmd == "finetune":
            from .api import fine_tune_dirs

            r = fine_tune_dirs(Path(a.init), a.data, Path(a.out), a.seconds, a.holdout, a.subjects, a.adapt,
                                 threads=a.threads, label_gate=a.label_gate, wise=a.wise,
                                 reference=Path(a.reference) if a.reference else None, anchor=a.anchor)
            held = (f"held-out phase RMSE {r['before']['phase_rmse_pct']:.2f} % → {r['after']['phase_rmse_pct']:.2f} %"
                    if r["before"] is not None else "no held-out part (--holdout 0)")
            print(f"{held} ({r['windows_train']} training windows, {r['seconds']:.0f} s, from the "
                  f"{'reference' if r['start'] == 'reference' else 'initial model'}); model in {a.out}")
            if r["reference"] is not None:
                print(f"reference on the held-out part: {r['reference']['phase_rmse_pct']:.2f} %")
            if r["anchor_before"] is not None:
                print(f"anchor: {r['anchor_before']['phase_rmse_pct']:.2f} % → {r['anchor_after']['phase_rmse_pct']:.2f} %")
    except (D.DataError, ValueError, FileNotFoundError) as err:
        print(f"exo-train {a.cmd}: error: {err}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
