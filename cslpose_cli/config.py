"""Strict dataclass configs loaded from YAML (imports only errors and fileio from the package).

A training config (``configs/*.yaml``) has the sections of :class:`TrainRunConfig`. Loading is
strict: an unknown key is an error that names the key and suggests the closest known one, a value
of the wrong type or out of range is an error naming the key and the allowed values. Keys left out
take the defaults below; :func:`to_dict` gives the resolved config that every run saves beside
its outputs.

Paths in a config are taken relative to the current directory; the resolved config holds them
absolute.
"""

from __future__ import annotations

import dataclasses
import difflib
import types
import typing
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal, Optional, Union

import yaml

from .errors import ConfigError
from .fileio import write_text_atomic


def _f(default: Any = dataclasses.MISSING, *, lo: float | None = None, hi: float | None = None,
       lo_open: bool = False, length: int | None = None, help: str = "", factory: Any = None) -> Any:
    """A dataclass field with validation metadata: numeric range [lo, hi] (lo excluded when
    ``lo_open``), exact list length, and a one-line help text."""
    meta = {"lo": lo, "hi": hi, "lo_open": lo_open, "length": length, "help": help}
    if factory is not None:
        return field(default_factory=factory, metadata=meta)
    return field(default=default, metadata=meta)


@dataclass
class DataConfig:
    """Where the training instances come from (a BOP split + the encoded NPZ maps)."""

    dataset: str = _f("", help="BOP dataset root (holds SPLIT/)")
    split: str = _f("train_synth", help="split folder under the dataset")
    objects: Optional[list[int]] = _f(None, help="object ids to train; null = every object in the split")
    models_info: str = _f("", help="models_info.json for the symmetries; empty = from the encoded maps' headers")
    image: Literal["auto", "rgb", "gray"] = _f("auto", help="image folder; auto = rgb/ if present else gray/")
    min_visib_fract: float = _f(0.1, lo=0.0, hi=1.0, help="instances with visib_fract above this are used")
    negatives: float = _f(0.0, lo=0.0, hi=0.9, help="per-object networks: this fraction of the training crops are centred on "
                          "other objects' instances, with an empty segmentation target (the network learns to leave a "
                          "part that is not its own unsegmented); 0 = none")
    crops_per_instance: int = _f(1, lo=1, help="crops per instance per epoch (paper: 10)")
    crop_variants: int = _f(0, lo=0, help="fixed crops per instance, used in turn (0 = a fresh crop every time)")
    cache: bool = _f(False, help="cut the crop variants once into a memory-mapped cache on disk (needs crop_variants > 0)")
    cache_dir: str = _f("", help="where caches live; empty = DATASET/cslpose-cache")
    workers: int = _f(1, lo=0, help="DataLoader worker processes (0 = load in the training process)")
    prefetch: int = _f(4, lo=1, help="batches each worker prepares ahead")


@dataclass
class CropConfig:
    """Training crops around an instance's box (the test crop is the detection box, scale 1, no jitter)."""

    input_size: int = _f(112, lo=16, help="input side in pixels (multiple of 16); outputs are half of it")
    box: Literal["obj", "visib"] = _f("obj", help="centre crops on the amodal box (obj, as the authors) or the visible one")
    scale_mean: float = _f(1.0, lo=0.1, help="crop side = s * max(w, h), s ~ max(N(mean, std), min)")
    scale_std: float = _f(0.2, lo=0.0)
    scale_min: float = _f(0.6, lo=0.1)
    shift_std: float = _f(0.1, lo=0.0, help="centre jitter per axis, N(0, shift_std * side)")


@dataclass
class AugmentConfig:
    """Photometric augmentation, drawn afresh for every crop (on the 0..255 scale)."""

    enabled: bool = _f(True)
    contrast: list[float] = _f(factory=lambda: [0.75, 1.25], length=2, lo=0.0, help="contrast factor U(lo, hi)")
    per_channel_prob: float = _f(0.5, lo=0.0, hi=1.0, help="probability of one contrast factor per colour channel")
    noise_std: float = _f(10.24, lo=0.0, help="Gaussian noise sigma")
    brightness: float = _f(25.6, lo=0.0, help="brightness offset U(-b, b)")


@dataclass
class ModelConfig:
    """The DenseNet-like encoder/decoder. Encoder levels at 1/2, 1/4, 1/8, 1/16 of the input;
    decoder levels at 1/8, 1/4, 1/2 (the output)."""

    widths: list[int] = _f(factory=lambda: [48, 96, 160, 256], length=4, lo=1, help="channels of the strided conv per encoder level")
    dense_layers: list[int] = _f(factory=lambda: [2, 3, 4, 4], length=4, lo=0, help="dense layers per encoder level")
    growth: list[int] = _f(factory=lambda: [16, 24, 32, 48], length=4, lo=1, help="growth rate per encoder level")
    decoder_widths: list[int] = _f(factory=lambda: [160, 96, 48], length=3, lo=1, help="channels after each upsampling")
    decoder_layers: list[int] = _f(factory=lambda: [2, 2, 2], length=3, lo=0, help="dense layers per decoder level")
    decoder_growth: list[int] = _f(factory=lambda: [32, 24, 16], length=3, lo=1)
    decoders: Literal["separate", "shared"] = _f("separate", help="one decoder per head (paper) or one trunk for all")
    coord_scale_mm: float = _f(0.0, lo=0.0, help="mm per unit of the coordinate outputs; 0 = from the data")
    norm: Literal["none", "batch", "group"] = _f("none", help="normalisation after every convolution")
    activation: Literal["selu", "relu"] = _f("selu", help="selu (LeCun init, as the authors) or relu (He init)")
    output_init: float = _f(1.0, lo=0.0, help="scale of the seg/coordinate output layers' initial weights")
    coords: bool = _f(False, help="give the network each pixel's crop position (CoordConv) at its input and outputs")
    context: Literal["none", "add", "film"] = _f(
        "none", help="global context from the pooled deepest features: added at the bottleneck, or as a "
        "per-channel gain and offset (FiLM) of the decoder output")
    shared_outputs: bool = _f(False, help="a network shared by several objects: one 1 x 1 output layer for all of "
                              "them (their coordinates still in units of each one's size) instead of a slice each; "
                              "for pretraining on many parts, each seen rarely")


@dataclass
class LossConfig:
    coord: Literal["l2", "l1"] = _f("l2", help="star/dash/xyz error per pixel: squared or absolute (sum over xyz)")
    seg_weight: float = _f(1.0, lo=0.0)
    coord_weight: float = _f(1.0, lo=0.0, help="weight of star + dash (csl) or xyz (baselines)")
    nll_weight: float = _f(0.1, lo=0.0, help="weight of the reprojection NLL (phase 2)")
    depth_weight: float = _f(0.1, lo=0.0, help="weight of the depth NLL (phase 2; 0 = no depth head training)")
    nll_cap: float = _f(20.0, lo=0.0, lo_open=True, help="per-pixel cap of each NLL (nats)")
    info_eps: float = _f(1e-4, lo=0.0, lo_open=True, help="added to the information (Omega + eps I)")


# ------------------------------------------------------------------------------------------------
# Keys every training task shares (the pose networks here, the detector in detect/config.py): the
# training engine (cslpose_cli.training) reads these.


@dataclass
class ScheduleConfig:
    """The optimisation schedule and where it runs (the ``train`` keys of every task)."""

    batch_size: int = _f(16, lo=1, help="images per step and process")
    lr: float = _f(1e-4, lo=0.0, lo_open=True)
    lr_schedule: Literal["constant", "cosine"] = _f(
        "constant", help="constant lr, or cosine decay from lr to lr_final (from decay_start on)")
    lr_final: float = _f(0.0, lo=0.0, help="the last step's lr of the cosine schedule")
    warmup_steps: int = _f(0, lo=0, help="steps of linear lr warm-up from lr / warmup_steps to lr")
    decay_start: float = _f(0.0, lo=0.0, hi=1.0, help="fraction of the steps after which the cosine decay starts")
    minutes: float = _f(0.0, lo=0.0, help="train for this many minutes (the step count is fixed from the speed "
                        "of the first steps, planned again until the lr decay begins, and kept on --resume); "
                        "0 = the steps the config gives")
    precision: Literal["auto", "fp32", "bf16"] = _f(
        "fp32", help="bf16 autocast of the forward (the pose networks' coordinate and seg outputs stay fp32); "
        "auto = bf16 where the CPU or GPU has it natively")
    seed: int = _f(0, lo=0)
    device: str = _f("auto", help="auto (CUDA when present), cpu, cuda, cuda:N")
    threads: int = _f(0, lo=0, help="torch CPU threads per process (0 = torch's default; under torchrun the "
                      "cores are shared by the processes)")
    log_every: int = _f(10, lo=1, help="steps between metrics.jsonl lines")
    checkpoint_every: int = _f(500, lo=1, help="steps between checkpoints (also one at the end)")
    deterministic: bool = _f(True, help="deterministic kernels (cuDNN) for reproducible runs")
    compile: Union[bool, Literal["auto"]] = _f(
        "auto", help="compile the training step with torch.compile: true, false, or auto (on CUDA only: on a 2-core "
        "CPU it measured -8 % to +17 % a step after 15-50 s of compiling); falls back to eager with a warning where "
        "it cannot compile")

    def check(self, path: str | None = None) -> None:
        """The rules of the shared keys across fields; raises ConfigError."""
        dev = self.device
        if not (dev in ("auto", "cpu", "cuda") or (dev.startswith("cuda:") and dev[5:].isdigit())):
            raise ConfigError(f"train.device must be auto, cpu, cuda or cuda:N, got {dev!r}", path=path)


@dataclass
class ValSchedule:
    """When and on what a held-out validation runs (the ``val`` keys of every task): at step 0,
    every ``every`` steps and at the end."""

    every: int = _f(0, lo=0, help="steps between validations; 0 = no validation")
    split: str = _f("", help="split to validate on (prepared like data.split); empty = held-out images of data.split")
    holdout: float = _f(0.1, lo=0.0, hi=0.9, help="with split empty: this fraction of each scene's images (the "
                        "last ones) is held out of training")


def default(cls: type, name: str, value: Any) -> Any:
    """The field ``name`` of the config class ``cls`` with another default (same range and help), for
    a subclass: ``lr: float = default(ScheduleConfig, "lr", 5e-3)``."""
    return field(default=value, metadata=cls.__dataclass_fields__[name].metadata)


@dataclass
class TrainConfig(ScheduleConfig):
    """The pose networks' ``train`` section: the shared schedule and what the networks learn."""

    method: Literal["csl", "plain", "pmos", "imos"] = _f("csl", help="csl or an object-coordinate baseline")
    share_objects: Union[bool, Literal["auto"]] = _f(
        False, help="one network for all objects (true), one per object (false, as the paper), or auto: the mode "
        "that measured better for the number of objects and --minutes (docs/train.md)")
    parallel_networks: Union[int, Literal["auto"]] = _f(
        1, lo=1, help="one network per object: train this many at once, each in a process of its own with its share "
        "of the CPU threads (auto: one per thread on a CPU, one process, no torchrun; see docs/train.md); 1 = one "
        "after another")
    init: str = _f("scratch", help="start weights: scratch (random), trunk (the pretrained trunk that ships with "
                   "cslpose) or a PATH (a trunk folder, a run folder or checkpoint.pt); the output layers start fresh")
    amsgrad: bool = _f(True)
    unit: Literal["steps", "epochs"] = _f("epochs", help="unit of pretrain and finetune")
    pretrain: float = _f(2.0, lo=0.0, help="phase 1: segmentation + coordinates")
    finetune: float = _f(10.0, lo=0.0, help="phase 2: + uncertainty NLLs")
    continuous_samples: int = _f(36, lo=2, help="angles sampling a continuous symmetry for pmos/imos")


@dataclass
class ValConfig(ValSchedule):
    """The pose networks' held-out validation (coordinate error against the best constant output,
    segmentation IoU, optionally AR from GT boxes)."""

    instances: int = _f(300, lo=1, help="at most this many validation instances (a fixed, seeded subset)")
    jitter: float = _f(0.05, lo=0.0, help="GT visible boxes jittered as `gt-detections --jitter`")
    pose: bool = _f(True, help="also estimate poses and score AR_MSSD and AR_MSPD (needs DATASET/models_eval or models)")


@dataclass
class TrainRunConfig:
    """A whole ``cslpose train`` config."""

    out: str = _f("runs/default", help="run folder")
    data: DataConfig = field(default_factory=DataConfig)
    crop: CropConfig = field(default_factory=CropConfig)
    augment: AugmentConfig = field(default_factory=AugmentConfig)
    model: ModelConfig = field(default_factory=ModelConfig)
    loss: LossConfig = field(default_factory=LossConfig)
    train: TrainConfig = field(default_factory=TrainConfig)
    val: ValConfig = field(default_factory=ValConfig)

    def check(self, path: str | None = None) -> "TrainRunConfig":
        """Cross-field rules; raises ConfigError."""
        if self.crop.input_size % 16:
            raise ConfigError(f"crop.input_size must be a multiple of 16, got {self.crop.input_size}", path=path)
        if self.augment.contrast[0] > self.augment.contrast[1]:
            raise ConfigError("augment.contrast must be [lo, hi] with lo <= hi", path=path)
        if self.train.pretrain + self.train.finetune <= 0:
            raise ConfigError("train.pretrain + train.finetune must be > 0", path=path)
        if self.train.unit == "steps" and (self.train.pretrain % 1 or self.train.finetune % 1):
            raise ConfigError("train.pretrain and train.finetune must be whole numbers of steps", path=path)
        self.train.check(path)
        if not self.data.dataset:
            raise ConfigError("data.dataset is required (the BOP dataset root)", path=path)
        if self.data.cache and self.data.crop_variants == 0:
            raise ConfigError("data.cache needs data.crop_variants > 0 (the cache holds that many crops per instance)",
                              path=path)
        if self.data.negatives > 0 and self.train.share_objects is True:
            raise ConfigError("data.negatives is for one network per object (with train.share_objects every "
                              "object's crops are already another slice's positives)", path=path)
        return self


# ------------------------------------------------------------------------------------------------
# Generic strict loading


def _type_name(tp: Any) -> str:
    origin = typing.get_origin(tp)
    if origin is Literal:
        return " | ".join(repr(a) for a in typing.get_args(tp))
    if origin in (Union, types.UnionType):
        return " or ".join(_type_name(a) for a in typing.get_args(tp))
    if origin is list:
        return f"list of {_type_name(typing.get_args(tp)[0])}"
    return "null" if tp is type(None) else getattr(tp, "__name__", str(tp))


def _coerce(value: Any, tp: Any, key: str, path: str | None, meta: dict) -> Any:
    """Check ``value`` against the annotation ``tp`` and the range metadata; return it converted."""
    origin = typing.get_origin(tp)
    bad = ConfigError(f"{key} must be {_type_name(tp)}, got {value!r}", path=path)
    if origin in (Union, types.UnionType):
        args = typing.get_args(tp)
        if value is None and type(None) in args:
            return None
        errors = []
        for a in args:
            if a is type(None):
                continue
            try:
                return _coerce(value, a, key, path, meta)
            except ConfigError as err:
                errors.append(err)
        inner = [a for a in args if a is not type(None)]
        # A value of the right kind with a bad part (e.g. one list entry) gets the specific message.
        if len(inner) == 1 and isinstance(value, typing.get_origin(inner[0]) or inner[0]):
            raise errors[0]
        raise bad
    if origin is Literal:
        if value not in typing.get_args(tp):
            raise ConfigError(f"{key} must be one of {', '.join(map(repr, typing.get_args(tp)))}, got {value!r}",
                              path=path)
        return value
    if origin is list:
        if not isinstance(value, list):
            raise bad
        if meta.get("length") is not None and len(value) != meta["length"]:
            raise ConfigError(f"{key} must have {meta['length']} entries, got {len(value)}", path=path)
        (item,) = typing.get_args(tp)
        return [_coerce(v, item, f"{key}[{i}]", path, meta) for i, v in enumerate(value)]
    if tp is bool:
        if not isinstance(value, bool):
            raise bad
        return value
    if tp in (int, float):
        if tp is float and isinstance(value, str):
            # YAML 1.1 reads 1e-5 (no dot) as a string; take it as the number it spells.
            try:
                value = float(value)
            except ValueError:
                raise bad from None
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise bad
        if tp is int and (isinstance(value, float) and not value.is_integer()):
            raise bad
        value = tp(value)
        lo, hi = meta.get("lo"), meta.get("hi")
        if lo is not None and (value < lo or (meta.get("lo_open") and value <= lo)):
            raise ConfigError(f"{key} must be {'>' if meta.get('lo_open') else '>='} {lo}, got {value}", path=path)
        if hi is not None and value > hi:
            raise ConfigError(f"{key} must be <= {hi}, got {value}", path=path)
        return value
    if tp is str:
        if not isinstance(value, str):
            raise bad
        return value
    raise ConfigError(f"{key}: unsupported config type {tp}", path=path)  # a programming error


def from_dict(cls: type, data: Any, *, path: str | None = None, prefix: str = "") -> Any:
    """Build the dataclass ``cls`` from a (nested) dict, strictly. Raises ConfigError."""
    where = prefix.rstrip(".") or "the config"
    if data is None:
        data = {}
    if not isinstance(data, dict):
        raise ConfigError(f"{where} must be a mapping of keys to values, got {type(data).__name__}", path=path)
    hints = typing.get_type_hints(cls)
    fields = {f.name: f for f in dataclasses.fields(cls)}
    for key in data:
        if key not in fields:
            close = difflib.get_close_matches(str(key), list(fields), n=1, cutoff=0.5)
            hint = f" (did you mean '{prefix}{close[0]}'?)" if close else f" (known: {', '.join(fields)})"
            raise ConfigError(f"unknown key '{prefix}{key}'{hint}", path=path)
    kwargs = {}
    for name, f in fields.items():
        if name not in data:
            continue
        tp = hints[name]
        if dataclasses.is_dataclass(tp):
            kwargs[name] = from_dict(tp, data[name], path=path, prefix=f"{prefix}{name}.")
        else:
            kwargs[name] = _coerce(data[name], tp, f"{prefix}{name}", path, dict(f.metadata))
    return cls(**kwargs)


def to_dict(cfg: Any) -> dict:
    """The resolved config as plain YAML-able data."""
    return dataclasses.asdict(cfg)


def apply_overrides(data: dict, overrides: list[str], *, path: str | None = None) -> dict:
    """Apply ``section.key=value`` overrides (value parsed as YAML) to a nested dict (copied)."""
    import copy

    out = copy.deepcopy(data) if data else {}
    for item in overrides:
        if "=" not in item:
            raise ConfigError(f"override {item!r} must be KEY=VALUE, e.g. train.batch_size=8", path=path)
        key, text = item.split("=", 1)
        try:
            value = yaml.safe_load(text)
        except yaml.YAMLError:
            raise ConfigError(f"override {key}: cannot parse value {text!r}", path=path) from None
        node = out
        parts = key.strip().split(".")
        for p in parts[:-1]:
            if not isinstance(node.get(p, {}), dict):
                raise ConfigError(f"override {key}: {p} is not a section", path=path)
            node = node.setdefault(p, {})
        node[parts[-1]] = value
    return out


class _UniqueKeyLoader(yaml.SafeLoader):
    """yaml's safe loader, refusing a key given twice in one mapping (yaml keeps the last silently)."""

    def construct_mapping(self, node, deep=False):
        seen: dict = {}
        for key_node, _ in node.value:
            key = self.construct_object(key_node, deep=True)
            line = key_node.start_mark.line + 1
            if key in seen:
                raise ConfigError(f"key {key!r} is given twice, at lines {seen[key]} and {line}",
                                  path=getattr(self, "source_path", None))
            seen[key] = line
        return super().construct_mapping(node, deep=deep)


def load_yaml(path: str | Path) -> dict:
    """Read a YAML config: a non-empty mapping, without duplicate keys; ConfigError otherwise
    (naming the file, and the line where yaml knows it)."""
    path = Path(path)
    if not path.is_file():
        raise ConfigError("config file not found", path=path)
    try:
        text = path.read_text(encoding="utf-8-sig")
    except (OSError, UnicodeDecodeError) as err:
        raise ConfigError(f"cannot read ({getattr(err, 'strerror', None) or err})", path=path) from None
    loader = _UniqueKeyLoader(text)
    loader.source_path = str(path)
    try:
        data = loader.get_single_data()
    except yaml.YAMLError as err:
        mark = getattr(err, "problem_mark", None)
        where = f" at line {mark.line + 1}" if mark is not None else ""
        raise ConfigError(f"not valid YAML{where}: {getattr(err, 'problem', err)}", path=path) from None
    finally:
        loader.dispose()
    if data is None:
        raise ConfigError("the config is empty; start from one of configs/*.yaml (e.g. configs/cpu.yaml)", path=path)
    if not isinstance(data, dict):
        raise ConfigError(f"a config is a mapping of sections (data:, train:, ...), this file holds a "
                          f"{type(data).__name__}", path=path)
    return data


def load_train_config(path: str | Path | None, overrides: list[str] = (), *, resolve_paths: bool = True) -> TrainRunConfig:
    """Load and check a training config: YAML file (or None for the defaults) + overrides.

    Relative ``out`` and ``data.dataset`` are made absolute against the current directory.
    """
    where = None if path is None else str(path)
    data = load_yaml(path) if path is not None else {}
    data = apply_overrides(data, list(overrides), path=where)
    cfg = from_dict(TrainRunConfig, data, path=where)
    if resolve_paths:
        if cfg.data.dataset:
            cfg.data.dataset = str(Path(cfg.data.dataset).expanduser().absolute())
        if cfg.data.models_info:
            cfg.data.models_info = str(Path(cfg.data.models_info).expanduser().absolute())
        if cfg.data.cache_dir:
            cfg.data.cache_dir = str(Path(cfg.data.cache_dir).expanduser().absolute())
        cfg.out = str(Path(cfg.out).expanduser().absolute())
    return cfg.check(where)


def train_config_from_dict(data: dict, *, path: str | None = None) -> TrainRunConfig:
    """Rebuild a config saved by :func:`save_config` (paths kept as written)."""
    return from_dict(TrainRunConfig, data, path=path).check(path)


def save_config(cfg: Any, path: str | Path) -> None:
    """Write the resolved config as YAML (atomically)."""
    write_text_atomic(path, yaml.safe_dump(to_dict(cfg), sort_keys=False))
