"""The ``cslpose`` command line: a thin typer app over the core (parse, call one stage, summarise)."""

from __future__ import annotations

from typing import Optional

import typer

from .. import __version__

app = typer.Typer(
    name="cslpose",
    help="6-DoF pose estimation of symmetric objects with the closed symmetry loop (csl).",
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
    rich_markup_mode="rich",
)


def _version(value: bool) -> None:
    if value:
        typer.echo(f"cslpose {__version__}")
        raise typer.Exit()


@app.callback()
def _root(
    version: Optional[bool] = typer.Option(
        None, "--version", callback=_version, is_eager=True, help="Print the version and exit."
    ),
) -> None:
    """6-DoF pose estimation of symmetric objects with the closed symmetry loop (csl)."""


# Each command lives in its own module and registers itself on `app` when imported; the order
# here is the order of `cslpose --help`: the pipeline first, then the tools around it.
from .models import models_app  # noqa: E402
from . import models_info as _models_info  # noqa: E402,F401  (adds `models info`)

app.add_typer(models_app, name="models")
from . import render_gt as _render_gt  # noqa: E402,F401
from . import encode as _encode  # noqa: E402,F401
from . import train as _train  # noqa: E402,F401
from . import merge as _merge  # noqa: E402,F401
from . import detect as _detect  # noqa: E402,F401
from . import infer as _infer  # noqa: E402,F401
from . import eval as _eval  # noqa: E402,F401
from . import demo as _demo  # noqa: E402,F401
from . import symmetry as _symmetry  # noqa: E402,F401
from . import gt_detections as _gt_detections  # noqa: E402,F401
from . import export as _export  # noqa: E402,F401
from . import toy as _toy  # noqa: E402,F401


def main() -> None:
    """Console-script entry point."""
    app()
