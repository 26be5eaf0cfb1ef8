"""``cslpose models info MODELS_DIR``: models_info.json from the meshes, symmetries found automatically."""

from __future__ import annotations

from pathlib import Path
from typing import Optional

import typer
from rich.table import Table

from .. import bop
from ..errors import FormatError
from ..models.symmetry import DEFAULT_TOLERANCE_REL, AxisSummary, SymmetryFinding, ModelReport, analyse_models, model_files
from ._common import console, handle_errors, track, warn
from .models import models_app


def _vec(v) -> str:
    return "(" + ", ".join(f"{x:.3f}".rstrip("0").rstrip(".").replace("-0", "0") if abs(x) >= 5e-4 else "0"
                           for x in v) + ")"


def _axis_text(a: AxisSummary) -> str:
    kind = "continuous" if a.order == 0 else f"{a.order}-fold"
    text = f"{kind} about {_vec(a.axis)}"
    return text + (f" through {_vec(a.center)} mm" if float(abs(a.center).max()) >= 5e-3 else "")


def _symmetry_cells(det: SymmetryFinding) -> tuple[str, str]:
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
    files = model_files(models_dir)
    out_path = out if out is not None else models_dir / "models_info.json"
    listed = None
    if check:
        if not out_path.exists():
            raise FormatError("no models_info.json to check (run without --check to write one)", path=out_path)
        listed = bop.read_models_info(out_path)
    elif out_path.exists() and not overwrite:
        raise FormatError("exists already (pass --overwrite to replace it, or --check to compare it with the meshes)",
                          path=out_path)
    reports = analyse_models(files, tolerance, listed=listed, listed_name=out_path.name, track=track, warn=warn)
    title = f"{'check of ' + str(out_path) if check else 'models_info from ' + str(models_dir)}"
    console.print(_table(title, reports, check))
    tol_text = f"{tolerance:g} mm" if tolerance is not None else f"{DEFAULT_TOLERANCE_REL:g} x diameter"
    if check:
        for r in reports:
            for m in r.problems:
                console.print(f"[red]object {r.obj_id}[/]: {m}", highlight=False, soft_wrap=True)
        n_problems = sum(len(r.problems) for r in reports)
        if n_problems:
            console.print(f"[bold red]{n_problems} problem(s)[/] in {out_path} (tolerance {tol_text})")
            raise typer.Exit(1)
        console.print(f"[green]{out_path} agrees with the meshes[/] (tolerance {tol_text})")
        return
    infos = {r.obj_id: r.info for r in reports}
    bop.write_models_info(out_path, infos)
    console.print(f"wrote {out_path} ({len(infos)} objects, tolerance {tol_text})")


def _table(title: str, reports: list[ModelReport], check: bool) -> Table:
    """One row per object: diameter, the symmetries found with their residuals, the verdict."""
    table = Table(title=title)
    for col, just in (("obj_id", "right"), ("diameter (mm)", "right"), ("symmetries found in the mesh", "left"),
                      ("residual (mm)", "right"), ("verdict", "left")):
        table.add_column(col, justify=just)
    for r in reports:
        det, msgs = r.detection, r.problems
        sym, res = _symmetry_cells(det) if det is not None else ("-", "-")
        if check:
            verdict = "[green]ok[/]" if not msgs else f"[red]{len(msgs)} problem{'s' * (len(msgs) > 1)}[/]"
        else:
            verdict = (f"{det.group}" if det.axes() else "no symmetry") + (" [yellow](warnings)[/]" if det.warnings else "")
        table.add_row(str(r.obj_id), f"{r.info.diameter:.2f}", sym, res, verdict)
    return table
