"""BOP19 target bookkeeping and greedy one-to-one matching (as the toolkit's pose_matching).

Per target (scene, image, object, inst_count):

* only the inst_count highest-scored estimates of that object in that image are scored (ties keep
  the order of the results file);
* only the inst_count most visible GT instances of the object (visib_fract, ties by gt_id) can be
  matched; they are the target's "valid" instances and what recall is counted against;
* matching is greedy in descending score order: each estimate takes the unmatched valid GT with the
  smallest error strictly below the threshold (ties: the lowest gt_id); each GT is taken once.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .. import bop
from .dataset import SceneData


@dataclass(frozen=True)
class Case:
    """One target ready for scoring.

    target: the BOP target; gt_ids: (G,) int, the valid GT ids (ascending), G <= inst_count;
    est_idx: (E,) int indices into the estimates list, in matching order (descending score),
    E <= inst_count (fewer when estimates are missing).
    """

    target: bop.Target
    gt_ids: np.ndarray
    est_idx: np.ndarray


def valid_gt_ids(gt: list[bop.GtPose], info: list[bop.GtInfo], inst_counts: dict[int, int]) -> dict[int, list[int]]:
    """The matchable GT ids per object of one image: the inst_count most visible instances.

    gt, info: the image's scene_gt and scene_gt_info lists; inst_counts: obj_id -> inst_count of
    the image's targets. Returns obj_id -> ascending gt ids.
    """
    order = sorted(range(len(gt)), key=lambda i: info[i].visib_fract, reverse=True)  # stable on ties
    left = dict(inst_counts)
    out: dict[int, list[int]] = {obj_id: [] for obj_id in inst_counts}
    for gt_id in order:
        obj_id = gt[gt_id].obj_id
        if left.get(obj_id, 0) > 0:
            out[obj_id].append(gt_id)
            left[obj_id] -= 1
    return {obj_id: sorted(ids) for obj_id, ids in out.items()}


def build_cases(targets: list[bop.Target], scene: SceneData, estimates: list[bop.PoseEstimate]) -> list[Case]:
    """One :class:`Case` per target (in the targets' order) of one scene: ``targets`` and
    ``estimates`` are that scene's; ``est_idx`` indexes ``estimates``."""
    by_key: dict[tuple[int, int], list[int]] = {}
    for i, est in enumerate(estimates):
        by_key.setdefault((est.im_id, est.obj_id), []).append(i)
    per_image: dict[int, dict[int, int]] = {}
    for t in targets:
        per_image.setdefault(t.im_id, {})[t.obj_id] = t.inst_count
    valid = {im_id: valid_gt_ids(scene.gt[im_id], scene.gt_info[im_id], counts) for im_id, counts in per_image.items()}
    cases = []
    for t in targets:
        idx = by_key.get((t.im_id, t.obj_id), [])
        scores = np.array([estimates[i].score for i in idx], dtype=np.float64)
        order = np.argsort(-scores, kind="stable")[: t.inst_count]
        cases.append(Case(t, np.array(valid[t.im_id][t.obj_id], dtype=np.int64), np.array(idx, dtype=np.int64)[order]))
    return cases


def greedy_match(errors: np.ndarray, thresholds: np.ndarray) -> np.ndarray:
    """Greedy one-to-one matching of one target, for many thresholds at once.

    errors: (E, G, C) error of estimate e (matching order) w.r.t. valid GT g, for each of C
    threshold settings (the same error repeated, or one per VSD tau); thresholds: (C,).
    Returns (C, E) int: the matched GT's column index per estimate, -1 if unmatched.
    """
    E, G, C = errors.shape
    out = np.full((C, E), -1, dtype=np.int64)
    if E == 0 or G == 0:
        return out
    taken = np.zeros((C, G), dtype=bool)
    cols = np.arange(C)
    for e in range(E):
        err = errors[e].T  # (C, G)
        ok = ~taken & (err < thresholds[:, None])
        j = np.argmin(np.where(ok, err, np.inf), axis=1)  # first of equal minima = lowest gt_id
        hit = ok[cols, j]
        out[hit, e] = j[hit]
        taken[cols[hit], j[hit]] = True
    return out
