"""``cslpose export RUN_DIR --onnx OUT.onnx``: the trained networks as ONNX models."""

from __future__ import annotations

from pathlib import Path

import typer

from . import app
from ._common import console, handle_errors


@app.command("export")
@handle_errors
def export_cmd(
    run_dir: Path = typer.Argument(..., help="A `cslpose train` run folder."),
    onnx: Path = typer.Option(..., "--onnx", help="Output: OUT.onnx for a run with one network, else a folder "
                              "that receives NAME.onnx per network."),
) -> None:
    """Export a trained run to ONNX (for `cslpose infer --onnx`, or any ONNX runtime).

    Inputs image (B, 1, S, S) float32 and obj_index (B,) int64; one output per head. Each file
    carries what inference needs (method, sizes, objects, symmetries) as metadata. Needs the extra
    `pip install 'cslpose\\[onnx]'`.
    """
    from ..export import export_onnx

    for path in export_onnx(run_dir, onnx):
        console.print(f"wrote {path}")
