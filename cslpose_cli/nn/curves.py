"""The training-curve picture of a run: ``NAME/curves.png`` beside ``NAME/metrics.jsonl``.

Three panels against the step: the losses (total, segmentation, coordinates: star + dash for csl,
xyz for the baselines), the mean distance of the recovered object point to the ground truth (mm),
and the learning rate. Phase 2 (the uncertainty NLLs) is shaded.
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
    if not rows:
        return
    steps = [r["step"] for r in rows]
    fig, axes = plt.subplots(1, 3, figsize=(12, 3.4))
    for key in ("loss", "seg", "star", "dash", "xyz"):
        if key in rows[0]:
            axes[0].plot(steps, [r.get(key, float("nan")) for r in rows], lw=1.2 if key == "loss" else 0.9, label=key)
    axes[0].set_yscale("log")
    axes[0].set_title("losses")
    axes[0].legend(fontsize=7)
    axes[1].plot(steps, [r.get("point_err_mm", float("nan")) for r in rows], color="tab:red", lw=0.9)
    axes[1].set_title("object point error (mm)")
    axes[2].plot(steps, [r.get("lr", float("nan")) for r in rows], color="tab:gray")
    axes[2].set_title("learning rate")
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
