"""``cslpose models ...``: commands about CAD models (built-in set, models_info.json)."""

from __future__ import annotations

from pathlib import Path
from typing import Optional

import numpy as np
import typer
from rich.table import Table

from ..errors import CslposeError
from ._common import console, handle_errors, track, warn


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
    from ..models.builtin import builtin_object, builtin_objects, write_builtin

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


@models_app.command("import")
@handle_errors
def import_cmd(
    meshes: list[Path] = typer.Argument(..., help="Mesh files (STL, OBJ, PLY, OFF, GLB, ...), in the order of their obj_ids."),
    out: Path = typer.Option(..., "--out", help="BOP models folder to write obj_XXXXXX.ply into (created)."),
    units: str = typer.Option("mm", "--units", help="Unit of the files' coordinates: mm, cm, m or in."),
    first_id: int = typer.Option(1, "--first-id", min=1, help="obj_id of the first file; the next files count up."),
    center: bool = typer.Option(False, "--center", help="Move each bounding-box centre to the origin (changes the "
                                "model frame: only for models without poses)."),
    overwrite: bool = typer.Option(False, "--overwrite", help="Replace existing obj_XXXXXX.ply files."),
) -> None:
    """Convert CAD meshes to a BOP models folder: PLY in mm named obj_XXXXXX.ply.

    Each file is scaled to millimetres, duplicated vertices are merged, degenerate and repeated
    triangles dropped; holes, implausible sizes (wrong --units?) and far-away origins are reported.
    The model frame is kept (poses refer to it) unless --center.

    Next: cslpose models info OUT (models_info.json with the symmetries found in the meshes)
    """
    from ..models.importing import import_mesh, write_imported

    items = [import_mesh(p, first_id + k, units, center) for k, p in enumerate(meshes)]
    write_imported(out, items, overwrite)
    table = Table(title=f"{len(items)} models written to {out}")
    for col in ("obj_id", "source", "vertices", "faces", "extent (mm)", "watertight"):
        table.add_column(col)
    for it in items:
        m = it.mesh
        table.add_row(str(it.obj_id), it.source.name, str(len(m.vertices)), str(len(m.faces)),
                      "x".join(f"{e:.4g}" for e in it.extent_mm), "yes" if it.watertight else "[yellow]no[/]")
    console.print(table)
    console.print(f"cleaning: {sum(it.merged_vertices for it in items)} duplicated vertices merged, "
                  f"{sum(it.dropped_faces for it in items)} degenerate or repeated triangles dropped")
    for it in items:
        for w in it.warnings:
            warn(f"{it.source}: {w}")
    console.print(f"Next: cslpose models info {out}")


@models_app.command("random")
@handle_errors
def random_cmd(
    count: int = typer.Argument(..., min=1, help="Number of parts to make (obj_ids 1..N)."),
    out: Path = typer.Option(..., "--out", help="Dataset folder to write models/ into (created; rerun to resume)."),
    seed: int = typer.Option(0, "--seed", help="Random seed: the parts are a function of it (and of N's range)."),
    workers: int = typer.Option(0, "--workers", "-j", help="Worker processes (0 = one per core)."),
    overview: int = typer.Option(24, "--overview", min=0, help="Write a picture of the first N parts to "
                                 "OUT/models/overview.png (0: none)."),
) -> None:
    """Make random procedural CAD parts with known symmetry (for pretraining; never the built-in parts).

    Shafts, bushings, bolt flanges, n-gon plates, holed plates and levers with steps, grooves,
    chamfers, holes, bosses, ribs and lugs; symmetry drawn from a stated mix (continuous 25 %,
    2-fold 20 %, 3-fold 10 %, 4-fold 15 %, 6-fold 10 %, none 20 %) about z, x, y or any axis,
    sometimes off the model origin. Each part is verified as `models info --check` does and redrawn
    when its mesh has another symmetry than the stated one. Writes OUT/models/ (obj_XXXXXX.ply,
    models_info.json, random_parts.json with each part's family and symmetry).

    Next: cslpose render-gt OUT/models --out OUT
    """
    from collections import Counter

    from ..batch import default_workers
    import json

    from ..models.random_parts import CLASS_MIX, MANIFEST, class_name, contact_sheet, write_random_parts

    models = out / "models"
    for _ in track(write_random_parts(count, out, seed, workers or default_workers()), "random parts", total=count):
        pass
    parts = json.loads((models / MANIFEST).read_text(encoding="utf-8"))["parts"].values()
    table = Table(title=f"{count} random parts (seed {seed}) in {models}")
    for col in ("symmetry", "parts", "families"):
        table.add_column(col)
    for order in sorted(CLASS_MIX, key=lambda o: (o == 1, o)):  # continuous, 2-6-fold, none
        fams = Counter(p["family"] for p in parts if p["order"] == order)
        table.add_row(class_name(order), str(sum(fams.values())), ", ".join(f"{f} {n}" for f, n in sorted(fams.items())))
    console.print(table)
    if overview:
        console.print(f"overview: {contact_sheet(models, models / 'overview.png', overview)}")
    console.print(f"Next: cslpose render-gt {models} --out {out}")
