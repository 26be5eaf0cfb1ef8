"""The detector: COCO AP on known boxes, training a few steps, exact resume, `cslpose detect` in both
forms, its JSON read back by `infer`, `infer --detector`, `eval --detections`, and bad input.

A tiny run (a few steps on 8 rendered images) tests the plumbing; what the detector reaches is the
benchmark's job (docs/results/detect.md).
"""

from __future__ import annotations

import dataclasses
import json
import shutil

import numpy as np
import pytest
import torch
import yaml

from cslpose_cli import bop
from cslpose_cli.evaluation.detection import coco_ap, gt_coco

TINY = {"task": "detect", "model": {"input_width": 64, "widths": [8, 8, 16, 16, 16], "blocks": [0, 1, 1, 1, 0],
                                    "decoder_width": 16, "head_width": 8},
        "train": {"batch_size": 2, "steps": 6, "checkpoint_every": 3, "log_every": 1, "threads": 1,
                  "warmup_steps": 2, "precision": "fp32"},
        "val": {"every": 3, "images": 4, "holdout": 0.25}}


def _config(tmp_path, dataset, **train) -> str:
    cfg = json.loads(json.dumps(TINY))
    cfg["data"] = {"dataset": str(dataset)}
    cfg["train"].update(train)
    path = tmp_path / "detect.yaml"
    path.write_text(yaml.safe_dump(cfg))
    return str(path)


@pytest.fixture(scope="module")
def data(rendered8, tmp_path_factory):
    """rendered8 with a 4-image test split of another seed (a copy: tests here add files to it)."""
    from conftest import run_cli

    ds = tmp_path_factory.mktemp("detect") / "ds"
    shutil.copytree(rendered8, ds, ignore=shutil.ignore_patterns("cslpose-cache"))
    run_cli("render-gt", ds / "models", "--out", ds, "--split", "test", "-n", "4", "--size", "128x96",
            "--distance", "250-350", "--seed", "7", "-j", "1", check=True)
    return ds


@pytest.fixture(scope="module")
def det_run(data, tmp_path_factory):
    from conftest import run_cli

    tmp = tmp_path_factory.mktemp("detrun")
    out = tmp / "run"
    proc = run_cli("train", _config(tmp, data), "--out", out, check=True)
    assert "detector: step 6/6 (done)" in proc.stdout
    return out


# ------------------------------------------------------------------------------------------------
# COCO AP on known boxes


def _gt_dets(ds, split="test", shift=0.0):
    """Detections at the GT visible boxes (instances >= 10 % visible), x shifted by ``shift`` x width."""
    dets = []
    for scene_id in bop.scene_ids(ds, split):
        sd = bop.scene_dir(ds, split, scene_id)
        gts, infos = bop.read_scene_gt(sd / "scene_gt.json"), bop.read_scene_gt_info(sd / "scene_gt_info.json")
        for im_id in gts:
            for gt, info in zip(gts[im_id], infos[im_id]):
                x, y, w, h = info.bbox_visib
                if info.visib_fract >= 0.1 and w > 0:
                    dets.append(bop.Detection(scene_id, im_id, gt.obj_id, 0.9, (x + shift * w, y, w, h)))
    return dets


def test_ap_of_perfect_and_shifted_boxes(data):
    gt = gt_coco(data, "test")
    assert all(a["iscrowd"] == (a["visib_fract"] < 0.1) for a in gt["annotations"])  # too little visible: ignored
    dets = _gt_dets(data)
    assert dets
    perfect = coco_ap(gt, dets)
    assert perfect["AP"] == pytest.approx(1.0) and perfect["AP50"] == pytest.approx(1.0)
    assert all(v["AP"] == pytest.approx(1.0) for v in perfect["per_object"].values() if v["instances"])
    # x shifted by s w: IoU = (1 - s) / (1 + s) = 0.62, a hit at the IoU thresholds 0.50, 0.55, 0.60 of ten
    s = (1 - 0.62) / 1.62
    shifted = coco_ap(gt, _gt_dets(data, shift=s))
    assert shifted["AP50"] == pytest.approx(1.0)
    assert shifted["AP75"] == pytest.approx(0.0)
    assert shifted["AP"] == pytest.approx(0.3, abs=1e-6)
    assert coco_ap(gt, [])["AP"] == 0.0  # no detections


# ------------------------------------------------------------------------------------------------
# Training


def test_training_writes_a_run_folder(det_run):
    info = json.loads((det_run / "run.json").read_text())
    assert info["schema"] == "cslpose.detector-run/1" and info["categories"]
    rows = [json.loads(line) for line in (det_run / "detector" / "metrics.jsonl").read_text().splitlines()]
    assert [r["step"] for r in rows if "val" in r] == [0, 3, 6]
    assert all(np.isfinite(r["loss"]) for r in rows if "loss" in r)
    assert (det_run / "detector" / "curves.png").stat().st_size > 1000
    ckpt = torch.load(det_run / "detector" / "checkpoint.pt", weights_only=True)
    assert ckpt["finished"] and ckpt["step"] == 6


def test_resume_gives_the_uninterrupted_weights(data, det_run, tmp_path):
    from cslpose_cli.detect.config import load_detect_config
    from cslpose_cli.detect.train import train_detector
    from cslpose_cli.training.engine import StopTraining

    cfg = load_detect_config(_config(tmp_path, data), [f"out={tmp_path / 'killed'}"])

    def stop_at_4(ev):
        if ev["step"] == 4:
            raise StopTraining

    with pytest.raises(StopTraining):
        train_detector(cfg, progress=stop_at_4)
    assert torch.load(tmp_path / "killed" / "detector" / "checkpoint.pt", weights_only=True)["step"] == 3
    res = train_detector(cfg, resume=True)
    assert res.finished and res.step == 6
    a = torch.load(det_run / "detector" / "checkpoint.pt", weights_only=True)["model"]
    b = torch.load(tmp_path / "killed" / "detector" / "checkpoint.pt", weights_only=True)["model"]
    assert all(torch.equal(a[k], b[k]) for k in a)


DDP_SCRIPT = """
import sys
from cslpose_cli.detect.config import load_detect_config
from cslpose_cli.detect.train import train_detector
cfg = load_detect_config(sys.argv[1], sys.argv[2:])
res = train_detector(cfg)
assert res.finished and res.step == 3, res
"""


def test_two_cpu_processes_train_the_detector_under_torchrun(data, tmp_path):
    """torchrun with 2 CPU ranks (gloo): every rank checks the run folder before rank 0 writes it (a
    slower rank must not find it taken), both train the same steps, rank 0 writes the files."""
    import os
    import subprocess
    import sys

    script = tmp_path / "ddp_detect.py"
    script.write_text(DDP_SCRIPT)
    out = tmp_path / "run"
    env = dict(os.environ, OMP_NUM_THREADS="1")
    proc = subprocess.run([sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node", "2",
                           str(script), _config(tmp_path, data, steps=3, threads=1), f"out={out}",
                           "val.every=0"], capture_output=True, text=True, timeout=300, env=env)
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    ckpt = torch.load(out / "detector" / "checkpoint.pt", weights_only=True)
    assert ckpt["world_size"] == 2 and ckpt["step"] == 3 and ckpt["finished"]
    rows = [json.loads(line) for line in (out / "detector" / "metrics.jsonl").read_text().splitlines()]
    assert [r["step"] for r in rows] == [1, 2, 3] and all(r["world_size"] == 2 for r in rows)


def test_category_loss_is_the_cross_entropy_of_object_cells():
    """loss.category_weight: softmax cross-entropy among the categories on the object cells only:
    ln C for equal logits, ~0 for a confident right category, large for a confident wrong one."""
    from cslpose_cli.detect.config import detect_config_from_dict
    from cslpose_cli.detect.train import detection_losses

    cfg = detect_config_from_dict({"task": "detect", "data": {"dataset": "unused"},
                                   "loss": {"category_weight": 2.0}})
    C, H, W = 3, 4, 5
    gt = torch.zeros(1, C, H, W)
    gt[0, 2, 1:3, 1:4] = 1.0  # six cells of category 2, the rest background
    batch = {"cls": gt, "weight": torch.ones(1, H, W), "ltrb": torch.ones(1, 4, H, W) * 8.0,
             "ctr": torch.ones(1, H, W)}

    def losses(cls_logits):
        out = {"cls": cls_logits, "box": torch.zeros(1, 4, H, W) + np.log(2.0), "ctr": torch.zeros(1, 1, H, W)}
        return detection_losses(out, batch, cfg)

    assert losses(torch.zeros(1, C, H, W))["cat"] == pytest.approx(np.log(C), abs=1e-5)
    right = torch.zeros(1, C, H, W)
    right[0, 2] = 20.0
    right[0, 0, 0, 0] = 50.0  # a background cell's logits do not count
    assert losses(right)["cat"] < 1e-6
    wrong = torch.zeros(1, C, H, W)
    wrong[0, 0] = 20.0
    assert losses(wrong)["cat"] == pytest.approx(20.0, abs=1e-3)
    cfg0 = detect_config_from_dict({"task": "detect", "data": {"dataset": "unused"}})  # category_weight 0
    out = {"cls": wrong, "box": torch.zeros(1, 4, H, W), "ctr": torch.zeros(1, 1, H, W)}
    assert (detection_losses(out, batch, cfg)["loss"] - detection_losses(out, batch, cfg0)["loss"]).item() == \
        pytest.approx(2.0 * 20.0, abs=1e-2)


def test_trunk_encoder_starts_from_the_trunk_and_loads_back(data, tmp_path):
    """model.encoder: trunk: the encoder starts as the shipped trunk's, trains, and the run loads
    (its checkpoint names the encoder); weights of runs from before (named levels.*) load too."""
    from cslpose_cli.demo import SHIPPED_DETECTOR
    from cslpose_cli.detect.config import load_detect_config
    from cslpose_cli.detect.model import DenseDetector, trunk_encoder
    from cslpose_cli.detect.run import load_detector
    from cslpose_cli.detect.train import train_detector

    cfg = load_detect_config(_config(tmp_path, data, steps=2), [f"out={tmp_path / 'trunk'}", "model.encoder=trunk",
                                                                 "val.every=0"])
    arch, state = trunk_encoder("trunk")
    assert arch and state
    res = train_detector(cfg)
    assert res.finished
    ckpt = torch.load(tmp_path / "trunk" / "detector" / "checkpoint.pt", weights_only=True)
    assert ckpt["encoder"] == arch
    trained = {k[len("encoder."):]: v for k, v in ckpt["model"].items() if k.startswith("encoder.")}
    assert trained.keys() == state.keys()
    # two steps away from the trunk: every conv weight still correlates with the trunk's (a random start would not)
    convs = [k for k in state if k.endswith("weight") and state[k].dim() == 4]
    assert convs and not all(torch.equal(state[k], trained[k]) for k in convs)
    for k in convs:
        assert np.corrcoef(state[k].flatten().numpy(), trained[k].flatten().numpy())[0, 1] > 0.8, k
    det = load_detector(tmp_path / "trunk", "cpu")
    assert type(det.model.encoder).__name__ == "Encoder"
    with torch.no_grad():
        assert det.model(torch.zeros(1, 1, 64, 64))["cls"].shape[-2:] == (16, 16)
    assert type(load_detector(SHIPPED_DETECTOR, "cpu").model.encoder).__name__ == "Encoder"  # the shipped one too
    # weights of a run from before model.encoder (own encoder, named levels.*) load into today's network
    own = DenseDetector(cfg.model, 2)
    old_names = {k.replace("encoder.levels.", "levels.", 1): v for k, v in own.state_dict().items()}
    assert any(k.startswith("levels.") for k in old_names)
    again = DenseDetector(cfg.model, 2)
    again.load_state_dict(old_names)
    assert all(torch.equal(again.state_dict()[k], v) for k, v in own.state_dict().items())


def test_frozen_levels_keep_the_trunks_weights_and_statistics(data, tmp_path):
    """model.freeze_levels: 1: after training, the first encoder level (weights and BatchNorm running
    statistics) is exactly the trunk's, the second has moved; eval mode stays on it while training."""
    from cslpose_cli.detect.config import load_detect_config
    from cslpose_cli.detect.model import DenseDetector, trunk_encoder
    from cslpose_cli.detect.train import train_detector

    cfg = load_detect_config(_config(tmp_path, data, steps=2), [f"out={tmp_path / 'frozen'}", "model.encoder=trunk",
                                                                 "model.freeze_levels=1", "val.every=0"])
    assert train_detector(cfg).finished
    arch, state = trunk_encoder("trunk")
    ckpt = torch.load(tmp_path / "frozen" / "detector" / "checkpoint.pt", weights_only=True)
    trained = {k[len("encoder."):]: v for k, v in ckpt["model"].items() if k.startswith("encoder.")}
    first = [k for k in state if k.startswith("levels.0.") and not k.endswith("num_batches_tracked")]
    second = [k for k in state if k.startswith("levels.1.") and k.endswith("weight")]
    assert first and all(torch.equal(trained[k], state[k]) for k in first)
    unfrozen = DenseDetector(dataclasses.replace(cfg.model, freeze_levels=0), 2, arch)
    assert ckpt["model"].keys() == unfrozen.state_dict().keys()  # each weight once: freezing adds no keys
    assert any(not torch.equal(trained[k], state[k]) for k in second)
    net = DenseDetector(cfg.model, 2, arch).train()
    assert not net.encoder.levels[0].training and net.encoder.levels[1].training
    assert not any(p.requires_grad for p in net.encoder.levels[0].parameters())


def test_init_starts_every_weight_from_a_detector_run(data, det_run, cli, tmp_path):
    """train.init: a detector run folder: the network starts as that run ended (held-out AP at step 0 is
    the run's last, weights after one step at a vanishing lr are its weights) and run.json names the
    checkpoint; other categories, other model keys or a missing run are one-line errors."""
    out = tmp_path / "more"
    proc = cli("train", _config(tmp_path, data, steps=1, lr=1e-9), "--init", det_run, "--out", out)
    assert proc.returncode == 0, proc.stderr
    def val(run):
        rows = [json.loads(line) for line in (run / "detector" / "metrics.jsonl").read_text().splitlines()]
        return [{k: r["val"][k] for k in ("instances", "AP", "AP50", "AP75")} for r in rows if "val" in r]

    assert val(out)[0] == val(det_run)[-1]
    a = torch.load(det_run / "detector" / "checkpoint.pt", weights_only=True)["model"]
    b = torch.load(out / "detector" / "checkpoint.pt", weights_only=True)["model"]
    weights = [k for k in a if k.endswith("weight")]
    assert weights and all(torch.allclose(a[k], b[k], atol=1e-6) for k in weights)
    init = json.loads((out / "run.json").read_text())["init"]
    assert init["init"] == str(det_run / "detector" / "checkpoint.pt") and len(init["fingerprint"]) == 64
    assert json.loads((det_run / "run.json").read_text())["init"] == {"init": "scratch"}
    first_category = json.loads((det_run / "run.json").read_text())["categories"][0]
    for args, words in ((["--init", det_run, "--set", "model.head_width=16"], "model keys"),
                        (["--init", det_run, "--set", f"data.objects=[{first_category}]"], "categories"),
                        (["--init", tmp_path / "nowhere"], "not found")):
        bad = tmp_path / f"bad-{words[:3]}"
        proc = cli("train", _config(tmp_path, data), *args, "--out", bad)
        assert proc.returncode == 1 and words in proc.stderr and "Traceback" not in proc.stderr, proc.stderr
        assert len(proc.stderr.strip().splitlines()) == 1
        assert not (bad / "detector" / "checkpoint.pt").exists()


def test_a_run_from_init_resumes_without_its_start(data, det_run, tmp_path):
    """A run started with train.init resumes from its own checkpoint when the start has gone since,
    and run.json keeps the start's record."""
    from cslpose_cli.detect.config import load_detect_config
    from cslpose_cli.detect.train import train_detector
    from cslpose_cli.training.engine import StopTraining

    start = tmp_path / "start"
    shutil.copytree(det_run, start)
    cfg = load_detect_config(_config(tmp_path, data), [f"out={tmp_path / 'on'}", f"train.init={start}"])

    def stop_at_4(ev):
        if ev["step"] == 4:
            raise StopTraining

    with pytest.raises(StopTraining):
        train_detector(cfg, progress=stop_at_4)
    recorded = json.loads((tmp_path / "on" / "run.json").read_text())["init"]
    assert recorded["init"] == str(start / "detector" / "checkpoint.pt")
    shutil.rmtree(start)
    res = train_detector(cfg, resume=True)
    assert res.finished and res.step == 6
    assert json.loads((tmp_path / "on" / "run.json").read_text())["init"] == recorded


def test_existing_run_needs_resume(data, det_run, cli, tmp_path):
    proc = cli("train", _config(tmp_path, data), "--out", det_run)
    assert proc.returncode == 1 and "--resume" in proc.stderr and "Traceback" not in proc.stderr


def test_unknown_key_is_one_line(data, cli, tmp_path):
    proc = cli("train", _config(tmp_path, data), "--set", "model.widht=3")
    assert proc.returncode == 1 and "model.widht" in proc.stderr and "Traceback" not in proc.stderr


def test_bad_encoder_is_one_line(data, cli, tmp_path):
    proc = cli("train", _config(tmp_path, data), "--set", "model.encoder=scratch", "--out", tmp_path / "r")
    assert proc.returncode == 1 and "model.encoder" in proc.stderr and "Traceback" not in proc.stderr
    assert not (tmp_path / "r" / "detector" / "checkpoint.pt").exists()
    # The trunk's encoder has 4 levels: freezing 5 is an error, not all 4 frozen in silence.
    proc = cli("train", _config(tmp_path, data), "--set", "model.encoder=trunk", "--set", "model.freeze_levels=5",
               "--out", tmp_path / "r5")
    assert proc.returncode == 1 and "model.freeze_levels" in proc.stderr and "4 levels" in proc.stderr
    assert "Traceback" not in proc.stderr and not (tmp_path / "r5" / "detector" / "checkpoint.pt").exists()


# ------------------------------------------------------------------------------------------------
# Running: both forms, read back by infer, infer --detector, eval --detections


def test_detect_split_and_image_forms(data, det_run, cli, tmp_path):
    out = tmp_path / "dets.json"
    proc = cli("detect", "--dataset", data, "--split", "test", "--model", det_run, "--out", out,
               "--score-threshold", "0", "--top-k", "5")
    assert proc.returncode == 0, proc.stderr
    dets = bop.read_detections(out)  # the form infer reads
    assert dets and {(d.scene_id, d.im_id) for d in dets} <= {(0, i) for i in range(4)}
    assert all(d.bbox[1] + d.bbox[3] <= 96 + 1e-6 for d in dets)  # nothing from the input's padding
    assert all(d.segmentation is not None and d.time >= 0 for d in dets)
    assert max(sum(1 for d in dets if d.im_id == i) for i in range(4)) <= 5
    one = tmp_path / "one.json"
    im = dets[0].im_id
    img = bop.image_path(data, "test", 0, im, "rgb")
    proc = cli("detect", img, "--model", det_run, "--out", one, "--score-threshold", "0", "--top-k", "5")
    assert proc.returncode == 0, proc.stderr
    single = bop.read_detections(one)
    same = [d for d in dets if d.im_id == im]
    assert [d.bbox for d in single] == [d.bbox for d in same] and all(d.scene_id == 0 for d in single)

    proc = cli("eval", "--detections", out, "--dataset", data, "--split", "test")
    assert proc.returncode == 0, proc.stderr
    scores = json.loads((tmp_path / "dets_coco.json").read_text())
    # The CLI's figure is the scorer's on the file it wrote (a 6-step detector's AP is near 0, so
    # its value says nothing; that the command reads, matches and scores the file as pycocotools does does).
    direct = coco_ap(gt_coco(data, "test"), bop.read_detections(out))
    assert scores["bbox"]["AP"] == pytest.approx(direct["AP"]) and scores["bbox"]["AP50"] == pytest.approx(direct["AP50"])
    assert "segm" in scores and scores["bbox"]["per_object"] and scores["bbox"]["instances"] == direct["instances"]


def test_infer_reads_detect_output_and_runs_the_detector(data, det_run, cli, tmp_path):
    from cslpose_cli.demo import SHIPPED_RUN

    dets = tmp_path / "dets.json"
    cli("detect", "--dataset", data, "--split", "test", "--model", det_run, "--out", dets, "--score-threshold", "0",
        "--top-k", "3", check=True)
    a = cli("infer", "--dataset", data, "--split", "test", "--detections", dets, "--model", SHIPPED_RUN,
            "--out", tmp_path / "a")
    assert a.returncode == 0, a.stderr
    b = cli("infer", "--dataset", data, "--split", "test", "--detector", det_run, "--det-threshold", "0",
            "--model", SHIPPED_RUN, "--out", tmp_path / "b")
    assert b.returncode == 0, b.stderr
    written = list((tmp_path / "b").glob("*.detections.json"))
    assert len(written) == 1 and bop.read_detections(written[0])
    assert list((tmp_path / "b").glob("*.csv"))
    proc = cli("infer", "--dataset", data, "--split", "test", "--model", SHIPPED_RUN, "--out", tmp_path / "c")
    assert proc.returncode == 1 and "--detector" in proc.stderr


# ------------------------------------------------------------------------------------------------
# Bad input


def test_bad_images_are_skipped_and_recorded(data, det_run, cli, tmp_path):
    bad = tmp_path / "bad"
    shutil.copytree(data, bad, ignore=shutil.ignore_patterns("train_synth", "cslpose-cache"))
    bop.image_path(bad, "test", 0, 1, "rgb").write_bytes(b"")  # an empty file
    img = bop.image_path(bad, "test", 0, 3, "rgb")
    bop.write_image(img, np.zeros((50, 60, 3), np.uint8))  # not camera.json's size
    out = tmp_path / "dets.json"
    proc = cli("detect", "--dataset", bad, "--split", "test", "--model", det_run, "--out", out)
    assert proc.returncode == 0, proc.stderr
    assert "2 image(s) skipped" in proc.stderr
    skipped = json.loads((tmp_path / "dets.skipped.json").read_text())
    reasons = {s["image_id"]: s["reason"] for s in skipped}
    assert set(reasons) == {1, 3} and "cannot decode" in reasons[1] and "camera.json" in reasons[3]
    assert {d.im_id for d in bop.read_detections(out)} <= {0, 2}
    strict = cli("detect", "--dataset", bad, "--split", "test", "--model", det_run, "--out", tmp_path / "s.json",
                 "--strict")
    assert strict.returncode == 1 and not (tmp_path / "s.json").exists()


def test_bad_run_and_category_are_one_line_errors(data, det_run, cli, tmp_path):
    img = bop.image_path(data, "test", 0, 0, "rgb")
    proc = cli("detect", img, "--model", det_run, "--objects", "99")
    assert proc.returncode == 1 and "99" in proc.stderr and "Traceback" not in proc.stderr
    broken = tmp_path / "broken"
    shutil.copytree(det_run, broken)
    ck = broken / "detector" / "checkpoint.pt"
    ck.write_bytes(ck.read_bytes()[: 1000])
    proc = cli("detect", img, "--model", broken, "--out", tmp_path / "x.json")
    assert proc.returncode == 1 and "cannot read the checkpoint" in proc.stderr and "Traceback" not in proc.stderr
    from cslpose_cli.demo import SHIPPED_RUN

    proc = cli("detect", img, "--model", SHIPPED_RUN)
    assert proc.returncode == 1 and "pose run" in proc.stderr
    empty = tmp_path / "empty.png"
    empty.write_bytes(b"")
    proc = cli("detect", empty, "--model", det_run)
    assert proc.returncode == 1 and "cannot decode" in proc.stderr and "Traceback" not in proc.stderr


def test_gt_detections_checks_objects_against_models_info(data, cli, tmp_path):
    ds = tmp_path / "ds"
    shutil.copytree(data, ds, ignore=shutil.ignore_patterns("train_synth", "cslpose-cache"))
    used = {g.obj_id for gts in bop.read_scene_gt(bop.scene_dir(ds, "test", 0) / "scene_gt.json").values() for g in gts}
    info = json.loads((ds / "models" / "models_info.json").read_text())
    missing = min(used)
    del info[str(missing)]
    (ds / "models" / "models_info.json").write_text(json.dumps(info))
    proc = cli("gt-detections", ds, "--split", "test", "--out", tmp_path / "d.json")
    assert proc.returncode == 1 and f"object {missing} " in proc.stderr and "models_info.json" in proc.stderr
    assert "Traceback" not in proc.stderr and not (tmp_path / "d.json").exists()


def test_infer_skips_and_records_unusable_images(data, cli, tmp_path):
    from cslpose_cli.demo import SHIPPED_RUN

    bad = tmp_path / "bad"
    shutil.copytree(data, bad, ignore=shutil.ignore_patterns("train_synth", "cslpose-cache"))
    dets = tmp_path / "gt.json"
    cli("gt-detections", bad, "--split", "test", "--out", dets, check=True)
    img = bop.image_path(bad, "test", 0, 1, "rgb")
    img.write_bytes(img.read_bytes()[:200])  # truncated
    bop.image_path(bad, "test", 0, 2, "depth").unlink()  # a missing depth image
    out = tmp_path / "out"
    proc = cli("infer", "--dataset", bad, "--split", "test", "--detections", dets, "--model", SHIPPED_RUN,
               "--use-depth", "--out", out)
    assert proc.returncode == 0, proc.stderr
    assert "2 image(s) skipped" in proc.stderr and "Traceback" not in proc.stderr
    poses = json.loads(next(out.glob("*.poses.json")).read_text())
    skipped = {s["im_id"]: s["reason"] for s in poses["skipped"] if s.get("image_skipped")}
    assert set(skipped) == {1, 2} and "not found" in skipped[2]
    ests = bop.read_results(next(out.glob("*.csv")))
    assert {e.im_id for e in ests} <= {0, 3} and ests
    strict = cli("infer", "--dataset", bad, "--split", "test", "--detections", dets, "--model", SHIPPED_RUN,
                 "--use-depth", "--out", tmp_path / "strict", "--strict")
    assert strict.returncode == 1 and "--strict" in strict.stderr
    assert not list((tmp_path / "strict").glob("*.*"))  # no results, no progress file
