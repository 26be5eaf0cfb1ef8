"""The command line as a user meets it: help, version, `symmetry`, and one-line errors."""

from __future__ import annotations

import json

import numpy as np

from cslpose_cli import __version__, bop
from cslpose_cli.geometry.rotations import axis_angle_to_matrix


def _models_dir(tmp_path):
    M = np.eye(4)
    M[:3, :3], M[:3, 3] = np.diag([-1.0, -1.0, 1.0]), [-14.0, 0.0, 0.0]
    quarter = [np.eye(4) for _ in range(3)]
    for k, Q in enumerate(quarter, start=1):
        Q[:3, :3] = axis_angle_to_matrix(np.array([0, 0, 1.0]), k * np.pi / 2)
    infos = {1: bop.ModelInfo(120.0, np.zeros(3), np.ones(3), [], [(np.array([0, 0, 1.0]), np.zeros(3))]),
             25: bop.ModelInfo(90.0, np.zeros(3), np.ones(3), [M], []),
             27: bop.ModelInfo(80.0, np.zeros(3), np.ones(3), quarter, []),
             18: bop.ModelInfo(70.0, np.zeros(3), np.ones(3), [], [])}
    d = tmp_path / "models"
    bop.write_models_info(d / "models_info.json", infos)
    return d


def test_help_and_version(cli):
    out = cli("--help", check=True).stdout
    assert "symmetry" in out and "demo" in out
    assert cli("--version", check=True).stdout.strip() == f"cslpose {__version__}"


def test_help_keeps_bracketed_text():
    """--help goes through rich markup, which would swallow an unescaped [text] (as it once did
    with pip install 'cslpose[onnx]'): every help text escapes its brackets but the style tags."""
    import re

    import typer

    from cslpose_cli.cli import app

    tag = re.compile(r"(\\*)\[([a-z#/@][^\[]*?)\]")  # rich's markup tag
    styles = {"bold", "dim", "red", "yellow", "green", "/"}

    def texts(cmd):
        yield cmd.help or ""
        yield from (getattr(p, "help", None) or "" for p in cmd.params)
        for sub in getattr(cmd, "commands", {}).values():
            yield from texts(sub)

    swallowed = [m.group(0) for t in texts(typer.main.get_command(app)) for m in tag.finditer(t)
                 if not m.group(1) and m.group(2) not in styles]
    assert swallowed == []


def test_symmetry_table_and_json(cli, tmp_path):
    d = _models_dir(tmp_path)
    table = cli("symmetry", d, check=True).stdout
    assert "continuous" in table and "discrete" in table and "none" in table and "-7" in table
    rows = json.loads(cli("symmetry", d, "--json", check=True).stdout)
    by_id = {r["obj_id"]: r for r in rows}
    assert set(rows[0]) == {"obj_id", "class", "order", "axis", "point", "diameter"}
    assert by_id[1]["class"] == "continuous" and by_id[1]["order"] == 0
    assert by_id[25]["order"] == 2 and np.allclose(by_id[25]["point"], [-7, 0, 0])
    assert by_id[27]["order"] == 4 and by_id[18]["class"] == "none" and by_id[18]["order"] == 1


def test_errors_are_one_line_without_traceback(cli, tmp_path):
    proc = cli("symmetry", tmp_path)
    assert proc.returncode == 1
    assert "models_info.json" in proc.stderr and "Traceback" not in proc.stderr
    assert len(proc.stderr.strip().splitlines()) == 1
    bad = tmp_path / "bad"
    bad.mkdir()
    (bad / "models_info.json").write_text('{"1": {"diameter": 10, "symmetries_discrete": '
                                          '[[0, -1, 0, 0, 1, 0, 0, 0, 0, 0, 1, 0, 0, 0, 0, 1]]}}')
    proc = cli("symmetry", bad)
    assert proc.returncode == 1 and "object 1" in proc.stderr and "closed" in proc.stderr
    assert "Traceback" not in proc.stderr
