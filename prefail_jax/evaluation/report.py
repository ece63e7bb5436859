"""Evaluation reports: ``metrics.json``, a Markdown ``report.md`` beside the paper's figures, and plots
(risk curves of example trajectories of each case, as in the paper's Fig. 5; the threshold sweep).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from prefail_jax.evaluation.split import format_metric, result_table
from prefail_jax.evaluation.metrics import CASES
from prefail_jax.predictor import to_json

# The paper's simulated-data figures for PREFAIL (their data, ResNet-18/50/152; paper Table I-III).
PAPER_SIM = {"precision": "0.991-0.995", "accuracy": "0.995-0.997", "recall": "0.995", "eta": "0.923-0.964"}
PAPER_ABLATION = {"without relative motion": "precision 0.812, eta 0.596", "without past risk": "precision 0.314",
                  "without joint speeds": "precision 0.384", "without images": "precision 0.973, eta 0.904"}
PAPER_CURVES = {"hermite": "0.995 / 0.923", "bezier": "0.973 / 0.887", "linear": "0.958 / 0.825",
                "step": "0.314 / 0.137"}


def plot_examples(result: dict, data, path: Path, per_case: int = 1) -> Path:
    """Predicted vs ground-truth risk of example trajectories of each case, with t_stop, the alarm
    (t_stop_pred) and t_fail marked."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    picks = [(c, i) for c in range(len(CASES)) for i in np.flatnonzero(result["cases"] == c)[:per_case]]
    fig, axes = plt.subplots(1, max(len(picks), 1), figsize=(3.2 * max(len(picks), 1), 2.8), squeeze=False)
    for ax, (case, i) in zip(axes[0], picks):
        traj, n = int(result["trajectories"][i]), int(result["lengths"][i])
        gt = np.asarray(data.frames["risk"][data.offsets[traj]:data.offsets[traj] + n])
        ax.plot(gt, color="0.4", lw=1.5, label="ground truth")
        ax.plot(result["risks"][i, :n], color="tab:blue", lw=1.5, label="predicted")
        ax.axhline(0.5, color="0.7", lw=0.8, ls=":")
        if result["t_stop"][i] >= 0:
            ax.axvline(result["t_stop"][i], color="tab:green", ls="--", lw=1, label="t_stop")
            ax.axvline(result["t_fail"][i], color="tab:red", ls="--", lw=1, label="t_fail")
        if result["t_pred"][i] >= 0:
            ax.axvline(result["t_pred"][i], color="tab:orange", lw=1, label="t_stop_pred (alarm)")
        ax.set_title(f"{CASES[case]} (trajectory {traj})", fontsize=9)
        ax.set_xlabel("frame")
        ax.set_ylim(-0.05, 1.05)
    axes[0][0].set_ylabel("risk")
    handles, labels = [], []
    for ax in axes[0]:
        for h, lab in zip(*ax.get_legend_handles_labels()):
            if lab not in labels:
                handles.append(h)
                labels.append(lab)
    fig.legend(handles, labels, loc="lower center", ncol=5, fontsize=8, frameon=False)
    fig.tight_layout(rect=(0, 0.1, 1, 1))
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


def plot_sweep(sweep: list[dict], path: Path) -> Path:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    th = [r["threshold"] for r in sweep]
    fig, ax = plt.subplots(figsize=(5, 3.2))
    for key in ("precision", "recall", "accuracy", "eta"):
        ax.plot(th, [np.nan if r[key] is None else r[key] for r in sweep], marker=".", label=key)
    ax.axvline(0.5, color="0.7", ls=":", lw=1)
    ax.set_xlabel("alarm threshold")
    ax.set_ylim(0, 1.02)
    ax.legend(fontsize=8)
    ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


def write_report(out_dir: Path, result: dict, data, info: dict) -> dict[str, Path]:
    """Writes metrics.json, report.md and the plots of one evaluation into ``out_dir``."""
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    paths = {"examples": plot_examples(result, data, out_dir / "risk_curves.png")}
    if "threshold_sweep" in result:
        paths["sweep"] = plot_sweep(result["threshold_sweep"], out_dir / "threshold_sweep.png")
    metrics = {"split": result["split"], "evaluated": result["evaluated"], "excluded": result["excluded"],
               "overall": result["overall"], "per_family": result["per_family"],
               "threshold_sweep": result.get("threshold_sweep", []), **info}
    paths["metrics"] = out_dir / "metrics.json"
    paths["metrics"].write_text(to_json(metrics))
    fmt = format_metric
    o = result["overall"]
    lines = [f"# PREFAIL evaluation: {result['split']} split", "",
             f"{result['evaluated']} trajectories evaluated causally (the predictor's own past risks), "
             f"alarm at the first frame with risk >= 0.5. Excluded: "
             f"{', '.join(f'{v} {k}' for k, v in result['excluded'].items()) or 'none'}. "
             f"Unpreventable failures (no safe e-stop frame; never a TP): {o.get('unpreventable', 0)}"
             + (" (the row 'preventable only' leaves them out)." if o.get("unpreventable") else "."), "",
             result_table(result), "",
             "## Beside the paper (simulated data; theirs, not ours)", "",
             "| | precision | accuracy | recall | eta |", "|---|---:|---:|---:|---:|",
             f"| this run | {fmt(o['precision'])} | {fmt(o['accuracy'])} | {fmt(o['recall'])} | {fmt(o['eta'])} |"]
    if "twin" in info:  # train.py's twin stage: twin.md
        t = info["twin"]["test"]
        lines += [f"| the twin, {info['twin']['rule']} (twin.md) | {fmt(t['precision'])} | {fmt(t['accuracy'])} | "
                  f"{fmt(t['recall'])} | {fmt(t['eta'])} |"]
    lines += [f"| paper, PREFAIL (ResNet-18/50/152) | {PAPER_SIM['precision']} | {PAPER_SIM['accuracy']} | "
             f"{PAPER_SIM['recall']} | {PAPER_SIM['eta']} |", "",
             "![risk curves](risk_curves.png)", ""]
    if "sweep" in paths:
        lines += ["## Threshold sweep", "", "| threshold | precision | accuracy | recall | eta |",
                  "|---:|---:|---:|---:|---:|"]
        lines += [f"| {r['threshold']:.2f} | {fmt(r['precision'])} | {fmt(r['accuracy'])} | {fmt(r['recall'])} | "
                  f"{fmt(r['eta'])} |" for r in result["threshold_sweep"]]
        lines += ["", "![threshold sweep](threshold_sweep.png)", ""]
    if info:
        lines += ["## Run", "", "```json", to_json(info), "```", ""]
    paths["report"] = out_dir / "report.md"
    paths["report"].write_text("\n".join(lines))
    return paths
