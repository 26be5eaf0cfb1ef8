"""`cslpose infer`: decoding ground-truth maps, noise, depth fusion, shards, bad input, ONNX.

One tiny dataset is rendered for the module (built-in objects, render-gt + encode) and one tiny
network is trained on it for two steps (only the plumbing of the network path is tested here:
the pose accuracy of trained networks is the benchmark's job).
"""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from cslpose_cli import bop, maps
from cslpose_cli.geometry import pixel_grid, solve_pnp_ransac
from cslpose_cli.geometry.csl import destar
from cslpose_cli.geometry.symmetry import symmetry_from_info
from cslpose_cli.infer.decode import InferConfig, decode_instance, sample_depth


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    from conftest import run_cli

    root = tmp_path_factory.mktemp("infer")
    ds = root / "ds"
    run_cli("models", "builtin", ds, check=True)
    run_cli("render-gt", ds / "models", "--out", ds, "--split", "test", "-n", "4", "--size", "256x192",
            "--objects-per-image", "3-4", "--clutter", "0-1", "--distance", "500-700", "-j", "1", check=True)
    run_cli("encode", ds, "--split", "test", "-j", "1", check=True)
    run_cli("gt-detections", ds, "--split", "test", "--out", ds / "dets.json", "--jitter", "0.03", check=True)
    return ds


@pytest.fixture(scope="module")
def run_dir(data, tmp_path_factory):
    from conftest import run_cli

    out = tmp_path_factory.mktemp("run") / "run"
    run_cli("train", "configs/cpu.yaml", "--out", out, "--dataset", data, "--set", "data.split=test",
            "--set", "train.share_objects=true", "--set", "train.unit=steps", "--set", "train.pretrain=1",
            "--set", "train.finetune=1", "--set", "data.workers=0", "--set", "train.batch_size=4", check=True)
    return out


def _gt(ds, scene_id=0):
    sd = bop.scene_dir(ds, "test", scene_id)
    infos = bop.read_models_info(ds / "models" / "models_info.json")
    return bop.read_scene_gt(sd / "scene_gt.json"), bop.read_scene_camera(sd / "scene_camera.json"), infos


def _pose_error(R_e, t_e, R_g, t_g, info):
    """(rotation deg, translation mm) up to the object's symmetry."""
    spec = symmetry_from_info(info)
    if spec.order == 0:
        a_e, a_g = R_e @ spec.axis, R_g @ spec.axis
        rot = np.degrees(np.arccos(np.clip(a_e @ a_g, -1, 1)))
        return rot, float(np.linalg.norm((R_e @ spec.center + t_e) - (R_g @ spec.center + t_g)))
    Rs, ts = spec.transforms()
    errs = [(Rotation.from_matrix(R_e.T @ R_g @ Rs[k]).magnitude(), np.linalg.norm(t_e - (R_g @ ts[k] + t_g)))
            for k in range(len(Rs))]
    rot, tr = min(errs)
    return float(np.degrees(rot)), float(tr)


def test_from_maps_recovers_gt_poses_and_scores_one(data, tmp_path, cli):
    out = tmp_path / "out"
    cli("infer", "--dataset", data, "--split", "test", "--from-maps", data, "--out", out, check=True)
    poses = json.loads((out / "csl_ds-test.poses.json").read_text())
    gts, _, infos = _gt(data)
    gt_info = bop.read_scene_gt_info(bop.scene_dir(data, "test", 0) / "scene_gt_info.json")
    assert poses["estimates"]
    # Only slivers may be skipped (e.g. one row of pixels at the image border), with a reason.
    for s in poses["skipped"]:
        assert gt_info[s["im_id"]][s["det_index"]].visib_fract < 0.1 and s["reason"]
    for e in poses["estimates"]:
        if gt_info[e["im_id"]][e["det_index"]].visib_fract < 0.1:
            continue  # not a BOP target; tiny slivers have ill-conditioned poses
        g = gts[e["im_id"]][e["det_index"]]  # from maps, the index is the gt_id
        rot, tr = _pose_error(np.reshape(e["R"], (3, 3)), np.array(e["t"]), g.R_m2c, g.t_m2c, infos[e["obj_id"]])
        assert rot < 0.5 and tr < 1.0, (e["obj_id"], rot, tr)
        assert np.all(np.linalg.eigvalsh(np.array(e["cov"])) > 0)
    proc = cli("eval", out / "csl_ds-test.csv", "--dataset", data, "--split", "test", "--out", tmp_path, check=True)
    scores = json.loads(next(tmp_path.glob("*scores*.json")).read_text())
    assert scores["bop19_average_recall"] >= 0.99, proc.stdout
    # With clean depth, the placement, ICP and the verified hypotheses (the defaults) keep AR 1.
    cli("infer", "--dataset", data, "--split", "test", "--from-maps", data, "--use-depth", "--name", "rgbd",
        "--out", out, check=True)
    refined = json.loads((out / "rgbd_ds-test.poses.json").read_text())["estimates"]
    assert all(e["refine"]["method"] == "icp" and "agreements" in e["refine"] for e in refined)
    proc = cli("eval", out / "rgbd_ds-test.csv", "--dataset", data, "--split", "test", "--out", tmp_path / "d",
               check=True)
    scores = json.loads(next((tmp_path / "d").glob("*scores*.json")).read_text())
    assert scores["bop19_average_recall"] >= 0.99, proc.stdout


def _noisy_instance(data, rng, sigma_fn):
    """The first instance's GT maps with per-pixel noise of std sigma_fn(n) mm on star and dash."""
    m = maps.read_encoded(next((bop.scene_dir(data, "test", 0) / "csl").glob("000000_*.npz")))
    uv = pixel_grid(tuple(int(v) for v in m.bbox))
    sigma = sigma_fn(m.mask.shape)
    noise = lambda: rng.normal(0, 1, m.star.shape) * sigma[..., None]  # noqa: E731
    return m, uv, m.star + noise(), m.dash + noise(), sigma


def test_refinement_with_uncertainty_beats_ransac_alone(data):
    """Half the pixels 10x noisier: the Omega-weighted refinement beats the RANSAC pose."""
    rng = np.random.default_rng(0)
    gts, cams, infos = _gt(data)
    cfg = InferConfig()
    e_ransac, e_refined = [], []
    for trial in range(12):
        m, uv, star, dash, sigma = _noisy_instance(data, rng, lambda s: np.where(rng.random(s) < 0.5, 0.3, 3.0))
        gt_id = int(next((bop.scene_dir(data, "test", 0) / "csl").glob("000000_*.npz")).stem.split("_")[1])
        g, K = gts[0][gt_id], cams[0].K
        z = (m.star.reshape(-1, 3) @ g.R_m2c.T + g.t_m2c)[:, 2].mean()
        info = np.eye(2) / ((sigma * K[0, 0] / z) ** 2)[..., None, None]
        res = destar(star, dash, m.mask, uv, K, m.sym)
        pnp = solve_pnp_ransac(res.points[res.valid], uv[res.valid], K, reproj_px=10.0)
        dec = decode_instance(star, dash, m.mask, uv, K, m.sym, InferConfig(ransac_px=10.0), info=info)
        R, t = dec.R, dec.t
        e_ransac.append(_pose_error(pnp.R_m2c, pnp.t_m2c, g.R_m2c, g.t_m2c, infos[m.obj_id])[1])
        e_refined.append(_pose_error(R, t, g.R_m2c, g.t_m2c, infos[m.obj_id])[1])
    assert cfg.use_uncertainty
    assert np.median(e_refined) < np.median(e_ransac), (e_refined, e_ransac)


def test_depth_fusion_reduces_the_error_along_the_ray(data):
    """2 mm noise on the maps: fusing the rendered depth cuts the error along the viewing ray. The
    error is measured at the symmetry axis point c in the camera (R c + t), which every symmetric
    twin of the pose shares."""
    rng = np.random.default_rng(1)
    gts, cams, _ = _gt(data)
    depth = bop.read_depth(bop.image_path(data, "test", 0, 0, "depth"), cams[0].depth_scale)
    along_rgb, along_rgbd = [], []
    for trial in range(10):
        m, uv, star, dash, _ = _noisy_instance(data, rng, lambda s: np.full(s, 2.0))
        gt_id = int(next((bop.scene_dir(data, "test", 0) / "csl").glob("000000_*.npz")).stem.split("_")[1])
        g, K = gts[0][gt_id], cams[0].K
        c_true = g.R_m2c @ m.sym.center + g.t_m2c
        ray = c_true / np.linalg.norm(c_true)
        for out, kw in ((along_rgb, {}), (along_rgbd, {"depth": sample_depth(depth, uv)})):
            dec = decode_instance(star, dash, m.mask, uv, K, m.sym, InferConfig(), **kw)
            R, t = dec.R, dec.t
            out.append(abs(ray @ (R @ m.sym.center + t - c_true)))
    assert np.mean(along_rgbd) < 0.5 * np.mean(along_rgb), (along_rgb, along_rgbd)


def test_shards_concatenate_into_the_full_results(data, tmp_path, cli):
    full, s1, s2 = tmp_path / "full", tmp_path / "s1", tmp_path / "s2"
    cli("infer", "--dataset", data, "--split", "test", "--from-maps", data, "--out", full, check=True)
    cli("infer", "--dataset", data, "--split", "test", "--from-maps", data, "--out", s1, "--shard", "1/2", check=True)
    cli("infer", "--dataset", data, "--split", "test", "--from-maps", data, "--out", s2, "--shard", "2/2", check=True)
    merged = tmp_path / "csl_ds-test.csv"
    # The documented merge: keep the first header, drop the others.
    subprocess.run(f"awk 'FNR > 1 || NR == 1' {s1}/*.csv {s2}/*.csv > {merged}", shell=True, check=True)
    got = sorted((e.scene_id, e.im_id, e.obj_id, round(e.t[2], 3)) for e in bop.read_results(merged))
    want = sorted((e.scene_id, e.im_id, e.obj_id, round(e.t[2], 3)) for e in bop.read_results(full / "csl_ds-test.csv"))
    assert got == want and len({(g[0], g[1]) for g in got}) == 4


def test_network_inference_writes_results_eval_accepts(data, run_dir, tmp_path, cli):
    out = tmp_path / "net"
    dets = bop.read_detections(data / "dets.json")
    # Bad detections are skipped with a reason; one bad detection never stops the split.
    bad = [bop.Detection(0, 0, dets[0].obj_id, 0.5, (10.0, 10.0, 0.0, 5.0)),
           bop.Detection(0, 0, dets[0].obj_id, 0.5, (5000.0, 10.0, 20.0, 20.0)),
           bop.Detection(0, 0, 99, 0.5, (10.0, 10.0, 30.0, 30.0))]
    # With --det-masks a detection mask (COCO RLE) restricts the pixels: an empty one leaves none, a
    # wrong size is a reason.
    from pycocotools import mask as mask_util

    H, W = bop.read_image(bop.image_path(data, "test", 0, 0, "rgb")).shape[:2]
    empty = mask_util.encode(np.zeros((H, W), np.uint8, order="F"))
    wrong = mask_util.encode(np.zeros((H + 1, W), np.uint8, order="F"))
    first = next(d for d in dets if d.im_id == 0)
    for rle in (empty, wrong):
        rle["counts"] = rle["counts"].decode()
        bad.append(bop.Detection(0, 0, first.obj_id, 0.5, first.bbox, rle))
    bop.write_detections(tmp_path / "dets.json", dets + bad)
    proc = cli("infer", "--dataset", data, "--split", "test", "--detections", tmp_path / "dets.json", "--model",
               run_dir, "--out", out, "--seg-threshold", "0.0", "--vis", "--save-maps", "--det-masks",
               check=True)
    poses = json.loads((out / "csl_ds-test.poses.json").read_text())
    reasons = " | ".join(s["reason"] for s in poses["skipped"])
    assert "zero area" in reasons and "outside" in reasons and "object 99" in reasons, reasons
    assert "only 0 valid pixels" in reasons and "segmentation is" in reasons, reasons
    ests = bop.read_results(out / "csl_ds-test.csv")
    assert len(ests) + len(poses["skipped"]) == len(dets) + len(bad)
    # The score: the real detection score times the verified pose's agreement with the image.
    all_dets = dets + bad
    for e in poses["estimates"]:
        ref = e["refine"]
        assert len(ref["agreements"]) == ref["hypotheses"] >= 1
        assert e["score"] == pytest.approx(all_dets[e["det_index"]].score * ref["agreements"][ref["chosen"]], abs=1e-4)
    assert all(e.time > 0 for e in ests)
    # One overlay per image with detections, whether or not any of them gave a pose.
    assert len(list((out / "vis").glob("*.png"))) == len({(d.scene_id, d.im_id) for d in dets + bad})
    assert list((out / "maps").rglob("*.npz"))
    maps.read_encoded(next((out / "maps").rglob("*.npz")))  # the encode schema
    cli("eval", out / "csl_ds-test.csv", "--dataset", data, "--split", "test", "--out", tmp_path, check=True)
    assert "skipped" in proc.stderr
    # An image none of whose detections gives a pose still gets its overlay (with no outline).
    bop.write_detections(tmp_path / "unknown.json", [bop.Detection(0, 0, 99, 0.5, (10.0, 10.0, 30.0, 30.0))])
    cli("infer", "--dataset", data, "--split", "test", "--detections", tmp_path / "unknown.json", "--model", run_dir,
        "--out", tmp_path / "none", "--vis", check=True)
    assert not bop.read_results(tmp_path / "none" / "csl_ds-test.csv")
    assert [p.name for p in (tmp_path / "none" / "vis").glob("*.png")] == ["000000_000000.png"]


def test_detection_masks_are_used_only_on_request(data, run_dir):
    """By default the network's own segmentation picks the pixels (a detection's mask is ignored);
    with use_det_masks an empty mask leaves no pixels."""
    from pycocotools import mask as mask_util

    from cslpose_cli.infer.jobs import ImageJob
    from cslpose_cli.infer.predictor import NetworkPredictor
    from cslpose_cli.infer.pipeline import infer_image

    det = next(d for d in bop.read_detections(data / "dets.json") if d.im_id == 0)
    image = bop.image_path(data, "test", 0, 0, "rgb")
    H, W = bop.read_image(image).shape[:2]
    rle = mask_util.encode(np.zeros((H, W), np.uint8, order="F"))
    rle["counts"] = rle["counts"].decode()
    det = bop.Detection(0, 0, det.obj_id, det.score, det.bbox, rle)
    K = bop.read_scene_camera(bop.scene_dir(data, "test", 0) / "scene_camera.json")[0].K
    job = ImageJob(0, 0, image, K, None, 1.0, [(0, det)])
    predictor = NetworkPredictor(run_dir, device="cpu")
    ests, skips = infer_image(job, predictor, InferConfig(seg_threshold=0.0))
    assert len(ests) == 1 and not skips
    ests, skips = infer_image(job, predictor, InferConfig(seg_threshold=0.0, use_det_masks=True))
    assert not ests and "only 0 valid pixels" in skips[0].reason


def test_onnx_export_gives_the_same_outputs(data, run_dir, tmp_path, cli):
    """ONNX Runtime reproduces the torch heads on real crops (the tolerance stated in docs/formats.md:
    coordinates within 0.01 mm, segmentation probabilities within 1e-4), so it gives the same poses
    wherever a pose is well conditioned."""
    pytest.importorskip("onnxruntime")
    from cslpose_cli.infer.predictor import NetworkPredictor, crop_detection

    cli("export", run_dir, "--onnx", tmp_path / "net.onnx", check=True)
    torch_net, onnx_net = NetworkPredictor(run_dir, device="cpu"), NetworkPredictor(onnx=tmp_path / "net.onnx")
    gray = bop.read_image(bop.image_path(data, "test", 0, 0, "rgb"), gray=True)
    dets = [d for d in bop.read_detections(data / "dets.json") if d.im_id == 0]
    crops = np.stack([crop_detection(gray, d, torch_net.input_size, torch_net.output_size)[0] for d in dets])
    a = torch_net.predict(crops, [d.obj_id for d in dets])
    b = onnx_net.predict(crops, [d.obj_id for d in dets])
    for x, y in zip(a, b):
        assert np.abs(x["seg"] - y["seg"]).max() < 1e-4
        for head in ("star", "dash"):
            assert np.abs(x[head] - y[head]).max() < 1e-2
    assert onnx_net.symmetry(dets[0].obj_id).order == torch_net.symmetry(dets[0].obj_id).order
    # The ONNX path (crops, network, decoding) runs without importing torch.
    script = ("import sys; import numpy as np; from cslpose_cli import bop; "
              "from cslpose_cli.infer.predictor import NetworkPredictor, crop_detection; "
              f"net = NetworkPredictor(onnx={str(tmp_path / 'net.onnx')!r}); "
              f"c = crop_detection(np.zeros((100, 100), np.uint8), bop.Detection(0, 0, {dets[0].obj_id}, 1.0, "
              "(10, 10, 30, 30)), net.input_size, net.output_size)[0]; "
              f"net.predict(c[None], [{dets[0].obj_id}]); print('torch' in sys.modules)")
    out = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, check=True).stdout
    assert out.strip() == "False"


def test_single_image_mode_and_fatal_errors(data, run_dir, tmp_path, cli):
    img = bop.image_path(data, "test", 0, 0, "rgb")
    K = bop.read_scene_camera(bop.scene_dir(data, "test", 0) / "scene_camera.json")[0].K
    dets = [d for d in bop.read_detections(data / "dets.json") if d.im_id == 0]
    bop.write_detections(tmp_path / "d0.json", dets)
    k_arg = f"{K[0, 0]},{K[1, 1]},{K[0, 2]},{K[1, 2]}"
    depth = bop.image_path(data, "test", 0, 0, "depth")
    proc = cli("infer", img, "--detections", tmp_path / "d0.json", "--K", k_arg, "--model", run_dir, "--out",
               tmp_path / "o", "--depth", depth, "--depth-scale", 0.1, "--seg-threshold", 0.0, check=True)
    assert (tmp_path / "o" / f"csl_{img.stem}-image.csv").exists()
    # Without models the defaults fall back to the depth placement and one hypothesis, and say so.
    assert "no models folder given" in proc.stderr
    poses = json.loads((tmp_path / "o" / f"csl_{img.stem}-image.poses.json").read_text())["estimates"]
    assert poses and all(e["refine"]["method"] == "place" for e in poses)
    # With --models: ICP and verified hypotheses.
    cli("infer", img, "--detections", tmp_path / "d0.json", "--K", k_arg, "--model", run_dir, "--out",
        tmp_path / "m", "--depth", depth, "--depth-scale", 0.1, "--seg-threshold", 0.0, "--models", data / "models",
        check=True)
    poses = json.loads((tmp_path / "m" / f"csl_{img.stem}-image.poses.json").read_text())["estimates"]
    assert poses and all(e["refine"]["method"] == "icp" and "agreements" in e["refine"] for e in poses)
    # Fatal errors: one line, exit 1, no traceback.
    for args, text in [(["--K", "1,2,3"], "four numbers"),
                       (["--K", k_arg, "--model", tmp_path], "run.json"),
                       (["--K", k_arg, "--model", run_dir, "--refine", "icp"], "needs depth"),
                       (["--K", k_arg, "--model", run_dir, "--hypotheses", "3"], "need the objects' models"),
                       (["--K", k_arg, "--model", run_dir, "--models", tmp_path, "--hypotheses", "3"],
                        "models_info.json")]:
        proc = cli("infer", img, "--detections", tmp_path / "d0.json", *args)
        assert proc.returncode == 1 and text in proc.stderr and "Traceback" not in proc.stderr
    (tmp_path / "broken.png").write_bytes(b"not a png")
    proc = cli("infer", tmp_path / "broken.png", "--detections", tmp_path / "d0.json", "--K", k_arg, "--model", run_dir)
    assert proc.returncode == 1 and "broken.png" in proc.stderr and "Traceback" not in proc.stderr
