"""encode: symmetric twins give identical star/dash maps (rendered end to end), the CLI, bad input."""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest
from typer.testing import CliRunner

from cslpose_cli import bop
from cslpose_cli.cli import app
from cslpose_cli.encode import encode_instance
from cslpose_cli.geometry.csl import dash, star
from cslpose_cli.geometry.rotations import axis_angle_to_matrix
from cslpose_cli.maps import encoded_path, objcoords_path, read_encoded, read_objcoords
from cslpose_cli.render import gtinfo
from cslpose_cli.models.builtin import builtin_model_info, builtin_objects, write_builtin
from cslpose_cli.render.renderer import Renderer
from cslpose_cli.render.synth import SynthConfig, plan_synthesis, run_synthesis

W, H = 160, 120
K = np.array([[200.0, 0.0, 79.5], [0.0, 200.0, 59.5], [0.0, 0.0, 1.0]])
runner = CliRunner()


@pytest.fixture(scope="module")
def renderer():
    r = Renderer(W, H)
    for o in builtin_objects():
        r.add_model(o.obj_id, o.mesh())
    yield r
    r.close()


def _maps(renderer, obj, R, t):
    """Render one object alone and encode it: (EncodedMaps, ObjCoords)."""
    pose = bop.GtPose(obj.obj_id, R, t)
    ir = renderer.render_instance(obj.obj_id, K, R, t)
    visib = ir.in_image(W, H) > 0
    oc = gtinfo.object_coordinates(ir, visib, K, pose, builtin_model_info(obj))
    return encode_instance(oc, K, R, obj.symmetry), oc


@pytest.mark.parametrize("obj", [o for o in builtin_objects() if o.symmetry.order != 1], ids=lambda o: o.name)
def test_symmetric_twins_have_identical_star_and_dash(renderer, obj):
    """Poses T and T S of a symmetric object look the same; their object coordinates differ, their
    star and dash maps must not (the closed symmetry loop), also for the offset axis."""
    spec = obj.symmetry
    R = axis_angle_to_matrix(np.array([0.3, -0.8, 0.5]) / np.linalg.norm([0.3, -0.8, 0.5]), 2.1)
    t = np.array([5.0, -3.0, 520.0])
    angle = 2 * np.pi * 5 / 48 if spec.order == 0 else 2 * np.pi / spec.order  # exact on the mesh
    Rs = axis_angle_to_matrix(spec.axis, angle)
    ts = spec.center - Rs @ spec.center
    a, oc_a = _maps(renderer, obj, R, t)
    b, oc_b = _maps(renderer, obj, R @ Rs, R @ ts + t)
    assert np.array_equal(a.bbox, b.bbox)
    both = a.mask & b.mask
    assert both.sum() > 0.98 * max(a.mask.sum(), b.mask.sum()) and both.sum() > 250
    assert np.abs(oc_a.xyz[both] - oc_b.xyz[both]).max() > 10  # the object points do differ
    assert np.abs(a.star[both] - b.star[both]).max() < 0.05
    assert np.abs(a.dash[both] - b.dash[both]).max() < 0.05


def test_encode_instance_is_the_csl_core(renderer):
    obj = builtin_objects()[4]  # offset axis
    R = axis_angle_to_matrix(np.array([1.0, 0.0, 0.0]), 0.7)
    enc, oc = _maps(renderer, obj, R, np.array([0.0, 0.0, 480.0]))
    x, y, w, h = oc.bbox
    jj, ii = np.meshgrid(np.arange(w) + x, np.arange(h) + y)
    uv = np.stack([jj, ii], -1)[oc.mask].astype(float)
    p = oc.xyz[oc.mask].astype(np.float64)
    assert np.allclose(enc.star[oc.mask], star(p, obj.symmetry), atol=1e-3)
    assert np.allclose(enc.dash[oc.mask], dash(p, R, uv, K, obj.symmetry), atol=1e-3)
    assert enc.star.dtype == np.float32 and not enc.star[~oc.mask].any()


@pytest.fixture(scope="module")
def tiny_dataset(tmp_path_factory):
    root = tmp_path_factory.mktemp("enc")
    write_builtin(root)
    plan = plan_synthesis(root / "models", root, SynthConfig(n_images=3, width=W, height=H, images_per_scene=2,
                                                             objects_per_image=(2, 3), seed=5))
    list(run_synthesis(plan, workers=1))
    return root


def test_encode_cli_end_to_end(tiny_dataset, tmp_path):
    root = tmp_path / "ds"
    shutil.copytree(tiny_dataset, root)
    r = runner.invoke(app, ["encode", str(root), "--split", "train_synth", "--show", "2", "-j", "1"])
    assert r.exit_code == 0, r.output
    assert "already encoded" in r.output and "2 pictures written" in r.output
    n = 0
    for s in bop.scene_ids(root, "train_synth"):
        sdir = bop.scene_dir(root, "train_synth", s)
        gts = bop.read_scene_gt(sdir / "scene_gt.json")
        cams = bop.read_scene_camera(sdir / "scene_camera.json")
        for im_id, poses in gts.items():
            for gt_id, g in enumerate(poses):
                enc = read_encoded(encoded_path(root, "train_synth", s, im_id, gt_id))
                oc = read_objcoords(objcoords_path(root, "train_synth", s, im_id, gt_id))
                spec = next(o.symmetry for o in builtin_objects() if o.obj_id == g.obj_id)
                ref = encode_instance(oc, cams[im_id].K, g.R_m2c, spec)
                assert enc.obj_id == g.obj_id and np.array_equal(enc.mask, oc.mask)
                assert np.array_equal(enc.star, ref.star) and np.array_equal(enc.dash, ref.dash)
                assert enc.sym.order == spec.order and np.allclose(enc.sym.center, spec.center)
                n += 1
    pics = sorted((root / "train_synth").rglob("csl/*.png"))
    assert len(pics) == 2 and n >= 6
    pic = bop.read_image(pics[0])
    assert pic.ndim == 3 and pic.shape[1] >= 3 * 2
    r = runner.invoke(app, ["encode", str(root), "--split", "train_synth", "-j", "1"])
    assert r.exit_code == 0 and f"0 instances encoded, {n} already encoded" in " ".join(r.output.split())


def test_encode_shards_cover_the_split_once(tiny_dataset, tmp_path):
    root = tmp_path / "ds"
    shutil.copytree(tiny_dataset, root)
    for s in bop.scene_ids(root, "train_synth"):
        shutil.rmtree(bop.scene_dir(root, "train_synth", s) / "csl", ignore_errors=True)
    seen = []
    for k in (1, 2):
        r = runner.invoke(app, ["encode", str(root), "--split", "train_synth", "--shard", f"{k}/2", "-j", "1"])
        assert r.exit_code == 0, r.output
        now = sorted(str(p.relative_to(root)) for p in root.rglob("csl/*.npz"))
        seen.append([p for p in now if p not in sum(seen, [])])
    scenes = [{p.split("/")[1] for p in part} for part in seen]
    assert scenes == [{"000000"}, {"000001"}]  # shard K/N takes the scenes K, K + N, ...
    r = runner.invoke(app, ["encode", str(root), "--split", "train_synth", "-j", "1"])
    assert "0 instances encoded" in " ".join(r.output.split())
    r = runner.invoke(app, ["encode", str(root), "--split", "train_synth", "--shard", "3/2"])
    assert r.exit_code == 1 and "--shard" in r.output


def test_encode_bad_input(tiny_dataset, tmp_path):
    root = tmp_path / "ds"
    shutil.copytree(tiny_dataset, root)
    p = objcoords_path(root, "train_synth", 0, 0, 0)
    p.write_bytes(b"not a zip")
    # one unreadable file: that instance is skipped and recorded, the rest is encoded
    r = runner.invoke(app, ["encode", str(root), "--split", "train_synth", "-j", "1"])
    assert r.exit_code == 0 and "Traceback" not in r.output
    assert "1 instance(s) skipped" in " ".join(r.output.split())
    skipped = json.loads((root / "train_synth" / "encode_skipped.json").read_text())
    assert [(s["scene_id"], s["im_id"], s["gt_id"]) for s in skipped] == [(0, 0, 0)] and skipped[0]["path"] == str(p)
    assert not encoded_path(root, "train_synth", 0, 0, 0).exists() and encoded_path(root, "train_synth", 0, 0, 1).exists()
    r = runner.invoke(app, ["encode", str(root), "--split", "train_synth", "-j", "1", "--strict"])
    assert r.exit_code == 1 and "--strict" in r.output and "Traceback" not in r.output
    for s in bop.scene_ids(root, "train_synth"):
        shutil.rmtree(bop.scene_dir(root, "train_synth", s) / "obj_coords")
    r = runner.invoke(app, ["encode", str(root), "--split", "train_synth"])
    assert r.exit_code == 1 and "run `cslpose render-gt` first" in " ".join(r.output.split())
    info = bop.read_models_info(root / "models" / "models_info.json")
    del info[next(iter(info))]
    bop.write_models_info(root / "models" / "models_info.json", info)
    r = runner.invoke(app, ["encode", str(root), "--split", "train_synth"])
    assert r.exit_code == 1 and "is not in models_info.json" in " ".join(r.output.split())
