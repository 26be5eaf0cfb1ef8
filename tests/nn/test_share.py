"""train.share_objects: auto: the rule (nearest measured cell of benchmarks/many.py) and a training
that resolves it, saves the resolved value and resumes with it."""

from __future__ import annotations

import json

import yaml

from cslpose_cli.config import load_train_config
from cslpose_cli.nn.share import MEASURED, Cell, nearest_cell, resolve_share_objects
from cslpose_cli.nn.train import train
from conftest import REPO

FAST = ["train.unit=steps", "train.pretrain=1", "train.finetune=0", "train.batch_size=2", "data.workers=0",
        "train.threads=1", "train.minutes=0", "val.every=0", "train.init=scratch", "data.objects=[1,5]"]
#: Two made-up cells: per-object wins for 6 parts in 30 minutes, shared for 30 parts in 30 minutes.
CELLS = (Cell(6, 30, 0.30, 0.20), Cell(30, 30, 0.20, 0.30))


def test_explicit_values_pass_through():
    assert resolve_share_objects(True, 12, 120) is True and resolve_share_objects(False, 12, 120) is False


def test_auto_takes_the_better_mode_of_the_nearest_cell():
    assert nearest_cell(7, 40, CELLS) == CELLS[0] and nearest_cell(24, 20, CELLS) == CELLS[1]
    assert resolve_share_objects("auto", 7, 40, cells=CELLS) is False
    assert resolve_share_objects("auto", 24, 20, cells=CELLS) is True
    # One object, a run by steps (no --minutes) and negatives are per object whatever the cells say.
    assert resolve_share_objects("auto", 1, 30, cells=CELLS) is False
    assert resolve_share_objects("auto", 30, 0, cells=CELLS) is False
    assert resolve_share_objects("auto", 30, 30, negatives=0.15, cells=CELLS) is False
    # The shipped cells: each the winner of its own cell.
    for c in MEASURED:
        assert resolve_share_objects("auto", c.parts, c.minutes) is (c.ar_shared > c.ar_per_object)


def test_the_shipped_cells_are_the_benchmarks_rgbd_rows():
    """MEASURED is docs/results/many.json: every cell whose two modes were measured with input rgbd,
    with their AR (so that a rerun of the benchmark that changes a cell fails here until the
    table follows)."""
    rows = json.loads((REPO / "docs" / "results" / "many.json").read_text())
    ar = {(r["objects"], r["total_minutes"], r["mode"]): r["AR"] for r in rows if r["input"] == "rgbd"}
    cells = {(o, m) for o, m, mode in ar if (o, m, "shared") in ar and (o, m, "per-object") in ar}
    assert {(c.parts, c.minutes) for c in MEASURED} == cells
    for c in MEASURED:
        assert (c.ar_per_object, c.ar_shared) == (ar[c.parts, c.minutes, "per-object"], ar[c.parts, c.minutes, "shared"])


def _saved(run) -> tuple:
    info = json.loads((run / "run.json").read_text())
    cfg = yaml.safe_load((run / "config.yaml").read_text())
    return info["share_objects"], cfg["train"]["share_objects"], [n["name"] for n in info["networks"]]


def test_a_run_saves_the_resolved_mode_and_resumes_with_it(rendered8, tmp_path):
    def cfg(run, *extra):
        return load_train_config(REPO / "configs" / "cpu.yaml", [f"data.dataset={rendered8}", f"out={run}", *FAST,
                                                                *extra])

    assert cfg(tmp_path / "x").train.share_objects == "auto"
    nets = train(cfg(tmp_path / "auto"))  # by steps: one network per object
    assert [n.name for n in nets] == ["obj_000001", "obj_000005"]
    assert _saved(tmp_path / "auto") == (False, False, ["obj_000001", "obj_000005"])
    # A shared run resumed with auto goes on shared (its saved mode), with one more step.
    train(cfg(tmp_path / "shared", "train.share_objects=true"))
    (net,) = train(cfg(tmp_path / "shared", "train.finetune=1"), resume=True)
    assert net.name == "shared" and net.step == 2
    assert _saved(tmp_path / "shared") == (True, True, ["shared"])
