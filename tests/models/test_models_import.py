"""`cslpose models import`: CAD meshes in other formats and units -> a BOP models folder."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh

from cslpose_cli import bop
from cslpose_cli.errors import FormatError
from cslpose_cli.models.importing import import_mesh
from cslpose_cli.models.builtin import builtin_object


def _cad(tmp_path, obj_id: int, suffix: str, scale: float, shift=(0.0, 0.0, 0.0)):
    """A built-in part written as a CAD export would be: other format, other unit, one vertex per
    triangle corner (as STL always stores them)."""
    mesh = builtin_object(obj_id).mesh()
    soup = trimesh.Trimesh(mesh.vertices[mesh.faces].reshape(-1, 3) * scale + shift,
                           np.arange(3 * len(mesh.faces)).reshape(-1, 3), process=False)
    path = tmp_path / f"part{obj_id}.{suffix}"
    soup.export(str(path))
    return path, mesh


def test_metres_stl_becomes_the_same_part_in_mm(tmp_path):
    path, original = _cad(tmp_path, 4, "stl", 0.001)
    item = import_mesh(path, 7, units="m")
    assert item.obj_id == 7 and item.watertight and not item.warnings
    welded = original.copy()
    welded.merge_vertices()
    assert len(item.mesh.vertices) == len(welded.vertices)  # the triangle soup is welded again
    assert len(item.mesh.faces) == len(original.faces) and item.merged_vertices == 3 * len(original.faces) - len(welded.vertices)
    assert np.allclose(item.mesh.bounds, original.bounds, atol=1e-3)


def test_units_center_and_warnings(tmp_path):
    path, original = _cad(tmp_path, 2, "obj", 1.0, shift=(500.0, 0.0, 0.0))
    far = import_mesh(path, 1)
    assert any("origin" in w for w in far.warnings)
    centred = import_mesh(path, 1, center=True)
    assert np.allclose(centred.mesh.bounds.sum(axis=0), 0.0, atol=1e-6) and not centred.warnings
    tiny = import_mesh(path, 1, units="mm", center=True)
    assert np.allclose(tiny.extent_mm, original.extents, atol=1e-6)
    inches = import_mesh(path, 1, units="in", center=True)
    assert np.allclose(inches.extent_mm, 25.4 * original.extents, atol=1e-4)
    mm_as_m = import_mesh(_cad(tmp_path, 1, "stl", 0.001)[0], 1)  # metres read as mm: 0.1 mm long
    assert any("--units" in w for w in mm_as_m.warnings)


def test_bad_files_are_format_errors(tmp_path):
    bad = tmp_path / "broken.stl"
    bad.write_text("solid nothing\nendsolid\n")
    with pytest.raises(FormatError, match="broken.stl"):
        import_mesh(bad, 1)
    with pytest.raises(FormatError, match="not found"):
        import_mesh(tmp_path / "absent.ply", 1)
    with pytest.raises(FormatError, match="unit"):
        import_mesh(_cad(tmp_path, 1, "ply", 1.0)[0], 1, units="ft")


def test_cli_writes_bop_names_and_keeps_existing_files(tmp_path, cli):
    a, _ = _cad(tmp_path, 4, "stl", 0.001)
    b, original = _cad(tmp_path, 2, "obj", 0.001)
    out = tmp_path / "models"
    proc = cli("models", "import", a, b, "--units", "m", "--first-id", "3", "--out", out)
    assert proc.returncode == 0, proc.stderr
    assert sorted(p.name for p in out.iterdir()) == ["obj_000003.ply", "obj_000004.ply"]
    assert np.allclose(bop.read_model(out / "obj_000004.ply").bounds, original.bounds, atol=1e-3)
    again = cli("models", "import", a, "--units", "m", "--first-id", "3", "--out", out)
    assert again.returncode == 1 and "obj_000003.ply: exists" in again.stderr and "Traceback" not in again.stderr
    assert cli("models", "import", a, "--units", "m", "--first-id", "3", "--out", out, "--overwrite").returncode == 0
    info = cli("models", "info", out)
    assert info.returncode == 0 and "4-fold" in info.stdout and "2-fold" in info.stdout
