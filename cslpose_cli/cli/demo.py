"""``cslpose demo``: the main job on the built-in default (what ``make demo`` runs)."""

from __future__ import annotations

import typer
from rich.table import Table

from . import app
from ._common import console, handle_errors


@app.command("demo")
@handle_errors
def demo_cmd(
    trials: int = typer.Option(20, min=1, help="Random poses per part."),
    noise: float = typer.Option(1.0, min=0.0, help="Gaussian noise (mm) added to the star and dash maps."),
    seed: int = typer.Option(0, help="Random seed."),
) -> None:
    """Run the csl round trip on the built-in parts (every symmetry class) and print the errors.

    For each part: random pose -> star and dash of the visible surface (+ noise) -> destar ->
    RANSAC PnP -> pose error up to symmetry (MSSD relative to the diameter).
    """
    from ..demo import geometry_roundtrip

    rows = geometry_roundtrip(trials=trials, noise_mm=noise, seed=seed)
    table = Table(title=f"csl round trip: {trials} poses per part, {noise:g} mm noise on star and dash")
    for col in ("part", "symmetry", "median MSSD / diameter", "MSSD < 0.02 d"):
        table.add_column(col)
    for r in rows:
        sym = "continuous" if r.order == 0 else ("none" if r.order == 1 else f"{r.order}-fold")
        table.add_row(r.name, sym, f"{r.mssd_rel_median:.4f}", f"{100 * r.success_rate:.0f} %")
    console.print(table)
