"""Bring CAD meshes into a BOP models folder: any mesh format trimesh reads -> obj_XXXXXX.ply in mm.

BOP models are PLY files named ``obj_XXXXXX.ply`` with vertices in millimetres in the object's own
frame (the frame the poses refer to). CAD exports often differ: STL/OBJ/glTF files, metres or
inches, duplicated vertices at every facet, degenerate triangles, holes. :func:`import_mesh`
loads one file, scales it to mm, merges duplicated vertices, drops degenerate and repeated faces
and reports what a user should look at (holes, an implausible size that hints at wrong units).
It never moves the model frame unless asked (``center``), because poses refer to it.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .. import bop
from ..errors import FormatError

#: Millimetres per unit.
UNITS = {"mm": 1.0, "cm": 10.0, "m": 1000.0, "in": 25.4}
#: Object sizes (largest extent, mm) outside this range get a "check --units" warning.
PLAUSIBLE_MM = (5.0, 3000.0)
#: Vertices that agree to this many decimals of a mm are one vertex (STL's float32 in metres
#: keeps ~1e-5 mm, so copies of one corner can differ below 1e-4 mm).
MERGE_DIGITS = 4


@dataclass
class ImportedMesh:
    """One imported model: the mesh (trimesh, mm) and what was found on the way."""

    obj_id: int
    source: Path
    mesh: object
    extent_mm: np.ndarray
    watertight: bool
    merged_vertices: int
    dropped_faces: int
    warnings: list[str] = field(default_factory=list)


def import_mesh(path: str | Path, obj_id: int, units: str = "mm", center: bool = False) -> ImportedMesh:
    """Load ``path`` (STL, OBJ, PLY, OFF, GLB/glTF, ...), scale to mm, clean, return it (nothing written).

    center: move the bounding-box centre to the origin (changes the model frame: only for models
    that have no poses yet). Raises FormatError for unreadable files or files without triangles.
    """
    import trimesh

    path = Path(path)
    if units not in UNITS:
        raise FormatError(f"unknown unit {units!r} (use {', '.join(UNITS)})", path=path)
    mesh = bop.read_model(path)  # any format trimesh reads, by the file's suffix; errors name the file
    if len(mesh.faces) == 0:
        raise FormatError("file holds no triangle mesh", path=path)
    mesh = trimesh.Trimesh(vertices=np.asarray(mesh.vertices, dtype=np.float64) * UNITS[units],
                           faces=np.asarray(mesh.faces), process=False)
    n_vertices, n_faces = len(mesh.vertices), len(mesh.faces)
    mesh.merge_vertices(digits_vertex=MERGE_DIGITS)
    keep = mesh.nondegenerate_faces() & mesh.unique_faces()
    mesh.update_faces(keep)
    mesh.remove_unreferenced_vertices()
    if len(mesh.faces) == 0:
        raise FormatError("every triangle is degenerate", path=path)
    if center:
        lo, hi = mesh.bounds
        mesh.apply_translation(-(lo + hi) / 2.0)
    extent = np.asarray(mesh.extents, dtype=np.float64)
    out = ImportedMesh(obj_id, path, mesh, extent, bool(mesh.is_watertight), n_vertices - len(mesh.vertices),
                       n_faces - len(mesh.faces))
    if not out.watertight:
        out.warnings.append("not watertight (holes or open edges): rendering works, but check the symmetry "
                            "report of `cslpose models info` and the masks of the first renders")
    if not PLAUSIBLE_MM[0] <= extent.max() <= PLAUSIBLE_MM[1]:
        out.warnings.append(f"largest extent {extent.max():.3g} mm: are the units right (--units)?")
    if not center:
        lo, hi = mesh.bounds
        if np.linalg.norm((lo + hi) / 2.0) > extent.max():
            out.warnings.append("the model origin lies far outside the part (the poses refer to it; --center "
                                "moves it, for models without poses only)")
    return out


def write_imported(models_dir: str | Path, items: list[ImportedMesh], overwrite: bool = False) -> list[Path]:
    """Write each mesh as MODELS_DIR/obj_XXXXXX.ply (binary PLY, atomically). An existing file is
    an error unless ``overwrite`` (checked for all before anything is written)."""
    models_dir = Path(models_dir)
    paths = [bop.model_path(models_dir, it.obj_id) for it in items]
    if not overwrite:
        existing = [p for p in paths if p.exists()]
        if existing:
            raise FormatError("exists (pass --overwrite to replace it)", path=existing[0])
    for it, p in zip(items, paths):
        bop.write_model(p, it.mesh)
    return paths
