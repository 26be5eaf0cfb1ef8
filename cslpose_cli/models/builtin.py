"""The built-in object set: six procedural CAD parts (mm) spanning T-LESS's symmetry classes.

| obj_id | name | symmetry (model frame) |
|---|---|---|
| 1 | grooved shaft | continuous about z |
| 2 | bridge bracket | 2-fold about z |
| 3 | z-connector | 2-fold about y |
| 4 | square flange with bore | 4-fold about z |
| 5 | offset twin-boss housing | 2-fold about an axis parallel to z through (-8, 3, 0) (like T-LESS 25/26) |
| 6 | angle lever | none |

Every part is a union of closed, exactly symmetric pieces (revolved profiles with a multiple of 4
sections, boxes, extruded plates with holes), so each listed symmetry maps the mesh's vertices onto
its vertices (tested in ``tests/models/test_builtin.py``). Sizes are T-LESS-like (diameters 110-140 mm),
meshes a few thousand faces (fast on a CPU). Use :func:`builtin_objects` for the list with its
:class:`SymmetrySpec` and :func:`write_builtin` to write ``models/``, ``models_eval/`` and
``models_info.json`` (symmetries in BOP's convention).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import numpy as np

from ..bop import ModelInfo, model_path, write_model, write_models_info
from ..errors import CslposeError
from ..geometry.mesh import basic_model_info
from ..geometry.symmetry import SymmetrySpec, spec_to_bop

SECTIONS = 48  # of revolved parts: a multiple of 4, so 2- and 4-fold rotations map vertices onto vertices
_Z = np.array([0.0, 0.0, 1.0])
_Y = np.array([0.0, 1.0, 0.0])


# ----------------------------------------------------------------------------------------------
# Mesh pieces (all closed, outward normals, mm)


def _revolve(profile: list[tuple[float, float]], *, closed: bool = False):
    """Revolve a (radius, z) polyline about the z axis (SECTIONS sections, first at +x).

    ``closed``: the profile is a closed loop off the axis (a ring); otherwise it starts and ends on
    the axis."""
    import trimesh

    pts = np.asarray(profile, dtype=np.float64)
    if closed:
        pts = np.vstack([pts, pts[:1]])
    mesh = trimesh.creation.revolve(pts, sections=SECTIONS)
    if mesh.volume < 0:
        mesh.invert()
    return mesh


def _box(lo, hi):
    import trimesh

    lo, hi = np.asarray(lo, float), np.asarray(hi, float)
    return trimesh.creation.box(extents=hi - lo, transform=_translation((lo + hi) / 2))


def _translation(t) -> np.ndarray:
    T = np.eye(4)
    T[:3, 3] = t
    return T


def _rotation(axis, angle: float) -> np.ndarray:
    import trimesh

    return trimesh.transformations.rotation_matrix(angle, axis)


def _plate(x_edges, y_edges, holes: dict[tuple[int, int], float], z0: float, z1: float, k: int = 6):
    """An extruded rectangle z0..z1 over a grid of cells with round holes centred in some cells.

    x_edges, y_edges: cell boundaries (mm); holes: {(i, j): radius} for cell x_edges[i..i+1] x
    y_edges[j..j+1}; k: boundary points per cell edge (shared by neighbours, so no cracks). Plain
    cells are fans from their centre; holed cells rings from the cell boundary to the circle.
    Symmetric grids give exactly symmetric meshes.
    """
    import trimesh

    index: dict[tuple[float, float], int] = {}
    pts2: list[tuple[float, float]] = []

    def vid(p) -> int:
        key = (round(float(p[0]), 9), round(float(p[1]), 9))
        if key not in index:
            index[key] = len(pts2)
            pts2.append(key)
        return index[key]

    tris: list[tuple[int, int, int]] = []
    s = np.arange(k) / k
    for i in range(len(x_edges) - 1):
        for j in range(len(y_edges) - 1):
            x0, x1, y0, y1 = x_edges[i], x_edges[i + 1], y_edges[j], y_edges[j + 1]
            loop = np.concatenate([  # counter-clockwise seen from +z
                np.stack([x0 + s * (x1 - x0), np.full(k, y0)], 1), np.stack([np.full(k, x1), y0 + s * (y1 - y0)], 1),
                np.stack([x1 - s * (x1 - x0), np.full(k, y1)], 1), np.stack([np.full(k, x0), y1 - s * (y1 - y0)], 1)])
            c = np.array([(x0 + x1) / 2, (y0 + y1) / 2])
            outer = [vid(p) for p in loop]
            n = len(outer)
            if (i, j) in holes:
                d = loop - c
                circle = c + holes[(i, j)] * d / np.linalg.norm(d, axis=1, keepdims=True)
                inner = [vid(p) for p in circle]
                for a in range(n):
                    b = (a + 1) % n
                    tris += [(outer[a], outer[b], inner[b]), (outer[a], inner[b], inner[a])]
            else:
                ci = vid(c)
                tris += [(ci, outer[a], outer[(a + 1) % n]) for a in range(n)]
    p2 = np.asarray(pts2)
    m = len(p2)
    verts = np.vstack([np.column_stack([p2, np.full(m, z1)]), np.column_stack([p2, np.full(m, z0)])])
    t = np.asarray(tris)
    faces = [t, t[:, ::-1] + m]  # top (+z), bottom (-z)
    # Walls along edges used by one triangle only (outer boundary and holes), outward.
    edges = np.concatenate([t[:, [0, 1]], t[:, [1, 2]], t[:, [2, 0]]])
    key = np.sort(edges, axis=1)
    _, inv, counts = np.unique(key, axis=0, return_inverse=True, return_counts=True)
    border = edges[counts[inv.ravel()] == 1]
    a, b = border[:, 0], border[:, 1]
    faces += [np.stack([a + m, b + m, b], 1), np.stack([a + m, b, a], 1)]
    return trimesh.Trimesh(verts, np.concatenate(faces), process=False)


def _union(*parts, shift=(0.0, 0.0, 0.0)):
    import trimesh

    mesh = trimesh.util.concatenate(list(parts))
    mesh.apply_translation(shift)
    return mesh


# ----------------------------------------------------------------------------------------------
# The six parts


def _grooved_shaft():
    profile = [(0, 0), (14, 0), (16, 2), (16, 20), (28, 20), (28, 28), (16, 28), (16, 45), (13, 47), (13, 51),
               (16, 53), (16, 70), (13, 72), (13, 76), (16, 78), (16, 100), (12, 108), (0, 108)]
    return _union(_revolve(profile), shift=(0, 0, -54))


def _bridge_bracket():
    import trimesh

    plate = _plate([-60, -45, -25, 25, 45, 60], [-30, -10, 10, 30], {(1, 1): 5.5, (3, 1): 5.5}, 0, 8)
    block = _box((-25, -12, 8), (25, 12, 28))
    bar = trimesh.creation.cylinder(radius=8, height=64, sections=SECTIONS)  # along x, over the block
    bar.apply_transform(_translation((0, 0, 30)) @ _rotation(_Y, np.pi / 2))
    return _union(plate, block, bar, shift=(0, 0, -19))


def _z_connector():
    import trimesh

    body = _box((-25, -20, -10), (25, 20, 10))
    arm = _plate([20, 50], [-20, 20], {(0, 0): 7.0}, 10, 22)
    lug = _box((44, -20, -10), (50, 20, 10))  # end lug under the arm
    twin = _rotation(_Y, np.pi)
    arm_b, lug_b = arm.copy(), lug.copy()
    arm_b.apply_transform(twin)
    lug_b.apply_transform(twin)
    pin = trimesh.creation.cylinder(radius=7, height=64, sections=SECTIONS)  # along y through the origin
    pin.apply_transform(_rotation(np.array([1.0, 0, 0]), np.pi / 2))
    return _union(body, arm, lug, arm_b, lug_b, pin)


def _square_flange():
    e = [-45, -35, -25, 25, 35, 45]
    holes = {(1, 1): 4.5, (1, 3): 4.5, (3, 1): 4.5, (3, 3): 4.5, (2, 2): 10.0}
    plate = _plate(e, e, holes, 0, 10, k=8)
    tube = _revolve([(10, 10), (20, 10), (20, 30), (17, 32), (17, 36), (20, 38), (20, 45), (10, 45)], closed=True)
    return _union(plate, tube, shift=(0, 0, -22))


def _offset_housing():
    import trimesh

    plate = _plate([-55, -45, -25, 25, 45, 55], [-25, -8, 8, 25], {(1, 1): 6.0, (3, 1): 6.0}, 0, 10)
    bosses = []
    for x in (-35.0, 35.0):
        b = trimesh.creation.annulus(r_min=6, r_max=11, height=18, sections=SECTIONS)
        b.apply_translation((x, 0, 19))
        bosses.append(b)
    rib = _box((-20, -5, 10), (20, 5, 22))
    # The whole part is 2-fold about z through its own centre; the model origin is elsewhere, so the
    # axis passes through (-8, 3, 0) in the model frame (BOP: t = c - R c = (-16, 6, 0)).
    return _union(plate, *bosses, rib, shift=(-8, 3, -14))


def _angle_lever():
    import trimesh

    plate = _plate([-50, -34, -18, 25, 45, 50], [-20, -10, 10, 20], {(3, 1): 6.0}, 0, 8)
    wall = _box((-50, -20, 8), (-42, 20, 55))
    gusset = _box((-42, -3, 8), (-20, 3, 30))
    boss = trimesh.creation.cylinder(radius=9, height=18, sections=SECTIONS)
    boss.apply_translation((5, 8, 17))
    return _union(plate, wall, gusset, boss, shift=(5, 0, -25))


@dataclass(frozen=True)
class BuiltinObject:
    """One built-in part: its obj_id, a short name, a description and its symmetry (model frame)."""

    obj_id: int
    name: str
    description: str
    symmetry: SymmetrySpec
    make: Callable[[], object]

    def mesh(self):
        """The part as a ``trimesh.Trimesh`` (mm, model frame); freshly built on every call."""
        return self.make()


_OBJECTS = (
    BuiltinObject(1, "grooved shaft", "shaft with a collar, two grooves and chamfered ends",
                  SymmetrySpec(0, _Z, np.zeros(3)), _grooved_shaft),
    BuiltinObject(2, "bridge bracket", "plate with two holes, a block and a cross bar on top",
                  SymmetrySpec(2, _Z, np.zeros(3)), _bridge_bracket),
    BuiltinObject(3, "z-connector", "body with a through pin and two holed arms, one up, one down",
                  SymmetrySpec(2, _Y, np.zeros(3)), _z_connector),
    BuiltinObject(4, "square flange", "square flange with four bolt holes and a grooved bored tube",
                  SymmetrySpec(4, _Z, np.zeros(3)), _square_flange),
    BuiltinObject(5, "offset housing", "holed plate with two tubular bosses; axis off the model origin",
                  SymmetrySpec(2, _Z, np.array([-8.0, 3.0, 0.0])), _offset_housing),
    BuiltinObject(6, "angle lever", "plate with one hole, an end wall, a gusset and an off-centre boss",
                  SymmetrySpec(), _angle_lever),
)


def builtin_objects() -> list[BuiltinObject]:
    """The built-in parts, by obj_id."""
    return list(_OBJECTS)


def builtin_object(obj_id: int) -> BuiltinObject:
    for o in _OBJECTS:
        if o.obj_id == obj_id:
            return o
    raise CslposeError(f"no built-in object {obj_id} (the built-in ids are 1-{len(_OBJECTS)})")


def builtin_model_info(obj: BuiltinObject, mesh=None) -> ModelInfo:
    """models_info entry of a part: BOP diameter and extents, symmetries in BOP's convention."""
    return model_info_of(obj.mesh() if mesh is None else mesh, obj.symmetry)


def model_info_of(mesh, symmetry: SymmetrySpec) -> ModelInfo:
    """models_info entry of a mesh with a known symmetry: BOP diameter and extents, the symmetry in
    BOP's convention (rounded to 1e-12, so files show 0 and 1 as such)."""
    info = basic_model_info(np.asarray(mesh.vertices))
    disc, cont = spec_to_bop(symmetry)
    clean = lambda a: np.round(np.asarray(a, float), 12) + 0.0  # noqa: E731  (no -0.0 or 1e-16 noise)
    info.symmetries_discrete = [clean(M) for M in disc]
    info.symmetries_continuous = [(clean(a), clean(o)) for a, o in cont]
    return info


def write_builtin(out_dir: str | Path, *, obj_ids: list[int] | None = None) -> Path:
    """Write the built-in set as a BOP dataset's models: ``OUT/models/`` and ``OUT/models_eval/``
    (identical meshes: obj_{id:06d}.ply + models_info.json each). Returns ``OUT``.

    Files are written atomically; existing files of the same names are replaced (they are
    generated, deterministic content).
    """
    out = Path(out_dir)
    objs = [builtin_object(i) for i in obj_ids] if obj_ids else builtin_objects()
    infos = {}
    meshes = {}
    for o in objs:
        meshes[o.obj_id] = o.mesh()
        infos[o.obj_id] = builtin_model_info(o, meshes[o.obj_id])
    for sub in ("models", "models_eval"):
        d = out / sub
        d.mkdir(parents=True, exist_ok=True)
        for obj_id, mesh in meshes.items():
            write_model(model_path(d, obj_id), mesh)
        write_models_info(d / "models_info.json", infos)
    return out


__all__ = ["BuiltinObject", "builtin_objects", "builtin_object", "builtin_model_info", "model_info_of", "write_builtin",
           "SECTIONS"]
