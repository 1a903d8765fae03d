"""Plots of `exo-fleet demo` (run by it with the training venv's matplotlib):
plots/data.json -> phase_rmse.png, trajectory_rmse.png, phase_traces.png."""
import json
import sys
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402


def bars(ax, names, a, b, la, lb, ylabel, title):
    x = range(len(names))
    w = 0.38
    ax.bar([i - w / 2 for i in x], [v if v is not None else 0 for v in a], w, label=la, color="#9aa5b1")
    ax.bar([i + w / 2 for i in x], [v if v is not None else 0 for v in b], w, label=lb, color="#2b7bba")
    ax.set_xticks(list(x), names)
    ax.set_ylabel(ylabel)
    ax.set_title(title)
    ax.legend()
    ax.grid(axis="y", alpha=0.3)


def main(data_path: str, out_dir: str) -> None:
    data = json.loads(Path(data_path).read_text())
    out = Path(out_dir)
    ws = data["summary"]["wearers"]
    names = [w["device"] for w in ws]

    fig, ax = plt.subplots(figsize=(7, 4))
    bars(ax, names, [w["phase_rmse_before_pct"] for w in ws], [w["phase_rmse_after_pct"] for w in ws],
         "base model v1", "personal model", "phase RMSE, % of the cycle",
         "Walk 2 (unseen by both models) vs retrospective labels")
    fig.tight_layout()
    fig.savefig(out / "phase_rmse.png", dpi=110)
    plt.close(fig)

    fig, ax = plt.subplots(figsize=(7, 4))
    bars(ax, names, [w["trajectory_rmse_fleet_deg"] for w in ws], [w["trajectory_rmse_refit_deg"] for w in ws],
         "fleet template", "per-wearer refit", "hip angle RMSE, degrees",
         "Planned θ(φ) vs measured hip angle (held-out strides)")
    fig.tight_layout()
    fig.savefig(out / "trajectory_rmse.png", dpi=110)
    plt.close(fig)

    traces = data.get("traces", {})
    if traces:
        n = len(traces)
        fig, axes = plt.subplots(n, 2, figsize=(11, 2.2 * n), squeeze=False, sharey=True)
        for row, (dev, tr) in enumerate(sorted(traces.items())):
            for col, part in enumerate(("before", "after")):
                ax = axes[row][col]
                d = tr[part]
                ax.plot(d["t_s"], d["label"], color="black", lw=1.2, label="label (retrospective)")
                ax.plot(d["t_s"], d["estimate"], color="#d9534f" if part == "before" else "#2b7bba", lw=1.0,
                        label="estimate")
                v = sorted(set(d["model_version"]))
                ax.set_title(f"{dev}: {part} the update (model v{', v'.join(map(str, v))})", fontsize=9)
                ax.set_ylim(-0.05, 1.05)
                if col == 0:
                    ax.set_ylabel("phase")
                if row == n - 1:
                    ax.set_xlabel("time in walk 2, s")
                if row == 0 and col == 0:
                    ax.legend(fontsize=8, loc="upper right")
        fig.tight_layout()
        fig.savefig(out / "phase_traces.png", dpi=100)
        plt.close(fig)


if __name__ == "__main__":
    main(sys.argv[1], sys.argv[2])
