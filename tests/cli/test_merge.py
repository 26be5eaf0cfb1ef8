"""`cslpose train --objects` and `cslpose merge`: per-object runs trained as examples/train-array.sh
trains them (one array task per object) join into one run folder that infers exactly as the runs
did one at a time; what merge refuses, it refuses in one line, writing nothing."""

from __future__ import annotations

import csv
import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
import torch
import yaml

from conftest import REPO

FAST = ("--set train.unit=steps --set train.pretrain=1 --set train.finetune=1 --set train.batch_size=2 "
        "--set data.workers=0 --set train.threads=1 --set val.every=0 --set train.init=scratch --set train.minutes=0 "
        "--set model.output_init=1")  # full-scale outputs: a 2-step network segments something


def train_array(*args, **env) -> subprocess.CompletedProcess:
    """examples/train-array.sh with the test's cslpose on PATH."""
    full = dict(os.environ, PATH=f"{Path(sys.executable).parent}:{os.environ['PATH']}", NO_COLOR="1", **env)
    full.pop("SLURM_ARRAY_TASK_ID", None)
    return subprocess.run(["bash", str(REPO / "examples" / "train-array.sh"), *map(str, args)], capture_output=True,
                          text=True, env=full, timeout=600)


@pytest.fixture(scope="module")
def runs(rendered8, tmp_path_factory):
    """RUNS/obj_000001 and RUNS/obj_000002: array tasks 1 and 2 over the built-in objects."""
    root = tmp_path_factory.mktemp("merge")
    for task in ("1", "2"):
        proc = train_array("train", REPO / "configs" / "demo.yaml", rendered8, root / "runs", TASK=task, TRAIN_ARGS=FAST)
        assert proc.returncode == 0, proc.stdout[-2000:] + proc.stderr[-2000:]
    return root / "runs"


def _rows(csv_path: Path) -> list[tuple]:
    with open(csv_path, newline="") as f:
        return sorted(tuple(v for k, v in r.items() if k != "time") for r in csv.DictReader(f))


def test_merged_run_infers_as_its_runs_one_at_a_time(runs, rendered8, tmp_path, cli):
    a, b = runs / "obj_000001", runs / "obj_000002"
    assert yaml.safe_load((a / "config.yaml").read_text())["data"]["objects"] == [1]  # --objects 1 of task 1
    proc = train_array("merge", runs, tmp_path / "merged")
    assert proc.returncode == 0, proc.stderr
    merged = tmp_path / "merged"
    info = json.loads((merged / "run.json").read_text())
    assert [n["name"] for n in info["networks"]] == ["obj_000001", "obj_000002"]
    config = yaml.safe_load((merged / "config.yaml").read_text())
    assert config["data"]["objects"] == [1, 2] and config["out"] == str(merged)
    assert (merged / "obj_000002" / "metrics.jsonl").read_bytes() == (b / "obj_000002" / "metrics.jsonl").read_bytes()
    dets = tmp_path / "dets.json"
    cli("gt-detections", rendered8, "--split", "train_synth", "--out", dets, check=True)
    csvs = {}
    for name, model in (("merged", merged), ("a", a), ("b", b)):
        cli("infer", "--dataset", rendered8, "--split", "train_synth", "--detections", dets, "--model", model,
            "--out", tmp_path / name, check=True)
        (csvs[name],) = (tmp_path / name).glob("*.csv")
    rows = _rows(csvs["merged"])
    assert {r[2] for r in rows} == {"1", "2"} and len(rows) >= 4
    assert rows == sorted(_rows(csvs["a"]) + _rows(csvs["b"]))


def test_merge_refuses_with_one_line_and_writes_nothing(runs, tmp_path, cli):
    a, b = runs / "obj_000001", runs / "obj_000002"

    def refused(*args, match: str) -> None:
        proc = cli("merge", *args, "--out", tmp_path / "out")
        assert proc.returncode != 0 and match in proc.stderr, proc.stderr
        assert len(proc.stderr.strip().splitlines()) == 1 and "Traceback" not in proc.stderr
        assert not (tmp_path / "out").exists() and not list(tmp_path.glob(".out*"))

    refused(a, a, match="object 1 is trained both here and in")
    other = tmp_path / "lr"  # the same object set, another learning rate
    shutil.copytree(b, other)
    cfg = yaml.safe_load((other / "config.yaml").read_text())
    cfg["train"]["lr"] = cfg["train"]["lr"] / 2
    (other / "config.yaml").write_text(yaml.safe_dump(cfg))
    refused(a, other, match="differs from the first run's config in train.lr")
    cut = tmp_path / "cut"  # as a run killed before its end leaves it
    shutil.copytree(b, cut)
    ckpt = torch.load(cut / "obj_000002" / "checkpoint.pt", weights_only=True)
    torch.save({**ckpt, "finished": False, "step": 1}, cut / "obj_000002" / "checkpoint.pt")
    refused(a, cut, match="network obj_000002 has not finished (step 1 of 2)")
    refused(a, tmp_path / "nowhere", match="not a run folder")
    (tmp_path / "full").mkdir()
    (tmp_path / "full" / "x").write_text("x")
    proc = cli("merge", a, b, "--out", tmp_path / "full")
    assert proc.returncode != 0 and "already exists and is not empty" in proc.stderr


def test_train_objects_takes_ids_and_refuses_anything_else(cli, tmp_path):
    proc = cli("train", REPO / "configs" / "demo.yaml", "--objects", "3,x", "--out", tmp_path / "r")
    assert proc.returncode != 0 and "--objects takes object ids separated by commas" in proc.stderr
    assert not (tmp_path / "r").exists()
