"""Checkpoints: written atomically, read with their schema checked, and the RNG states they carry.

A checkpoint is ``torch.save`` of a dict of plain types and tensors, loadable with
``weights_only=True``. The engine writes ``step, total_steps, pretrain_steps, finished, config,
model, optimizer, rng, world_size, parameters, torch_version, name`` and the task's own keys
(``schema`` and what the network serves); see docs/formats.md.
"""

from __future__ import annotations

import random
from pathlib import Path

import numpy as np
import torch

from ..errors import FormatError
from ..fileio import atomic_path

#: The keys every checkpoint of the engine holds.
ENGINE_KEYS = ("model", "optimizer", "step", "config", "rng", "finished")


def save_checkpoint(path: str | Path, ckpt: dict) -> None:
    """Write a checkpoint dict atomically (a killed write leaves the previous one intact)."""
    with atomic_path(path) as tmp:
        torch.save(ckpt, tmp)


def load_torch_file(path: str | Path, map_location: str | torch.device = "cpu") -> dict:
    """``torch.load`` of a checkpoint (tensors and plain data only); FormatError saying what is wrong
    with a missing, empty, cut-off or corrupt file."""
    path = Path(path)
    if not path.is_file():
        raise FormatError("checkpoint not found", path=path)
    if path.stat().st_size == 0:
        raise FormatError("the checkpoint is empty (0 bytes): a copy or a save that did not finish; copy it "
                          "again, or train again", path=path)
    try:
        return torch.load(path, map_location=map_location, weights_only=True)
    except Exception as err:  # truncated/corrupt zip, pickle errors
        detail = f"{type(err).__name__}: {err}" if str(err) else type(err).__name__
        raise FormatError(f"cannot read the checkpoint, the file is cut off or corrupt ({detail}); copy it "
                          "again, or train again", path=path) from None


def read_checkpoint(path: str | Path, schema: str, keys: tuple[str, ...] = (),
                    map_location: str | torch.device = "cpu") -> dict:
    """A checkpoint of ``schema`` with the engine's keys and the task's ``keys``; FormatError on a
    bad file, another schema or missing keys."""
    ckpt = load_torch_file(path, map_location)
    if not isinstance(ckpt, dict) or ckpt.get("schema") != schema:
        got = ckpt.get("schema") if isinstance(ckpt, dict) else type(ckpt).__name__
        raise FormatError(f"schema is {got!r}, expected {schema!r}", path=path)
    missing = [k for k in (*ENGINE_KEYS, *keys) if k not in ckpt]
    if missing:
        raise FormatError(f"checkpoint lacks {missing}", path=path)
    return ckpt


def rng_state() -> dict:
    """The torch, Python, numpy (and CUDA) RNG states as plain data."""
    np_state = np.random.get_state()
    state = {"torch": torch.get_rng_state(), "python": list(random.getstate()[1]),
             "python_version": random.getstate()[0], "python_gauss": random.getstate()[2],
             "numpy": [np_state[0], np_state[1].tolist(), int(np_state[2]), int(np_state[3]), float(np_state[4])]}
    if torch.cuda.is_available():
        state["cuda"] = torch.cuda.get_rng_state_all()
    return state


def set_rng_state(state: dict) -> None:
    """Restore what :func:`rng_state` saved."""
    torch.set_rng_state(state["torch"])
    random.setstate((state["python_version"], tuple(state["python"]), state["python_gauss"]))
    n = state["numpy"]
    np.random.set_state((n[0], np.asarray(n[1], dtype=np.uint32), n[2], n[3], n[4]))
    if "cuda" in state and torch.cuda.is_available():
        torch.cuda.set_rng_state_all(state["cuda"])
