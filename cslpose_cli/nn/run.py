"""The run folder of ``cslpose train`` and loading a trained run for inference.

Layout (``OUT`` is the config's ``out`` or ``--out``)::

    OUT/config.yaml            the resolved config (every key, absolute paths)
    OUT/run.json               {"schema": "cslpose.run/1", "method", "share_objects", "input_size",
                                "output_size", "networks": [{"name", "objects", "symmetries",
                                "coord_scale_mm"}]}
    OUT/NAME/checkpoint.pt     latest checkpoint of network NAME (obj_000001, ... or "shared")
    OUT/NAME/metrics.jsonl     one JSON object per logged step

Checkpoint (``torch.save`` of a dict of plain types and tensors, written atomically, loadable
with ``weights_only=True``): see :data:`CHECKPOINT_SCHEMA` and ``docs/formats.md``.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

from ..config import TrainRunConfig, train_config_from_dict
from ..errors import FormatError
from ..geometry.symmetry import SymmetrySpec
from ..training.checkpoint import read_checkpoint as _read_checkpoint
from ..training.run_folder import read_run_info
from .model import CslNet, build_model

CHECKPOINT_SCHEMA = "cslpose.checkpoint/1"
RUN_SCHEMA = "cslpose.run/1"


def network_name(obj_ids: list[int], shared: bool) -> str:
    return "shared" if shared else f"obj_{obj_ids[0]:06d}"


def checkpoint_path(out: str | Path, name: str) -> Path:
    return Path(out) / name / "checkpoint.pt"


def spec_to_dict(spec: SymmetrySpec) -> dict:
    return spec.as_dict()


def spec_from_dict(d: dict) -> SymmetrySpec:
    return SymmetrySpec(int(d["order"]), np.asarray(d["axis"], dtype=np.float64), np.asarray(d["point"], dtype=np.float64))


#: The pose checkpoint's own keys (beside the training engine's, ``training.checkpoint.ENGINE_KEYS``).
CHECKPOINT_KEYS = ("method", "obj_ids", "symmetries", "coord_scale_mm")


def read_checkpoint(path: str | Path, map_location: str | torch.device = "cpu") -> dict:
    """Read and check a pose checkpoint (schema string and keys). FormatError on a bad file."""
    return _read_checkpoint(path, CHECKPOINT_SCHEMA, CHECKPOINT_KEYS, map_location)


@dataclass
class LoadedNetwork:
    """One trained network of a run.

    model: CslNet in eval mode; obj_ids: the objects it serves (obj_index = position in this list);
    symmetries: obj_id -> SymmetrySpec used for its targets; coord_scale_mm: obj_id -> mm per unit;
    step / total_steps / finished: how far training got.
    """

    name: str
    model: CslNet
    obj_ids: list[int]
    symmetries: dict[int, SymmetrySpec]
    coord_scale_mm: dict[int, float]
    step: int
    total_steps: int
    finished: bool


@dataclass
class LoadedRun:
    """A trained run: its config, method, crop size and networks (see :func:`load_run`)."""

    config: TrainRunConfig
    method: str
    input_size: int
    output_size: int
    networks: list[LoadedNetwork] = field(default_factory=list)

    def network_for(self, obj_id: int) -> tuple[LoadedNetwork, int]:
        """The network serving ``obj_id`` and the object's index in it (pass it as ``obj_index``)."""
        for net in self.networks:
            if obj_id in net.obj_ids:
                return net, net.obj_ids.index(obj_id)
        raise FormatError(f"object {obj_id} was not trained in this run (objects: {self.obj_ids})")

    @property
    def obj_ids(self) -> list[int]:
        return sorted(o for n in self.networks for o in n.obj_ids)


def load_network(path: str | Path, device: str | torch.device = "cpu") -> LoadedNetwork:
    """Build the network of one checkpoint with its weights (eval mode, on ``device``)."""
    ckpt = read_checkpoint(path)
    cfg = train_config_from_dict(ckpt["config"], path=str(path))
    obj_ids = [int(o) for o in ckpt["obj_ids"]]
    model = build_model(cfg.model, ckpt["method"], len(obj_ids), [float(s) for s in ckpt["coord_scale_mm"]])
    model.load_state_dict(ckpt["model"])
    model.to(device).eval()
    syms = {int(o): spec_from_dict(d) for o, d in ckpt["symmetries"].items()}
    scales = dict(zip(obj_ids, (float(s) for s in ckpt["coord_scale_mm"])))
    return LoadedNetwork(Path(path).parent.name, model, obj_ids, syms, scales, int(ckpt["step"]),
                         int(ckpt.get("total_steps", ckpt["step"])), bool(ckpt["finished"]))


def load_run(run_dir: str | Path, device: str | torch.device = "cpu", *, require_finished: bool = False) -> LoadedRun:
    """Load a trained run for inference.

    run_dir: a ``cslpose train`` output folder (with run.json and NAME/checkpoint.pt). Networks
    without a checkpoint yet are skipped; with ``require_finished`` an unfinished one is an error.
    Use :meth:`LoadedRun.network_for` to get an object's network, then
    ``net.model(image (B, 1, S, S), obj_index (B,))`` -> heads at S / 2 (see ``nn/model.py``);
    the input crop is made with ``crops.crop_image`` + ``to_gray`` + ``normalise`` around the
    detection box (``box_center_side``, scale 1, no jitter).
    """
    run_dir = Path(run_dir)
    info = read_run_info(run_dir, RUN_SCHEMA, "training run")
    from ..config import load_yaml

    cfg = train_config_from_dict(load_yaml(run_dir / "config.yaml"), path=str(run_dir / "config.yaml"))
    run = LoadedRun(cfg, info["method"], int(info["input_size"]), int(info["output_size"]))
    for net in info["networks"]:
        p = checkpoint_path(run_dir, net["name"])
        if not p.is_file():
            if require_finished:
                raise FormatError("network not trained yet (no checkpoint)", path=p)
            continue
        loaded = load_network(p, device)
        if require_finished and not loaded.finished:
            raise FormatError(f"training stopped at step {loaded.step} of {loaded.total_steps} "
                              "(rerun cslpose train --resume)", path=p)
        run.networks.append(loaded)
    if not run.networks:
        raise FormatError("no trained network in this run yet", path=run_dir)
    return run
