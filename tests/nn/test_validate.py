"""Held-out validation: a run that learns beats the best constant output, one that cannot does not."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from cslpose_cli.config import DataConfig, load_train_config
from cslpose_cli.nn import data as D
from cslpose_cli.nn.train import train
from cslpose_cli.nn.validate import Validator, beaten_constant
from conftest import REPO

torch.set_num_threads(1)
CONFIGS = REPO / "configs"
#: Training crops that are exactly the validation crops (GT visible box, scale 1, no jitter, no
#: augmentation), validated on the training split itself: a network that learns must beat a constant.
MEMORISE = ["data.objects=[4]", "data.min_visib_fract=0.3", "crop.scale_std=0", "crop.shift_std=0", "val.jitter=0",
            "augment.enabled=false", "data.crop_variants=1", "val.split=train_synth", "train.batch_size=4",
            "train.unit=steps", "train.threads=1", "data.workers=0", "train.warmup_steps=20", "train.decay_start=0.6",
            "train.log_every=10"]


@pytest.fixture(scope="module")
def dataset(rendered8):
    return rendered8  # conftest.py: 8 rendered and encoded images of the built-in objects


def test_held_out_images_are_left_out_of_training(dataset):
    data = DataConfig(dataset=str(dataset), min_visib_fract=0.0)
    every = D.index_instances(data, "csl")
    train_part = D.index_instances(data, "csl", holdout=0.25, part="train")
    val_part = D.index_instances(data, "csl", holdout=0.25, part="val")
    key = lambda i: (i.scene_id, i.im_id, i.gt_id)  # noqa: E731
    assert {i.im_id for i in val_part} == {6, 7}  # the last quarter of the scene's images
    assert set(map(key, train_part)) | set(map(key, val_part)) == set(map(key, every))
    assert not set(map(key, train_part)) & set(map(key, val_part))


def test_a_run_that_learns_beats_the_constant_and_one_that_cannot_does_not(dataset, tmp_path, cli):
    base = [a for kv in MEMORISE for a in ("--set", kv)]
    ok = cli("train", CONFIGS / "cpu.yaml", "--dataset", dataset, "--out", tmp_path / "ok", *base,
             "--set", "train.pretrain=200", "--set", "train.finetune=20", "--set", "val.every=110")
    assert ok.returncode == 0, ok.stderr
    lines = [json.loads(x) for x in (tmp_path / "ok" / "obj_000004" / "metrics.jsonl").read_text().splitlines()]
    vals = [(x["step"], x["val"]) for x in lines if "val" in x]
    assert [s for s, _ in vals] == [0, 110, 220]  # step 0, every val.every, the end
    first, last = vals[0][1], vals[-1][1]
    assert first["star_ratio"] > 1.0 and last["star_ratio"] < 0.5, (first, last)
    assert last["seg_iou"] > first["seg_iou"] and last["instances"] > 0
    # A memorised part gives poses (about 0.84 / 0.74 measured); the untrained start gives none.
    assert first["ar_pose"] == 0.0 and last["ar_mssd"] >= 0.5 and last["ar_mspd"] >= 0.4 and last["pose_failed"] == 0
    assert "not below the best constant" not in ok.stderr and "x const" in ok.stdout
    assert (tmp_path / "ok" / "obj_000004" / "curves.png").stat().st_size > 1000

    stuck = cli("train", CONFIGS / "cpu.yaml", "--dataset", dataset, "--out", tmp_path / "stuck", *base,
                "--set", "train.pretrain=4", "--set", "train.finetune=0", "--set", "val.every=2",
                "--set", "train.lr=1e-12")
    assert stuck.returncode == 0, stuck.stderr
    last = [json.loads(x) for x in (tmp_path / "stuck" / "obj_000004" / "metrics.jsonl").read_text().splitlines()][-1]
    assert last["val"]["star_ratio"] >= 1.0 and beaten_constant(last["val"]) is False
    assert "obj_000004: the held-out coordinate error is not below the best constant output's" in stuck.stderr


@pytest.mark.parametrize("method", ["pmos", "plain"])
def test_baselines_are_scored_to_their_targets(dataset, tmp_path, method):
    cfg = load_train_config(CONFIGS / f"cpu-{method}.yaml", [f"data.dataset={dataset}", f"out={tmp_path / 'r'}",
                                                             *MEMORISE, "train.pretrain=2", "train.finetune=0",
                                                             "val.every=2", "val.pose=false"])
    (net,) = train(cfg, validate=Validator(cfg))
    assert set(net.val) >= {"xyz", "xyz_const", "xyz_ratio", "seg_iou"} and "ar_mssd" not in net.val
    assert np.isfinite(net.val["xyz_ratio"])


def test_no_held_out_instance_is_reported_not_fatal(dataset, tmp_path):
    cfg = load_train_config(CONFIGS / "cpu.yaml", [f"data.dataset={dataset}", f"out={tmp_path / 'r'}", *MEMORISE,
                                                   "train.pretrain=1", "train.finetune=0", "val.every=1",
                                                   "val.split=''", "val.holdout=0.01"])
    (net,) = train(cfg, validate=Validator(cfg))  # 1 % of 8 images is none
    assert net.val == {"instances": 0, "seconds": net.val["seconds"], "elapsed_s": net.val["elapsed_s"]}
    assert beaten_constant(net.val) is None


def test_a_validation_split_reads_the_symmetries_of_its_own_maps(dataset, tmp_path):
    from conftest import run_cli

    from cslpose_cli import maps

    # Another split whose (scene, image, gt) ids name other objects than train_synth's do.
    run_cli("render-gt", dataset / "models", "--out", dataset, "--split", "val_other", "-n", "3", "--size", "128x96",
            "--distance", "250-350", "--seed", "7", "--objects", "2,5", "-j", "1", check=True)
    run_cli("encode", dataset, "--split", "val_other", "-j", "1", check=True)
    data = DataConfig(dataset=str(dataset), min_visib_fract=0.0)
    insts = D.index_instances(data, "csl", split="val_other")
    specs = D.object_symmetries(data, insts)
    assert sorted(specs) == sorted({i.obj_id for i in insts})
    for inst in insts:
        own = maps.read_encoded(maps.encoded_path(dataset, "val_other", inst.scene_id, inst.im_id, inst.gt_id)).sym
        assert specs[inst.obj_id].order == own.order and np.allclose(specs[inst.obj_id].axis, own.axis)


def test_the_training_part_scores_the_images_training_used(dataset, tmp_path):
    """Validator(cfg, part="train") (benchmarks/gap.py) takes its crops from the training images, the
    default from the held-out ones: a network that memorised its training crops scores better there."""
    sets = [f"data.dataset={dataset}", f"out={tmp_path / 'r'}", *MEMORISE, "val.split=''", "val.holdout=0.25",
            "data.objects=null", "train.share_objects=true", "train.pretrain=150", "train.finetune=0", "val.every=0"]
    cfg = load_train_config(CONFIGS / "cpu.yaml", sets)
    (net,) = train(cfg)
    held, seen = (Validator(cfg, part=p)(net.name, net.model, net.obj_ids, net.step) for p in ("val", "train"))
    data = DataConfig(dataset=str(dataset), min_visib_fract=0.3)
    counts = {p: len(D.index_instances(data, "csl", holdout=0.25, part=p)) for p in ("val", "train")}
    assert (held["instances"], seen["instances"]) == (counts["val"], counts["train"])
    assert seen["star_ratio"] < held["star_ratio"], (seen, held)
