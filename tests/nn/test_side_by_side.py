"""train.parallel_networks: per-object networks trained side by side in spawned processes learn
exactly what they learn one after another, share the minutes by rounds, and pass errors on."""

from __future__ import annotations

import json

import pytest
import torch

from cslpose_cli.config import TrainRunConfig, load_train_config
from cslpose_cli.errors import ConfigError
from cslpose_cli.nn.train import side_by_side_count, train
from cslpose_cli.training.dist import Dist
from cslpose_cli.training.side_by_side import run_side_by_side
from conftest import REPO

FAST = ["train.unit=steps", "train.pretrain=2", "train.finetune=1", "train.batch_size=2", "data.workers=0",
        "train.minutes=0", "val.every=0", "train.init=scratch", "train.share_objects=false", "data.objects=[1,5]"]
CPU = Dist(0, 1, 0, torch.device("cpu"))


def _cfg(dataset, out, *extra):
    return load_train_config(REPO / "configs" / "cpu.yaml", [f"data.dataset={dataset}", f"out={out}", *FAST, *extra])


def test_how_many_at_once(rendered8, tmp_path):
    auto = _cfg(rendered8, tmp_path, "train.parallel_networks=auto", "train.threads=2")
    assert side_by_side_count(auto, CPU, 2) == 2 and side_by_side_count(auto, CPU, 1) == 1
    assert side_by_side_count(auto, Dist(0, 2, 0, torch.device("cpu")), 2) == 1  # torchrun
    assert side_by_side_count(auto, Dist(0, 1, 0, torch.device("meta")), 2) == 1  # not a CPU
    assert side_by_side_count(auto, CPU, 2, validate=lambda *a: {}) == 1  # a callback a child cannot receive
    assert side_by_side_count(_cfg(rendered8, tmp_path, "train.parallel_networks=3"), CPU, 5) == 3
    assert side_by_side_count(_cfg(rendered8, tmp_path, "train.parallel_networks=1"), CPU, 5) == 1
    assert TrainRunConfig().train.parallel_networks == 1  # without a preset: one after another, as before


def test_side_by_side_learns_what_one_after_another_learns(rendered8, tmp_path):
    one = train(_cfg(rendered8, tmp_path / "one", "train.threads=1"))
    two = train(_cfg(rendered8, tmp_path / "two", "train.threads=2", "train.parallel_networks=2"))
    assert [n.name for n in two] == ["obj_000001", "obj_000005"] and all(n.finished and n.step == 3 for n in two)
    for a, b in zip(one, two):
        sa, sb = a.model.state_dict(), b.model.state_dict()
        assert all(torch.equal(sa[k], sb[k]) for k in sa), a.name
        lines = [json.loads(s) for s in (tmp_path / "two" / a.name / "metrics.jsonl").read_text().splitlines()]
        assert [m["step"] for m in lines if "loss" in m][-1] == 3
    # Resuming the finished run side by side trains nothing more and returns the same networks.
    again = train(_cfg(rendered8, tmp_path / "two", "train.threads=2", "train.parallel_networks=2"), resume=True)
    assert [n.step for n in again] == [3, 3]


def test_side_by_side_cuts_every_cache_before_any_network_trains(rendered8, tmp_path):
    """A network's step budget comes from the speed of its first steps: no sibling may be cutting
    its crop cache then, so every network's cache is built before the first step."""
    events = []
    train(_cfg(rendered8, tmp_path / "run", "train.threads=2", "train.parallel_networks=2",
               f"data.cache_dir={tmp_path / 'cache'}"), progress=events.append)
    cut = [k for k, e in enumerate(events) if "cache" in e]
    stepped = [k for k, e in enumerate(events) if "step" in e]
    assert {events[k]["network"] for k in cut} == {"obj_000001", "obj_000005"}
    assert stepped and max(cut) < min(stepped)


def test_side_by_side_by_minutes_gives_each_network_a_round(rendered8, tmp_path):
    train(_cfg(rendered8, tmp_path / "run", "train.threads=2", "train.parallel_networks=2", "train.minutes=0.05"))
    info = json.loads((tmp_path / "run" / "run.json").read_text())
    assert [n["budget"]["minutes"] for n in info["networks"]] == [0.05, 0.05]  # one round: all the minutes


def _failing_worker(take, emit):
    while (index := take()) is not None:
        if index == 1:
            raise ConfigError("job 1 is bad", path="x.yaml")
        emit("done", (index, index * 10))


def _progress_worker(take, emit):
    while (index := take()) is not None:
        emit("progress", index)
        emit("done", (index, -index))


def test_run_side_by_side_collects_results_and_raises_a_childs_error():
    seen = []
    assert run_side_by_side(3, 2, _progress_worker, (), lambda kind, p: seen.append((kind, p))) == {0: 0, 1: -1, 2: -2}
    assert sorted(seen) == [("progress", 0), ("progress", 1), ("progress", 2)]
    with pytest.raises(ConfigError, match="job 1 is bad"):
        run_side_by_side(3, 2, _failing_worker, (), lambda kind, p: None)
