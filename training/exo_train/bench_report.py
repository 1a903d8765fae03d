"""The benchmark's report: the paper's Tables I–IV filled by a run, its Fig. 7 (RMSE and MAE
versus look-back) and Fig. 8 (per subject × terrain heatmap), and an estimated-vs-true phase plot
of a transition bout; every number also in `summary.json`."""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from . import data as D
from .methods import LABELS, LEARNED, METHODS, SEED_FAMILIES, labels_for
from .models import TERRAINS
from .results import costs, nested_choices

WALK_TERRAINS = [t for t in TERRAINS if t != "ST"]


def mean_std(values) -> tuple[float, float, int]:
    v = np.asarray([x for x in values if x is not None and np.isfinite(x)], dtype=np.float64)
    if v.size == 0:
        return float("nan"), float("nan"), 0
    return float(v.mean()), float(v.std(ddof=1)) if v.size > 1 else 0.0, int(v.size)


def paired_t(a: list[float], b: list[float]) -> tuple[float, float]:
    """Two-sided paired t-test on subject-wise values: (t, p)."""
    from scipy import stats

    a, b = np.asarray(a, dtype=np.float64), np.asarray(b, dtype=np.float64)
    if a.size < 2 or np.allclose(a, b):
        return float("nan"), float("nan")
    r = stats.ttest_rel(a, b)
    return float(r.statistic), float(r.pvalue)


def marks(p: float) -> str:
    """The paper's significance marks."""
    if not np.isfinite(p):
        return ""
    return "***" if p < 0.001 else "**" if p < 0.01 else "*" if p < 0.05 else "n.s."


def _fmt(ms: tuple[float, float, int], digits: int = 2) -> str:
    m, s, n = ms
    return "—" if n == 0 else f"{m:.{digits}f} ± {s:.{digits}f}"


def summary(results: dict, proposed: str = "tctst-pre") -> dict:
    """Aggregates: method → window → metric → (mean, std, n); t-tests against `proposed`."""
    keys = ["phase_rmse_pct", "rate_mae_pct", "stable_phase_rmse_pct", "transition_phase_rmse_pct",
            "stable_rate_mae_pct", "transition_rate_mae_pct"] + [f"{t}_phase_rmse_pct" for t in WALK_TERRAINS]
    agg: dict = {}
    for m, by_w in results.items():
        for w, subj in by_w.items():
            agg.setdefault(m, {})[str(w)] = {k: mean_std([subj[s].get(k) for s in subj]) for k in keys}
    tests: dict = {}
    for w in {w for by_w in results.values() for w in by_w}:
        ref = results.get(proposed, {}).get(w)
        if not ref:
            continue
        for m, by_w in results.items():
            if m == proposed or w not in by_w:
                continue
            common = sorted(set(ref) & set(by_w[w]))
            for k in ("phase_rmse_pct", "rate_mae_pct"):
                t, p = paired_t([ref[s][k] for s in common], [by_w[w][s][k] for s in common])
                tests.setdefault(str(w), {}).setdefault(m, {})[k] = {"t": t, "p": p, "n": len(common),
                                                                     "mark": marks(p)}
    return {"aggregate": agg, "t_tests": tests, "lookback": lookback_summary(results)}


def write_parquet(out: Path, results: dict, folds: list[dict]) -> Path:
    """Every per-subject number as one long-form Parquet table (`results.parquet`): one row per
    method × window × test subject, one column per metric, plus the subject's fold."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    fold_of = {s: k for k, f in enumerate(folds) for s in f["test"]}
    rows = [{"method": m, "window": int(w), "subject": s, "fold": fold_of.get(s, -1), **vals}
            for m, by_w in sorted(results.items()) for w, subj in sorted(by_w.items())
            for s, vals in sorted(subj.items())]
    keys = sorted({k for r in rows for k in r} - {"method", "window", "subject", "fold"})
    cols = {"method": pa.array([r["method"] for r in rows], pa.string()),
            "window": pa.array([r["window"] for r in rows], pa.int32()),
            "subject": pa.array([r["subject"] for r in rows], pa.string()),
            "fold": pa.array([r["fold"] for r in rows], pa.int32())}
    for k in keys:
        cols[k] = pa.array([None if r.get(k) is None else float(r[k]) for r in rows], pa.float64())
    path = Path(out) / "results.parquet"
    pq.write_table(pa.table(cols), path)
    return path


def cost_lines(cost: dict, methods: list[str], window: int, labels: dict | None = None) -> list[str]:
    """Parameters and training time per fold of each learned method, from `benchmark.costs`
    (the cost each learned result file carries)."""
    names = labels or LABELS
    rows = []
    for m in methods:
        by_fold = cost.get(m, {}).get(str(window), {})
        ms = [c for c in by_fold.values() if c.get("train_seconds") is not None]
        if not ms:
            continue
        pre_s = [c["pretrain_seconds"] for c in ms if c.get("pretrain_seconds") is not None]
        caps = sorted({int(c["epochs_cap"]) for c in ms if c.get("epochs_cap") is not None})
        cap = f" (capped at {', '.join(map(str, caps))} in {sum(c.get('epochs_cap') is not None for c in ms)} " \
              f"of {len(ms)} folds)" if caps else ""
        cpu = [c.get("train_cpu_seconds") for c in ms]
        cpu_pre = [c.get("pretrain_cpu_seconds") for c in ms if c.get("pretrain_seconds") is not None]
        cpu_s = "—" if None in cpu else f"{np.median(cpu) / 60:.1f}"
        if pre_s and None not in cpu:
            cpu_s += " + —" if None in cpu_pre else f" + {np.median(cpu_pre) / 60:.1f}"
        rows.append(f"| {names.get(m, m)} | {ms[0]['params'] / 1e6:.2f} M | "
                    f"{np.median([c['train_seconds'] for c in ms]) / 60:.1f} | "
                    f"{np.median([c['epochs'] for c in ms]):.0f}{cap} | "
                    f"{(f'{np.median(pre_s) / 60:.1f}' if pre_s else '—')} | {cpu_s} | {len(ms)} |")
    if not rows:
        return []
    return ["", "### Cost (one CPU thread per run)", "",
            "Minutes are wall time of the run (a run paused, or sharing its core, counts the pause); "
            "CPU minutes (training + pre-training) are the work itself, recorded per epoch since "
            "the figure exists ('—' for runs older than it).", "",
            "| method | parameters | training min per fold (median) | epochs | pre-training min per fold | "
            "CPU min per fold (median) | folds |",
            "|---|---|---|---|---|---|---|"] + rows


SIZES = ["tctst", "tctst-mid", "tctst-pre", "tctst-pre-mid"]
"""The TCTST methods of the size comparison (Table II)."""


def size_lines(agg: dict, ws: str, labels: dict | None = None) -> list[str]:
    """Table II: TCTST at the paper's model sizes, when a run has more than the default one
    (`edge`, the `cpu` budget's; a method's own `preset` override otherwise)."""
    from .models import PRESETS

    names = labels or LABELS

    rows = [(m, METHODS[m][1].get("preset", "edge")) for m in SIZES if agg.get(m, {}).get(ws)]
    if not any(p != "edge" for _, p in rows):
        return []
    out = ["", "### Model size (Table II)", "", "| method | E | heads | layers | phase RMSE % | stable | transition | n |",
           "|---|---|---|---|---|---|---|---|"]
    for m, p in rows:
        a, c = agg[m][ws], PRESETS[p]
        out.append(f"| {names[m]} | {c['emb_dim']} | {c['n_heads']} | {c['n_layers']} | {_fmt(a['phase_rmse_pct'])} | "
                   f"{_fmt(a['stable_phase_rmse_pct'])} | {_fmt(a['transition_phase_rmse_pct'])} | "
                   f"{a['phase_rmse_pct'][2]} |")
    return out


def bar_lines(agg: dict, ws: str, proposed: str, bar_pct: float | None, reference: str = "tbe-oracle",
              results: dict | None = None, labels: dict | None = None) -> list[str]:
    """The acceptance bar of the real data: the proposed method against the oracle time-based
    estimator, every learned baseline and an absolute phase-RMSE figure. With the per-subject
    `results`, each method is compared on the test subjects both have (a method still running
    may have fewer)."""

    names = labels or LABELS
    a = agg.get(proposed, {}).get(ws)
    if not a:
        return []
    mine = a["phase_rmse_pct"][0]
    out = ["", "### The bar", "", "| against | its phase RMSE % | proposed, same subjects | subjects | met |",
           "|---|---|---|---|---|"]
    others = [m for m in agg if m != proposed and ws in agg[m]
              and (m == reference or METHODS.get(m, ("",))[0] in LEARNED)]
    w = int(ws)
    for m in others:
        theirs, ours, n = agg[m][ws]["phase_rmse_pct"][0], mine, agg[m][ws]["phase_rmse_pct"][2]
        if results is not None and w in results.get(m, {}) and w in results.get(proposed, {}):
            common = sorted(set(results[m][w]) & set(results[proposed][w]))
            if common:
                theirs = mean_std([results[m][w][s_]["phase_rmse_pct"] for s_ in common])[0]
                ours = mean_std([results[proposed][w][s_]["phase_rmse_pct"] for s_ in common])[0]
                n = len(common)
        out.append(f"| {names.get(m, m)} | {theirs:.2f} | {ours:.2f} | {n} | {'yes' if ours < theirs else 'no'} |")
    if bar_pct is not None:
        out.append(f"| absolute bar | {bar_pct:.2f} | {mine:.2f} | {a['phase_rmse_pct'][2]} | "
                   f"{'yes' if mine <= bar_pct else f'no (short by {mine - bar_pct:.2f} points)'} |")
    sd = a.get("SD_phase_rmse_pct")
    if sd:
        out += ["", f"Stable {_fmt(a['stable_phase_rmse_pct'])} %, transitions {_fmt(a['transition_phase_rmse_pct'])} %, "
                    f"stair descent {_fmt(sd)} % (mean ± std over test subjects)."]
    return out


def results_per_window(results: dict, methods=None) -> dict[int, int]:
    """How many (method, test subject) results each look-back has, over `methods` (default all)."""
    count: dict[int, int] = {}
    for m in results if methods is None else methods:
        for w, by_s in results.get(m, {}).items():
            count[w] = count.get(w, 0) + len(by_s)
    return count


def reference_window(results: dict, methods: list[str]) -> int | None:
    """The look-back Fig. 7's paired panel compares against: the one with the most (method, test
    subject) results among the methods run at more than one look-back; of ties, the one with the
    most results of all methods (the look-back the single-look-back methods were run at, which the
    report's tables are about), then the smallest."""
    count = results_per_window(results, [m for m in methods if len(results.get(m, {})) > 1])
    every = results_per_window(results)
    return min(count, key=lambda w: (-count[w], -every[w], w)) if count else None


def lookback_deltas(results: dict, method: str, ref: int, key: str = "phase_rmse_pct") -> dict[int, list[float]]:
    """Per look-back, the method's per-subject change of `key` against its own result at look-back
    `ref` on the same subject, over the subjects both have (a look-back run on two subjects is
    then compared on those two, not with the mean of all)."""
    by_w = results.get(method, {})
    base = by_w.get(ref, {})
    return {w: [by_w[w][s][key] - base[s][key] for s in sorted(by_w[w]) if s in base]
            for w in sorted(by_w)}


def lookback_summary(results: dict) -> dict:
    """Fig. 7's middle panel as numbers: for each method run at more than one look-back, each
    other look-back's change in phase RMSE against the reference look-back on the same test
    subjects — `{"reference": W, "methods": {m: {w: {mean, std, n, t, p, mark}}}}` (t and p of
    the paired test of the look-back against the reference)."""
    multi = [m for m in results if len(results[m]) > 1]
    ref = reference_window(results, multi)
    out: dict = {"reference": ref, "methods": {}}
    if ref is None:
        return out
    for m in multi:
        if ref not in results[m]:
            continue
        for w, d in lookback_deltas(results, m, ref).items():
            if w == ref or not d:
                continue
            t, p = paired_t(d, [0.0] * len(d))  # the paired test of the look-back against the reference
            mean, std, n = mean_std(d)
            out["methods"].setdefault(m, {})[str(w)] = {"mean": mean, "std": std, "n": n, "t": t, "p": p,
                                                         "mark": marks(p)}
    return out


def lookback_lines(lb: dict, windows: list[int], labels: dict, methods: list[str] | None = None) -> list[str]:
    """The report's table of `lookback_summary`: one row per method (in the order of `methods`,
    default that of `lb`), one column per look-back."""
    ref, rows = lb.get("reference"), lb.get("methods", {})
    others = [w for w in windows if w != ref and any(str(w) in r for r in rows.values())]
    if ref is None or not rows or not others:
        return []
    out = [f"## Look-back against {ref} samples (Fig. 7, middle panel)", "",
           f"Change in phase RMSE (points) of each look-back against the same method at look-back {ref}, "
           "on the test subjects both have: mean ± std over those subjects (n), paired t-test.", "",
           "| method | " + " | ".join(str(w) for w in others) + " |", "|---|" + "---|" * len(others)]
    for m in [m for m in (methods or rows) if m in rows]:
        cells = []
        for w in others:
            c = rows[m].get(str(w))
            mark = f", {c['mark']}" if c is not None and c["mark"] else ""
            cells.append("–" if c is None else
                         f"{c['mean']:+.2f} ± {c['std']:.2f} ({c['n']}{mark})" if c["n"] > 1 else
                         f"{c['mean']:+.2f} (1)")
        out.append(f"| {labels.get(m, m)} | " + " | ".join(cells) + " |")
    return out + [""]


def _lookback_plot(path: Path, results: dict, methods: list[str], plt, names: dict | None = None) -> bool:
    """Fig. 7: phase RMSE, its change against the reference look-back on the same subjects, and
    phase-rate MAE, versus look-back, for the methods run at more than one look-back. A hollow
    marker is a mean over fewer test subjects than the fullest point (its n written beside it)."""

    names = names or LABELS
    multi = [m for m in methods if len(results.get(m, {})) > 1]
    # The learned methods first (coloured, solid), then the non-learned (grey, dashed).
    multi.sort(key=lambda m: METHODS.get(m, ("learned",))[0] not in LEARNED)
    ref = reference_window(results, multi)
    if not multi or ref is None:
        return False
    n_full = max(len(by_s) for m in multi for by_s in results[m].values())
    fig, axes = plt.subplots(1, 3, figsize=(15, 4.6))
    colours = plt.get_cmap("tab10").colors
    learned = [m for m in multi if METHODS.get(m, ("learned",))[0] in LEARNED]
    span = max(w for m in multi for w in results[m]) - min(w for m in multi for w in results[m])
    step = 0.012 * max(span, 1)
    for i, m in enumerate(multi):
        is_learned = m in learned
        colour = colours[learned.index(m) % len(colours)] if is_learned else ("0.35", "0.55", "0.7")[i % 3]
        style = dict(color=colour, linestyle="-" if is_learned else "--", marker="os^Dv<>p"[i % 8],
                     capsize=3, markersize=6, linewidth=1.4)
        dx = (i - (len(multi) - 1) / 2) * step
        ws = sorted(results[m])
        ns = [len(results[m][w]) for w in ws]
        panels = [
            [mean_std([results[m][w][s]["phase_rmse_pct"] for s in results[m][w]]) for w in ws],
            [mean_std(d) if d else (np.nan, np.nan, 0) for d in lookback_deltas(results, m, ref).values()],
            [mean_std([results[m][w][s]["rate_mae_pct"] for s in results[m][w]]) for w in ws],
        ]
        for ax, stats in zip(axes, panels):
            x = [w + dx for w in ws]
            y = [a[0] for a in stats]
            ax.errorbar(x, y, yerr=[a[1] for a in stats], label=names.get(m, m), **style)
            # Means over fewer subjects than the fullest point: hollow, with their n.
            part = [(xi, yi, n) for xi, yi, n in zip(x, y, ns) if n < n_full and np.isfinite(yi)]
            if part:
                ax.plot([p[0] for p in part], [p[1] for p in part], linestyle="none", marker=style["marker"],
                        markersize=7, markerfacecolor="white", markeredgecolor=colour)
                for xi, yi, n in part:
                    ax.annotate(f"n={n}", (xi, yi), textcoords="offset points", xytext=(4, 4), fontsize=7,
                                color=colour)
    axes[0].set_ylabel("phase RMSE, % of cycle")
    axes[1].set_ylabel(f"Δ phase RMSE vs look-back {ref},\nsame method and subjects (points)")
    axes[1].axhline(0.0, color="k", linewidth=0.8)
    axes[2].set_ylabel("phase-rate MAE, % per sample")
    for ax in axes:
        ax.set_xlabel("look-back window, samples")
        ax.set_xticks(sorted({w for m in multi for w in results[m]}))
        ax.grid(alpha=0.3)
    handles, labels = axes[0].get_legend_handles_labels()
    fig.legend(handles, labels, loc="lower center", ncol=min(4, len(labels)), fontsize=8, frameon=False)
    fig.suptitle(f"Look-back (the methods run at more than one): mean ± std over test subjects; hollow: "
                 f"fewer than {n_full} subjects", fontsize=10)
    fig.tight_layout(rect=(0, 0.06 + 0.035 * ((len(labels) - 1) // 4), 1, 0.94))
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return True


def _plots(out: Path, results: dict, methods: list[str], windows: list[int], proposed: str) -> list[str]:
    import matplotlib

    names = labels_for(proposed)
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    files = []
    if len(windows) > 1 and _lookback_plot(out / "fig7_lookback.png", results, methods, plt, names):
        files.append("fig7_lookback.png")
    w0 = proposed_window(results, windows, proposed)
    if proposed in results and w0 in results[proposed]:
        subj = sorted(results[proposed][w0])
        mat = np.array([[results[proposed][w0][s].get(f"{t}_phase_rmse_pct", np.nan) for t in WALK_TERRAINS]
                        for s in subj], dtype=np.float64)
        fig, ax = plt.subplots(figsize=(6, 0.45 * len(subj) + 1.5))
        im = ax.imshow(mat, cmap="viridis", aspect="auto")
        ax.set_xticks(range(len(WALK_TERRAINS)), WALK_TERRAINS)
        ax.set_yticks(range(len(subj)), subj)
        for i in range(mat.shape[0]):
            for j in range(mat.shape[1]):
                if np.isfinite(mat[i, j]):
                    ax.text(j, i, f"{mat[i, j]:.1f}", ha="center", va="center", color="w", fontsize=8)
        fig.colorbar(im, ax=ax, label="phase RMSE, %")
        ax.set_title(f"{proposed}, window {w0}: per subject and terrain")
        fig.tight_layout()
        fig.savefig(out / "fig8_heatmap.png", dpi=110)
        plt.close(fig)
        files.append("fig8_heatmap.png")
    return files


def error_shares(by_subject: dict) -> dict:
    """Where a method's squared phase error is, from its per-subject results: per terrain the
    share of the squared error and of the walking samples, pooled over the subjects, and the
    per-subject phase RMSE over walking without stair descent (mean, std, n)."""
    tot_e = tot_n = 0.0
    per = {t: [0.0, 0.0] for t in WALK_TERRAINS}
    no_sd = []
    for r in by_subject.values():
        n, rm = r.get("samples", 0), r.get("phase_rmse_pct", float("nan"))
        if not n or not np.isfinite(rm):
            continue
        e = n * rm * rm
        tot_e += e
        tot_n += n
        for t in WALK_TERRAINS:
            nt, rt = r.get(f"{t}_samples", 0), r.get(f"{t}_phase_rmse_pct", float("nan"))
            if nt and np.isfinite(rt):
                per[t][0] += nt * rt * rt
                per[t][1] += nt
        n_sd, r_sd = r.get("SD_samples", 0), r.get("SD_phase_rmse_pct", float("nan"))
        if n_sd and np.isfinite(r_sd) and n > n_sd:
            no_sd.append(float(np.sqrt(max(e - n_sd * r_sd * r_sd, 0.0) / (n - n_sd))))
        elif not n_sd:
            no_sd.append(float(rm))
    out = {t: {"error_share": v[0] / tot_e if tot_e else float("nan"),
               "sample_share": v[1] / tot_n if tot_n else float("nan")} for t, v in per.items()}
    out["without_SD_phase_rmse_pct"] = mean_std(no_sd)
    return out


def error_share_lines(agg_methods: list[str], results: dict, w: int, labels: dict) -> list[str]:
    rows = [(m, error_shares(results[m][w])) for m in agg_methods if w in results.get(m, {})]
    if not rows:
        return []
    lines = ["", "### Where the error is", "",
             "Share of each method's squared phase error per terrain, pooled over its test subjects (the "
             "terrain's share of the walking samples in brackets), and its phase RMSE over walking without "
             "stair descent (mean ± std over subjects).", "",
             "| method | " + " | ".join(WALK_TERRAINS) + " | RMSE % without SD |",
             "|---|" + "---|" * (len(WALK_TERRAINS) + 1)]
    for m, sh in rows:
        cells = [f"{100 * sh[t]['error_share']:.0f} % ({100 * sh[t]['sample_share']:.0f} %)" for t in WALK_TERRAINS]
        lines.append(f"| {labels.get(m, m)} | " + " | ".join(cells) + f" | {_fmt(sh['without_SD_phase_rmse_pct'])} |")
    return lines


def proposed_window(results: dict, windows: list[int], proposed: str) -> int:
    """The look-back the per-subject figures show: the one where the proposed method has the
    most test subjects; of those, the one with the most results of all methods (the look-back
    the tables compare most methods at), then the first; else the first."""
    have = [w for w in windows if w in results.get(proposed, {})]
    total = results_per_window(results)
    return max(have, key=lambda w: (len(results[proposed][w]), total[w])) if have else windows[0]


def _transition_plot(out: Path, ds: D.Dataset, proposed: str, window: int, dest: Path | None = None) -> str | None:
    """The proposed method's estimate against the true phase around a terrain transition of a
    test subject of fold 0 (its run under `out`; the figure written to `dest`, default `out`)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from .train import evaluate_model, load_checkpoint, model_from_checkpoint

    run = out / "runs" / f"{proposed}-w{window}" / "fold0"
    folds = json.loads((out / "folds.json").read_text())
    if not (run / "ckpt" / "best.pt").exists():
        return None
    ck = load_checkpoint(run / "ckpt" / "best.pt")
    sub = ds.select([folds[0]["test"][0]])
    s = next((x for x in sub.sessions if x.transition.any()), None)
    if s is None:
        return None
    one = D.Dataset(sub.layout, sub.rate_hz, [s])
    w = D.windows(one, ck["window"], 1)
    _, g, _ = evaluate_model(model_from_checkpoint(ck), w)
    phi = (np.arctan2(g[:, 1], g[:, 0]) / (2 * np.pi)) % 1.0
    ends = w.ends
    i0 = int(np.flatnonzero(s.transition)[0])
    sel = (ends >= i0 - int(3 * ds.rate_hz)) & (ends < i0 + int(5 * ds.rate_hz))
    t = ends[sel] / ds.rate_hz
    fig, ax = plt.subplots(figsize=(9, 3))
    ax.plot(t, s.phase[ends[sel]], color="black", lw=1.2, label="true")
    ax.plot(t, phi[sel], color="#2b7bba", lw=1.0, label="estimated")
    tr = s.transition[ends[sel]]
    ax.fill_between(t, 0, 1, where=tr, color="orange", alpha=0.2, label="transition")
    ax.set_xlabel("time, s")
    ax.set_ylabel("phase")
    ax.set_title(f"{proposed} on {folds[0]['test'][0]} ({s.session}): a terrain transition")
    ax.legend(fontsize=8, loc="upper right")
    fig.tight_layout()
    fig.savefig((dest or out) / "fig_transition.png", dpi=110)
    plt.close(fig)
    return "fig_transition.png"


def selection_lines(methods: list[str], table: dict, choices: dict, labels: dict) -> list[str]:
    """How each figure was chosen: a nested method's per-fold choice (on the fold's validation
    subjects) and, for every other learned method, the warning that choosing it among the others
    by these figures is choosing on test subjects."""
    nested = [m for m in methods if table.get(m, ("",))[0] == "nested" and m in choices]
    lines = ["## How each figure was selected", "",
             "A **nested** method is a set of candidates; in each outer fold the candidate with the lowest phase "
             "RMSE on that fold's validation subject(s) is chosen and only then are the fold's test subjects scored, "
             "once. Every other row is one fixed method: its own figure is honest, but picking the best of these "
             "rows by their figures is a choice made on the test subjects (the historical rows of this report "
             "were chosen among many so), and such a pick is labelled *selected on test subjects* wherever it "
             "is quoted.", ""]
    for m in nested:
        for w, by_k in sorted(choices[m].items(), key=lambda x: int(x[0])):
            lines += [f"### {labels.get(m, m)}, look-back {w}: the choice per fold", "",
                      "| fold | validation | test | chosen | validation phase RMSE % of each candidate |",
                      "|---|---|---|---|---|"]
            for k, c in sorted(by_k.items(), key=lambda x: int(x[0])):
                vals = ", ".join(f"{n} {v:.2f}" for n, v in c["validation_phase_rmse_pct"].items())
                lines.append(f"| {int(k) + 1} | {' '.join(c['validation_subjects'])} | {' '.join(c['test'])} | "
                             f"{c['choice']} | {vals} |")
            lines.append("")
    return lines


def seed_lines(results: dict, families: dict, windows: list[int], labels: dict) -> list[str]:
    """A recipe retrained with several seeds: its mean over subjects per seed, the mean and
    spread over seeds, beside the spread over subjects (a difference inside the seed spread is
    no difference)."""
    lines = []
    for fam, members in families.items():
        for w in windows:
            have = [m for m in members if w in results.get(m, {})]
            if len(have) < 2:
                continue
            subjects = sorted(set.intersection(*[set(results[m][w]) for m in have]))
            if not subjects:
                continue
            per_seed = [float(np.mean([results[m][w][s]["phase_rmse_pct"] for s in subjects])) for m in have]
            per_subj = [float(np.mean([results[m][w][s]["phase_rmse_pct"] for m in have])) for s in subjects]
            if not lines:
                lines = ["## Spread over seeds", "",
                         "| recipe | look-back | seeds | subjects | mean over seeds | std over seeds | std over "
                         "subjects (seed mean) | per seed |", "|---|---|---|---|---|---|---|---|"]
            lines.append(f"| {labels.get(fam, fam)} | {w} | {len(have)} | {len(subjects)} | {np.mean(per_seed):.2f} | "
                         f"{np.std(per_seed, ddof=1):.2f} | {np.std(per_subj, ddof=1) if len(per_subj) > 1 else 0:.2f} | "
                         f"{', '.join(f'{v:.2f}' for v in per_seed)} |")
    return lines + [""] if lines else []


def write_report(out: Path, results: dict, ds: D.Dataset, methods: list[str], windows: list[int], budget: str,
                 seconds: float, proposed: str = "tctst-pre", bar_pct: float | None = None,
                 dest: Path | None = None) -> None:
    """The report of the benchmark folder `out` (its folds, runs and costs), with t-tests and the
    bar against `proposed`: `report.md`, `summary.json`, `results.parquet` and the figures, written
    to `dest` (default `out`)."""
    names = labels_for(proposed)

    out = Path(out)
    dest = Path(dest) if dest is not None else out
    dest.mkdir(parents=True, exist_ok=True)
    sm = summary(results, proposed)
    cost = costs(out)
    (dest / "summary.json").write_text(json.dumps({"results": results, **sm, "costs": cost}, indent=1,
                                                 default=float))
    files = _plots(dest, results, methods, windows, proposed)
    try:
        tp = _transition_plot(out, ds, proposed, proposed_window(results, windows, proposed), dest)
        if tp is None and (dest / "fig_transition.png").exists():
            tp = "fig_transition.png"  # restored with the results (the model is not on disk)
        if tp:
            files.append(tp)
    except Exception as e:  # a plot must not lose the report
        print(f"transition plot not drawn: {e}")
    folds = json.loads((out / "folds.json").read_text())
    write_parquet(dest, results, folds)
    lines = [f"# Benchmark: {ds.layout} at {ds.rate_hz:g} Hz, {len(ds.subjects)} subjects", "",
             f"Budget `{budget}`; {len(folds)} subject-wise folds (train / validation / test = "
             f"{len(folds[0]['train'])} / {len(folds[0]['val'])} / {len(folds[0]['test'])}), each subject tested "
             f"once; mean ± std over test subjects. This invocation ran {seconds / 60:.1f} min (results found on "
             f"disk are reused). Numbers: `summary.json` (aggregates, t-tests) and `results.parquet` (one row "
             f"per method × window × test subject). Phase RMSE in % of the gait cycle (circular error), phase-rate MAE in % of the "
             f"cycle per sample, over walking samples from the first full window on.", ""]
    agg = sm["aggregate"]
    for w in windows:
        ws = str(w)
        lines += [f"## Look-back {w} samples ({w / ds.rate_hz:.2f} s)", "",
                  "### Methods (Tables II–III)", "",
                  "| method | phase RMSE % | stable | transition | rate MAE %/sample | n |",
                  "|---|---|---|---|---|---|"]
        for m in methods:
            a = agg.get(m, {}).get(ws)
            if not a:
                continue
            lines.append(f"| {names.get(m, m)} | {_fmt(a['phase_rmse_pct'])} | {_fmt(a['stable_phase_rmse_pct'])} | "
                         f"{_fmt(a['transition_phase_rmse_pct'])} | {_fmt(a['rate_mae_pct'], 3)} | "
                         f"{a['phase_rmse_pct'][2]} |")
        lines += ["", "### Per terrain, phase RMSE %", "",
                  "| method | " + " | ".join(WALK_TERRAINS) + " |", "|---|" + "---|" * len(WALK_TERRAINS)]
        for m in methods:
            a = agg.get(m, {}).get(ws)
            if a:
                lines.append(f"| {names.get(m, m)} | " + " | ".join(_fmt(a[f"{t}_phase_rmse_pct"]) for t in WALK_TERRAINS)
                             + " |")
        lines += error_share_lines([m for m in methods if agg.get(m, {}).get(ws)], results, w, names)
        emb = [m for m in ("tctst", "tctst-rnn", "tctst-mlp", "tctst-patch") if agg.get(m, {}).get(ws)]
        if len(emb) > 1:
            lines += ["", "### Embeddings inside TCTST (Table I)", "", "| embedding | phase RMSE % | rate MAE | n |",
                      "|---|---|---|---|"]
            for m in emb:
                a = agg[m][ws]
                lines.append(f"| {names[m]} | {_fmt(a['phase_rmse_pct'])} | {_fmt(a['rate_mae_pct'], 3)} | "
                             f"{a['phase_rmse_pct'][2]} |")
        lines += size_lines(agg, ws, names)
        lines += bar_lines(agg, ws, proposed, bar_pct, results=results, labels=names)
        lines += cost_lines(cost, methods, w, names)
        tt = sm["t_tests"].get(ws, {})
        if tt:
            lines += ["", f"### Paired t-tests, {names.get(proposed, proposed)} vs each (Table IV)", "",
                      "| method | phase RMSE: t, p | rate MAE: t, p |", "|---|---|---|"]
            for m, r in tt.items():
                a, b = r["phase_rmse_pct"], r["rate_mae_pct"]
                lines.append(f"| {names.get(m, m)} | {a['t']:.2f}, {a['p']:.3g} {a['mark']} | "
                             f"{b['t']:.2f}, {b['p']:.3g} {b['mark']} |")
            lines += ["", "Marks: * p < 0.05, ** p < 0.01, *** p < 0.001, n.s. not significant (two-sided, paired "
                          "over test subjects)."]
        lines.append("")
    lines += lookback_lines(sm["lookback"], windows, names, methods)
    lines += selection_lines(methods, METHODS, nested_choices(out), names)
    lines += seed_lines(results, SEED_FAMILIES, windows, names)
    if files:
        lines += ["## Figures", ""]
        for f in files:
            lines += [f"![{f}]({f})", ""]
            if f == "fig7_lookback.png":
                multi = [m for m in methods if len(results.get(m, {})) > 1]
                lines += [f"Fig. 7 has the methods run at more than one look-back ({', '.join(multi)}); the "
                          "others are in the tables. Its middle panel is each method's change in phase RMSE "
                          f"against its own look-back {reference_window(results, multi)} on the same test "
                          "subjects, so that a look-back run on fewer folds is compared on those folds' "
                          "subjects, not with the mean of all.", ""]
    lines += ["## Folds", "", "| fold | train | validation | test |", "|---|---|---|---|"]
    for k, f in enumerate(folds):
        lines.append(f"| {k} | {' '.join(f['train'])} | {' '.join(f['val'])} | {' '.join(f['test'])} |")
    (dest / "report.md").write_text("\n".join(lines) + "\n")
