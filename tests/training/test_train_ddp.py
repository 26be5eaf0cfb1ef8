"""DistributedDataParallel under torchrun: 2 CPU processes (gloo) train a few steps, or a few
seconds, and end with the same weights on both ranks."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import textwrap

import torch

from cslpose_cli.nn.run import read_checkpoint
from conftest import REPO

CONFIGS = REPO / "configs"

SCRIPT = textwrap.dedent("""
    import os, sys, torch
    from cslpose_cli.config import load_train_config
    from cslpose_cli.nn.train import train
    cfg = load_train_config(sys.argv[1], sys.argv[3:])
    (net,) = train(cfg)
    torch.save(net.model.state_dict(), os.path.join(sys.argv[2], f"rank{os.environ['RANK']}.pt"))
""")


def _torchrun(tmp_path, *sets):
    """Train the tiny dataset's object 1 on 2 CPU ranks; (the run folder, the ranks' weights)."""
    from _train_tiny import make_tiny_dataset

    root = make_tiny_dataset(tmp_path / "ds", n_images=4)
    script = tmp_path / "ddp_train.py"
    script.write_text(SCRIPT)
    out = tmp_path / "run"
    sets = [f"data.dataset={root}", f"out={out}", "train.batch_size=2", "data.workers=0", "train.log_every=1",
            "data.objects=[1]", "train.threads=1", *sets]
    env = dict(os.environ, OMP_NUM_THREADS="1")
    proc = subprocess.run([sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node", "2",
                           str(script), str(CONFIGS / "cpu.yaml"), str(tmp_path), *sets],
                          capture_output=True, text=True, timeout=300, env=env)
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    return out, [torch.load(tmp_path / f"rank{r}.pt", weights_only=True) for r in (0, 1)]


def test_two_cpu_processes_hold_identical_weights(tmp_path):
    out, (w0, w1) = _torchrun(tmp_path, "train.unit=steps", "train.pretrain=2", "train.finetune=1")
    # The ranks load different samples (disjoint slices of every step), so equal weights mean that
    # the gradients were averaged.
    assert set(w0) == set(w1) and all(torch.equal(w0[k], w1[k]) for k in w0)
    ckpt = read_checkpoint(out / "obj_000001" / "checkpoint.pt")
    assert ckpt["world_size"] == 2 and ckpt["step"] == 3 and all(torch.equal(ckpt["model"][k], w0[k]) for k in w0)
    lines = [json.loads(s) for s in (out / "obj_000001" / "metrics.jsonl").read_text().splitlines()]
    assert [m["step"] for m in lines] == [1, 2, 3] and all(m["world_size"] == 2 for m in lines)


def test_a_run_by_minutes_plans_its_count_alike_on_every_rank(tmp_path):
    """Rank 0's count (fixed, then planned again every few steps) is every rank's: the ranks end
    together (a rank that planned otherwise would hang in a collective) with equal weights."""
    out, (w0, w1) = _torchrun(tmp_path, "train.minutes=0.1", "train.pretrain=1", "train.finetune=3",
                              "val.every=0", "train.checkpoint_every=1000")
    assert all(torch.equal(w0[k], w1[k]) for k in w0)
    budget = json.loads((out / "run.json").read_text())["networks"][0]["budget"]
    ckpt = read_checkpoint(out / "obj_000001" / "checkpoint.pt")
    assert ckpt["finished"] and ckpt["step"] == budget["steps"] and budget["replan_every"] >= 1
