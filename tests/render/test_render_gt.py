"""render-gt: known answers on a constructed scene (exact ray casting), both modes end to end,
determinism / shards / resume, the overwrite rule and bad input."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import trimesh
from scipy.spatial.transform import Rotation
from typer.testing import CliRunner

from cslpose_cli import bop
from cslpose_cli.cli import app
from cslpose_cli.geometry.mesh import basic_model_info
from cslpose_cli.maps import objcoords_path, read_objcoords
from cslpose_cli.models.builtin import write_builtin

W, H = 128, 96
K = np.array([[150.0, 0.0, 63.7], [0.0, 151.0, 47.2], [0.0, 0.0, 1.0]])
HALVES = {1: np.array([30.0, 20.0, 15.0]), 2: np.array([15.0, 15.0, 15.0])}
runner = CliRunner()


def ray_cast(half, R, t, window, shift=0.0):
    """Exact z-depth (h, w) and model-frame hit points (h, w, 3) of a centred box over a window
    [x, y, w, h] of image pixels; pixel (i, j) is the ray through (x + j + shift, y + i + shift)."""
    x, y, w, h = window
    jj, ii = np.meshgrid(np.arange(w, dtype=float) + x + shift, np.arange(h, dtype=float) + y + shift)
    v = (ii - K[1, 2]) / K[1, 1]
    u = (jj - K[0, 2]) / K[0, 0]
    rays = np.stack([u, v, np.ones_like(u)], -1).reshape(-1, 3)
    o, d = -R.T @ t, rays @ R
    with np.errstate(divide="ignore", invalid="ignore"):
        t1, t2 = (-half - o) / d, (half - o) / d
    tn, tf = np.nanmax(np.minimum(t1, t2), axis=1), np.nanmin(np.maximum(t1, t2), axis=1)
    hit = tn <= tf
    depth = np.where(hit, tn, 0.0).reshape(h, w)
    pts = (o + tn[:, None] * d).reshape(h, w, 3)
    return depth, pts


# Image 0: box 1 cut by the left border, box 2 in front of it (partial occlusion).
# Image 1: box 1 alone in view; box 2 hidden behind it (invisible).
SCENE = {
    0: [(1, (20, 35, -10), (-160.0, -5.0, 400.0)), (2, (10, 0, 30), (-125.0, 5.0, 330.0))],
    1: [(1, (-30, 20, 70), (0.0, 0.0, 360.0)), (2, (0, 0, 0), (0.0, 0.0, 520.0))],
}


def expected_gt(im_id, shift=0.0, delta=15.0):
    """The BOP toolkit's rules applied to exact ray casting: per GT (mask, visib, info dict)."""
    big = (-W, -H, 3 * W, 3 * H)
    full = [ray_cast(HALVES[o], Rotation.from_euler("xyz", e, degrees=True).as_matrix(), np.array(t), big, shift)[0]
            for o, e, t in SCENE[im_id]]
    # The scene depth comes from the dataset's depth image, which is exact (OpenCV convention).
    exact = [ray_cast(HALVES[o], Rotation.from_euler("xyz", e, degrees=True).as_matrix(), np.array(t),
                      (0, 0, W, H))[0] for o, e, t in SCENE[im_id]]
    stack = np.where(np.stack(exact) > 0, np.stack(exact), np.inf)
    scene = np.where(np.isfinite(stack.min(0)), stack.min(0), 0)
    jj, ii = np.meshgrid(np.arange(W), np.arange(H))
    f = np.sqrt(((jj - K[0, 2]) / K[0, 0]) ** 2 + ((ii - K[1, 2]) / K[1, 1]) ** 2 + 1)
    out = []
    for d_big in full:
        d = d_big[H:2 * H, W:2 * W]
        dist_gt, dist_sc = d * f, scene * f
        visib = (dist_gt > 0) & ((dist_gt - dist_sc <= delta) | (dist_sc == 0))
        ys, xs = np.nonzero(d_big > 0)
        vy, vx = np.nonzero(visib)
        info = {"px_count_all": int((d_big > 0).sum()), "px_count_valid": int((scene[d > 0] > 0).sum()),
                "px_count_visib": int(visib.sum()), "visib_fract": float(visib.sum() / max((d_big > 0).sum(), 1)),
                "bbox_obj": [int(xs.min() - W), int(ys.min() - H), int(xs.max() - xs.min()), int(ys.max() - ys.min())]
                if visib.any() else [-1] * 4,
                "bbox_visib": [int(vx.min()), int(vy.min()), int(vx.max() - vx.min()), int(vy.max() - vy.min())]
                if visib.any() else [-1] * 4}
        out.append((d > 0, visib, info))
    return out, scene


def make_dataset(root: Path) -> Path:
    """A BOP dataset with the constructed scene: models, camera, scene files, rgb, exact depth."""
    models = root / "models"
    models.mkdir(parents=True)
    infos = {}
    for obj_id, half in HALVES.items():
        mesh = trimesh.creation.box(extents=2 * half)
        bop.write_model(bop.model_path(models, obj_id), mesh)
        infos[obj_id] = basic_model_info(np.asarray(mesh.vertices))
    bop.write_models_info(models / "models_info.json", infos)
    bop.write_camera(root / "camera.json", bop.Camera(K, W, H, 0.1))
    sdir = bop.scene_dir(root, "test", 1)
    gts, cams = {}, {}
    for im_id, items in SCENE.items():
        gts[im_id] = [bop.GtPose(o, Rotation.from_euler("xyz", e, degrees=True).as_matrix(), np.array(t))
                      for o, e, t in items]
        cams[im_id] = bop.SceneCamera(K, 0.1)
        _, scene = expected_gt(im_id)
        bop.write_depth(sdir / "depth" / f"{im_id:06d}.png", scene, 0.1)
        bop.write_image(sdir / "rgb" / f"{im_id:06d}.png", np.full((H, W, 3), 90, np.uint8))
    bop.write_scene_gt(sdir / "scene_gt.json", gts)
    bop.write_scene_camera(sdir / "scene_camera.json", cams)
    return root


def iou(a, b):
    return (a & b).sum() / max((a | b).sum(), 1)


def check_agreement(root, expected_shift):
    infos = bop.read_scene_gt_info(bop.scene_dir(root, "test", 1) / "scene_gt_info.json")
    for im_id in SCENE:
        exp, _ = expected_gt(im_id, shift=expected_shift)
        for gt_id, (mask, visib, e) in enumerate(exp):
            got = infos[im_id][gt_id]
            assert np.abs(np.array(got.bbox_obj) - e["bbox_obj"]).max() <= 1
            assert np.abs(np.array(got.bbox_visib) - e["bbox_visib"]).max() <= 1
            for k in ("px_count_all", "px_count_valid", "px_count_visib"):
                assert abs(getattr(got, k) - e[k]) <= max(1, 0.005 * e[k]), k
            assert abs(got.visib_fract - e["visib_fract"]) <= 0.005
            m = bop.read_mask(bop.mask_path(root, "test", 1, im_id, gt_id))
            v = bop.read_mask(bop.mask_path(root, "test", 1, im_id, gt_id, visib=True))
            assert iou(m, mask) >= 0.995
            if visib.any():
                assert iou(v, visib) >= 0.995
            else:
                assert not v.any()
    return infos


def test_dataset_mode_matches_exact_answers(tmp_path):
    root = make_dataset(tmp_path / "ds")
    r = runner.invoke(app, ["render-gt", "--dataset", str(root), "--split", "test", "-j", "1", "--overview", "5"])
    assert r.exit_code == 0, r.output
    assert sorted(p.name for p in (root / "test" / "overview").iterdir()) == ["000001_000000.png", "000001_000001.png"]
    infos = check_agreement(root, expected_shift=0.0)
    # Hand-checkable facts of the constructed scene.
    cut, front = infos[0]
    assert cut.bbox_obj[0] < 0 and cut.px_count_all > bop.read_mask(bop.mask_path(root, "test", 1, 0, 0)).sum()
    assert 0.1 < cut.visib_fract < 0.95 and cut.px_count_valid > cut.px_count_visib  # cut and occluded
    assert front.px_count_visib == bop.read_mask(bop.mask_path(root, "test", 1, 0, 1)).sum()  # nothing in front
    assert infos[1][0].visib_fract == pytest.approx(1.0)
    hidden = infos[1][1]
    assert hidden.px_count_visib == 0 and hidden.visib_fract == 0 and hidden.bbox_obj == (-1, -1, -1, -1)
    targets = bop.read_targets(root / "test_targets_bop19.json")
    assert [(t.im_id, t.obj_id, t.inst_count) for t in targets] == [(0, 1, 1), (0, 2, 1), (1, 1, 1)]
    # Object coordinates: exact hit points of the rays in the model frame.
    for im_id, items in SCENE.items():
        for gt_id, (o, e, t) in enumerate(items):
            oc = read_objcoords(objcoords_path(root, "test", 1, im_id, gt_id))
            if not oc.mask.any():
                continue
            depth, pts = ray_cast(HALVES[o], Rotation.from_euler("xyz", e, degrees=True).as_matrix(), np.array(t),
                                  tuple(int(v) for v in oc.bbox))
            ok = oc.mask & (depth > 0)
            assert ok.sum() >= 0.99 * oc.mask.sum()
            assert np.abs(oc.xyz[ok] - pts[ok]).max() < 0.01
    # A second run finds nothing missing and changes nothing.
    before = (bop.scene_dir(root, "test", 1) / "scene_gt_info.json").stat().st_mtime_ns
    r = runner.invoke(app, ["render-gt", "--dataset", str(root), "--split", "test", "-j", "1"])
    assert r.exit_code == 0 and "0 images completed" in r.output
    assert (bop.scene_dir(root, "test", 1) / "scene_gt_info.json").stat().st_mtime_ns == before


def test_bop_pixel_convention_reproduces_the_toolkit_offset(tmp_path):
    root = make_dataset(tmp_path / "ds")
    (root / "camera.json").rename(root / "camera_sensor.json")  # like T-LESS: pass the camera file
    r = runner.invoke(app, ["render-gt", "--dataset", str(root), "--split", "test", "-j", "1", "--no-obj-coords",
                            "--pixel-convention", "bop", "--camera", str(root / "camera_sensor.json")])
    assert r.exit_code == 0, r.output
    check_agreement(root, expected_shift=0.5)  # the toolkit's pixel (i, j) samples (j + 0.5, i + 0.5)
    assert not (bop.scene_dir(root, "test", 1) / "obj_coords").exists()


def test_existing_bop_files_are_kept_unless_overwrite(tmp_path):
    root = make_dataset(tmp_path / "ds")
    sdir = bop.scene_dir(root, "test", 1)
    fake = bop.GtInfo((0, 0, 1, 1), (0, 0, 1, 1), 7, 7, 7, 1.0)
    bop.write_scene_gt_info(sdir / "scene_gt_info.json", {0: [fake, fake], 1: [fake, fake]})
    bop.write_mask(bop.mask_path(root, "test", 1, 0, 0), np.ones((H, W), bool))
    r = runner.invoke(app, ["render-gt", "--dataset", str(root), "--split", "test", "-j", "1"])
    assert r.exit_code == 0, r.output
    assert bop.read_scene_gt_info(sdir / "scene_gt_info.json")[0][0].px_count_all == 7
    assert bop.read_mask(bop.mask_path(root, "test", 1, 0, 0)).all()  # kept
    assert bop.mask_path(root, "test", 1, 0, 1).exists()  # the missing ones were made
    # test targets come from the (user's) scene_gt_info
    assert all(t.inst_count >= 1 for t in bop.read_targets(root / "test_targets_bop19.json"))
    (root / "camera.json").unlink()  # the image size then comes from the images
    r = runner.invoke(app, ["render-gt", "--dataset", str(root), "--split", "test", "-j", "1", "--overwrite"])
    assert r.exit_code == 0, r.output
    check_agreement(root, expected_shift=0.0)


SYNTH = ["--images", "4", "--size", f"{W}x{H}", "--images-per-scene", "2", "--objects-per-image", "2-3",
         "--seed", "3"]


def _tree(root: Path) -> dict[str, bytes]:
    """Every file of a split by relative path (NPZ compared by content, records excluded)."""
    out = {}
    for p in sorted(root.rglob("*")):
        if p.is_file() and ".cslpose_records" not in p.parts and p.name != "render_config.json":
            if p.suffix == ".npz":
                with np.load(p) as z:
                    out[str(p.relative_to(root))] = b"".join(z[k].tobytes() for k in sorted(z.files))
            else:
                out[str(p.relative_to(root))] = p.read_bytes()
    return out


@pytest.fixture(scope="module")
def builtin_models(tmp_path_factory):
    return write_builtin(tmp_path_factory.mktemp("builtin")) / "models"


def test_synthesis_end_to_end_deterministic_sharded_resumable(tmp_path, builtin_models):
    a, b = tmp_path / "a", tmp_path / "b"
    r = runner.invoke(app, ["render-gt", str(builtin_models), "--out", str(a), *SYNTH, "-j", "1", "--overview", "2"])
    assert r.exit_code == 0, r.output
    split = a / "train_synth"
    assert sorted(p.name for p in split.iterdir()) == ["000000", "000001", "overview", "render_config.json"]
    assert len(list((split / "overview").glob("*.png"))) == 2
    for s in (0, 1):
        sdir = split / f"{s:06d}"
        gts = bop.read_scene_gt(sdir / "scene_gt.json")
        infos = bop.read_scene_gt_info(sdir / "scene_gt_info.json")
        cams = bop.read_scene_camera(sdir / "scene_camera.json")
        assert sorted(gts) == sorted(infos) == sorted(cams) == [0, 1]
        for im_id, poses in gts.items():
            assert 2 <= len(poses) <= 3 and len(infos[im_id]) == len(poses)
            img = bop.read_image(bop.image_path(a, "train_synth", s, im_id))
            assert img.shape == (H, W, 3)
            depth = bop.read_depth(sdir / "depth" / f"{im_id:06d}.png", cams[im_id].depth_scale)
            for gt_id, (g, info) in enumerate(zip(poses, infos[im_id])):
                visib = bop.read_mask(bop.mask_path(a, "train_synth", s, im_id, gt_id, visib=True))
                assert visib.sum() == info.px_count_visib
                oc = read_objcoords(objcoords_path(a, "train_synth", s, im_id, gt_id))
                if oc.mask.any():
                    # Object points project back onto their pixels and lie at the image's depth.
                    x, y, w, h = oc.bbox
                    ii, jj = np.nonzero(oc.mask)
                    cam = oc.xyz[oc.mask].astype(np.float64) @ g.R_m2c.T + g.t_m2c
                    uv = cam @ cams[im_id].K.T
                    uv = uv[:, :2] / uv[:, 2:]
                    assert np.abs(uv - np.stack([x + jj, y + ii], 1)).max() < 1e-3
                    assert np.abs(cam[:, 2] - depth[y + ii, x + jj]).max() < 0.06  # depth PNG at 0.1 mm
                    assert visib[y:y + h, x:x + w][oc.mask].all()
    # Two workers and two shards give identical files; a rerun resumes a damaged run.
    r = runner.invoke(app, ["render-gt", str(builtin_models), "--out", str(b), *SYNTH, "-j", "2", "--shard", "2/2",
                            "--overview", "2"])
    assert r.exit_code == 0, r.output
    assert not (b / "train_synth" / "000000").exists()
    r = runner.invoke(app, ["render-gt", str(builtin_models), "--out", str(b), *SYNTH, "-j", "1", "--shard", "1/2",
                            "--overview", "2"])
    assert r.exit_code == 0, r.output
    ta = _tree(split)
    assert ta == _tree(b / "train_synth")
    sdir = split / "000001"
    (sdir / ".cslpose_records" / "000001.json").unlink()
    (sdir / "rgb" / "000001.jpg").unlink()
    (sdir / "scene_gt_info.json").unlink()
    r = runner.invoke(app, ["render-gt", str(builtin_models), "--out", str(a), *SYNTH, "-j", "1", "--overview", "2"])
    assert r.exit_code == 0 and "1 images rendered, 3 already done" in r.output, r.output
    assert _tree(split) == ta
    # Other settings on the same split are refused.
    r = runner.invoke(app, ["render-gt", str(builtin_models), "--out", str(a), *SYNTH[:-1], "4"])
    assert r.exit_code == 1 and "other settings (seed differ)" in r.output


def _one_line_error(result, *needles):
    assert result.exit_code == 1, result.output
    assert "Traceback" not in result.output
    text = " ".join(result.output.split())
    assert text.startswith("error:"), result.output
    for n in needles:
        assert n in text, (n, text)


def test_bad_models(tmp_path, builtin_models):
    out = tmp_path / "out"
    bad = tmp_path / "bad"
    bad.mkdir()
    info = bop.read_models_info(builtin_models / "models_info.json")
    bop.write_models_info(bad / "models_info.json", {1: info[1]})
    _one_line_error(runner.invoke(app, ["render-gt", str(bad), "--out", str(out), "--images", "1"]),
                    "obj_000001.ply", "model not found")
    (bad / "obj_000001.ply").write_text("ply\nnot a mesh\n")
    _one_line_error(runner.invoke(app, ["render-gt", str(bad), "--out", str(out), "--images", "1"]),
                    "obj_000001.ply", "cannot read mesh")
    metres = trimesh.creation.box(extents=(0.06, 0.04, 0.03))
    bop.write_model(bop.model_path(bad, 1), metres)
    _one_line_error(runner.invoke(app, ["render-gt", str(bad), "--out", str(out), "--images", "1"]),
                    "obj_000001.ply", "looks like metres")
    _one_line_error(runner.invoke(app, ["render-gt", str(builtin_models), "--out", str(out), "--images", "1",
                                        "--objects", "1,42"]), "models_info.json", "object 42 is not in models_info.json")
    _one_line_error(runner.invoke(app, ["render-gt", str(builtin_models), "--out", str(out), "--K", "1,2,3"]),
                    "--K", "fx,fy,cx,cy")
    assert not (out / "train_synth" / "000000").exists()  # nothing half-written


def test_bad_dataset_input(tmp_path):
    root = make_dataset(tmp_path / "ds")
    sdir = bop.scene_dir(root, "test", 1)
    gt_text = (sdir / "scene_gt.json").read_text()
    data = json.loads(gt_text)
    data["0"][0]["obj_id"] = 9
    (sdir / "scene_gt.json").write_text(json.dumps(data))
    _one_line_error(runner.invoke(app, ["render-gt", "--dataset", str(root), "--split", "test"]),
                    "models_info.json", "object 9 is not in models_info.json")
    data = json.loads(gt_text)
    data["0"][0]["cam_R_m2c"] = [1, 0, 0, 0, 1, 0, 0, 0, 2]
    (sdir / "scene_gt.json").write_text(json.dumps(data))
    _one_line_error(runner.invoke(app, ["render-gt", "--dataset", str(root), "--split", "test"]),
                    "scene_gt.json", "cam_R_m2c", "not orthonormal")
    (sdir / "scene_gt.json").write_text(gt_text.replace("400.0", "NaN", 1))
    _one_line_error(runner.invoke(app, ["render-gt", "--dataset", str(root), "--split", "test"]),
                    "scene_gt.json", "NaN")
    (sdir / "scene_gt.json").write_text(gt_text)
    cams = json.loads((sdir / "scene_camera.json").read_text())
    cams["0"]["cam_K"] = [150.0, 0, 63.7, 0, 151.0, 47.2]
    (sdir / "scene_camera.json").write_text(json.dumps(cams))
    _one_line_error(runner.invoke(app, ["render-gt", "--dataset", str(root), "--split", "test"]),
                    "scene_camera.json", "cam_K", "9 numbers")
    bop.write_scene_camera(sdir / "scene_camera.json", {i: bop.SceneCamera(K, 0.1) for i in SCENE})
    bop.write_image(sdir / "rgb" / "000000.png", np.zeros((H + 2, W, 3), np.uint8))
    _one_line_error(runner.invoke(app, ["render-gt", "--dataset", str(root), "--split", "test", "-j", "1",
                                        "--strict"]), "000000.png", "the camera says 128 x 96")
    assert not (sdir / "mask").exists() or not any((sdir / "mask").iterdir())
    assert not (sdir / "scene_gt_info.json").exists()


@pytest.mark.parametrize("damage", ["truncated depth", "missing depth", "wrong image size"])
def test_dataset_mode_skips_an_unusable_image(tmp_path, damage):
    """One bad image: skipped and recorded, the rest complete, the BOP files consistent without it;
    fixed and rerun: the split ends as if nothing had happened."""
    root = make_dataset(tmp_path / "ds")
    sdir = bop.scene_dir(root, "test", 1)
    depth1 = sdir / "depth" / "000001.png"
    good = depth1.read_bytes()
    if damage == "truncated depth":
        depth1.write_bytes(good[:100])
    elif damage == "missing depth":
        depth1.unlink()
    else:
        bop.write_image(sdir / "rgb" / "000001.png", np.zeros((H, W + 4, 3), np.uint8))
    args = ["render-gt", "--dataset", str(root), "--split", "test", "-j", "1"]
    res = runner.invoke(app, args)
    assert res.exit_code == 0, res.output
    assert "1 image(s) skipped" in res.output and "render_skipped.json" in res.output
    listed = json.loads((root / "test" / "render_skipped.json").read_text())
    assert [(r["scene_id"], r["im_id"]) for r in listed] == [(1, 1)]
    assert listed[0]["path"].endswith("000001.png") and listed[0]["reason"]
    assert sorted(p.name for p in (sdir / "mask_visib").iterdir()) == ["000000_000000.png", "000000_000001.png"]
    assert sorted(bop.read_scene_gt_info(sdir / "scene_gt_info.json")) == [0]
    targets = json.loads((root / "test_targets_bop19.json").read_text())
    assert {t["im_id"] for t in targets} == {0}
    from cslpose_cli.detect.config import DetectDataConfig
    from cslpose_cli.detect.data import index_images

    assert [it.im_id for it in index_images(DetectDataConfig(dataset=str(root), split="test"))] == [0]
    # --strict on the same split: the one-line error, nothing new written
    _one_line_error(runner.invoke(app, args + ["--strict"]), "000001.png")
    # fixed: the rerun completes image 1, rewrites scene_gt_info and drops the skip list
    depth1.write_bytes(good)
    bop.write_image(sdir / "rgb" / "000001.png", np.full((H, W, 3), 90, np.uint8))
    res = runner.invoke(app, args)
    assert res.exit_code == 0 and "skipped" not in res.output, res.output
    assert not (root / "test" / "render_skipped.json").exists()
    check_agreement(root, 0.0)
    targets = json.loads((root / "test_targets_bop19.json").read_text())
    assert {t["im_id"] for t in targets} == {0, 1}
