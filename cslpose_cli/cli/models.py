"""``cslpose models ...``: commands about CAD models (built-in set, models_info.json)."""

from __future__ import annotations

from pathlib import Path
from typing import Optional

import numpy as np
import typer
from rich.table import Table

from ..errors import CslposeError
from ._common import console, handle_errors


def parse_id_list(text: str, option: str) -> list[int]:
    """``"1,2,5"`` -> [1, 2, 5]; a one-line error naming the option otherwise."""
    try:
        ids = [int(v) for v in text.split(",") if v.strip()]
    except ValueError:
        raise CslposeError(f"expected comma-separated integer ids, got {text!r}", entry=option) from None
    if not ids:
        raise CslposeError("no ids given", entry=option)
    return ids

models_app = typer.Typer(help="Work with CAD models: the built-in set, models_info.json and symmetries.",
                         no_args_is_help=True)


@models_app.command("builtin")
@handle_errors
def builtin_cmd(
    out: Path = typer.Argument(..., help="Dataset folder to write models/ and models_eval/ into (created)."),
    objects: Optional[str] = typer.Option(None, "--objects", help="Comma-separated obj_ids to write (default: all)."),
) -> None:
    """Write the built-in CAD set: six procedural parts (mm) spanning T-LESS's symmetry classes.

    Writes OUT/models/ and OUT/models_eval/ (PLYs and models_info.json with BOP symmetry annotations).

    Next: cslpose render-gt OUT/models --out OUT
    """
    from ..render.builtin import builtin_object, builtin_objects, write_builtin

    ids = parse_id_list(objects, "--objects") if objects else None
    objs = [builtin_object(i) for i in ids] if ids else builtin_objects()
    write_builtin(out, obj_ids=ids)
    table = Table(title=f"built-in objects written to {out / 'models'} and {out / 'models_eval'}")
    for col in ("obj_id", "name", "symmetry", "description"):
        table.add_column(col)
    for o in objs:
        s = o.symmetry
        sym = "none" if s.order == 1 else ("continuous" if s.order == 0 else f"{s.order}-fold")
        if s.order != 1:
            sym += f" about {np.round(s.axis, 3).tolist()}"
            if np.any(s.center != 0):
                sym += f" through {np.round(s.center, 3).tolist()} mm"
        table.add_row(str(o.obj_id), o.name, sym, o.description)
    console.print(table)
