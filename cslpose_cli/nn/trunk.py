"""A pretrained trunk: the encoder, decoder(s) and global context of a pose network, learned once on
random parts (``cslpose models random``) and used as the start of users' training (``train.init``).

The object-specific parts (the 1 x 1 output layers and the coordinate scales) are not in it: they
start fresh for the user's objects. A trunk fits a config whose model keys :data:`ARCH_KEYS` are
the trunk's (the input crop size may differ: the convolutions do not depend on it).

Folder (the shipped one is ``cslpose_cli/data/trunk/``)::

    TRUNK/trunk.pt     torch.save of {"schema": "cslpose.trunk/1", "model": {ARCH_KEYS}, "state": {name: tensor}}
    TRUNK/trunk.json   {"schema", "model", "input_size", "parameters", "fingerprint": SHA-256 of trunk.pt,
                        "source": how it was trained (config, data, steps, CPU hours)}
    TRUNK/pretrain.yaml  the pretraining run's config

``train.init`` is ``scratch`` (random weights), ``trunk`` (the shipped trunk) or a PATH: a trunk
folder, or a ``cslpose train`` run folder or checkpoint.pt whose network's trunk is taken (for a run
with one network per object, the first one's).
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import asdict, dataclass
from pathlib import Path

import torch

from ..config import ModelConfig
from ..errors import ConfigError, FormatError
from ..fileio import atomic_path, write_text_atomic

TRUNK_SCHEMA = "cslpose.trunk/1"
#: The model keys that decide the trunk's tensor shapes and meaning.
ARCH_KEYS = ("widths", "dense_layers", "growth", "decoder_widths", "decoder_layers", "decoder_growth", "decoders",
             "norm", "activation", "coords", "context")
#: State-dict prefixes of the trunk (everything but ``outputs.*`` and ``coord_scale_mm``).
TRUNK_PREFIXES = ("encoder.", "decoders.", "context.")


def builtin_trunk_dir() -> Path:
    return Path(__file__).resolve().parents[1] / "data" / "trunk"


def architecture(cfg: ModelConfig) -> dict:
    d = asdict(cfg)
    return {k: d[k] for k in ARCH_KEYS}


def fingerprint(path: Path) -> str:
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()


def save_trunk(out_dir: str | Path, state: dict[str, torch.Tensor], model_cfg: ModelConfig, input_size: int,
               source: dict) -> Path:
    """Write a trunk folder (trunk.pt, then trunk.json with its fingerprint). Returns the folder."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    pt = out / "trunk.pt"
    with atomic_path(pt) as tmp:
        torch.save({"schema": TRUNK_SCHEMA, "model": architecture(model_cfg), "state": state}, tmp)
    meta = {"schema": TRUNK_SCHEMA, "model": architecture(model_cfg), "input_size": int(input_size),
            "parameters": int(sum(v.numel() for k, v in state.items()
                                  if "running_" not in k and not k.endswith("num_batches_tracked"))),
            "fingerprint": fingerprint(pt), "source": source}
    write_text_atomic(out / "trunk.json", json.dumps(meta, indent=1) + "\n")
    return out


def _from_checkpoint(path: Path):
    """(config, checkpoint, trunk state) of a training checkpoint."""
    from ..config import train_config_from_dict
    from .run import read_checkpoint

    ckpt = read_checkpoint(path)
    cfg = train_config_from_dict(ckpt["config"], path=str(path))
    state = {k: v for k, v in ckpt["model"].items() if k.startswith(TRUNK_PREFIXES)}
    return cfg, ckpt, state


def _run_checkpoint(run_dir: Path) -> Path:
    """A run folder's checkpoint to take a trunk from: the shared network's, else the first."""
    ckpts = sorted(run_dir.glob("*/checkpoint.pt"), key=lambda c: (c.parent.name != "shared", c.parent.name))
    if not ckpts:
        raise FormatError("neither a trunk folder (trunk.pt) nor a training run (NAME/checkpoint.pt)", path=run_dir)
    return ckpts[0]


def trunk_from_run(run_dir: str | Path, out_dir: str | Path, note: dict | None = None, *,
                   require_finished: bool = True) -> Path:
    """Write the trunk of a training run (its shared network, e.g. a pretraining run of
    configs/pretrain-cpu.yaml) as a trunk folder, with the run's config as pretrain.yaml.
    ``note``: more facts for trunk.json's "source" (e.g. CPU hours). FormatError for an unfinished
    run when ``require_finished``."""
    run_dir = Path(run_dir)
    ckpt_path = _run_checkpoint(run_dir)
    cfg, ckpt, state = _from_checkpoint(ckpt_path)
    if require_finished and not ckpt["finished"]:
        raise FormatError(f"training has not finished (step {ckpt['step']})", path=ckpt_path)
    source = {"run": run_dir.name, "network": ckpt_path.parent.name, "step": int(ckpt["step"]),
              "finished": bool(ckpt["finished"]), "objects": len(ckpt["obj_ids"]), "method": ckpt["method"],
              "dataset": cfg.data.dataset, "split": cfg.data.split, **(note or {})}
    out = save_trunk(out_dir, state, cfg.model, cfg.crop.input_size, source)
    if (run_dir / "config.yaml").is_file():
        write_text_atomic(out / "pretrain.yaml", (run_dir / "config.yaml").read_text(encoding="utf-8"))
    return out


@dataclass
class Trunk:
    """A trunk read from disk: its architecture (:data:`ARCH_KEYS`), tensors and the file they came from."""

    arch: dict
    state: dict[str, torch.Tensor]
    file: Path

    @property
    def info(self) -> dict:
        """What run.json records about the start: {"init": file, "fingerprint": SHA-256}."""
        return {"init": str(self.file), "fingerprint": fingerprint(self.file)}

    def check_fits(self, model_cfg: ModelConfig) -> None:
        """ConfigError naming every model key whose value differs from the trunk's."""
        mine = architecture(model_cfg)
        diff = [f"model.{k}: trunk {self.arch.get(k)!r}, config {mine[k]!r}" for k in ARCH_KEYS
                if self.arch.get(k) != mine[k]]
        if diff:
            raise ConfigError("the trunk does not fit this network (" + "; ".join(diff) + "); use the trunk's "
                              "model keys, or train.init: scratch", path=str(self.file), entry="train.init")

    def apply(self, model: torch.nn.Module) -> None:
        """Copy the trunk into a CslNet of a fitting config; its output layers keep their fresh init."""
        own = {k: v for k, v in model.state_dict().items() if k.startswith(TRUNK_PREFIXES)}
        bad = sorted(set(own) ^ set(self.state)) or [k for k in own if own[k].shape != self.state[k].shape]
        if bad:
            raise FormatError(f"trunk tensors do not match the network ({bad[:3]} ...)", path=self.file)
        model.load_state_dict(self.state, strict=False)


def read_trunk(source: str | Path) -> Trunk:
    """The trunk of a trunk folder, a run folder or a checkpoint. FormatError when it is none of
    them, unreadable, or (a trunk folder) trunk.json is missing or its fingerprint does not match."""
    p = Path(source)
    if p.is_dir() and (p / "trunk.pt").is_file():
        pt = p / "trunk.pt"
        meta_path = p / "trunk.json"
        if not meta_path.is_file():
            raise FormatError("trunk.json not found (it holds the trunk's fingerprint)", path=meta_path)
        try:
            meta = json.loads(meta_path.read_text(encoding="utf-8"))
        except json.JSONDecodeError as err:
            raise FormatError(f"not valid JSON ({err})", path=meta_path) from None
        if not isinstance(meta, dict) or meta.get("fingerprint") != fingerprint(pt):
            raise FormatError("fingerprint does not match trunk.json (a damaged or replaced file)", path=pt)
        try:
            data = torch.load(pt, map_location="cpu", weights_only=True)
        except Exception as err:  # truncated zip, pickle errors
            raise FormatError(f"cannot read the trunk ({type(err).__name__}: {err})", path=pt) from None
        if not isinstance(data, dict) or data.get("schema") != TRUNK_SCHEMA:
            raise FormatError(f"not a trunk file (schema {TRUNK_SCHEMA!r} expected)", path=pt)
        return Trunk(data["model"], data["state"], pt)
    if p.is_dir():
        p = _run_checkpoint(p)
    elif not p.is_file():
        raise FormatError("not found (train.init: scratch, trunk, or a trunk folder, run folder or checkpoint.pt)",
                          path=p)
    cfg, _, state = _from_checkpoint(p)
    return Trunk(architecture(cfg.model), state, p)


def resolve_init(init: str) -> Path | None:
    """``train.init`` -> None (scratch) or the trunk source path. ConfigError for ``trunk`` when no
    trunk ships with this installation."""
    if init == "scratch":
        return None
    if init == "trunk":
        d = builtin_trunk_dir()
        if not (d / "trunk.pt").is_file():
            raise ConfigError(f"no pretrained trunk ships with this installation ({d}); use train.init: scratch",
                              entry="train.init")
        return d
    return Path(init)


__all__ = ["ARCH_KEYS", "TRUNK_SCHEMA", "Trunk", "architecture", "builtin_trunk_dir", "read_trunk", "resolve_init",
           "save_trunk", "trunk_from_run"]
