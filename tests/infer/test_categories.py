"""Category by the pose networks (``infer --categories pose``): boxes merged across categories, each
box taking the candidate that the category model finds most probable from what its pose network
found (the verified pose's agreement, the pixels segmented, the inliers, the detection score)."""

from __future__ import annotations

import importlib.util
import json
from dataclasses import replace

import numpy as np
import pytest

from cslpose_cli import bop
from cslpose_cli.infer.categories import box_iou, category_probabilities, choose, merge_categories
from cslpose_cli.infer.decode import Decoded
from conftest import REPO, run_cli

SHIPPED = REPO / "cslpose_cli" / "data" / "demo-run"


def _det(im_id, obj_id, score, box):
    return bop.Detection(0, im_id, obj_id, score, box)


def test_boxes_merge_across_categories_with_their_best_candidates():
    dets = list(enumerate([
        _det(0, 1, 0.4, (10, 10, 50, 50)),
        _det(0, 2, 0.9, (12, 11, 50, 48)),    # the same part, another category: leads the group
        _det(0, 2, 0.3, (10, 10, 52, 50)),    # category 2 again, lower: the group keeps 0.9
        _det(0, 3, 0.6, (200, 10, 40, 40)),   # elsewhere: its own box
        _det(1, 1, 0.5, (11, 10, 50, 50)),    # another image: its own box
        _det(0, 7, 0.8, (11, 10, 50, 50)),    # a category no network serves: not a candidate
        _det(0, 4, 0.2, (10, 10, 50, 50)),
    ]))
    assert box_iou((0, 0, 10, 10), (5, 0, 10, 10)) == 50 / 150
    boxes, cands = merge_categories(dets, {1, 2, 3, 4}, top=2)
    assert [k for k, _ in boxes] == [1, 3, 4]
    assert cands == {1: [(2, 0.9), (1, 0.4)], 3: [(3, 0.6)], 4: [(1, 0.5)]}
    boxes, cands = merge_categories(dets, {1, 2, 3, 4}, top=3)
    assert cands[1] == [(2, 0.9), (1, 0.4), (4, 0.2)]
    # Boxes overlapping less than the threshold stay apart; a box of no served category keeps none.
    boxes, cands = merge_categories(list(enumerate([_det(0, 7, 0.9, (0, 0, 10, 10)), _det(0, 1, 0.5, (6, 0, 10, 10))])),
                                    {1})
    assert [k for k, _ in boxes] == [0, 1] and cands == {1: [(1, 0.5)]}


def _found(n_points, n_inliers, agreement, icp_inliers=None):
    refine = {} if icp_inliers is None else {"method": "icp", "inlier_fraction": icp_inliers}
    return Decoded(np.eye(3), np.zeros(3), np.eye(6), n_points, n_inliers, agreement, {}, refine)


def test_the_category_model_weighs_what_each_network_found():
    """The detector's favourite loses to a candidate whose network segmented the whole part and
    whose pose agrees; the detection score, the agreement (with depth: against the box's best) and
    ICP's inliers count in their direction, and so do the pixels with the image alone (with depth the
    fit gave them a small negative weight); a candidate without a pose has none."""
    det = _det(0, 1, 0.6, (10, 10, 50, 50))
    for icp in (False, True):
        ici = (lambda f: f) if icp else (lambda f: None)
        wrong = (det, _found(300, 120, 0.35, ici(0.3)))
        right = (replace(det, obj_id=2, score=0.45), _found(800, 600, 0.7, ici(0.8)))
        p = category_probabilities([wrong, right, (replace(det, obj_id=3), None)], icp)
        assert p[2] is None and 0 < p[0] < p[1] < 1 and choose(p) == 1
        base = category_probabilities([right, wrong], icp)[0]

        def p_right(score=0.45, agreement=0.7, icp_inliers=0.8, other_points=300, other_agreement=0.35):
            return category_probabilities([(replace(det, obj_id=2, score=score),
                                            _found(800, 600, agreement, ici(icp_inliers))),
                                           (det, _found(other_points, 120, other_agreement, ici(0.3)))], icp)[0]
        assert p_right(score=0.6) > base
        if icp:  # with depth its agreement counts against the box's best
            assert p_right(icp_inliers=0.9) > base and p_right(other_agreement=0.9) < base
        else:
            assert p_right(agreement=0.8) > base
            assert p_right(other_points=1600) < base  # fewer pixels than another candidate's
    assert choose([None, None]) == -1 and choose([0.5, 0.5]) == 0


@pytest.fixture(scope="module")
def uncluttered(tmp_path_factory):
    """7 images of 400 x 300, one built-in part each, rendered by the real commands."""
    data = tmp_path_factory.mktemp("categories") / "data"
    run_cli("models", "builtin", data, check=True)
    run_cli("render-gt", data / "models", "--out", data, "--split", "test", "-n", "7", "--size", "400x300",
            "--distance", "450-650", "--objects-per-image", "1", "--seed", "11", "-j", "1", check=True)
    return data


def test_pose_networks_correct_a_wrong_category(uncluttered, tmp_path, cli):
    """The shipped networks on two uncluttered parts whose detector named them wrongly with a higher
    score: with --categories pose each box gets its right category and one pose; by the detector's
    categories both candidates are estimated."""
    data = uncluttered
    cli("gt-detections", data, "--split", "test", "--out", tmp_path / "gt.json", check=True)
    gt = [d for d in json.loads((tmp_path / "gt.json").read_text()) if d["image_id"] in (0, 6)]
    assert [d["category_id"] for d in gt] == [1, 2]
    dets = [e for d in gt for e in ({**d, "category_id": d["category_id"] % 6 + 1, "score": 0.55}, {**d, "score": 0.5})]
    (tmp_path / "dets.json").write_text(json.dumps(dets))
    common = ("infer", "--dataset", data, "--split", "test", "--detections", tmp_path / "dets.json",
              "--model", SHIPPED, "--name", "t")
    cli(*common, "--categories", "pose", "--out", tmp_path / "pose", check=True)
    poses = json.loads((tmp_path / "pose" / "t_data-test.poses.json").read_text())["estimates"]
    assert [(e["im_id"], e["obj_id"]) for e in poses] == [(0, 1), (6, 2)]
    for e in poses:
        (wrong, s_wrong, a_wrong), (right, s_right, a_right) = e["category"]["candidates"]
        p_wrong, p_right = e["category"]["probabilities"]
        assert e["category"]["detector"] == wrong != right == e["obj_id"] and s_wrong > s_right
        assert a_right > a_wrong and p_right > p_wrong and abs(e["score"] - p_right) < 1e-3
    rows = (tmp_path / "pose" / "t_data-test.csv").read_text().splitlines()
    assert len(rows) == 3
    # pose-all: each box's other candidate follows its choice, at its own lower probability.
    cli(*common, "--categories", "pose-all", "--out", tmp_path / "all", check=True)
    every = json.loads((tmp_path / "all" / "t_data-test.poses.json").read_text())["estimates"]
    assert [(e["im_id"], e["obj_id"]) for e in every[::2]] == [(e["im_id"], e["obj_id"]) for e in poses]
    for chosen, other in zip(every[::2], every[1::2]):
        (wrong, _, _), _ = chosen["category"]["candidates"]
        p_wrong, _ = chosen["category"]["probabilities"]
        assert other["det_index"] == chosen["det_index"] and other["obj_id"] == wrong
        assert abs(other["score"] - p_wrong) < 1e-3 and other["score"] < chosen["score"]
    if importlib.util.find_spec("onnxruntime") is not None:  # the exported networks choose alike
        cli("export", SHIPPED, "--onnx", tmp_path / "onnx", check=True)
        assert common[-4:-2] == ("--model", SHIPPED)
        cli(*common[:-4], "--onnx", tmp_path / "onnx", "--name", "t", "--categories", "pose", "--out",
            tmp_path / "onnx-pose", check=True)
        by_onnx = json.loads((tmp_path / "onnx-pose" / "t_data-test.poses.json").read_text())["estimates"]
        assert [(e["im_id"], e["obj_id"]) for e in by_onnx] == [(0, 1), (6, 2)]
    cli(*common, "--out", tmp_path / "det", check=True)
    by_det = json.loads((tmp_path / "det" / "t_data-test.poses.json").read_text())["estimates"]
    assert len(by_det) == 4 and all("category" not in e for e in by_det)
    # The verification it rests on needs the models: without them the mode refuses, naming why.
    res = cli(*common, "--categories", "pose", "--hypotheses", "1", "--out", tmp_path / "x")
    assert res.returncode != 0 and "--categories pose verifies" in res.stderr and "Traceback" not in res.stderr


def test_detect_with_pose_model_scores_the_candidates(uncluttered, tmp_path, cli):
    """`cslpose detect --pose-model`: the shipped detector's boxes merged across categories, each
    written once per candidate category with a pose, the pose networks' choice at the box's top;
    `cslpose eval --detections` scores the file."""
    det = REPO / "cslpose_cli" / "data" / "demo-detector"
    common = ("detect", "--dataset", uncluttered, "--split", "test", "--model", det, "--score-threshold", "0.2",
              "--threads", "1")
    cli(*common, "--out", tmp_path / "plain.json", check=True)
    cli(*common, "--pose-model", SHIPPED, "--out", tmp_path / "pose.json", check=True)
    plain = bop.read_detections(tmp_path / "plain.json")
    pose = bop.read_detections(tmp_path / "pose.json")
    boxes = {}
    for d in pose:  # every box is one of the detector's boxes, once per category
        assert any(p.bbox == d.bbox and p.im_id == d.im_id for p in plain) and 0 <= d.score <= 1
        boxes.setdefault((d.im_id, d.bbox), []).append(d)
    assert 0 < len(boxes) < len(plain) and any(len(v) > 1 for v in boxes.values())
    for (im_id, box), ds in boxes.items():  # distinct categories; merged boxes overlap little
        assert len({d.obj_id for d in ds}) == len(ds)
        assert all(box_iou(box, b) < 0.5 for i, b in boxes if i == im_id and b != box)
    # The box's first candidate is the pose run's choice: the estimate infer gives that box.
    cli("infer", "--dataset", uncluttered, "--split", "test", "--detections", tmp_path / "plain.json", "--model",
        SHIPPED, "--categories", "pose", "--name", "t", "--out", tmp_path / "inf", check=True)
    chosen = json.loads((tmp_path / "inf" / "t_data-test.poses.json").read_text())["estimates"]
    assert len(chosen) == len(boxes)
    for e in chosen:
        b = plain[e["det_index"]]
        top = max(boxes[(b.im_id, b.bbox)], key=lambda d: d.score)
        cat = e["category"]
        p_c = next(p for (o, _, _), p in zip(cat["candidates"], cat["probabilities"]) if o == e["obj_id"])
        assert top.obj_id == e["obj_id"] and abs(top.score - p_c) < 1e-3 and abs(e["score"] - top.score) < 1e-3
    res = cli("eval", "--detections", tmp_path / "pose.json", "--dataset", uncluttered, "--split", "test",
              "--out", tmp_path / "ev", check=True)
    assert res.returncode == 0
    # One image: with its camera and the models it gives that image's boxes; without a camera, an error.
    img = bop.image_path(uncluttered, "test", 0, 0, "rgb")
    K = bop.read_scene_camera(bop.scene_dir(uncluttered, "test", 0) / "scene_camera.json")[0].K
    one = ("detect", img, "--model", det, "--pose-model", SHIPPED, "--models", uncluttered / "models",
           "--score-threshold", "0.2")
    cli(*one, "--K", f"{K[0, 0]},{K[1, 1]},{K[0, 2]},{K[1, 2]}", "--out", tmp_path / "one.json", check=True)
    assert [(d.obj_id, d.bbox) for d in bop.read_detections(tmp_path / "one.json")] == \
        [(d.obj_id, d.bbox) for d in pose if d.im_id == 0]
    res = cli(*one, "--out", tmp_path / "none.json")
    assert res.returncode != 0 and "--camera" in res.stderr and "Traceback" not in res.stderr
