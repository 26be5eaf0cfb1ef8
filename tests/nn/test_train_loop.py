"""Training end to end on a tiny dataset the test makes: every preset, overfitting, exact resume, CLI."""

from __future__ import annotations

import json
import math
from pathlib import Path

import pytest
import torch

from cslpose_cli.config import AugmentConfig, CropConfig, DataConfig, LossConfig, ModelConfig, load_train_config
from cslpose_cli.errors import ConfigError
from cslpose_cli.nn import data as D
from cslpose_cli.nn.losses import SymmetryTable, compute_losses
from cslpose_cli.nn.model import build_model
from cslpose_cli.nn.run import load_run, read_checkpoint
from cslpose_cli.training.engine import StopTraining
from cslpose_cli.nn.train import train
from cslpose_cli.training.engine import lr_at
from conftest import REPO

torch.set_num_threads(1)  # 2 OpenMP threads on the shared 2-core machine were many times slower
CONFIGS = REPO / "configs"
#: The pose presets (the detector's, task: detect, trains in tests/detect/test_detect.py).
PRESETS = sorted(p.name for p in CONFIGS.glob("*.yaml") if "task: detect" not in p.read_text())
FAST = ["train.unit=steps", "train.pretrain=1", "train.finetune=1", "train.batch_size=2", "data.workers=0",
        "train.log_every=1", "train.threads=1", "train.minutes=0"]


@pytest.fixture(scope="module")
def dataset(rendered8):
    return rendered8  # conftest.py: 8 rendered and encoded images of the built-in objects


def _cfg(preset: str, dataset: Path, out: Path, *extra: str):
    return load_train_config(CONFIGS / preset, [f"data.dataset={dataset}", f"out={out}", *FAST, *extra])


def _metrics(path: Path) -> list[dict]:
    return [json.loads(line) for line in path.read_text().splitlines()]


def test_presets_exist():
    assert {"paper.yaml", "cpu.yaml", "cpu-plain.yaml", "cpu-pmos.yaml", "cpu-imos.yaml"} <= set(PRESETS)


@pytest.mark.parametrize("preset", PRESETS)
def test_every_preset_trains_two_steps(preset, dataset, tmp_path):
    # One image per step for the ~10 M-parameter paper network keeps this test short on a CPU.
    cfg = _cfg(preset, dataset, tmp_path / "run", "data.objects=[5]", *(["train.batch_size=1"] if preset == "paper.yaml" else []))
    (net,) = train(cfg)
    name = "shared" if cfg.train.share_objects is True else "obj_000005"
    assert net.name == name and net.finished and net.step == 2
    lines = _metrics(tmp_path / "run" / name / "metrics.jsonl")
    assert [m["phase"] for m in lines] == [1, 2]
    assert (tmp_path / "run" / name / "curves.png").stat().st_size > 1000  # the training curves, drawn at the end
    assert all(math.isfinite(m["loss"]) for m in lines) and "nll" in lines[1] and "nll" not in lines[0]
    ckpt = read_checkpoint(tmp_path / "run" / name / "checkpoint.pt")
    assert ckpt["finished"] and ckpt["step"] == 2 and ckpt["method"] == cfg.train.method
    assert ckpt["symmetries"]["5"]["point"] == pytest.approx([-8.0, 3.0, 0.0], abs=1e-6)  # the offset axis is kept
    run = load_run(tmp_path / "run", require_finished=True)
    loaded, k = run.network_for(5)
    S = run.input_size
    with torch.no_grad():
        out = loaded.model(torch.zeros(1, 1, S, S), torch.tensor([k]))
    assert out["seg"].shape == (1, 1, S // 2, S // 2) and run.output_size == S // 2
    a, b = loaded.model.state_dict(), net.model.state_dict()
    assert all(torch.equal(a[key], b[key]) for key in a)


def test_one_network_per_object(dataset, tmp_path):
    cfg = _cfg("cpu.yaml", dataset, tmp_path / "run", "data.objects=[1, 5]", "train.finetune=0",
               "train.share_objects=false")
    nets = train(cfg)
    assert [n.name for n in nets] == ["obj_000001", "obj_000005"] and all(n.model.n_objects == 1 for n in nets)
    info = json.loads((tmp_path / "run" / "run.json").read_text())
    assert [n["name"] for n in info["networks"]] == ["obj_000001", "obj_000005"]
    assert info["networks"][0]["symmetries"]["1"]["class"] == "continuous"
    assert load_run(tmp_path / "run").obj_ids == [1, 5]


def test_negatives_train_per_object_networks_with_other_objects_crops(dataset, tmp_path, monkeypatch):
    """data.negatives through train(): each network's crops (and its crop cache) hold about that
    fraction of the other objects' instances, and the run trains."""
    from cslpose_cli.nn import train as train_module

    cfg = _cfg("cpu.yaml", dataset, tmp_path / "run", "data.objects=[1, 5]", "data.negatives=0.25",
               "train.finetune=0")
    captured = []
    original = train_module.PoseTask.__init__

    def keep(self, *args, **kwargs):  # the real constructor; the test only looks at the dataset it built
        original(self, *args, **kwargs)
        captured.append(self.ds)

    monkeypatch.setattr(train_module.PoseTask, "__init__", keep)
    nets = train(cfg)
    assert [n.name for n in nets] == ["obj_000001", "obj_000005"] and all(n.finished for n in nets)
    drawn = set()
    for ds, obj in zip(captured, (1, 5)):
        negatives = ds.instances[ds.positives:]
        assert negatives and all(i.obj_id != obj for i in negatives)
        assert abs(len(negatives) / len(ds.instances) - 0.25) < 0.1
        assert ds.cache is not None and ds.cache.meta["instances"] == len(ds.instances)
        drawn |= {i.obj_id for i in negatives}
    assert drawn - {1, 5}  # from every object of the split, not only the trained ones


def test_one_network_shared_by_all_objects(dataset, tmp_path):
    cfg = _cfg("cpu-pmos.yaml", dataset, tmp_path / "run", "train.share_objects=true")
    (net,) = train(cfg)
    assert net.name == "shared" and net.obj_ids == [1, 2, 3, 4, 5, 6] and net.model.n_objects == 6
    run = load_run(tmp_path / "run")
    assert run.network_for(3)[1] == 2 and run.obj_ids == [1, 2, 3, 4, 5, 6]


def test_a_fixed_tiny_batch_is_overfitted(dataset):
    """60 Adam steps on 4 fixed crops (no augmentation): the phase-1 loss falls at least 10-fold."""
    torch.manual_seed(0)
    data = DataConfig(dataset=str(dataset), workers=0, objects=[1])
    insts = D.index_instances(data, "csl")
    specs = D.object_symmetries(data, insts)
    ds = D.CropDataset(insts, [1], specs, "csl", data, CropConfig(input_size=32), AugmentConfig(enabled=False),
                       seed=0, train=False)
    batch = torch.utils.data.default_collate([ds[p] for p in range(4)])
    model = build_model(ModelConfig(widths=[16, 16, 32, 32], dense_layers=[1, 1, 1, 1], growth=[8, 8, 8, 8],
                                    decoder_widths=[32, 16, 16], decoder_layers=[1, 1, 1],
                                    decoder_growth=[8, 8, 8], decoders="shared"), "csl", 1, [40.0])
    opt = torch.optim.Adam(model.parameters(), lr=2e-3, amsgrad=True)
    table = SymmetryTable.build([specs[1]], 36)
    scale = torch.full((4,), 40.0)
    losses = []
    for _ in range(60):
        parts = compute_losses(model(batch["image"], batch["obj_index"]), batch, "csl", 1, table, LossConfig(), scale)
        opt.zero_grad()
        parts["loss"].backward()
        opt.step()
        losses.append(parts["loss"].item())
    assert losses[-1] < losses[0] / 10, (losses[0], losses[-1])


def test_resume_after_an_interruption_gives_the_same_weights(dataset, tmp_path):
    over = ["train.pretrain=2", "train.finetune=3", "train.checkpoint_every=2", "data.objects=[2]",
            "train.lr_schedule=cosine", "train.lr_final=1e-5", "train.share_objects=false", "train.warmup_steps=0",
            "train.decay_start=0"]
    full = train(_cfg("cpu.yaml", dataset, tmp_path / "a", *over))[0]

    def kill_at_3(ev):
        if ev["step"] == 3:
            raise StopTraining

    # The interrupted run also loads with a worker process: the sample stream must not depend on it.
    cfg_b = _cfg("cpu.yaml", dataset, tmp_path / "b", *over, "data.workers=1")
    with pytest.raises(StopTraining):
        train(cfg_b, progress=kill_at_3)
    assert read_checkpoint(tmp_path / "b" / "obj_000002" / "checkpoint.pt")["step"] == 2
    with pytest.raises(ConfigError, match="--resume"):
        train(cfg_b)
    with pytest.raises(ConfigError, match="train.lr"):
        train(_cfg("cpu.yaml", dataset, tmp_path / "b", *over, "train.lr=0.1"), resume=True)
    resumed = train(cfg_b, resume=True)[0]
    assert resumed.step == full.step == 5
    a, b = full.model.state_dict(), resumed.model.state_dict()
    assert all(torch.equal(a[k], b[k]) for k in a)
    keys = ("step", "phase", "loss", "seg", "star", "dash", "nll")
    ma = [{k: m.get(k) for k in keys} for m in _metrics(tmp_path / "a" / "obj_000002" / "metrics.jsonl")]
    mb = [{k: m.get(k) for k in keys} for m in _metrics(tmp_path / "b" / "obj_000002" / "metrics.jsonl")]
    assert ma == mb and [m["step"] for m in ma] == [1, 2, 3, 4, 5]
    lrs = [m["lr"] for m in _metrics(tmp_path / "b" / "obj_000002" / "metrics.jsonl")]
    assert lrs == sorted(lrs, reverse=True) and lrs[-1] == pytest.approx(1e-5)  # the cosine ends at lr_final
    # A finished run resumes to nothing.
    assert train(cfg_b, resume=True)[0].step == 5


def test_a_run_saved_before_a_key_existed_resumes_with_its_default(tmp_path):
    """A run folder from an earlier cslpose lacks keys added since (train.init, model.shared_outputs):
    they count as their defaults (scratch, false), which is how that run trained; today's cpu.yaml
    starts from the trunk, so resuming such a run with it is the usual config-differs error."""
    from cslpose_cli.config import to_dict
    from cslpose_cli.training.run_folder import check_resume_config

    cfg = load_train_config(CONFIGS / "cpu.yaml", ["train.init=scratch"])
    saved = to_dict(cfg)
    del saved["train"]["init"], saved["model"]["shared_outputs"]
    check_resume_config(saved, cfg, tmp_path / "config.yaml", set())
    with pytest.raises(ConfigError, match="train.init"):
        check_resume_config(saved, load_train_config(CONFIGS / "cpu.yaml"), tmp_path / "config.yaml", set())


def test_minutes_fix_the_step_count_and_resume_keeps_it(dataset, tmp_path):
    # A constant learning rate: a count planned again inside a cosine decay moves the decay's start
    # (budget.decay_from), which no run by steps has (tests/training/test_engine.py covers that).
    over = ["train.minutes=0.15", "train.pretrain=1", "train.finetune=3", "train.checkpoint_every=2",
            "data.objects=[2]", "val.every=0", "train.lr_schedule=constant"]

    def kill_at_3(ev):
        if ev.get("step") == 3:
            raise StopTraining

    cfg = _cfg("cpu.yaml", dataset, tmp_path / "a", *over)
    with pytest.raises(StopTraining):
        train(cfg, progress=kill_at_3)
    budget = json.loads((tmp_path / "a" / "run.json").read_text())["networks"][0]["budget"]
    assert budget["minutes"] == pytest.approx(0.15) and budget["steps"] > 3
    assert budget["pretrain_steps"] == round(budget["steps"] / 4) and min(budget["seconds_per_step"]) > 0
    resumed = train(cfg, resume=True)[0]  # the speed is not measured again (the count may be planned again)
    kept = json.loads((tmp_path / "a" / "run.json").read_text())["networks"][0]["budget"]
    assert kept["seconds_per_step"] == budget["seconds_per_step"]
    assert resumed.finished and resumed.step == resumed.total_steps == kept["steps"]
    # ... and the run equals one given its final step count from the start.
    fixed = train(_cfg("cpu.yaml", dataset, tmp_path / "b", *over[1:], "train.minutes=0",
                       f"train.pretrain={kept['pretrain_steps']}",
                       f"train.finetune={kept['steps'] - kept['pretrain_steps']}"))[0]
    a, b = resumed.model.state_dict(), fixed.model.state_dict()
    assert all(torch.equal(a[k], b[k]) for k in a)


def test_warmup_hold_and_late_cosine_decay():
    cfg = load_train_config(CONFIGS / "cpu.yaml", ["train.lr=1e-3", "train.lr_final=1e-5", "train.warmup_steps=10",
                                                   "train.decay_start=0.5", "train.lr_schedule=cosine"])
    lrs = [lr_at(cfg, s, 101) for s in range(101)]
    assert lrs[0] == pytest.approx(1e-4) and lrs[9] == pytest.approx(1e-3)  # linear warm-up to lr
    assert set(lrs[10:51]) == {1e-3}  # hold until half the steps
    assert all(a > b for a, b in zip(lrs[50:], lrs[51:])) and lrs[-1] == pytest.approx(1e-5)


def test_cosine_schedule_runs_from_lr_to_lr_final():
    cfg = load_train_config(CONFIGS / "cpu.yaml", ["train.lr_schedule=cosine", "train.lr=1e-3", "train.lr_final=1e-5",
                                                   "train.warmup_steps=0", "train.decay_start=0"])
    lrs = [lr_at(cfg, s, 101) for s in range(101)]
    assert lrs[0] == pytest.approx(1e-3) and lrs[50] == pytest.approx(0.5 * (1e-3 + 1e-5)) and lrs[-1] == pytest.approx(1e-5)
    assert all(a > b for a, b in zip(lrs, lrs[1:]))
    constant = load_train_config(CONFIGS / "cpu.yaml", ["train.lr_schedule=constant", "train.warmup_steps=0"])
    assert {lr_at(constant, s, 101) for s in range(101)} == {constant.train.lr}


def test_cli_trains_and_reports_bad_configs_in_one_line(dataset, tmp_path, cli):
    out = tmp_path / "run"
    sets = [a for s in FAST + ["data.objects=[3]", "train.share_objects=false"] for a in ("--set", s)]
    proc = cli("train", CONFIGS / "cpu-imos.yaml", "--dataset", dataset, "--out", out, *sets)
    assert proc.returncode == 0, proc.stderr
    assert "obj_000003" in proc.stdout and "done" in proc.stdout
    assert load_train_config(out / "config.yaml").train.method == "imos"
    bad = tmp_path / "bad.yaml"
    bad.write_text("train:\n  batch_sise: 4\n")
    proc = cli("train", bad, "--dataset", dataset, "--out", tmp_path / "x")
    assert proc.returncode == 1 and "Traceback" not in proc.stderr
    assert "unknown key 'train.batch_sise' (did you mean 'train.batch_size'?)" in proc.stderr
    assert str(bad) in proc.stderr and not (tmp_path / "x").exists()
    proc = cli("train", CONFIGS / "cpu.yaml", "--dataset", tmp_path / "nowhere", "--out", tmp_path / "y")
    assert proc.returncode == 1 and "split folder not found" in proc.stderr


def test_resume_with_a_longer_schedule_trains_the_extra_steps(dataset, tmp_path):
    over = ["train.pretrain=2", "train.finetune=1", "data.objects=[2]", "val.every=0"]
    cfg = _cfg("cpu.yaml", dataset, tmp_path / "a", *over)
    assert train(cfg)[0].step == 3
    longer = _cfg("cpu.yaml", dataset, tmp_path / "a", *over, "train.finetune=3")
    (net,) = train(longer, resume=True)
    assert net.finished and net.step == net.total_steps == 5
    assert [m["step"] for m in _metrics(tmp_path / "a" / "obj_000002" / "metrics.jsonl")] == [1, 2, 3, 4, 5]
    assert read_checkpoint(tmp_path / "a" / "obj_000002" / "checkpoint.pt")["total_steps"] == 5
    assert train(longer, resume=True)[0].step == 5  # finished again: nothing more to do


def test_resume_of_a_finished_run_by_minutes_with_another_schedule_says_why_not(dataset, tmp_path):
    over = ["train.minutes=0.05", "train.pretrain=1", "train.finetune=1", "data.objects=[2]", "val.every=0"]
    assert train(_cfg("cpu.yaml", dataset, tmp_path / "a", *over))[0].finished
    with pytest.raises(ConfigError, match="by minutes.*train.finetune adds nothing"):
        train(_cfg("cpu.yaml", dataset, tmp_path / "a", *over, "train.finetune=5"), resume=True)
