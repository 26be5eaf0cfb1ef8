"""The training engine driven by a toy task (a linear model on a synthetic stream): a killed and
resumed run ends with the weights and metrics of an uninterrupted one, the metrics after the
checkpoint are cut back on resume, a run by minutes fixes its step count from its speed, keeps it
on resume and plans it again when the steps slow down, and a
compiled step (``train.compile``) learns as the eager one, resumes across the switch and falls back
to eager, with a warning, where it cannot compile."""

from __future__ import annotations

import json
from dataclasses import dataclass, field

import pytest
import torch

from cslpose_cli.config import ScheduleConfig, ValSchedule
from cslpose_cli.training.dist import Dist
from cslpose_cli.training.engine import (Engine, StopTraining, Task, decay_begins, decay_keeping_lr, lr_at,
                                         steps_filling)
from cslpose_cli.training.run_folder import RESUMABLE_CHANGES, RunFolder

TRUE_W = torch.tensor([[1.5], [-2.0], [0.5]])


@dataclass
class LineTrain(ScheduleConfig):
    steps: int = 20


@dataclass
class LineConfig:
    out: str = ""
    train: LineTrain = field(default_factory=LineTrain)
    val: ValSchedule = field(default_factory=ValSchedule)


class LineTask(Task):
    """y = x W + noise, noise drawn from the global RNG in the forward (so exact resume needs the
    RNG state of the checkpoint); phase 2 doubles the loss weight."""

    name = "line"
    checkpoint_schema = "test.line/1"

    def __init__(self, cfg: LineConfig, validation: bool = False):
        self.cfg, self.validation = cfg, validation
        torch.manual_seed(0)
        self.model = torch.nn.Linear(3, 1)

    def new_optimizer(self, params):
        return torch.optim.SGD(params, lr=self.cfg.train.lr, momentum=0.9)

    def epoch_len(self) -> int:
        return 64

    def plan(self, world: int) -> tuple[int, int]:
        return self.cfg.train.steps // 2, self.cfg.train.steps

    def loader(self, start: int, total: int, dist: Dist):
        for s in range(start, total):
            x = torch.randn(self.cfg.train.batch_size, 3, generator=torch.Generator().manual_seed(s))
            yield {"x": x, "y": x @ TRUE_W}

    def forward(self, net, batch: dict, phase: int):
        return net(batch["x"]) + 0.01 * torch.randn(len(batch["x"]), 1)

    def losses(self, outputs, batch: dict, phase: int) -> dict:
        mse = torch.mean((outputs - batch["y"]) ** 2)
        return {"loss": mse * phase, "mse": float(mse.detach())}

    @property
    def has_validation(self) -> bool:
        return self.validation

    def validate(self, step: int) -> dict:
        return {"instances": 1, "w_err": float((self.model.weight.T - TRUE_W).abs().max())}

    def checkpoint_keys(self) -> dict:
        return {"schema": self.checkpoint_schema}


def _train(out, progress=None, resume=False, validation=False, **train):
    opts = {"batch_size": 4, "lr": 0.05, "log_every": 1, "checkpoint_every": 5, **train}
    cfg = LineConfig(out=str(out), train=LineTrain(**opts), val=ValSchedule(every=5 if validation else 0))
    dist = Dist(0, 1, 0, torch.device("cpu"))
    task = LineTask(cfg, validation)
    folder = RunFolder(cfg, dist, {"schema": "test.line-run/1", "networks": [{"name": "line"}]}, resume=resume,
                       resumable=RESUMABLE_CHANGES)
    engine = Engine(task, dist, progress=progress)
    done = engine.run(resume, folder.budget("line"), lambda b: folder.record_budget("line", b))
    return task, done


def _metrics(out) -> list[dict]:
    return [json.loads(line) for line in (out / "line" / "metrics.jsonl").read_text().splitlines()]


def _stop_at(n):
    def progress(ev):
        if ev["step"] == n:
            raise StopTraining
    return progress


def test_a_killed_and_resumed_run_ends_as_an_uninterrupted_one(tmp_path):
    start = LineTask(LineConfig()).model.weight.detach().clone()
    whole, done = _train(tmp_path / "a")
    assert done.finished and done.step == 20
    err = lambda w: float((w.detach() - TRUE_W.T).abs().max())  # noqa: E731
    assert err(whole.model.weight) < 0.5 * err(start)  # it learns
    with pytest.raises(StopTraining):
        _train(tmp_path / "b", progress=_stop_at(8))
    assert [m["step"] for m in _metrics(tmp_path / "b")] == list(range(1, 9))  # past the checkpoint at 5
    resumed, done = _train(tmp_path / "b", resume=True)
    assert done.finished and done.step == 20
    a, b = whole.model.state_dict(), resumed.model.state_dict()
    assert all(torch.equal(a[k], b[k]) for k in a)
    # Steps 6-8 were cut back and trained again: each step once, with the uninterrupted run's losses.
    ma, mb = _metrics(tmp_path / "a"), _metrics(tmp_path / "b")
    assert [m["step"] for m in mb] == list(range(1, 21))
    assert [m["loss"] for m in ma] == [m["loss"] for m in mb]
    assert [m["phase"] for m in mb] == [1] * 10 + [2] * 10  # plan: 10 of 20 in phase 1
    # A finished run resumed again trains nothing.
    _, again = _train(tmp_path / "b", resume=True)
    assert again.finished and again.step == 20 and len(_metrics(tmp_path / "b")) == 20


def test_a_run_by_minutes_fixes_its_step_count_once(tmp_path):
    with pytest.raises(StopTraining):
        _train(tmp_path / "m", progress=_stop_at(7), minutes=0.02, validation=True)
    budget = json.loads((tmp_path / "m" / "run.json").read_text())["networks"][0]["budget"]
    assert budget["minutes"] == 0.02 and budget["steps"] >= 7 and budget["pretrain_steps"] == budget["steps"]
    assert len(budget["seconds_per_step"]) == 2 and budget["seconds_per_step"][0] > 0
    # Resumed, it keeps the plan (no new measurement; it may plan the count again from its speed)
    # and finishes the count that run.json holds.
    _, done = _train(tmp_path / "m", resume=True, minutes=0.02, validation=True)
    kept = json.loads((tmp_path / "m" / "run.json").read_text())["networks"][0]["budget"]
    assert kept["seconds_per_step"] == budget["seconds_per_step"] and kept["replan_every"] > 0
    assert done.finished and done.total_steps == kept["steps"]
    vals = [m for m in _metrics(tmp_path / "m") if "val" in m]
    assert vals[0]["step"] == 0 and vals[-1]["step"] == kept["steps"]
    assert all("elapsed_s" in v["val"] and v["step"] % 5 == 0 or v["step"] == kept["steps"] for v in vals)


def test_the_count_that_fills_the_time_left_is_the_first_plan_at_the_first_speeds():
    speeds, f1 = (0.05, 0.06), 0.4  # phase 2 slower, as the pose networks' (more heads)
    total, pre = steps_filling(300.0, 0, None, f1, speeds)
    assert (total, pre) == (5357, 2143)  # 300 s / (0.4 x 0.05 + 0.6 x 0.06) s
    # Planned again in phase 1 or in phase 2, at the same speeds, with the time the plan left: the same count.
    assert steps_filling(300.0 - 1000 * 0.05, 1000, pre, f1, speeds) == (5357, 2143)
    used = 2143 * 0.05 + 857 * 0.06
    assert steps_filling(300.0 - used, 3000, pre, f1, speeds) == (5357, 2143)
    # Twice as slow from step 1000 on, phase 1 keeping its share: 250 s = (0.4 T - 1000) 0.1 + 0.6 T 0.12.
    assert steps_filling(250.0, 1000, 2143, f1, (0.1, 0.12)) == (3125, 1250)
    # Too little time left for phase 1's share: it ends now and the rest is phase 2.
    assert steps_filling(1.2, 2000, 2143, f1, speeds) == (2020, 2000)


def test_a_count_planned_again_inside_the_decay_keeps_the_learning_rate_where_it_is():
    from types import SimpleNamespace

    cfg = SimpleNamespace(train=SimpleNamespace(lr=0.05, lr_final=0.001, warmup_steps=10, decay_start=0.5,
                                                lr_schedule="cosine"))
    # Before the decay, where the new count's own decay begins later: nothing to move (a run of 900 steps).
    assert decay_keeping_lr(cfg, 300, 1000, None, 900) is None
    # ... or already begun: the decay begins now, the rate still the full one.
    d = decay_keeping_lr(cfg, 480, 1000, None, 700)
    assert d == 480 and lr_at(cfg, 480, 700, d) == 0.05 and lr_at(cfg, 481, 700, d) < 0.05
    # Inside the decay, fewer or more steps left, once or twice: the rate at the step and before it stays.
    for old_from, new_total in ((None, 800), (None, 1500), (620.5, 720)):
        d = decay_keeping_lr(cfg, 700, 1000, old_from, new_total)
        assert lr_at(cfg, 700, new_total, d) == pytest.approx(lr_at(cfg, 700, 1000, old_from), rel=1e-12)
        assert d < 700 and lr_at(cfg, new_total - 1, new_total, d) == pytest.approx(0.001)
        assert (lr_at(cfg, 701, new_total, d) < lr_at(cfg, 701, 1000, old_from)) == (new_total < 1000)


def _slowed_run(out, in_decay: bool, sleep: float, **opts):
    """A run by minutes (0.05, cosine from half the count) whose steps cost ``sleep`` seconds more
    from its first step on, or (``in_decay``) once its learning rate has begun to fall (a neighbour
    started): (task, outcome, the budget when the steps slowed and that step, the kept one, the
    logged lrs {update index: lr}, every tenth)."""
    import time

    at_slowdown = {}
    cfg = LineConfig(train=LineTrain(decay_start=0.5))

    def slow(ev):
        if not at_slowdown:
            budget = json.loads((out / "run.json").read_text())["networks"][0]["budget"]
            if not in_decay or ev["step"] > budget.get("decay_from", decay_begins(cfg, budget["steps"])) + 10:
                at_slowdown.update(budget, step=ev["step"])
        if at_slowdown:
            time.sleep(sleep)

    # Checkpoints and metrics lines as seldom as a real run has them: the plan's speed is the steps' own.
    task, done = _train(out, progress=slow, minutes=0.05, lr_schedule="cosine", decay_start=0.5, lr_final=0.001,
                        checkpoint_every=1000, log_every=10, **opts)
    budget = json.loads((out / "run.json").read_text())["networks"][0]["budget"]
    lrs = {m["step"] - 1: m["lr"] for m in _metrics(out) if "lr" in m}  # update index -> its lr
    return task, done, at_slowdown, budget, lrs


def test_a_run_by_minutes_whose_steps_slow_down_plans_its_count_again_before_the_decay(tmp_path):
    task, done, first, budget, lrs = _slowed_run(tmp_path / "s", False, 0.002)
    # The first plan, from the fast first steps, was far more steps than 3 s at 2 ms a step hold.
    assert first["steps"] > 3 * budget["steps"] and budget["replanned_at"] > 0
    assert done.finished and done.step == budget["steps"]
    assert max(lrs) == budget["steps"] - 1 and lrs[9] == 0.05
    # The learning rate held, then fell to lr_final once, without a jump (a decay of many steps).
    seq = [lrs[k] for k in sorted(lrs)]
    assert all(a >= b and a - b < 0.02 for a, b in zip(seq, seq[1:])) and seq[-1] == pytest.approx(0.001)
    assert seq[-1] == pytest.approx(lr_at(task.cfg, budget["steps"] - 1, budget["steps"], budget.get("decay_from")))


def test_a_run_by_minutes_that_slows_down_inside_its_decay_plans_fewer_steps_and_moves_the_decay(tmp_path):
    task, done, then, budget, lrs = _slowed_run(tmp_path / "d", True, 0.01)
    # Slowed after its count's decay had begun: planned again there, to fewer steps, and the decay's
    # start moved later so that the rate's fall goes on from where it was, faster.
    assert budget["steps"] < 0.8 * then["steps"] and budget["replanned_at"] > then["step"]
    assert then.get("decay_from", 0.5 * then["steps"]) < budget["decay_from"] < budget["replanned_at"]
    assert done.finished and max(lrs) == budget["steps"] - 1
    # One decay from the full rate to lr_final (steeper after the plan): never up, the last step at lr_final.
    seq = [lrs[k] for k in sorted(lrs)]
    assert seq[0] == 0.05 and all(a >= b for a, b in zip(seq, seq[1:])) and seq[-1] == pytest.approx(0.001)
    # From the last plan on, each step's rate is that of the schedule run.json keeps (what a resume reads).
    tail = [k for k in sorted(lrs) if k >= budget["replanned_at"]]
    assert tail and [lrs[k] for k in tail] == pytest.approx(
        [lr_at(task.cfg, k, budget["steps"], budget["decay_from"]) for k in tail])


def test_a_changed_config_is_refused_unless_only_resumable_keys_differ(tmp_path):
    from cslpose_cli.errors import ConfigError

    _train(tmp_path / "r", steps=4)
    with pytest.raises(ConfigError, match="already holds a run"):
        _train(tmp_path / "r", steps=4)
    with pytest.raises(ConfigError, match="differs from the run's saved config in train.lr"):
        _train(tmp_path / "r", resume=True, steps=4, lr=0.01)
    _, done = _train(tmp_path / "r", resume=True, steps=4, threads=1)  # where it runs, not what it learns
    assert done.finished and done.step == 4


def test_a_compiled_step_follows_the_eager_losses_and_resumes_across_the_switch(tmp_path):
    eager, _ = _train(tmp_path / "e", steps=8, compile=False)
    events = []

    def progress(ev):  # compiled through phase 1 into phase 2, killed after the checkpoint at 5
        events.append(ev)
        _stop_at(6)(ev)

    with pytest.raises(StopTraining):
        _train(tmp_path / "c", progress=progress, steps=8, compile=True)
    assert not [ev for ev in events if "warning" in ev]  # it did compile
    resumed, done = _train(tmp_path / "c", resume=True, steps=8, compile=False)  # compile may change on resume
    assert done.finished and done.step == 8
    le = [m["loss"] for m in _metrics(tmp_path / "e")]
    lc = [m["loss"] for m in _metrics(tmp_path / "c")]
    # The forward's noise comes from another generator when compiled: equal up to it (0.01 of ~1).
    assert len(lc) == 8 and le[0] > 2 * le[-1]  # it learns (phase 2 doubles the loss)
    assert lc == pytest.approx(le, rel=0.05, abs=1e-3)
    assert torch.allclose(resumed.model.weight, eager.model.weight, atol=0.02)


def test_compile_without_a_compiler_warns_and_trains_eager(tmp_path, monkeypatch):
    eager, _ = _train(tmp_path / "e", steps=4, compile=False)
    monkeypatch.setenv("CXX", str(tmp_path / "no-such-c++"))
    warnings = []
    task, done = _train(tmp_path / "w", steps=4, compile=True,
                        progress=lambda ev: warnings.append(ev["warning"]) if "warning" in ev else None)
    assert done.finished and len(warnings) == 1 and "C++ compiler" in warnings[0] and "eager" in warnings[0]
    assert torch.equal(task.model.weight, eager.model.weight)  # exactly the eager run
    with pytest.warns(UserWarning, match="train.compile"):  # no progress callback: a Python warning
        _train(tmp_path / "p", steps=2, compile=True)


def test_a_compile_that_fails_at_run_time_warns_once_and_trains_eager(tmp_path):
    """A compiler that is there but does not work (CXX=/bin/false): the first step's compile fails,
    the step is redone eager, and the run ends as an eager one (in a fresh process and inductor
    cache, so that nothing compiled earlier is reused)."""
    import os
    import subprocess
    import sys
    from pathlib import Path

    from conftest import REPO

    code = (
        "import sys, warnings; from pathlib import Path; import torch\n"
        f"sys.path[:0] = [{str(REPO / 'tests')!r}, {str(Path(__file__).parent)!r}]\n"
        "from test_engine import _train\n"
        "with warnings.catch_warnings(record=True) as w:\n"
        "    warnings.simplefilter('always')\n"
        f"    task, done = _train(Path({str(tmp_path)!r}) / 'c', steps=4, compile=True)\n"
        f"eager, _ = _train(Path({str(tmp_path)!r}) / 'e', steps=4, compile=False)\n"
        "msgs = [str(x.message) for x in w if 'train.compile' in str(x.message)]\n"
        "print(len(msgs), msgs[0] if msgs else '', done.finished, torch.equal(task.model.weight, eager.model.weight))\n")
    env = {**os.environ, "CXX": "/bin/false", "TORCHINDUCTOR_CACHE_DIR": str(tmp_path / "inductor")}
    proc = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr[-2000:]
    count, *rest = proc.stdout.strip().splitlines()[-1].split(" ")
    assert count == "1" and "torch.compile failed" in " ".join(rest) and rest[-2:] == ["True", "True"]
