"""``cslpose models info MODELS_DIR``: models_info.json from the meshes, symmetries found automatically."""

from __future__ import annotations

import re
from pathlib import Path
from typing import Optional

import typer
from rich.table import Table

from .. import bop
from ..errors import CslposeError, FormatError
from ..symmetry_detect import DEFAULT_TOLERANCE_REL, AxisSummary, Detection, analyse_mesh, check_mesh
from ._common import console, handle_errors, track, warn
from .models import models_app

_MODEL_NAME = re.compile(r"^obj_(\d{6})\.ply$")


def _model_files(models_dir: Path) -> dict[int, Path]:
    if not models_dir.is_dir():
        raise FormatError("not a folder (give a BOP models/ folder with obj_XXXXXX.ply files)", path=models_dir)
    files = {int(m.group(1)): p for p in sorted(models_dir.iterdir()) if (m := _MODEL_NAME.match(p.name))}
    if not files:
        raise FormatError("no obj_XXXXXX.ply meshes here", path=models_dir)
    return files


def _vec(v) -> str:
    return "(" + ", ".join(f"{x:.3f}".rstrip("0").rstrip(".").replace("-0", "0") if abs(x) >= 5e-4 else "0"
                           for x in v) + ")"


def _axis_text(a: AxisSummary) -> str:
    kind = "continuous" if a.order == 0 else f"{a.order}-fold"
    text = f"{kind} about {_vec(a.axis)}"
    return text + (f" through {_vec(a.center)} mm" if float(abs(a.center).max()) >= 5e-3 else "")


def _symmetry_cells(det: Detection) -> tuple[str, str]:
    axes = det.axes()
    if not axes:
        return "none", "-"
    return "\n".join(_axis_text(a) for a in axes), "\n".join(f"{a.residual:.3f}" for a in axes)


@models_app.command("info")
@handle_errors
def models_info_cmd(
    models_dir: Path = typer.Argument(..., help="BOP models folder with obj_XXXXXX.ply meshes (mm)."),
    out: Optional[Path] = typer.Option(None, "--out", help="File to write (default: MODELS_DIR/models_info.json); "
                                       "with --check, the file to check."),
    tolerance: Optional[float] = typer.Option(None, "--tolerance", min=0.0, help=(
        f"Largest surface deviation (mm) a symmetry may have, for every model (default: "
        f"{DEFAULT_TOLERANCE_REL:g} x each model's diameter).")),
    check: bool = typer.Option(False, "--check", help="Compare an existing models_info.json with the meshes instead "
                               "of writing one; exit code 1 when they disagree."),
    overwrite: bool = typer.Option(False, "--overwrite", help="Replace an existing output file."),
) -> None:
    """Write models_info.json from the meshes: BOP diameter and extents, and the symmetries found in each mesh.

    A symmetry is a rotation (about any axis, also one that misses the model origin) that maps the
    surface onto itself within the tolerance: the symmetric Hausdorff distance between the surface and
    its rotated copy, measured on dense surface samples. Found: continuous axes, n-fold rotations and
    2-fold flips, written as BOP's symmetries_continuous / symmetries_discrete (every non-identity
    element of the discrete group; with a continuous axis, one flip perpendicular to it if there is one).
    See docs/models_info.md.
    """
    if tolerance is not None and tolerance <= 0:
        raise FormatError(f"--tolerance must be positive, got {tolerance}")
    files = _model_files(models_dir)
    out_path = out if out is not None else models_dir / "models_info.json"
    listed: dict[int, bop.ModelInfo] = {}
    if check:
        if not out_path.exists():
            raise FormatError("no models_info.json to check (run without --check to write one)", path=out_path)
        listed = bop.read_models_info(out_path)
    elif out_path.exists() and not overwrite:
        raise FormatError("exists already (pass --overwrite to replace it, or --check to compare it with the meshes)",
                          path=out_path)

    infos: dict[int, bop.ModelInfo] = {}
    rows = []
    n_problems = 0
    for obj_id, path in track(list(files.items()), "models", total=len(files)):
        mesh = bop.read_model(path)
        try:
            if check and obj_id in listed:
                info, det, problems = check_mesh(mesh.vertices, mesh.faces, listed[obj_id], tolerance)
            else:
                info, det = analyse_mesh(mesh.vertices, mesh.faces, tolerance)
                problems = []
        except CslposeError as err:
            if err.path is None:  # name the mesh in the one-line error
                err.path = str(path)
            raise
        for w in det.warnings:
            warn(f"{path}: {w}")
        infos[obj_id] = info
        sym, res = _symmetry_cells(det)
        if check:
            msgs = [f"{p.kind}: {p.message}" for p in problems]
            if obj_id not in listed:
                msgs.append(f"missing: object {obj_id} has a mesh but no entry in {out_path.name}")
            n_problems += len(msgs)
            verdict = "[green]ok[/]" if not msgs else f"[red]{len(msgs)} problem{'s' * (len(msgs) > 1)}[/]"
            rows.append((obj_id, info.diameter, sym, res, verdict, msgs))
        else:
            verdict = (f"{det.group}" if det.axes() else "no symmetry") + (" [yellow](warnings)[/]" if det.warnings else "")
            rows.append((obj_id, info.diameter, sym, res, verdict, []))
    if check:
        for obj_id in sorted(set(listed) - set(files)):
            n_problems += 1
            rows.append((obj_id, listed[obj_id].diameter, "-", "-", "[red]1 problem[/]",
                         [f"missing: {out_path.name} lists object {obj_id} but there is no mesh for it"]))

    title = f"{'check of ' + str(out_path) if check else 'models_info from ' + str(models_dir)}"
    table = Table(title=title)
    for col, just in (("obj_id", "right"), ("diameter (mm)", "right"), ("symmetries found in the mesh", "left"),
                      ("residual (mm)", "right"), ("verdict", "left")):
        table.add_column(col, justify=just)
    for obj_id, diameter, sym, res, verdict, _ in rows:
        table.add_row(str(obj_id), f"{diameter:.2f}", sym, res, verdict)
    console.print(table)
    tol_text = f"{tolerance:g} mm" if tolerance is not None else f"{DEFAULT_TOLERANCE_REL:g} x diameter"
    if check:
        for obj_id, *_, msgs in rows:
            for m in msgs:
                console.print(f"[red]object {obj_id}[/]: {m}", highlight=False, soft_wrap=True)
        if n_problems:
            console.print(f"[bold red]{n_problems} problem(s)[/] in {out_path} (tolerance {tol_text})")
            raise typer.Exit(1)
        console.print(f"[green]{out_path} agrees with the meshes[/] (tolerance {tol_text})")
        return
    bop.write_models_info(out_path, infos)
    console.print(f"wrote {out_path} ({len(infos)} objects, tolerance {tol_text})")
