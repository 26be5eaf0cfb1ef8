"""A network's metrics (``NAME/metrics.jsonl``) and its training curves (``NAME/curves.png``).

metrics.jsonl holds one JSON object per line: ``{"step", "epoch", "phase", <losses>, "lr",
"images_per_s", "loader_frac", "world_size"}`` every ``train.log_every`` steps, and
``{"step", "val": {...}}`` for each held-out validation.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

from ..fileio import atomic_path, write_text_atomic


def read_metrics(path: str | Path) -> list[dict]:
    """The JSON lines of a metrics.jsonl (a torn last line of a killed run is ignored)."""
    rows = []
    for line in Path(path).read_text(encoding="utf-8").splitlines():
        try:
            rows.append(json.loads(line))
        except json.JSONDecodeError:
            continue
    return rows


def truncate_metrics(path: Path, step: int) -> None:
    """Keep the metrics lines up to ``step`` (a resumed run rewrites what came after its checkpoint;
    a run that starts at step 0 keeps nothing)."""
    if not path.is_file():
        return
    if step == 0:
        write_text_atomic(path, "")
        return
    keep = []
    for line in path.read_text(encoding="utf-8").splitlines():
        try:
            if json.loads(line).get("step", 0) <= step:
                keep.append(line)
        except json.JSONDecodeError:
            break  # a line cut by a kill: drop it and the rest
    write_text_atomic(path, "".join(f"{line}\n" for line in keep))


@dataclass(frozen=True)
class Panel:
    """One panel of the curves picture: ``keys`` ((key, label) pairs) of the training lines, or with
    ``val`` of the validation lines, against the step; log scale, y range and a reference line."""

    title: str
    keys: tuple[tuple[str, str], ...]
    val: bool = False
    log: bool = False
    ylim: tuple[float, float] | None = None
    hline: float | None = None


def plot_curves(metrics: str | Path, out_png: str | Path, title: str, panels: tuple[Panel, ...]) -> None:
    """Draw ``panels`` and the learning rate from a metrics.jsonl into ``out_png`` (atomically).

    A validation panel is left out until a validation with instances is logged; keys missing from
    the lines are skipped; phase 2 (lines with ``"phase": 2``) is shaded.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = read_metrics(metrics)
    vals = [(r["step"], r["val"]) for r in rows if isinstance(r.get("val"), dict) and r["val"].get("instances")]
    rows = [r for r in rows if "loss" in r]
    if not rows:
        return
    steps = [r["step"] for r in rows]
    panels = [p for p in panels if vals or not p.val]
    fig, axes = plt.subplots(1, len(panels) + 1, figsize=(4 * (len(panels) + 1), 3.4))
    for ax, panel in zip(axes, panels):
        xs, ys = ([s for s, _ in vals], [v for _, v in vals]) if panel.val else (steps, rows)
        shown = [(k, label) for k, label in panel.keys if any(k in y for y in ys)]
        for k, label in shown:
            ax.plot(xs, [y.get(k, float("nan")) for y in ys], marker="." if panel.val else None,
                    lw=1.2 if k == "loss" else 0.9, label=label)
        if panel.log:
            ax.set_yscale("log")
        if panel.ylim:
            ax.set_ylim(*panel.ylim)
        if panel.hline is not None:
            ax.axhline(panel.hline, color="k", lw=0.6, ls=":")
        if len(shown) > 1:
            ax.legend(fontsize=7)
        ax.set_title(panel.title)
    axes[-1].plot(steps, [r.get("lr", float("nan")) for r in rows], color="tab:gray", lw=0.9)
    axes[-1].set_title("learning rate")
    phase2 = [s for s, r in zip(steps, rows) if r.get("phase") == 2]
    for ax in axes:
        ax.set_xlabel("step")
        ax.grid(alpha=0.3)
        if phase2:
            ax.axvspan(phase2[0], steps[-1], color="tab:blue", alpha=0.06, lw=0)
    fig.suptitle(title)
    fig.tight_layout()
    with atomic_path(out_png) as tmp:
        fig.savefig(tmp, dpi=100, format="png")
    plt.close(fig)
