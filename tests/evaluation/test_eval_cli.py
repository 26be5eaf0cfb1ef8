"""``cslpose eval`` end to end on a tiny rendered dataset: known answers, outputs, bad input."""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest

from cslpose_cli import bop
from cslpose_cli.errors import FormatError
from cslpose_cli.evaluation import EvalConfig, evaluate, load_dataset
from cslpose_cli.evaluation.synthetic import SyntheticSpec, make_dataset, random_rotation
from cslpose_cli.geometry.symmetry import eval_symmetry_transforms

AR_KEYS = ("bop19_average_recall", "bop19_average_recall_vsd", "bop19_average_recall_mssd",
           "bop19_average_recall_mspd")


def _poses():
    rng = np.random.default_rng(7)

    def g(obj_id, x, y, z, R=None):
        return bop.GtPose(obj_id, random_rotation(rng) if R is None else R, np.array([x, y, z], float))

    return {1: {
        0: [g(2, -70, 0, 600), g(5, 70, 0, 600), g(1, 0, 65, 650)],
        1: [g(3, -60, 0, 600), g(3, 60, 0, 600), g(4, 0, -70, 620)],
        # obj 2 hidden behind the box: visib_fract 0, so not a target and never matchable
        2: [g(1, 0, 0, 500, np.eye(3)), g(2, 0, 0, 800, np.eye(3)), g(5, 80, 40, 600)],
    }}


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    root = tmp_path_factory.mktemp("evalds")
    models = make_dataset(root, SyntheticSpec(width=320, height=240, focal=300.0), poses=_poses())
    gts = bop.read_scene_gt(bop.scene_dir(root, "test", 1) / "scene_gt.json")
    return root, models, gts


def _est(gt: bop.GtPose, im_id: int, R=None, t=None, score=1.0, time=0.5):
    return bop.PoseEstimate(1, im_id, gt.obj_id, score, gt.R_m2c if R is None else R, gt.t_m2c if t is None else t, time)


def _exact(gts):
    return [_est(g, im_id) for im_id, im in gts.items() for g in im]


def _score(root, ests, tmp_path, name="m_x-test.csv"):
    path = tmp_path / name
    bop.write_results(path, ests)
    return evaluate(path, load_dataset(root, "test"), EvalConfig(workers=1)).scores


def test_targets_of_the_dataset(data):
    root, _, _ = data
    targets = bop.read_targets(root / "test_targets_bop19.json")
    assert {(t.im_id, t.obj_id): t.inst_count for t in targets} == {
        (0, 1): 1, (0, 2): 1, (0, 5): 1, (1, 3): 2, (1, 4): 1, (2, 1): 1, (2, 5): 1}


def test_exact_gt_scores_one(data, tmp_path):
    root, _, gts = data
    s = _score(root, _exact(gts), tmp_path)
    assert [s[k] for k in AR_KEYS] == [1.0, 1.0, 1.0, 1.0]
    assert s["num_instances"] == 8 and s["num_targets"] == 7
    assert s["bop19_average_time_per_image"] == 0.5
    assert set(s["recall_per_symmetry_class"]) == {"continuous", "discrete", "none"}


def test_gt_composed_with_listed_symmetries_scores_one(data, tmp_path):
    root, models, gts = data
    rng = np.random.default_rng(1)
    ests = []
    for im_id, im in gts.items():
        for g in im:
            R_s, t_s = eval_symmetry_transforms(models[g.obj_id][1])
            k = int(rng.integers(1, len(R_s))) if len(R_s) > 1 else 0
            ests.append(_est(g, im_id, g.R_m2c @ R_s[k], g.R_m2c @ t_s[k] + g.t_m2c))
    s = _score(root, ests, tmp_path)
    assert s["bop19_average_recall_mssd"] == 1.0 and s["bop19_average_recall_mspd"] == 1.0
    assert s["bop19_average_recall_vsd"] == 1.0


def test_known_shifts_give_known_mssd_recall(data, tmp_path):
    root, models, gts = data
    rng = np.random.default_rng(2)
    deltas, ests = [], []
    for im_id, im in gts.items():
        for gt_id, g in enumerate(im):
            if (im_id, gt_id) == (2, 1):
                continue  # the hidden instance is no target
            delta = [0.12, 0.32, 0.07][len(deltas) % 3]
            d = rng.normal(size=3)
            d *= delta * models[g.obj_id][1].diameter / np.linalg.norm(d)
            ests.append(_est(g, im_id, t=g.t_m2c + d))
            deltas.append(delta)
    s = _score(root, ests, tmp_path)
    th = np.arange(0.05, 0.51, 0.05)
    expected = [float(np.mean([d < t for d in deltas])) for t in th]
    assert s["recall_per_threshold"]["mssd"]["recall"] == pytest.approx(expected, abs=1e-12)
    assert s["bop19_average_recall_mssd"] == pytest.approx(np.mean(expected), abs=1e-12)


def test_only_the_best_scored_estimates_count(data, tmp_path):
    root, models, gts = data
    g = gts[0][0]  # obj 2, inst_count 1
    far = g.t_m2c + np.array([0.4 * models[2][1].diameter, 0, 0])
    others = [_est(x, im_id) for im_id, im in gts.items() for x in im if x is not g]
    bad_first = _score(root, others + [_est(g, 0, t=far, score=0.9), _est(g, 0, score=0.5)], tmp_path)
    good_first = _score(root, others + [_est(g, 0, t=far, score=0.5), _est(g, 0, score=0.9)], tmp_path)
    assert good_first["bop19_average_recall"] == 1.0
    # only the 0.4 d estimate is scored: correct at MSSD thresholds 0.45 and 0.5 only
    assert bad_first["recall_per_object"]["2"]["ar_mssd"] == pytest.approx(0.2)
    assert bad_first["bop19_average_recall_mssd"] == pytest.approx((7 + 0.2) / 8)
    # ties in score keep the order of the file (the toolkit's stable sort)
    tie = _score(root, others + [_est(g, 0, t=far, score=0.7), _est(g, 0, score=0.7)], tmp_path)
    assert tie["recall_per_object"]["2"]["ar_mssd"] == pytest.approx(0.2)


def test_duplicates_missing_and_false_positives(data, tmp_path):
    root, _, gts = data
    a, b = gts[1][0], gts[1][1]  # two instances of obj 3: inst_count 2
    ests = [_est(x, im_id) for im_id, im in gts.items() for x in im if x.obj_id != 3]
    dup = _score(root, ests + [_est(a, 1, score=0.9), _est(a, 1, score=0.8)], tmp_path)
    assert dup["recall_per_object"]["3"]["ar"] == pytest.approx(0.5)  # one of the two instances found
    assert dup["bop19_average_recall_mssd"] == pytest.approx(7 / 8)
    both = _score(root, ests + [_est(a, 1, score=0.9), _est(b, 1, score=0.8)], tmp_path)
    assert both["bop19_average_recall"] == 1.0
    # a third estimate (a duplicate) beyond inst_count, false positives of objects not in the image
    # and estimates of the hidden instance (no target) cost nothing
    extra = [_est(a, 1, score=0.1), _est(gts[0][1], 1, score=0.99), _est(gts[2][1], 2, score=1.0)]
    fp = _score(root, ests + [_est(a, 1, score=0.9), _est(b, 1, score=0.8)] + extra, tmp_path)
    assert fp["bop19_average_recall"] == 1.0
    assert fp["num_estimates_without_target"] == 3 and fp["num_estimates_scored"] == fp["num_instances"]
    # missing estimates are misses: drop image 0 (3 of the 8 instances)
    missing = _score(root, [e for e in _exact(gts) if e.im_id != 0], tmp_path)
    assert missing["bop19_average_recall_mssd"] == pytest.approx(5 / 8)
    assert missing["recall_per_object"]["2"]["ar"] == 0.0


def test_continuous_symmetry_any_angle(data, tmp_path):
    root, _, gts = data
    ests = []
    for im_id, im in gts.items():
        for g in im:
            R, t = g.R_m2c, g.t_m2c
            if g.obj_id == 2:  # cylinder: any angle about its axis (z through the origin)
                c, s_ = np.cos(1.234), np.sin(1.234)
                R = R @ np.array([[c, -s_, 0], [s_, c, 0], [0, 0, 1.0]])
            elif g.obj_id == 4:  # offset cylinder: axis z through (15, 0, 0)
                c, s_ = np.cos(-2.5), np.sin(-2.5)
                Rz = np.array([[c, -s_, 0], [s_, c, 0], [0, 0, 1.0]])
                off = np.array([15.0, 0, 0])
                R, t = R @ Rz, R @ (off - Rz @ off) + t
            ests.append(_est(g, im_id, R, t))
    s = _score(root, ests, tmp_path)
    assert [s[k] for k in AR_KEYS] == [1.0, 1.0, 1.0, 1.0]


def test_computed_targets_and_models_fallback(data, tmp_path):
    root, _, gts = data
    copy = tmp_path / "ds"
    shutil.copytree(root, copy)
    (copy / "test_targets_bop19.json").unlink()
    shutil.rmtree(copy / "models_eval")
    (copy / "camera.json").unlink()  # as T-LESS or YCB-V: the image size comes from the images
    ds = load_dataset(copy, "test")
    assert ds.targets_source == "computed" and ds.models_dir.name == "models"
    assert any("targets computed" in n for n in ds.notices) and any("models_eval" in n for n in ds.notices)
    assert set(ds.targets) == set(bop.read_targets(root / "test_targets_bop19.json"))
    assert ds.image_width_height(1, 2) == (320, 240)
    path = tmp_path / "m_x-test.csv"
    bop.write_results(path, _exact(gts))
    assert evaluate(path, ds, EvalConfig(workers=1)).scores["bop19_average_recall"] == 1.0


def test_cli_outputs(data, tmp_path, cli):
    root, _, gts = data
    ests = _exact(gts)
    ests[0] = _est(gts[0][0], 0, t=gts[0][0].t_m2c + [30.0, 0, 0])
    bop.write_results(tmp_path / "a_x-test.csv", ests)
    bop.write_results(tmp_path / "b_x-test.csv", _exact(gts))
    out = tmp_path / "out"
    proc = cli("eval", tmp_path / "a_x-test.csv", tmp_path / "b_x-test.csv", "--dataset", root, "--split", "test",
               "--out", out, "--errors-csv", "--plot", "-j", "2")
    assert proc.returncode == 0, proc.stderr
    assert "AR_MSSD" in proc.stdout and "obj 3 (discrete)" in proc.stdout
    a = json.loads((out / "a_x-test_scores_bop19.json").read_text())
    b = json.loads((out / "b_x-test_scores_bop19.json").read_text())
    assert b["bop19_average_recall"] == 1.0 and a["bop19_average_recall"] < 1.0
    assert a["bop19_average_recall"] == pytest.approx(np.mean([a[k] for k in AR_KEYS[1:]]))
    for key in (*AR_KEYS, "bop19_average_time_per_image", "recall_per_object", "recall_per_symmetry_class",
                "recall_per_threshold"):
        assert key in a
    rows = (out / "a_x-test_errors.csv").read_text().splitlines()
    assert rows[0].startswith("scene_id,im_id,obj_id,line,score") and len(rows) == 1 + 10  # obj 3: 2 x 2 pairs
    assert (out / "a_x-test_recall.png").read_bytes()[:4] == b"\x89PNG"
    inproc = evaluate(tmp_path / "a_x-test.csv", load_dataset(root, "test"), EvalConfig(workers=1)).scores
    assert {k: inproc[k] for k in AR_KEYS} == {k: a[k] for k in AR_KEYS}


def test_worker_processes_give_the_same_errors(data, tmp_path, monkeypatch):
    from cslpose_cli.evaluation import workers

    root, _, gts = data
    rng = np.random.default_rng(5)
    ests = [_est(g, im_id, t=g.t_m2c + rng.normal(size=3) * 8) for im_id, im in gts.items() for g in im]
    path = tmp_path / "w_x-test.csv"
    bop.write_results(path, ests)
    ds = load_dataset(root, "test")
    errs1, errs2 = [], []
    one = evaluate(path, ds, EvalConfig(workers=1), on_scene=lambda r: errs1.extend(r.errors))
    monkeypatch.setattr(workers, "PAIRS_PER_WORKER", 1)  # share even this tiny job between 2 processes
    evaluate(path, ds, EvalConfig(workers=2), on_scene=lambda r: errs2.extend(r.errors))
    assert len(errs1) == len(errs2) == len(ds.targets)
    for e1, e2 in zip(errs1, errs2):
        assert np.array_equal(e1.mssd, e2.mssd) and np.array_equal(e1.mspd, e2.mspd)
        assert np.array_equal(e1.vsd, e2.vsd)
    assert 0 < one.scores["bop19_average_recall_vsd"] < 1


@pytest.mark.parametrize("line, message", [
    ("1,0,2,0.5,1 0 0 0 1 0 0 0 1,0 0 600", "line 2: expected 7 comma-separated fields"),
    ("1,0,2,0.5,1 0 0 0 1 0 0 0,0 0 600,0.5", "line 2: R must have 9 numbers"),
    ("1,0,2,abc,1 0 0 0 1 0 0 0 1,0 0 600,0.5", "line 2: not a number"),
    ("1,0,2,0.5,1 0 0 0 2 0 0 0 1,0 0 600,0.5", "line 2: R is not orthonormal"),
    ("1,0,99,0.5,1 0 0 0 1 0 0 0 1,0 0 600,0.5", "line 2: obj_id 99 is not an object"),
])
def test_bad_results_file(data, tmp_path, line, message):
    root, _, _ = data
    path = tmp_path / "bad_x-test.csv"
    path.write_text(bop.RESULTS_HEADER + "\n" + line + "\n")
    with pytest.raises(FormatError, match=message):
        evaluate(path, load_dataset(root, "test"), EvalConfig(workers=1))


def test_bad_input_on_the_command_line(data, tmp_path, cli):
    root, _, _ = data
    path = tmp_path / "bad_x-test.csv"
    path.write_text(bop.RESULTS_HEADER + "\n1,0,2,0.5,1 0 0 0 1 0 0 0 1,0 0 600,0.5\n"
                    "1,0,5,0.5,1 0 0 0 1 0 0 0 1,0 0 600,0.7\n")
    proc = cli("eval", path, "--dataset", root, "--split", "test")
    assert proc.returncode == 1
    assert "line 3" in proc.stderr and "time" in proc.stderr and "Traceback" not in proc.stderr
    assert not (tmp_path / "bad_x-test_scores_bop19.json").exists()
    proc = cli("eval", path, "--dataset", tmp_path / "nope", "--split", "test")
    assert proc.returncode == 1 and "dataset folder not found" in proc.stderr


@pytest.mark.parametrize("damage", ["missing", "truncated"])
def test_unusable_depth_stops_eval(data, tmp_path, cli, damage):
    """Skipping an image would change the scores silently: a missing or truncated depth image is
    the one-line error naming it, and no scores are written."""
    root, _, gts = data
    ds = tmp_path / "ds"
    shutil.copytree(root, ds)
    depth = bop.image_path(ds, "test", 1, 1, "depth")
    if damage == "missing":
        depth.unlink()
    else:
        depth.write_bytes(depth.read_bytes()[:80])
    path = tmp_path / "m_x-test.csv"
    bop.write_results(path, _exact(gts))
    proc = cli("eval", path, "--dataset", ds, "--split", "test", "-j", "1", "--errors-csv")
    assert proc.returncode == 1, proc.stderr
    lines = [line for line in proc.stderr.splitlines() if line.strip()]
    assert len(lines) == 1 and "000001.png" in lines[0] and "depth" in lines[0], proc.stderr
    assert "Traceback" not in proc.stderr
    assert not list(tmp_path.glob("m_x-test_*")) and not list(tmp_path.glob(".m_x-test_*"))  # nor a temporary file


def test_scenes_are_scored_one_at_a_time(tmp_path, cli):
    """Two scenes (the same images twice), estimates of the later scene first in the file: the
    per-scene sums give the recall of the whole split, the errors CSV has every pair of both."""
    root = tmp_path / "ds"
    poses = _poses()[1]
    make_dataset(root, SyntheticSpec(width=320, height=240, focal=300.0), poses={1: poses, 3: poses})
    ds = load_dataset(root, "test")
    assert list(ds.targets_by_scene()) == [1, 3] and len(ds.targets) == 14
    gts = bop.read_scene_gt(bop.scene_dir(root, "test", 1) / "scene_gt.json")
    scene3 = [bop.PoseEstimate(3, e.im_id, e.obj_id, e.score, e.R, e.t, e.time) for e in _exact(gts) if e.im_id != 0]
    path = tmp_path / "two_x-test.csv"
    bop.write_results(path, scene3 + _exact(gts))
    seen = []
    s = evaluate(path, ds, EvalConfig(workers=1), on_scene=lambda r: seen.append((r.scene_id, len(r.estimates))),
                 progress=lambda stage, done, total: seen.append((stage, done, total))).scores
    assert [x for x in seen if x[0] in (1, 3)] == [(1, 9), (3, 6)]
    assert seen[-1] == ("images", 6, 6)
    assert s["num_instances"] == 16 and s["num_targets"] == 14
    assert s["bop19_average_recall_mssd"] == pytest.approx((8 + 5) / 16)
    assert s["recall_per_object"]["3"]["targets"] == 2 and s["recall_per_object"]["3"]["instances"] == 4
    proc = cli("eval", path, "--dataset", root, "--split", "test", "--errors-csv", "-j", "1")
    assert proc.returncode == 0, proc.stderr
    rows = (tmp_path / "two_x-test_errors.csv").read_text().splitlines()[1:]
    assert [r.split(",")[0] for r in rows] == ["1"] * 10 + ["3"] * 7  # obj 3: 2 x 2 pairs per image 1


def test_an_empty_results_file_is_an_error_a_header_only_one_scores_zero(data, tmp_path, cli):
    """A crashed upstream step leaves a 0-byte file: that must not become a silent AR 0."""
    root, _, _ = data
    empty = tmp_path / "empty_x-test.csv"
    empty.write_bytes(b"")
    proc = cli("eval", empty, "--dataset", root, "--split", "test")
    assert proc.returncode == 1 and "Traceback" not in proc.stderr
    assert f"{empty}: the file is empty" in proc.stderr and len(proc.stderr.strip().splitlines()) == 1
    assert not (tmp_path / "empty_x-test_scores_bop19.json").exists()
    header = tmp_path / "none_x-test.csv"
    header.write_text(bop.RESULTS_HEADER + "\n")
    proc = cli("eval", header, "--dataset", root, "--split", "test")
    assert proc.returncode == 0, proc.stderr
    assert json.loads((tmp_path / "none_x-test_scores_bop19.json").read_text())["bop19_average_recall"] == 0.0


def test_a_results_file_saved_with_a_bom_scores_as_without(data, tmp_path):
    root, _, gts = data
    plain = tmp_path / "m_x-test.csv"
    bop.write_results(plain, _exact(gts))
    bom = tmp_path / "bom_x-test.csv"
    bom.write_bytes(b"\xef\xbb\xbf" + plain.read_bytes())  # as spreadsheet programs save UTF-8
    ds = load_dataset(root, "test")
    a, b = (evaluate(p, ds, EvalConfig(workers=1)).scores for p in (plain, bom))
    assert b["bop19_average_recall"] == a["bop19_average_recall"] == 1.0
    assert b["num_estimates"] == a["num_estimates"] == len(_exact(gts))
