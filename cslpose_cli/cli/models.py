"""``cslpose models ...``: commands about CAD models (built-in set, models_info.json)."""

from __future__ import annotations

import typer

models_app = typer.Typer(help="Work with CAD models: the built-in set, models_info.json and symmetries.",
                         no_args_is_help=True)
