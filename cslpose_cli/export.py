"""ONNX export of a trained run, and an ONNX Runtime runner with the same interface as torch.

``export_onnx(run_dir, out)`` writes one ONNX model per network of the run: ``out`` itself for a
run with one network, else ``out/NAME.onnx`` for each. Every model carries, as metadata under the
key ``cslpose``, a JSON object (schema "cslpose.onnx/1") with what inference needs without the run
folder: network name, method, input and output size, obj_ids, per-object symmetries and heads.
Inputs: ``image (B, 1, S, S) float32`` and ``obj_index (B,) int64``; outputs: one tensor per head,
as ``CslNet.forward`` (``nn/model.py``). Needs the optional extra ``cslpose[onnx]``.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .errors import FormatError
from .fileio import atomic_path
from .geometry.symmetry import SymmetrySpec

ONNX_SCHEMA = "cslpose.onnx/1"


def _need(module: str):
    import importlib

    try:
        return importlib.import_module(module)
    except ImportError:
        raise FormatError(f"{module} is not installed: pip install 'cslpose[onnx]' (onnx and onnxruntime)") from None


def export_onnx(run_dir: str | Path, out: str | Path) -> list[Path]:
    """Export every network of a trained run; returns the written paths."""
    import torch

    from .nn.run import load_run

    onnx = _need("onnx")
    run = load_run(run_dir, "cpu")
    out = Path(out)
    multi = len(run.networks) > 1
    written = []
    for net in run.networks:
        path = out / f"{net.name}.onnx" if multi else out
        S = run.input_size
        x = torch.zeros(2, 1, S, S)
        idx = torch.zeros(2, dtype=torch.long)
        heads = list(net.model.heads)
        meta = {"schema": ONNX_SCHEMA, "name": net.name, "method": run.method, "input_size": S,
                "output_size": run.output_size, "obj_ids": net.obj_ids, "heads": heads,
                "symmetries": {str(o): s.as_dict() for o, s in net.symmetries.items()}}
        with atomic_path(path) as tmp:
            torch.onnx.export(net.model, (x, idx), str(tmp), input_names=["image", "obj_index"], output_names=heads,
                              dynamic_axes={"image": {0: "batch"}, "obj_index": {0: "batch"},
                                            **{h: {0: "batch"} for h in heads}}, dynamo=False)
            model = onnx.load(str(tmp))
            entry = model.metadata_props.add()
            entry.key, entry.value = "cslpose", json.dumps(meta)
            onnx.save(model, str(tmp))
        written.append(path)
    return written


@dataclass
class OnnxNet:
    """One exported network: its session and metadata."""

    name: str
    method: str
    input_size: int
    output_size: int
    obj_ids: list[int]
    symmetries: dict[int, SymmetrySpec]
    heads: list[str]
    session: object

    def __call__(self, crops: np.ndarray, obj_index: np.ndarray) -> dict[str, np.ndarray]:
        outs = self.session.run(None, {"image": np.ascontiguousarray(crops, dtype=np.float32),
                                       "obj_index": np.ascontiguousarray(obj_index, dtype=np.int64)})
        return dict(zip(self.heads, outs))


def load_onnx(path: str | Path) -> list[OnnxNet]:
    """The networks of an ``export_onnx`` output (a file, or a folder of NAME.onnx files)."""
    ort = _need("onnxruntime")
    path = Path(path)
    files = sorted(path.glob("*.onnx")) if path.is_dir() else [path]
    if not files or not files[0].is_file():
        raise FormatError("no ONNX model here", path=path)
    nets = []
    for f in files:
        try:
            sess = ort.InferenceSession(str(f), providers=["CPUExecutionProvider"])
        except Exception as err:  # onnxruntime raises its own types on bad files
            raise FormatError(f"cannot load ONNX model ({err})", path=f) from None
        meta_text = sess.get_modelmeta().custom_metadata_map.get("cslpose")
        if not meta_text:
            raise FormatError("not a cslpose export (no 'cslpose' metadata)", path=f)
        meta = json.loads(meta_text)
        if meta.get("schema") != ONNX_SCHEMA:
            raise FormatError(f"schema is {meta.get('schema')!r}, expected {ONNX_SCHEMA!r}", path=f)
        syms = {int(o): SymmetrySpec(int(d["order"]), np.asarray(d["axis"], float), np.asarray(d["point"], float))
                for o, d in meta["symmetries"].items()}
        nets.append(OnnxNet(meta["name"], meta["method"], int(meta["input_size"]), int(meta["output_size"]),
                            [int(o) for o in meta["obj_ids"]], syms, list(meta["heads"]), sess))
    return nets
