"""The CLI reference (docs/cli.md), generated from the typer app itself so it cannot drift.

``python -m cslpose_cli.cli._reference > docs/cli.md`` rewrites it; ``tests/cli/test_cli_reference.py``
fails when the committed page differs from what the code generates.
"""

from __future__ import annotations

import typer


def _commands(group, ctx: typer.Context, prefix: str):
    """(path, command) of every command below a group (typer's command objects, duck-typed)."""
    for name in group.list_commands(ctx):
        cmd = group.get_command(ctx, name)
        if cmd is None or cmd.hidden:
            continue
        path = f"{prefix} {name}"
        if hasattr(cmd, "list_commands"):
            yield from _commands(cmd, typer.Context(cmd, info_name=name, parent=ctx), path)
        else:
            yield path, cmd


def _clean(text: str | None) -> str:
    import re

    return re.sub(r"\[/?(bold|dim|red|yellow|green)\]", "", (text or "").strip()).replace("\\[", "[")


def _param_row(p, ctx: typer.Context) -> str:
    if p.param_type_name == "argument":
        names = f"`{(p.metavar or p.name).upper()}`"
        kind = "argument" + (" (required)" if p.required else "")
    else:
        opts = list(p.opts) + [f"{o}" for o in getattr(p, "secondary_opts", [])]
        names = ", ".join(f"`{o}`" for o in opts)
        kind = "flag" if getattr(p, "is_flag", False) else p.display_type(ctx).strip("<>")
        if p.required:
            kind += " (required)"
    default = p.default
    # (`is`: 0 == False, and a default of 0 is worth showing)
    shown = "" if default is None or default is False or default == () or callable(default) else f"`{default}`"
    help_text = _clean(getattr(p, "help", "") or "").replace("\n", " ").replace("|", "\\|")
    return f"| {names} | {kind} | {shown} | {help_text} |"


def reference() -> str:
    """Markdown: one section per command with its help text and a table of its parameters."""
    from typer.main import get_command

    from . import app

    root = get_command(app)
    ctx = typer.Context(root, info_name="cslpose")
    lines = ["# Command reference", "",
             "Generated from the CLI (`python -m cslpose_cli.cli._reference > docs/cli.md`); a test fails "
             "when it is stale. `cslpose COMMAND --help` shows the same.", ""]
    for path, cmd in _commands(root, ctx, "cslpose"):
        lines += [f"## `{path}`", "", _clean(cmd.help), ""]
        params = [p for p in cmd.params if p.name != "help"]
        if params:
            lines += ["| parameter | kind | default | meaning |", "|---|---|---|---|"]
            lines += [_param_row(p, ctx) for p in params]
            lines.append("")
    return "\n".join(lines)


if __name__ == "__main__":
    print(reference(), end="")
