"""scripts/ship_demo_run.py: pose runs of disjoint objects (trainings side by side) ship as one run that
loads for inference (joined as `cslpose merge` joins them); runs whose configs differ in more than
their objects are refused."""

from __future__ import annotations

import importlib.util

import pytest
import torch

from cslpose_cli.config import load_train_config
from cslpose_cli.errors import ConfigError
from cslpose_cli.nn.run import load_run, read_checkpoint
from cslpose_cli.nn.train import train
from conftest import REPO

FAST = ["train.unit=steps", "train.pretrain=1", "train.finetune=1", "train.batch_size=2", "data.workers=0",
        "train.threads=1", "train.minutes=0", "val.every=0", "train.init=scratch"]
_spec = importlib.util.spec_from_file_location("ship_demo_run", REPO / "scripts" / "ship_demo_run.py")
ship_demo_run = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(ship_demo_run)


def _run(dataset, out, *extra):
    train(load_train_config(REPO / "configs" / "demo.yaml", [f"data.dataset={dataset}", f"out={out}", *FAST, *extra]))
    return out


def test_runs_of_disjoint_objects_ship_as_one_run(rendered8, tmp_path):
    a = _run(rendered8, tmp_path / "a", "data.objects=[1,3]")
    b = _run(rendered8, tmp_path / "b", "data.objects=[2]")
    shipped = ship_demo_run.ship([a, b], fp16=True, target=tmp_path / "shipped")
    run = load_run(shipped, require_finished=True)
    assert run.obj_ids == [1, 2, 3] and [n.name for n in run.networks] == ["obj_000001", "obj_000002", "obj_000003"]
    assert run.config.data.objects == [1, 2, 3]
    ckpt = read_checkpoint(shipped / "obj_000002" / "checkpoint.pt")
    assert not ckpt["optimizer"] and all(v.dtype != torch.float32 for v in ckpt["model"].values())
    original = read_checkpoint(b / "obj_000002" / "checkpoint.pt")["model"]
    assert all(torch.allclose(v.float(), original[k].float(), rtol=1e-3, atol=1e-4) for k, v in ckpt["model"].items())

    other = _run(rendered8, tmp_path / "c", "data.objects=[4]", "train.lr=0.001")
    with pytest.raises(ConfigError, match="differs from the first run's config in train.lr"):
        ship_demo_run.ship([a, other], target=tmp_path / "refused")
    with pytest.raises(ConfigError, match="object 1 is trained both here and in"):
        ship_demo_run.ship([a, a], target=tmp_path / "refused")
    assert not (tmp_path / "refused").exists()
