"""The trained networks of ``infer`` (a run folder through torch, or exported ONNX files through
onnxruntime) behind one ``predict`` call, and the crop of a detection they take (step 1-2 of
:mod:`cslpose_cli.infer`).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import numpy as np

from .. import bop
from ..errors import FormatError
from ..geometry.symmetry import SymmetrySpec


@dataclass
class _Net:
    """One network: the objects it serves and a forward function on numpy crops."""

    name: str
    obj_ids: list[int]
    symmetries: dict[int, SymmetrySpec]
    forward: Callable[[np.ndarray, np.ndarray], dict[str, np.ndarray]]


class NetworkPredictor:
    """Runs a trained run's networks on detection crops: torch from a run folder (``run_dir``), or
    ONNX Runtime from an ``export_onnx`` output (``onnx``, which needs no run folder)."""

    def __init__(self, run_dir: str | Path | None = None, *, onnx: str | Path | None = None, device: str | None = None,
                 threads: int = 1):
        """threads: torch CPU threads (1 by default: with small batches, 2 OpenMP threads on a busy
        2-core machine were measured 10x slower than one)."""
        if onnx is not None:
            from ..export import load_onnx

            loaded = load_onnx(onnx)
            self.method, self.input_size, self.output_size = (loaded[0].method, loaded[0].input_size,
                                                              loaded[0].output_size)
            self.nets = [_Net(n.name, n.obj_ids, n.symmetries, n) for n in loaded]
            return
        if run_dir is None:
            raise FormatError("give a trained run (--model RUN_DIR) or an exported network (--onnx FILE)")
        import torch

        from ..nn.run import load_run

        device = device or ("cuda" if torch.cuda.is_available() else "cpu")
        if threads > 0:
            torch.set_num_threads(threads)
        run = load_run(run_dir, device)
        self.method, self.input_size, self.output_size = run.method, run.input_size, run.output_size

        def torch_forward(model):
            def forward(crops: np.ndarray, obj_index: np.ndarray) -> dict[str, np.ndarray]:
                with torch.no_grad():
                    res = model(torch.from_numpy(np.ascontiguousarray(crops, dtype=np.float32)).to(device),
                                torch.from_numpy(obj_index).to(device))
                return {h: v.float().cpu().numpy() for h, v in res.items()}
            return forward

        self.nets = [_Net(n.name, n.obj_ids, n.symmetries, torch_forward(n.model)) for n in run.networks]

    @property
    def obj_ids(self) -> list[int]:
        return sorted(o for n in self.nets for o in n.obj_ids)

    def _net(self, obj_id: int) -> _Net:
        for n in self.nets:
            if obj_id in n.obj_ids:
                return n
        raise FormatError(f"object {obj_id} has no network (objects: {self.obj_ids})")

    def symmetry(self, obj_id: int) -> SymmetrySpec:
        return self._net(obj_id).symmetries[obj_id]

    def predict(self, crops: np.ndarray, obj_ids: list[int]) -> list[dict[str, np.ndarray]]:
        """crops (B, 1, S, S) float32 normalised -> per crop {head: (C, S/2, S/2) float32}; ``seg`` is
        returned as a probability (sigmoid of the logit)."""
        out: list[dict | None] = [None] * len(obj_ids)
        by_net: dict[str, list[int]] = {}
        for k, o in enumerate(obj_ids):
            by_net.setdefault(self._net(o).name, []).append(k)
        for name, idx in by_net.items():
            net = next(n for n in self.nets if n.name == name)
            obj_index = np.array([net.obj_ids.index(obj_ids[k]) for k in idx], dtype=np.int64)
            heads = net.forward(crops[idx], obj_index)
            for j, k in enumerate(idx):
                item = {h: v[j] for h, v in heads.items()}
                item["seg"] = 1.0 / (1.0 + np.exp(-item["seg"]))
                out[k] = item
        return out  # type: ignore[return-value]


def crop_detection(gray: np.ndarray, det: bop.Detection, input_size: int, output_size: int):
    """The network input of a detection and the original-image pixels of its outputs.

    gray (H, W) uint8 -> (input (1, S, S) float32, uv (S/2, S/2, 2) px, pixel size of an output pixel).
    """
    from ..crops import box_center_side, crop_image, crop_uv, normalise

    center, side = box_center_side(tuple(det.bbox))  # type: ignore[arg-type]
    crop = normalise(crop_image(gray, center, side, input_size))
    return crop, crop_uv(center, side, output_size), side / output_size
