"""The training-curve picture of a run: ``NAME/curves.png`` beside ``NAME/metrics.jsonl``.

Panels against the step: the losses (total, segmentation, coordinates: star + dash for csl,
xyz for the baselines), the mean distance of the recovered object point to the ground truth (mm),
the held-out validation when the run has one (coordinate error as a fraction of the best constant
output's, below 1 = better than a constant; segmentation IoU; AR_MSSD, AR_MSPD), and the learning
rate. Phase 2 (the uncertainty NLLs) is shaded.
"""

from __future__ import annotations

import json
from pathlib import Path

from ..fileio import atomic_path


def read_metrics(path: str | Path) -> list[dict]:
    """The JSON lines of a metrics.jsonl (a torn last line of a killed run is ignored)."""
    rows = []
    for line in Path(path).read_text(encoding="utf-8").splitlines():
        try:
            rows.append(json.loads(line))
        except json.JSONDecodeError:
            continue
    return rows


def plot_training(metrics: str | Path, out_png: str | Path, title: str = "") -> None:
    """Write the curves of one network's metrics.jsonl to ``out_png`` (atomically)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = read_metrics(metrics)
    vals = [(r["step"], r["val"]) for r in rows if r.get("val", {}).get("instances")]
    rows = [r for r in rows if "loss" in r]
    if not rows:
        return
    steps = [r["step"] for r in rows]
    fig, axes = plt.subplots(1, 4 if vals else 3, figsize=(16 if vals else 12, 3.4))
    for key in ("loss", "seg", "star", "dash", "xyz"):
        if key in rows[0]:
            axes[0].plot(steps, [r.get(key, float("nan")) for r in rows], lw=1.2 if key == "loss" else 0.9, label=key)
    axes[0].set_yscale("log")
    axes[0].set_title("losses")
    axes[0].legend(fontsize=7)
    axes[1].plot(steps, [r.get("point_err_mm", float("nan")) for r in rows], color="tab:red", lw=0.9)
    axes[1].set_title("object point error (mm)")
    if vals:
        ax = axes[2]
        vs = [s for s, _ in vals]
        for key, label in (("star_ratio", "star / constant"), ("dash_ratio", "dash / constant"),
                           ("xyz_ratio", "xyz / constant"), ("seg_iou", "seg IoU"), ("ar_mssd", "AR_MSSD"),
                           ("ar_mspd", "AR_MSPD")):
            if key in vals[-1][1]:
                ax.plot(vs, [v.get(key, float("nan")) for _, v in vals], marker=".", lw=0.9, label=label)
        ax.axhline(1.0, color="k", lw=0.6, ls=":")
        ax.set_ylim(0.0, 1.5)
        ax.set_title("held-out validation")
        ax.legend(fontsize=7)
    axes[-1].plot(steps, [r.get("lr", float("nan")) for r in rows], color="tab:gray")
    axes[-1].set_title("learning rate")
    phase2 = [s for s, r in zip(steps, rows) if r.get("phase") == 2]
    for ax in axes:
        ax.set_xlabel("step")
        ax.grid(alpha=0.3)
        if phase2:
            ax.axvspan(phase2[0], steps[-1], color="tab:blue", alpha=0.06, lw=0)
    fig.suptitle(title or Path(metrics).parent.name)
    fig.tight_layout()
    with atomic_path(out_png) as tmp:
        fig.savefig(tmp, dpi=100, format="png")
    plt.close(fig)
