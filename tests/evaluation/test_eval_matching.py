"""Target bookkeeping, greedy matching and the recall arithmetic, with known answers."""

from __future__ import annotations

import numpy as np
import pytest

from cslpose_cli import bop
from cslpose_cli.evaluation.matching import greedy_match, valid_gt_ids
from cslpose_cli.evaluation.score import (MSSD_THRESHOLDS, VSD_TAUS, Counts, average_time_per_image, summarise,
                                          symmetry_class)


def _info(vf):
    return bop.GtInfo((0, 0, 1, 1), (0, 0, 1, 1), 10, 10, int(10 * vf), vf)


def test_valid_gt_ids_are_the_most_visible_per_object():
    gt = [bop.GtPose(o, np.eye(3), np.zeros(3)) for o in (1, 2, 1, 1, 2)]
    info = [_info(v) for v in (0.3, 0.9, 0.8, 0.3, 0.05)]
    # object 1: 2 most visible of gt 0 (0.3), 2 (0.8), 3 (0.3) -> 2 and the first 0.3 (gt 0)
    assert valid_gt_ids(gt, info, {1: 2, 2: 1}) == {1: [0, 2], 2: [1]}
    assert valid_gt_ids(gt, info, {1: 5}) == {1: [0, 2, 3]}  # never more than there are


def test_greedy_match_order_and_ties():
    th = np.array([0.1, 0.3, 0.6])
    # est 0 (highest score) is close to GT 1, est 1 close to both; est 2 far from all.
    errors = np.array([[0.5, 0.05], [0.2, 0.2], [0.9, 0.9]])[..., None].repeat(3, axis=2)
    m = greedy_match(errors, th)
    assert m[0].tolist() == [1, -1, -1]  # th 0.1: only est 0 -> GT 1
    assert m[1].tolist() == [1, 0, -1]  # th 0.3: est 1 takes the remaining GT 0
    assert m[2].tolist() == [1, 0, -1]
    # equal errors: the lower gt index wins
    assert greedy_match(np.full((1, 3, 1), 0.2), np.array([0.5]))[0].tolist() == [0]
    # strict threshold: an error equal to the threshold is not correct
    assert greedy_match(np.full((1, 1, 1), 0.3), np.array([0.3]))[0].tolist() == [-1]
    # infinite errors (MSSD of far centres) never match; no estimates or no GT: nothing
    assert greedy_match(np.full((1, 1, 1), np.inf), np.array([1e9]))[0].tolist() == [-1]
    assert greedy_match(np.zeros((0, 2, 1)), np.array([0.5])).shape == (1, 0)


def test_greedy_match_one_to_one_with_duplicates():
    # two estimates at the same GT: the second finds it taken; a later estimate near GT 1 matches
    errors = np.array([[0.01, 0.7], [0.01, 0.7], [0.6, 0.02]])[..., None]
    assert greedy_match(errors, np.array([0.5]))[0].tolist() == [0, -1, 1]


def test_greedy_is_greedy_not_optimal():
    # est 0 takes GT 0 (its best), leaving GT 1 which est 1 cannot reach: the toolkit's rule
    errors = np.array([[0.1, 0.2], [0.15, 0.9]])[..., None]
    assert greedy_match(errors, np.array([0.5]))[0].tolist() == [0, -1]


def _naive_match(errors: np.ndarray, valid: list[bool], th: float) -> list[int]:
    """The toolkit's rule, one threshold at a time: for each estimate (in order) the first valid,
    unmatched GT whose error is below the best so far (starting at the threshold)."""
    taken, out = set(), []
    for e in range(errors.shape[0]):
        best, best_err = -1, th
        for g in range(errors.shape[1]):
            if valid[g] and g not in taken and errors[e, g] < best_err:
                best, best_err = g, errors[e, g]
        if best >= 0:
            taken.add(best)
        out.append(best)
    return out


def test_greedy_match_equals_the_naive_rule():
    rng = np.random.default_rng(0)
    th = np.array([0.05, 0.1, 0.2, 0.3, 0.5])
    for _ in range(300):
        E, G = rng.integers(0, 5), rng.integers(1, 5)
        errors = np.round(rng.uniform(0, 0.6, size=(E, G)), 1)  # coarse values: many ties
        errors[rng.random((E, G)) < 0.1] = np.inf
        fast = greedy_match(np.repeat(errors[..., None], len(th), axis=2), th)
        for k, t in enumerate(th):
            assert fast[k].tolist() == _naive_match(errors, [True] * G, t)


def _models():
    cont = bop.ModelInfo(100.0, np.zeros(3), np.ones(3), [], [(np.array([0, 0, 1.0]), np.zeros(3))])
    R = np.diag([-1.0, -1.0, 1.0])
    M = np.eye(4)
    M[:3, :3] = R
    disc = bop.ModelInfo(100.0, np.zeros(3), np.ones(3), [M], [])
    return {1: cont, 2: disc, 3: bop.ModelInfo(100.0, np.zeros(3), np.ones(3))}


def test_symmetry_classes():
    models = _models()
    assert [symmetry_class(models[o]) for o in (1, 2, 3)] == ["continuous", "discrete", "none"]


def test_summarise_known_recalls():
    infos = _models()
    n_vsd = len(VSD_TAUS) * 10
    # three targets: obj 1 with 2 instances, obj 2 and obj 3 with one each (4 instances)
    tp = {"mssd": np.array([[2] * 10, [1] * 5 + [0] * 5, [0] * 10]),
          "mspd": np.array([[1] * 10, [1] * 10, [1] * 10]),
          "vsd": np.array([[2] * n_vsd, [0] * n_vsd, [1] * n_vsd])}
    counts = Counts(np.array([1, 2, 3]), np.array([2, 1, 1]), tp, np.ones(3, int))
    s = summarise(counts, infos)
    # per-object sums of the targets split in two batches (eval's per-scene streaming): the same scores
    part = [Counts(counts.obj_ids[r], counts.n_valid[r], {k: v[r] for k, v in tp.items()}, counts.targets[r])
            for r in (slice(0, 2), slice(2, 3), slice(0, 0))]
    assert summarise(Counts.combine(part), infos) == s
    assert Counts.combine(part + part).targets.tolist() == [2, 2, 2]
    assert s["recall_per_threshold"]["mssd"]["recall"] == [0.75] * 5 + [0.5] * 5
    assert s["bop19_average_recall_mssd"] == 0.625
    assert s["bop19_average_recall_mspd"] == 0.75
    assert s["bop19_average_recall_vsd"] == 0.75
    assert s["bop19_average_recall"] == (0.625 + 0.75 + 0.75) / 3
    assert s["recall_per_object"]["2"]["ar_mssd"] == 0.5
    assert s["recall_per_object"]["1"]["ar_mspd"] == 0.5
    assert s["recall_per_symmetry_class"]["continuous"]["objects"] == [1]
    assert s["recall_per_symmetry_class"]["none"]["ar_vsd"] == 1.0
    assert len(s["recall_per_threshold"]["vsd"]["recall"]) == len(VSD_TAUS)
    assert s["recall_per_threshold"]["mssd"]["thresholds"] == [float(x) for x in MSSD_THRESHOLDS]


def test_no_targets_gives_zero_recall():
    counts = Counts(np.zeros(0, int), np.zeros(0, int), {k: np.zeros((0, n), int) for k, n in
                                                          (("vsd", 100), ("mssd", 10), ("mspd", 10))}, np.zeros(0, int))
    assert summarise(counts, _models())["bop19_average_recall"] == 0.0
    assert summarise(Counts.combine([]), _models())["bop19_average_recall"] == 0.0


def test_average_time_per_image():
    def est(scene, im, time):
        return bop.PoseEstimate(scene, im, 1, 1.0, np.eye(3), np.zeros(3), time)

    assert average_time_per_image([est(1, 0, 0.2), est(1, 0, 0.2), est(1, 1, 0.4), est(2, 0, 0.6)]) == pytest.approx(0.4)
    assert average_time_per_image([est(1, 0, 0.2), est(1, 1, -1)]) == -1.0
    assert average_time_per_image([]) == -1.0
