"""Round trips of every BOP reader/writer pair, and clear errors on malformed files."""

from __future__ import annotations

import json

import numpy as np
import pytest
import trimesh
from scipy.spatial.transform import Rotation

from cslpose_cli import bop
from cslpose_cli.errors import CslposeError, FormatError

K = np.array([[572.4, 0.0, 325.3], [0.0, 573.6, 242.0], [0.0, 0.0, 1.0]])


def _rot(seed):
    return Rotation.random(random_state=seed).as_matrix()


def test_camera_roundtrip(tmp_path):
    cam = bop.Camera(K=K, width=640, height=480, depth_scale=0.1)
    bop.write_camera(tmp_path / "camera.json", cam)
    back = bop.read_camera(tmp_path / "camera.json")
    assert np.allclose(back.K, K) and (back.width, back.height, back.depth_scale) == (640, 480, 0.1)


def test_scene_camera_roundtrip(tmp_path):
    cams = {0: bop.SceneCamera(K, 1.0), 5: bop.SceneCamera(K * [[1], [1], [1]], 0.1, _rot(1), np.array([1.0, 2, 3]))}
    bop.write_scene_camera(tmp_path / "sc.json", cams)
    back = bop.read_scene_camera(tmp_path / "sc.json")
    assert sorted(back) == [0, 5] and back[0].R_w2c is None
    assert np.allclose(back[5].R_w2c, cams[5].R_w2c) and np.allclose(back[5].t_w2c, [1, 2, 3])


def test_scene_gt_roundtrip(tmp_path):
    gts = {3: [bop.GtPose(1, _rot(2), np.array([1.5, -2.0, 700.0])), bop.GtPose(7, _rot(3), np.array([0.0, 0, 500]))]}
    bop.write_scene_gt(tmp_path / "gt.json", gts)
    back = bop.read_scene_gt(tmp_path / "gt.json")
    assert [g.obj_id for g in back[3]] == [1, 7]
    assert np.allclose(back[3][0].R_m2c, gts[3][0].R_m2c, atol=1e-12) and np.allclose(back[3][1].t_m2c, [0, 0, 500])


def test_scene_gt_info_roundtrip(tmp_path):
    infos = {0: [bop.GtInfo((1, 2, 30, 40), (5, 6, 10, 12), 1000, 990, 500, 0.5),
                 bop.GtInfo((-5, -3, 20, 20), (-1, -1, -1, -1), 400, 0, 0, 0.0)]}
    bop.write_scene_gt_info(tmp_path / "info.json", infos)
    assert bop.read_scene_gt_info(tmp_path / "info.json") == infos


def test_models_info_roundtrip(tmp_path):
    M = np.eye(4)
    M[:3, :3] = Rotation.from_euler("z", 180, degrees=True).as_matrix()
    M[:3, 3] = [-14.0, 0.0, 0.0]
    infos = {1: bop.ModelInfo(100.0, np.array([-1.0, -2, -3]), np.array([2.0, 4, 6]), [M], []),
             2: bop.ModelInfo(50.0, np.zeros(3), np.ones(3), [], [(np.array([0.0, 0, 1]), np.array([0.0, 0, 0]))])}
    bop.write_models_info(tmp_path / "models_info.json", infos)
    back = bop.read_models_info(tmp_path / "models_info.json")
    assert np.allclose(back[1].symmetries_discrete[0], M) and back[1].symmetries_continuous == []
    assert np.allclose(back[2].symmetries_continuous[0][0], [0, 0, 1]) and back[2].diameter == 50.0
    raw = json.loads((tmp_path / "models_info.json").read_text())
    assert set(raw["1"]) == {"diameter", "min_x", "min_y", "min_z", "size_x", "size_y", "size_z", "symmetries_discrete"}


def test_targets_roundtrip(tmp_path):
    targets = [bop.Target(1, 0, 5, 2), bop.Target(2, 10, 1, 1)]
    bop.write_targets(tmp_path / "t.json", targets)
    assert bop.read_targets(tmp_path / "t.json") == targets


def test_results_roundtrip_and_shards(tmp_path):
    ests = [bop.PoseEstimate(1, 0, 5, 0.9, _rot(4), np.array([1.0, 2.0, 800.0]), 0.25),
            bop.PoseEstimate(1, 0, 6, 0.1, _rot(5), np.array([-1.0, 2.0, 600.0]), 0.25),
            bop.PoseEstimate(1, 3, 5, 0.5, _rot(6), np.array([0.0, 0.0, 700.0]), -1.0)]
    bop.write_results(tmp_path / "r.csv", ests)
    back = bop.read_results(tmp_path / "r.csv")
    assert len(back) == 3 and back[2].time == -1.0
    assert np.allclose(back[0].R, ests[0].R, atol=1e-8) and np.allclose(back[1].t, ests[1].t)
    # Shards written without a header concatenate into one valid file.
    text = bop.format_results(ests[:2]) + bop.format_results(ests[2:], header=False)
    (tmp_path / "cat.csv").write_text(text)
    assert len(bop.read_results(tmp_path / "cat.csv")) == 3


@pytest.mark.parametrize("line, message", [
    ("1,0,5,0.9,1 0 0 0 1 0 0 0 1,1 2 3", "expected 7"),
    ("1,0,5,0.9,1 0 0 0 1 0 0 0,1 2 3,0.1", "R must have 9"),
    ("1,0,5,0.9,1 0 0 0 1 0 0 0 1,1 2,0.1", "t must have 3"),
    ("1,0,5,x,1 0 0 0 1 0 0 0 1,1 2 3,0.1", "not a number"),
    ("1,0,5,0.9,2 0 0 0 1 0 0 0 1,1 2 3,0.1", "orthonormal"),
    ("1,0,5,0.9,1 0 0 0 1 0 0 0 1,nan 2 3,0.1", "NaN"),
])
def test_results_malformed_lines(tmp_path, line, message):
    p = tmp_path / "bad.csv"
    p.write_text(bop.RESULTS_HEADER + "\n1,0,4,0.9,1 0 0 0 1 0 0 0 1,1 2 3,0.1\n" + line + "\n")
    with pytest.raises(FormatError) as err:
        bop.read_results(p)
    assert "line 3" in str(err.value) and str(p) in str(err.value) and message in str(err.value)


def test_results_inconsistent_time(tmp_path):
    p = tmp_path / "bad.csv"
    p.write_text(bop.RESULTS_HEADER + "\n1,0,4,0.9,1 0 0 0 1 0 0 0 1,1 2 3,0.1\n1,0,5,0.9,1 0 0 0 1 0 0 0 1,1 2 3,0.2\n")
    with pytest.raises(FormatError, match="line 3.*per image"):
        bop.read_results(p)


def test_detections_roundtrip(tmp_path):
    dets = [bop.Detection(1, 0, 5, 0.8, (10.0, 20.0, 30.5, 40.0), {"size": [480, 640], "counts": "abc"}, 0.05),
            bop.Detection(1, 2, 3, 0.3, (0.0, 0.0, 5.0, 5.0))]
    bop.write_detections(tmp_path / "d.json", dets)
    raw = json.loads((tmp_path / "d.json").read_text())
    assert set(raw[0]) == {"scene_id", "image_id", "category_id", "score", "bbox", "segmentation", "time"}
    assert bop.read_detections(tmp_path / "d.json") == dets


def test_rle_roundtrip_through_detections_json(tmp_path):
    """A mask encoded as a detection's segmentation survives the JSON file and decodes to itself."""
    from cslpose_cli.bop import decode_rle

    rng = np.random.default_rng(3)
    mask = rng.random((30, 41)) > 0.6
    seg = bop.encode_rle(mask)
    assert seg["size"] == [30, 41] and isinstance(seg["counts"], str)
    bop.write_detections(tmp_path / "d.json", [bop.Detection(0, 1, 2, 0.5, (0.0, 0.0, 41.0, 30.0), seg)])
    back = bop.read_detections(tmp_path / "d.json")[0].segmentation
    assert np.array_equal(decode_rle(back, (30, 41)), mask)


def test_images_depth_masks_roundtrip(tmp_path):
    rng = np.random.default_rng(0)
    rgb = rng.integers(0, 255, (12, 16, 3), dtype=np.uint8)
    bop.write_image(tmp_path / "a.png", rgb)
    assert np.array_equal(bop.read_image(tmp_path / "a.png"), rgb)
    gray = bop.read_image(tmp_path / "a.png", gray=True)
    assert gray.shape == (12, 16)
    depth = rng.uniform(300, 2000, (12, 16)).astype(np.float32)
    depth[0, 0] = 0
    bop.write_depth(tmp_path / "d.png", depth, depth_scale=0.1)
    back = bop.read_depth(tmp_path / "d.png", depth_scale=0.1)
    assert back.dtype == np.float32 and np.abs(back - depth).max() <= 0.05 + 1e-4 and back[0, 0] == 0
    mask = rng.random((12, 16)) > 0.5
    bop.write_mask(tmp_path / "m.png", mask)
    assert np.array_equal(bop.read_mask(tmp_path / "m.png"), mask)
    with pytest.raises(FormatError, match="uint16"):
        bop.write_depth(tmp_path / "far.png", depth * 1000, depth_scale=0.1)
    assert not (tmp_path / "far.png").exists()


def test_ply_keeps_vertex_order(tmp_path):
    mesh = trimesh.creation.icosphere(subdivisions=2, radius=50)
    perm = np.random.default_rng(0).permutation(len(mesh.vertices))
    inv = np.argsort(perm)
    shuffled = trimesh.Trimesh(mesh.vertices[perm], inv[mesh.faces], process=False)
    bop.write_model(tmp_path / "obj_000001.ply", shuffled)
    back = bop.read_model(bop.model_path(tmp_path, 1))
    assert np.allclose(back.vertices, shuffled.vertices) and np.array_equal(back.faces, shuffled.faces)


@pytest.mark.parametrize("reader, content, message", [
    (bop.read_scene_gt, "{not json", "invalid JSON"),
    (bop.read_scene_gt, '{"0": [{"obj_id": 1, "cam_R_m2c": [1,0,0,0,1,0,0,0,1]}]}', "missing key 'cam_t_m2c'"),
    (bop.read_scene_gt, '{"0": [{"obj_id": 1, "cam_R_m2c": [1,0,0,0,1,0,0,0,-1], "cam_t_m2c": [0,0,1]}]}', "reflection"),
    (bop.read_scene_camera, '{"0": {"cam_K": [1,0,0,0,1,0,0,0]}}', "9 numbers"),
    (bop.read_scene_gt_info, '{"0": [{"bbox_obj": [1,2,3,4]}]}', "missing key"),
    (bop.read_models_info, '{"1": {"diameter": -1}}', "positive"),
    (bop.read_models_info, '{"1": {"diameter": 10, "symmetries_discrete": [[1,0,0,0, 0,1,0,0, 0,0,1,0, 0,0,0]]}}',
     "16 numbers"),
    (bop.read_targets, '[{"scene_id": 1, "im_id": 0, "obj_id": 2}]', "inst_count"),
    (bop.read_detections, '[{"scene_id": 1, "image_id": 0, "category_id": 2, "score": 0.5, "bbox": [1, 2, 3]}]',
     "4 numbers"),
    (bop.read_camera, '{"fx": 1}', "missing key"),
    (bop.read_detections, '[{"scene_id": 1, "image_id": 0, "category_id": 2, "score": "high", "bbox": [1, 2, 3, 4]}]',
     "detection 0: score must be a number, got 'high'"),
    (bop.read_detections, '[{"scene_id": 1, "image_id": 0, "category_id": 2, "score": 1, "bbox": ["a", 2, 3, 4]}]',
     "detection 0: bbox must be a list of 4 numbers, got ['a', 2, 3, 4]"),
])
def test_malformed_files_name_file_and_entry(tmp_path, reader, content, message):
    p = tmp_path / "file.json"
    p.write_text(content)
    with pytest.raises(FormatError) as err:
        reader(p)
    assert str(p) in str(err.value) and message in str(err.value)
    assert isinstance(err.value, CslposeError)


def test_missing_files(tmp_path):
    for reader in (bop.read_scene_gt, bop.read_models_info, bop.read_results):
        with pytest.raises(FormatError, match="not found"):
            reader(tmp_path / "nope")
    with pytest.raises(FormatError, match="not found"):
        bop.read_model(tmp_path / "nope.ply")
    (tmp_path / "bad.ply").write_text("ply\nformat garbage\n")
    with pytest.raises(FormatError, match="bad.ply"):
        bop.read_model(tmp_path / "bad.ply")
