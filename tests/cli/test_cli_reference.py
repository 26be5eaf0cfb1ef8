"""docs/cli.md is generated from the CLI: this fails when it is stale (regenerate it as it says)."""

from __future__ import annotations


from cslpose_cli.cli._reference import reference
from conftest import REPO

DOC = REPO / "docs" / "cli.md"


def test_cli_reference_is_current():
    expected = reference()
    assert DOC.read_text(encoding="utf-8") == expected, (
        "docs/cli.md is stale: run `.venv/bin/python -m cslpose_cli.cli._reference > docs/cli.md`")
    for command in ("render-gt", "encode", "train", "infer", "eval", "demo", "models info", "models builtin"):
        assert f"## `cslpose {command}`" in expected
