"""The detector's training config (``configs/detect-cpu.yaml``), strict like the pose config.

A YAML file with ``task: detect`` at its top is a detector config; ``cslpose train`` reads it with
:func:`load_detect_config` (unknown keys, wrong types and out-of-range values are one-line errors).
The ``train`` and ``val`` sections are the shared schedule keys (``config.ScheduleConfig``,
``config.ValSchedule``, read by :mod:`cslpose_cli.training`) with the detector's defaults, plus its own.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal, Optional

from ..config import ScheduleConfig, ValSchedule, _f, apply_overrides, default, from_dict, load_yaml
from ..errors import ConfigError


@dataclass
class DetectDataConfig:
    """Training images: a BOP split with scene_gt.json, scene_gt_info.json and mask_visib/ (any render-gt output)."""

    dataset: str = _f("", help="BOP dataset root (holds SPLIT/)")
    split: str = _f("train_synth", help="split folder under the dataset")
    objects: Optional[list[int]] = _f(None, help="object ids (categories) to detect; null = every object in the split")
    image: Literal["auto", "rgb", "gray"] = _f("auto", help="image folder; auto = rgb/ if present else gray/")
    min_visib_fract: float = _f(0.1, lo=0.0, hi=1.0, help="instances at least this visible are objects to find "
                                "(BOP's rule for test targets); less visible ones are neither objects nor background")
    workers: int = _f(0, lo=0, help="DataLoader worker processes (0 = load in a thread of the training process)")
    prefetch: int = _f(4, lo=1, help="batches each worker prepares ahead (workers > 0)")


@dataclass
class DetectModelConfig:
    """A dense detector (FCOS-like, one level): strided conv encoder, upsampling decoder to 1/4 of the
    input, heads for per-category cell classes (also the visible masks), box distances, centre-ness."""

    input_width: int = _f(160, lo=32, help="images are resized to this width (height by the aspect ratio, "
                          "padded to a multiple of 32)")
    encoder: str = _f("own", help="own (widths, blocks), trunk (the pose networks' encoder with the weights of the "
                      "pretrained trunk that ships with cslpose), or PATH of a trunk folder")
    widths: list[int] = _f(factory=lambda: [16, 24, 48, 96, 128], length=5, lo=1,
                           help="encoder own: channels of the levels at 1/2, 1/4, 1/8, 1/16, 1/32")
    blocks: list[int] = _f(factory=lambda: [0, 1, 2, 2, 1], length=5, lo=0,
                           help="encoder own: residual 3 x 3 blocks after each level's strided conv")
    decoder_width: int = _f(48, lo=1, help="channels of the decoder (1/16 -> 1/4)")
    head_width: int = _f(32, lo=1, help="channels of each head's 3 x 3 conv")
    freeze_levels: int = _f(0, lo=0, hi=5, help="encoder levels (from the finest) whose weights and "
                            "BatchNorm statistics stay as they start (the trunk's): fewer gradients per step")


@dataclass
class DetectAugmentConfig:
    """Augmentation for grey industrial parts, drawn afresh per sample."""

    enabled: bool = _f(True)
    scale: list[float] = _f(factory=lambda: [0.9, 1.1], length=2, lo=0.1, help="zoom factor U(lo, hi) about a "
                            "random centre (objects of other sizes than in training)")
    contrast: list[float] = _f(factory=lambda: [0.8, 1.2], length=2, lo=0.0, help="contrast factor U(lo, hi)")
    brightness: float = _f(15.0, lo=0.0, help="brightness offset U(-b, b) on the 0..255 scale")
    gamma: list[float] = _f(factory=lambda: [0.9, 1.1], length=2, lo=0.1, help="gamma U(lo, hi)")
    noise_std: float = _f(3.0, lo=0.0, help="Gaussian noise sigma (0..255)")
    blur_prob: float = _f(0.0, lo=0.0, hi=1.0, help="probability of a Gaussian blur (sigma U(0.5, 1.5) px)")


@dataclass
class DetectLossConfig:
    cls_weight: float = _f(1.0, lo=0.0, help="sigmoid focal loss of the per-cell categories")
    box_weight: float = _f(1.0, lo=0.0, help="GIoU loss of the boxes of object cells (weighted by centre-ness)")
    ctr_weight: float = _f(1.0, lo=0.0, help="binary cross-entropy of the centre-ness of object cells")
    category_weight: float = _f(0.0, lo=0.0, help="softmax cross-entropy among the categories on object cells "
                                "(which part it is, apart from whether it is one)")


@dataclass
class DetectTrainConfig(ScheduleConfig):
    """The detector's ``train`` section: the shared schedule (its own defaults) and its own keys."""

    batch_size: int = default(ScheduleConfig, "batch_size", 8)
    lr: float = default(ScheduleConfig, "lr", 5e-3)
    lr_schedule: Literal["constant", "cosine"] = default(ScheduleConfig, "lr_schedule", "cosine")
    lr_final: float = default(ScheduleConfig, "lr_final", 2e-5)
    warmup_steps: int = default(ScheduleConfig, "warmup_steps", 200)
    decay_start: float = default(ScheduleConfig, "decay_start", 0.3)
    precision: Literal["auto", "fp32", "bf16"] = default(ScheduleConfig, "precision", "auto")
    checkpoint_every: int = default(ScheduleConfig, "checkpoint_every", 250)
    steps: int = _f(3000, lo=1, help="optimizer steps (with minutes = 0)")
    weight_decay: float = _f(1e-4, lo=0.0, help="AdamW weight decay")
    init: str = _f("scratch", help="start weights: scratch (model.encoder's, the rest random) or a PATH of a "
                   "detector run folder or its checkpoint.pt (every weight; same categories and model keys) to go "
                   "on training from")


@dataclass
class DetectValConfig(ValSchedule):
    """Held-out validation: COCO bbox AP / AP50 at step 0, every ``every`` steps and at the end."""

    every: int = default(ValSchedule, "every", 500)
    holdout: float = default(ValSchedule, "holdout", 0.05)
    images: int = _f(100, lo=1, help="at most this many validation images")


@dataclass
class DetectRunConfig:
    """A whole detector training config."""

    task: Literal["detect"] = _f("detect", help="marks a detector config for `cslpose train`")
    out: str = _f("runs/detector", help="run folder")
    data: DetectDataConfig = field(default_factory=DetectDataConfig)
    model: DetectModelConfig = field(default_factory=DetectModelConfig)
    augment: DetectAugmentConfig = field(default_factory=DetectAugmentConfig)
    loss: DetectLossConfig = field(default_factory=DetectLossConfig)
    train: DetectTrainConfig = field(default_factory=DetectTrainConfig)
    val: DetectValConfig = field(default_factory=DetectValConfig)

    def check(self, path: str | None = None) -> "DetectRunConfig":
        if not self.data.dataset:
            raise ConfigError("data.dataset is required (the BOP dataset root)", path=path)
        for key in ("scale", "contrast", "gamma"):
            lo, hi = getattr(self.augment, key)
            if lo > hi:
                raise ConfigError(f"augment.{key} must be [lo, hi] with lo <= hi", path=path)
        self.train.check(path)
        return self


def is_detect_config(data: dict) -> bool:
    """Whether a loaded YAML mapping is a detector config (``task: detect``)."""
    return isinstance(data, dict) and data.get("task") == "detect"


def load_detect_config(path: str | Path, overrides: list[str] = ()) -> DetectRunConfig:
    """Load and check a detector config: YAML + ``section.key=value`` overrides; paths made absolute."""
    where = str(path)
    data = apply_overrides(load_yaml(path), list(overrides), path=where)
    cfg = from_dict(DetectRunConfig, data, path=where)
    if cfg.data.dataset:
        cfg.data.dataset = str(Path(cfg.data.dataset).expanduser().absolute())
    cfg.out = str(Path(cfg.out).expanduser().absolute())
    if cfg.train.init != "scratch":
        cfg.train.init = str(Path(cfg.train.init).expanduser().absolute())
    return cfg.check(where)


def detect_config_from_dict(data: dict, *, path: str | None = None) -> DetectRunConfig:
    """Rebuild a config a run saved (paths kept as written)."""
    return from_dict(DetectRunConfig, data, path=path).check(path)
