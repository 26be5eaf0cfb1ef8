"""train.init: a trunk taken from a (pre)training run starts a new training, output layers fresh;
widths that do not match, a damaged trunk and the shipped trunk."""

from __future__ import annotations

import json
import shutil

import pytest
import torch

from cslpose_cli.config import load_train_config
from cslpose_cli.errors import ConfigError, FormatError
from cslpose_cli.nn.model import build_model
from cslpose_cli.nn.run import read_checkpoint
from cslpose_cli.nn.train import train
from cslpose_cli.nn.trunk import (TRUNK_PREFIXES, architecture, builtin_trunk_dir, read_trunk, resolve_init,
                                  trunk_from_run)
from conftest import REPO

torch.set_num_threads(1)
CONFIGS = REPO / "configs"
FAST = ["train.unit=steps", "train.pretrain=1", "train.finetune=1", "train.batch_size=2", "data.workers=0",
        "train.log_every=1", "train.threads=1", "train.minutes=0", "val.every=0"]


def _cfg(preset, dataset, out, *extra):
    return load_train_config(CONFIGS / preset, [f"data.dataset={dataset}", f"out={out}", *FAST, *extra])


@pytest.fixture(scope="module")
def pretrained(rendered8, tmp_path_factory):
    """A two-step 'pretraining' (one network shared by objects 1-4) and its trunk folder."""
    root = tmp_path_factory.mktemp("trunk")
    train(_cfg("pretrain-cpu.yaml", rendered8, root / "pre", "data.objects=[1,2,3,4]"))
    return root / "pre", trunk_from_run(root / "pre", root / "trunk", {"cpu_hours": 0.0})


def _trunk_tensors(state):
    return {k: v for k, v in state.items() if k.startswith(TRUNK_PREFIXES) and "running_" not in k
            and not k.endswith("num_batches_tracked")}


def test_trunk_folder_holds_the_run_networks_trunk(pretrained):
    run, folder = pretrained
    meta = json.loads((folder / "trunk.json").read_text())
    assert meta["schema"] == "cslpose.trunk/1" and meta["source"]["objects"] == 4 and meta["source"]["step"] == 2
    assert (folder / "pretrain.yaml").read_text() == (run / "config.yaml").read_text()
    ckpt = read_checkpoint(run / "shared" / "checkpoint.pt")
    trunk = read_trunk(folder)
    assert set(trunk.state) == {k for k in ckpt["model"] if k.startswith(TRUNK_PREFIXES)}
    assert all(torch.equal(trunk.state[k], ckpt["model"][k]) for k in trunk.state)
    assert not any(k.startswith("outputs.") for k in trunk.state)


@pytest.mark.parametrize("source", ["folder", "run"])
def test_training_starts_from_the_trunk_with_fresh_outputs(pretrained, rendered8, tmp_path, source):
    run, folder = pretrained
    init = folder if source == "folder" else run
    # lr ~ 0: the weights after one step are the start weights (BatchNorm statistics aside)
    cfg = _cfg("cpu.yaml", rendered8, tmp_path / "ft", "data.objects=[5]", f"train.init={init}", "train.lr=1e-12",
               "train.finetune=0", "train.warmup_steps=0")
    (net,) = train(cfg)
    trunk = read_trunk(init)
    got = net.model.state_dict()
    for k, v in _trunk_tensors(trunk.state).items():
        assert torch.allclose(got[k], v, atol=1e-7), k
    torch.manual_seed(cfg.train.seed)
    fresh = build_model(cfg.model, "csl", 1).state_dict()  # what train.init: scratch starts from
    for k in (k for k in got if k.startswith("outputs.")):
        assert torch.allclose(got[k], fresh[k], atol=1e-7), k  # the output layers start fresh
    assert any(not torch.allclose(got[k], fresh[k]) for k in _trunk_tensors(fresh))
    info = json.loads((tmp_path / "ft" / "run.json").read_text())["init"]
    assert info["init"] == str(trunk.file) and len(info["fingerprint"]) == 64


def test_widths_that_do_not_match_are_a_clear_error(pretrained, rendered8, tmp_path, cli):
    _, folder = pretrained
    narrow = "model.widths=[16, 32, 48, 64]"
    cfg = _cfg("cpu.yaml", rendered8, tmp_path / "ft", "data.objects=[5]", f"train.init={folder}", narrow)
    with pytest.raises(ConfigError, match=r"model\.widths: trunk \[32, 64, 96, 128\], config \[16, 32, 48, 64\]"):
        train(cfg)
    assert not (tmp_path / "ft").exists()  # nothing written
    proc = cli("train", CONFIGS / "cpu.yaml", "--dataset", rendered8, "--out", tmp_path / "ft2", "--set", narrow,
               "--set", f"train.init={folder}", "--set", "data.objects=[5]", *sum([["--set", f] for f in FAST], []))
    assert proc.returncode == 1 and "Traceback" not in proc.stderr
    assert "train.init" in proc.stderr and "model.widths" in proc.stderr and len(proc.stderr.strip().splitlines()) == 1


def test_a_damaged_trunk_or_a_wrong_path_is_a_one_line_error(pretrained, tmp_path):
    _, folder = pretrained
    bad = tmp_path / "bad"
    shutil.copytree(folder, bad)
    data = bytearray((bad / "trunk.pt").read_bytes())
    data[len(data) // 2] ^= 0xFF
    (bad / "trunk.pt").write_bytes(bytes(data))
    with pytest.raises(FormatError, match="fingerprint does not match"):
        read_trunk(bad)
    (bad / "trunk.json").unlink()
    with pytest.raises(FormatError, match="trunk.json not found"):
        read_trunk(bad)
    with pytest.raises(FormatError, match="not found"):
        read_trunk(tmp_path / "nope.pt")
    with pytest.raises(FormatError, match="neither a trunk folder"):
        read_trunk(tmp_path)


def test_the_shipped_trunk_fits_the_cpu_presets():
    """`train.init: trunk` is the trunk in cslpose_cli/data/trunk/, which has configs/cpu.yaml's
    architecture; without one (an installation before the first trunk shipped) it is a clear error."""
    cpu = load_train_config(CONFIGS / "cpu.yaml")
    if (builtin_trunk_dir() / "trunk.pt").is_file():
        trunk = read_trunk(resolve_init("trunk"))
        trunk.check_fits(cpu.model)
        assert trunk.arch == architecture(cpu.model)
        assert (builtin_trunk_dir() / "trunk.pt").stat().st_size < 20 * 2**20
        trunk.apply(build_model(cpu.model, "csl", 3))
    else:
        with pytest.raises(ConfigError, match="no pretrained trunk ships"):
            resolve_init("trunk")
