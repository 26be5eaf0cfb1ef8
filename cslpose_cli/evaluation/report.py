"""Outputs of ``cslpose eval`` for one results file, all written atomically:

* ``{stem}_scores_bop19.json``: the scores (toolkit keys first, then recall per threshold, per
  object, per symmetry class and bookkeeping);
* ``{stem}_errors.csv`` (optional): one row per scored (estimate, valid GT) pair with its raw and
  normalised errors and whether it was matched at each error's middle threshold;
* ``{stem}_recall.png`` (optional): recall against threshold per error type.

:func:`score_file` scores one results file and writes these (what ``cslpose eval`` does per file).
"""

from __future__ import annotations

import csv
import json
import math
from contextlib import ExitStack, contextmanager
from pathlib import Path
from typing import Callable, Iterator

import numpy as np

from ..fileio import atomic_path, write_text_atomic
from .dataset import EvalDataset
from .pipeline import EvalConfig, EvalResult, SceneResult, evaluate, normalised_errors
from .score import VSD_TAUS


def output_paths(results_path: Path, out_dir: Path | None) -> dict[str, Path]:
    """Where the outputs of one results file go: ``out_dir`` or the CSV's folder."""
    folder = Path(out_dir) if out_dir is not None else results_path.parent
    stem = results_path.name[:-4] if results_path.name.lower().endswith(".csv") else results_path.name
    return {"json": folder / f"{stem}_scores_bop19.json", "errors": folder / f"{stem}_errors.csv",
            "plot": folder / f"{stem}_recall.png"}


def _json_safe(value):
    if isinstance(value, float) and not math.isfinite(value):
        return None
    if isinstance(value, dict):
        return {k: _json_safe(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_json_safe(v) for v in value]
    return value


def write_scores(path: Path, scores: dict) -> None:
    write_text_atomic(path, json.dumps(_json_safe(scores), indent=2) + "\n")


ERRORS_HEADER = (["scene_id", "im_id", "obj_id", "line", "score", "rank", "gt_id", "visib_fract",
                  "mssd_mm", "mssd_norm", "mspd_px", "mspd_norm"] + [f"vsd_tau{t:.2f}" for t in VSD_TAUS])


@contextmanager
def errors_csv(path: Path, dataset: EvalDataset) -> Iterator[Callable[[SceneResult], None]]:
    """Per-pair errors (see the module doc), written scene by scene: yields the ``on_scene``
    callback of :func:`~cslpose_cli.evaluation.pipeline.evaluate`. The file appears at ``path``
    when the block ends without an error (nothing is left otherwise). mssd_mm is 'inf' when the
    model centres are a diameter or more apart (the toolkit does not compute it then)."""
    with atomic_path(path) as tmp, open(tmp, "w", newline="", encoding="utf-8") as f:
        w = csv.writer(f, lineterminator="\n")
        w.writerow(ERRORS_HEADER)

        def write_scene(r: SceneResult) -> None:
            for case, errs in zip(r.cases, r.errors):
                t = case.target
                infos = r.scene.gt_info[t.im_id]
                norm = normalised_errors(dataset, case, errs)
                for i, ei in enumerate(case.est_idx):
                    est = r.estimates[ei]
                    for j, gi in enumerate(case.gt_ids):
                        w.writerow([t.scene_id, t.im_id, t.obj_id, est.line, f"{est.score:.6g}", i, int(gi),
                                    f"{infos[gi].visib_fract:.4f}", f"{errs.mssd[i, j]:.10g}",
                                    f"{norm['mssd'][i, j]:.10g}", f"{errs.mspd[i, j]:.10g}",
                                    f"{norm['mspd'][i, j]:.10g}", *(f"{v:.10g}" for v in errs.vsd[i, j])])

        yield write_scene


def plot_recalls(path: Path, scores: dict, title: str = "") -> None:
    """Recall against threshold for VSD (one thin line per tau, their mean bold), MSSD, MSPD."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    per = scores["recall_per_threshold"]
    fig, axes = plt.subplots(1, 3, figsize=(12, 3.8), sharey=True)
    vsd = np.asarray(per["vsd"]["recall"])
    th = per["vsd"]["thresholds"]
    cmap = plt.get_cmap("viridis")
    for k, tau in enumerate(per["vsd"]["taus"]):
        axes[0].plot(th, vsd[k], color=cmap(k / max(1, len(vsd) - 1)), lw=0.8, alpha=0.8,
                     label=f"tau {tau:.2f}" if k in (0, len(vsd) - 1) else None)
    axes[0].plot(th, vsd.mean(axis=0), color="k", lw=2, label="mean over tau")
    axes[0].set_title(f"VSD  AR {scores['bop19_average_recall_vsd']:.3f}")
    axes[0].set_xlabel("threshold (VSD error)")
    axes[0].legend(fontsize=7, loc="lower right")
    axes[1].plot(per["mssd"]["thresholds"], per["mssd"]["recall"], "o-", color="tab:blue")
    axes[1].set_title(f"MSSD  AR {scores['bop19_average_recall_mssd']:.3f}")
    axes[1].set_xlabel("threshold (fraction of diameter)")
    axes[2].plot(per["mspd"]["thresholds"], per["mspd"]["recall"], "o-", color="tab:orange")
    axes[2].set_title(f"MSPD  AR {scores['bop19_average_recall_mspd']:.3f}")
    axes[2].set_xlabel("threshold (px at 640 px width)")
    axes[0].set_ylabel("recall")
    for ax in axes:
        ax.set_ylim(-0.02, 1.02)
        ax.grid(alpha=0.3)
    fig.suptitle(f"{title}  AR {scores['bop19_average_recall']:.4f}".strip())
    fig.tight_layout()
    with atomic_path(path) as tmp:
        fig.savefig(tmp, dpi=110)
    plt.close(fig)


def score_file(results_path: Path, dataset: EvalDataset, config: EvalConfig, out_dir: Path | None, *,
               with_errors: bool = False, plot: bool = False,
               progress: Callable[[str, int, int], None] | None = None,
               lock: Callable[[Path, str], None] | None = None) -> tuple[EvalResult, list[Path]]:
    """Score one BOP results CSV (:func:`~cslpose_cli.evaluation.pipeline.evaluate`) and write its
    outputs (:func:`output_paths`): the scores JSON, with ``with_errors`` the errors CSV, with
    ``plot`` the recall plot. ``lock(path, what)`` takes the scores' output lock
    (``.{stem}_scores_bop19.lock`` beside them) before anything is scored. Returns (the result,
    the files written in that order)."""
    paths = output_paths(results_path, out_dir)
    if lock is not None:
        lock(paths["json"].parent / f".{paths['json'].stem}.lock", f"the scores of {results_path.name}")
    with ExitStack() as stack:
        on_scene = stack.enter_context(errors_csv(paths["errors"], dataset)) if with_errors else None
        result = evaluate(results_path, dataset, config, progress=progress, on_scene=on_scene)
    write_scores(paths["json"], result.scores)
    written = [paths["json"]] + ([paths["errors"]] if with_errors else [])
    if plot:
        plot_recalls(paths["plot"], result.scores, title=results_path.name)
        written.append(paths["plot"])
    return result, written
