"""``cslpose symmetry MODELS_DIR``: the symmetry model of every object, as csl uses it."""

from __future__ import annotations

import json
from pathlib import Path

import typer
from rich.table import Table

from .. import bop
from ..errors import FormatError
from ..geometry.symmetry import symmetries_from_models_info
from . import app
from ._common import console, handle_errors, warn


def _fmt(v) -> str:
    return "(" + ", ".join(f"{x:.4g}" for x in v) + ")"


@app.command("symmetry")
@handle_errors
def symmetry_cmd(
    models_dir: Path = typer.Argument(..., help="Folder with models_info.json (a BOP models/ or models_eval/ folder)."),
    as_json: bool = typer.Option(False, "--json", help="Print a JSON list for scripts instead of a table."),
) -> None:
    """Show each object's symmetry: class, order, axis and a point on it (model frame, mm).

    The order is 1 for no symmetry, n for an n-fold discrete symmetry and 0 for a continuous one.
    The axis point is the point of the axis closest to the model origin; it is not the origin
    for parts like T-LESS 25/26 whose axis is offset.
    """
    info_path = models_dir / "models_info.json" if models_dir.is_dir() else models_dir
    if not info_path.exists():
        raise FormatError("no models_info.json here (write one with BOP's format)", path=info_path)
    infos = bop.read_models_info(info_path)
    specs = symmetries_from_models_info(infos, path=str(info_path))
    rows = [{"obj_id": obj_id, **specs[obj_id].as_dict(), "diameter": float(infos[obj_id].diameter)}
            for obj_id in sorted(specs)]
    for obj_id in sorted(specs):
        for note in specs[obj_id].notes:
            warn(f"{info_path}: object {obj_id}: {note}")
    if as_json:
        typer.echo(json.dumps(rows, indent=2))
        return
    table = Table(title=f"symmetries in {info_path}")
    for col in ("obj_id", "class", "order", "axis", "point on axis (mm)", "diameter (mm)"):
        table.add_column(col, justify="right" if col in ("obj_id", "order", "diameter (mm)") else "left")
    for r in rows:
        order = "inf" if r["class"] == "continuous" else str(r["order"])
        table.add_row(str(r["obj_id"]), r["class"], order, _fmt(r["axis"]), _fmt(r["point"]), f"{r['diameter']:.2f}")
    console.print(table)
