"""Strict configs: unknown keys and bad values are errors that name the key; presets load; round trip."""

from __future__ import annotations

from pathlib import Path

import pytest
import yaml

from cslpose_cli.config import TrainRunConfig, load_train_config, save_config, to_dict, train_config_from_dict
from cslpose_cli.errors import ConfigError
from conftest import REPO

CONFIGS = REPO / "configs"


def _write(tmp_path: Path, text: str) -> Path:
    p = tmp_path / "cfg.yaml"
    p.write_text(text)
    return p


@pytest.mark.parametrize("text,message", [
    ("train:\n  lrr: 0.1\n", "unknown key 'train.lrr' (did you mean 'train.lr'?)"),
    ("trian:\n  lr: 0.1\n", "unknown key 'trian' (did you mean 'train'?)"),
    ("model:\n  zzz: 1\n", "unknown key 'model.zzz' (known: widths, dense_layers"),
    ("train:\n  lr: -1\n", "train.lr must be > 0.0, got -1.0"),
    ("train:\n  batch_size: 2.5\n", "train.batch_size must be int, got 2.5"),
    ("train:\n  batch_size: '8'\n", "train.batch_size must be int, got '8'"),
    ("train:\n  amsgrad: yes please\n", "train.amsgrad must be bool"),
    ("train:\n  method: csll\n", "train.method must be one of 'csl', 'plain', 'pmos', 'imos', got 'csll'"),
    ("model:\n  widths: [8, 16]\n", "model.widths must have 4 entries, got 2"),
    ("model:\n  growth: [8, 8, x, 8]\n", "model.growth[2] must be int, got 'x'"),
    ("data:\n  min_visib_fract: 1.5\n", "data.min_visib_fract must be <= 1.0, got 1.5"),
    ("data:\n  objects: 3\n", "data.objects must be list of int or null, got 3"),
    ("crop:\n  input_size: 100\n", "crop.input_size must be a multiple of 16, got 100"),
    ("augment:\n  contrast: [1.2, 0.8]\n", "augment.contrast must be [lo, hi] with lo <= hi"),
    ("train:\n  device: gpu\n", "train.device must be auto, cpu, cuda or cuda:N, got 'gpu'"),
    ("train: 5\n", "train must be a mapping of keys to values, got int"),
    ("train:\n  lr: [1\n", "not valid YAML at line"),
    ("train:\n  unit: steps\n  pretrain: 1.5\n", "whole numbers of steps"),
    ("data:\n  negatives: 0.2\ntrain:\n  share_objects: true\n", "data.negatives is for one network per object"),
])
def test_bad_configs_name_the_key(tmp_path, text, message):
    path = _write(tmp_path, "data:\n  dataset: somewhere\n" + text if not text.startswith("data:") else text
                  .replace("data:\n", "data:\n  dataset: somewhere\n", 1))
    with pytest.raises(ConfigError) as err:
        load_train_config(path)
    assert message in str(err.value) and str(path) in str(err.value)


def test_missing_dataset_and_file_are_errors(tmp_path):
    with pytest.raises(ConfigError, match="data.dataset is required"):
        load_train_config(_write(tmp_path, "train:\n  lr: 0.001\n"))
    with pytest.raises(ConfigError, match="config file not found"):
        load_train_config(tmp_path / "absent.yaml")


def test_overrides_and_defaults(tmp_path):
    cfg = load_train_config(_write(tmp_path, "data:\n  dataset: ds\n"),
                            ["train.batch_size=4", "data.objects=[1, 3]", "train.method=pmos", "out=runs/x"])
    assert cfg.train.batch_size == 4 and cfg.data.objects == [1, 3] and cfg.train.method == "pmos"
    assert Path(cfg.data.dataset).is_absolute() and cfg.out.endswith("runs/x")
    assert cfg.train.lr == 1e-4 and cfg.train.amsgrad and cfg.data.min_visib_fract == 0.1  # the paper's values
    assert cfg.crop.scale_std == 0.2 and cfg.crop.scale_min == 0.6 and cfg.augment.noise_std == 10.24
    with pytest.raises(ConfigError, match="unknown key 'train.batchsize'"):
        load_train_config(None, ["data.dataset=x", "train.batchsize=4"])
    with pytest.raises(ConfigError, match="KEY=VALUE"):
        load_train_config(None, ["data.dataset=x", "train.batch_size"])


@pytest.mark.parametrize("preset", sorted(p.name for p in CONFIGS.glob("*.yaml")))
def test_presets_load_and_comment_every_key(preset, tmp_path):
    from cslpose_cli.detect.config import detect_config_from_dict, is_detect_config, load_detect_config

    detector = is_detect_config(yaml.safe_load((CONFIGS / preset).read_text()))
    load, from_saved = ((lambda p: load_detect_config(p, ["data.dataset=x"]), detect_config_from_dict) if detector
                        else (load_train_config, train_config_from_dict))
    cfg = load(CONFIGS / preset)
    # Every key of the dataclasses appears in the preset, each with a comment (on its line or a
    # group's first line, as for the crop scale triple).
    text = (CONFIGS / preset).read_text()
    data = yaml.safe_load(text)
    top = {"out", "task"} if detector else {"out"}
    flat = {f"{s}.{k}" for s, v in to_dict(cfg).items() if isinstance(v, dict) for k in v} | top
    written = {f"{s}.{k}" for s, v in data.items() if isinstance(v, dict) for k in v} | top
    assert flat == written, flat ^ written
    keyed = [line for line in text.splitlines() if line.strip() and not line.lstrip().startswith("#")
             and ":" in line and not line.rstrip().endswith(":")]
    uncommented = [line for line in keyed if "#" not in line]
    assert all(line.strip().startswith(("scale_std", "scale_min")) for line in uncommented), uncommented
    # The saved resolved config loads back to the same values.
    save_config(cfg, tmp_path / "resolved.yaml")
    again = from_saved(yaml.safe_load((tmp_path / "resolved.yaml").read_text()))
    assert to_dict(again) == to_dict(cfg)


def test_default_config_is_the_paper_schedule():
    cfg = TrainRunConfig()
    assert (cfg.train.unit, cfg.train.pretrain, cfg.train.finetune) == ("epochs", 2.0, 10.0)
    assert cfg.train.share_objects is False and cfg.model.decoders == "separate"
