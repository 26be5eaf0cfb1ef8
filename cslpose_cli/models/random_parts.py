"""Random procedural CAD parts with known symmetry: `cslpose models random N --out DIR --seed S`.

Parts of the kinds our users have, built from the built-in set's closed pieces (revolved profiles
of 48 sections, boxes, extruded plates with holes, regular prisms), so every stated symmetry maps
the mesh's vertices onto its vertices:

| family | symmetry (canonical frame: axis z through the origin) |
|---|---|
| shaft | continuous: a solid revolved profile with steps, grooves and chamfers |
| bushing | continuous: a bored revolved profile (flange, pulley, spacer) |
| bolt flange | n-fold (2, 3, 4, 6): a revolved disc with n bosses, pins or radial ribs on one face |
| prism | n-fold (3, 4, 6): a regular n-gon plate or nut with a hub on one face |
| plate | 2- or 4-fold: a rectangular / square plate with holes and a block or bosses on top |
| lever | none: one of the above with a single off-axis feature, or a plate with an end wall |

Features sit on one face only, so no part has a flip (a 2-fold rotation perpendicular to its
axis) it does not state. Each part is then placed in its model frame by a random rotation (axis
along z, along x or y, or any direction) and, for some symmetric parts, a shift that puts the
axis off the model origin (like T-LESS 25/26). Every part is verified with the detector of
`cslpose models info --check` (:func:`cslpose_cli.models.symmetry.check_mesh`): a part whose
mesh has another symmetry group than the stated one is redrawn (attempt 2, 3, ...), so the
output is a function of the seed alone.

Mix of symmetry classes (:data:`CLASS_MIX`): continuous 25 %, 2-fold 20 %, 3-fold 10 %, 4-fold 15 %,
6-fold 10 %, none 20 %; axis z 50 %, x or y 20 %, any direction 30 %; off the origin: 25 % of the
symmetric parts. Sizes: diameters of about 50-220 mm (T-LESS: 40-380).
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Iterator

import numpy as np

from ..bop import ModelInfo, model_path, write_model, write_models_info
from ..errors import FormatError, GeometryError
from ..fileio import write_text_atomic
from ..geometry.symmetry import SymmetrySpec
from .builtin import SECTIONS, _box, _plate, _revolve, _rotation, _translation, _union, model_info_of

CLASS_MIX = {0: 0.25, 2: 0.20, 3: 0.10, 4: 0.15, 6: 0.10, 1: 0.20}  # order -> share (0 continuous, 1 none)
AXIS_MIX = {"z": 0.5, "x or y": 0.2, "any": 0.3}
OFFSET_SHARE = 0.25
MAX_ATTEMPTS = 20
MANIFEST = "random_parts.json"
_Z = np.array([0.0, 0.0, 1.0])


@dataclass
class RandomPart:
    """One generated part: mesh (trimesh, mm, model frame), its symmetry (model frame), the family
    that made it, and the attempt (1 = first draw) that passed verification."""

    obj_id: int
    family: str
    symmetry: SymmetrySpec
    mesh: object
    attempt: int = 1

    def model_info(self) -> ModelInfo:
        """models_info entry: BOP diameter and extents, the symmetry in BOP's convention."""
        return model_info_of(self.mesh, self.symmetry)

    def manifest_entry(self) -> dict:
        s = self.symmetry
        return {"family": self.family, "order": int(s.order), "axis": [round(float(v), 9) for v in s.axis],
                "center": [round(float(v), 6) for v in s.center], "attempt": self.attempt,
                "faces": int(len(self.mesh.faces))}


# ----------------------------------------------------------------------------------------------
# Families (canonical frame: symmetry axis z through the origin; R = a size in mm)


def _profile(rng: np.random.Generator, R: float, length: float, bore: float = 0.0) -> list[tuple[float, float]]:
    """A revolved (radius, z) outline from z = 0 to ``length``: 1-4 steps of radius, grooves and
    chamfers of other sizes at the two ends (so the outline is not its own mirror image).
    ``bore`` > 0: the outline of a ring (closed by the bore); else it starts and ends on the axis."""
    n = int(rng.integers(1, 5))
    cuts = np.sort(rng.uniform(0.15, 0.85, n - 1)) * length
    zs = np.concatenate([[0.0], cuts, [length]])
    lo = bore + 0.25 * (R - bore) if bore else 0.35 * R
    radii = rng.uniform(lo, R, n)
    radii[int(rng.integers(n))] = R  # the widest step is R
    c0, c1 = rng.uniform(0.02, 0.12, 2) * R  # end chamfers of different sizes
    c1 = c1 if abs(c1 - c0) > 0.03 * R else c0 + 0.05 * R
    pts: list[tuple[float, float]] = [(bore, 0.0)]
    for k in range(n):
        r, z0, z1 = radii[k], zs[k], zs[k + 1]
        c_lo = min(c0, 0.3 * (r - bore), 0.3 * (z1 - z0)) if k == 0 else 0.0
        c_hi = min(c1, 0.3 * (r - bore), 0.3 * (z1 - z0)) if k == n - 1 else 0.0
        pts += [(r - c_lo, z0), (r, z0 + c_lo)]
        if z1 - z0 > 0.3 * R and rng.random() < 0.5:  # a groove in this step
            w, d = rng.uniform(0.05, 0.12) * R, rng.uniform(0.06, 0.15) * (r - bore)
            zm = z0 + rng.uniform(0.3, 0.7) * (z1 - z0)
            pts += [(r, zm - w), (r - d, zm - w), (r - d, zm + w), (r, zm + w)]
        pts += [(r, z1 - c_hi), (r - c_hi, z1)]
    pts.append((bore, length))
    clean = [pts[0]]
    for p in pts[1:]:  # drop repeated points (zero chamfers, equal neighbouring radii)
        if abs(p[0] - clean[-1][0]) > 1e-6 or abs(p[1] - clean[-1][1]) > 1e-6:
            clean.append(p)
    return clean


def _shaft(rng, R):
    length = R * rng.uniform(1.6, 4.0)
    return _revolve(_profile(rng, R, length))


def _bushing(rng, R):
    length = R * rng.uniform(0.3, 1.5)
    bore = R * rng.uniform(0.2, 0.55)
    return _revolve(_profile(rng, R, length, bore=bore), closed=True)


def _on_circle(piece, n: int, radius: float, z: float, phase: float = 0.0) -> list:
    """n copies of ``piece`` (built at the origin) at angles phase + 2 pi k / n on a circle at height z."""
    out = []
    for k in range(n):
        a = phase + 2 * math.pi * k / n
        p = piece.copy()
        p.apply_transform(_rotation(_Z, a) @ _translation((radius, 0.0, z)))
        out.append(p)
    return out


def _boss(rng, r: float, h: float):
    import trimesh

    if rng.random() < 0.5:
        return trimesh.creation.annulus(r_min=r * rng.uniform(0.35, 0.6), r_max=r, height=h, sections=SECTIONS)
    return trimesh.creation.cylinder(radius=r, height=h, sections=SECTIONS)


def _bolt_flange(rng, R, n: int):
    t = R * rng.uniform(0.15, 0.35)
    disc = _disc(rng, R, t)
    rc = R * rng.uniform(0.55, 0.8)
    kind = rng.choice(["bosses", "ribs", "lugs"])
    pieces = []
    if kind == "bosses":
        r = min(R * rng.uniform(0.1, 0.2), 0.8 * rc * math.sin(math.pi / n))
        h = R * rng.uniform(0.15, 0.45)
        pieces = _on_circle(_boss(rng, r, h), n, rc, t + h / 2)
    elif kind == "ribs":
        w, h = R * rng.uniform(0.06, 0.14), R * rng.uniform(0.15, 0.4)
        r0 = R * 0.3
        rib = _box((r0, -w / 2, 0.0), (R * 0.95, w / 2, h))
        pieces = _on_circle(rib, n, 0.0, t)
        hub = _revolve([(0, t), (r0 * 1.2, t), (r0 * 1.2, t + h * 1.3), (0, t + h * 1.3)])
        pieces.append(hub)
    else:  # lugs sticking out of the rim, with a boss each
        w = R * rng.uniform(0.2, 0.35)
        lug = _box((0.7 * R, -w / 2, 0.0), (1.3 * R, w / 2, t))
        pieces = _on_circle(lug, n, 0.0, 0.0)
        pieces += _on_circle(_boss(rng, 0.4 * w, t * 1.5), n, 1.15 * R, t * 1.75)
    return _union(disc, *pieces)


def _disc(rng, R, t):
    """A flat revolved disc 0..t (bored or not), chamfered on its top edge only."""
    c = min(R * rng.uniform(0.02, 0.08), 0.4 * t)
    if rng.random() < 0.5:
        b = R * rng.uniform(0.15, 0.3)
        return _revolve([(b, 0), (R, 0), (R, t - c), (R - c, t), (b, t)], closed=True)
    return _revolve([(0, 0), (R, 0), (R, t - c), (R - c, t), (0, t)])


def _prism(rng, R, n: int):
    import trimesh

    t = R * rng.uniform(0.2, 0.6)
    if rng.random() < 0.4:  # a nut-like n-gon with a short ring on one face
        outer = trimesh.creation.cylinder(radius=R, height=t, sections=n)
        outer.apply_translation((0, 0, t / 2))
        bore = R * rng.uniform(0.3, 0.5) * math.cos(math.pi / n)
        hub = _revolve([(bore * 0.9, t), (bore * 1.5, t), (bore * 1.5, t * 1.6), (bore * 0.9, t * 1.6)], closed=True)
        return _union(outer, hub)
    plate = trimesh.creation.cylinder(radius=R, height=t, sections=n)
    plate.apply_translation((0, 0, t / 2))
    rh = R * rng.uniform(0.25, 0.45) * math.cos(math.pi / n)
    h = R * rng.uniform(0.3, 1.0)
    hub = _revolve(_profile(rng, rh, h, bore=rh * rng.uniform(0.3, 0.6)), closed=True)
    hub.apply_translation((0, 0, t))
    pieces = [plate, hub]
    if rng.random() < 0.5:  # pins at the corners
        pins = _on_circle(_boss(rng, 0.08 * R, 0.4 * t), n, 0.75 * R, t + 0.2 * t)
        pieces += pins
    return _union(*pieces)


def _plate_part(rng, R, n: int):
    """A plate 2- or 4-fold about z: a grid symmetric under a half (quarter) turn, holes in
    cells that map onto each other, a block or bosses on top."""
    a = R * rng.uniform(0.7, 1.0)
    b = a if n == 4 else a * rng.uniform(0.45, 0.8)
    t = R * rng.uniform(0.1, 0.25)
    fx, fy = rng.uniform(0.15, 0.3), rng.uniform(0.15, 0.3)
    fy = fx if n == 4 else fy
    xe = [-a, -a * (1 - 2 * fx), a * (1 - 2 * fx), a]
    ye = [-b, -b * (1 - 2 * fy), b * (1 - 2 * fy), b]
    cell = min(xe[1] - xe[0], ye[1] - ye[0])
    hr = cell * rng.uniform(0.2, 0.38)
    holes = {(0, 0): hr, (2, 2): hr} if n == 2 and rng.random() < 0.5 else {(0, 0): hr, (2, 2): hr, (0, 2): hr,
                                                                            (2, 0): hr}
    if rng.random() < 0.5:
        holes[(1, 1)] = min(xe[2] - xe[1], ye[2] - ye[1]) * rng.uniform(0.15, 0.35)
    plate = _plate(xe, ye, holes, 0.0, t, k=6)
    top = []
    if n == 4 or rng.random() < 0.5:
        r = min(xe[2], ye[2]) * rng.uniform(0.4, 0.8)
        top.append(_revolve([(0, t), (r, t), (r, t + r * 0.8), (0, t + r * 0.8)]) if (1, 1) not in holes else
                   _revolve([(holes[(1, 1)], t), (holes[(1, 1)] * 1.6, t), (holes[(1, 1)] * 1.6, t + R * 0.4),
                             (holes[(1, 1)], t + R * 0.4)], closed=True))
    else:
        w, h = xe[2] * rng.uniform(0.6, 0.95), R * rng.uniform(0.15, 0.4)
        top.append(_box((-w, -ye[2] * 0.5, t), (w, ye[2] * 0.5, t + h)))
    if n == 2 and rng.random() < 0.5:
        top += _on_circle(_boss(rng, 0.1 * R, 0.3 * R), 2, xe[2] * 0.8, t + 0.15 * R)
    return _union(plate, *top)


def _lever(rng, R):
    """No symmetry: a symmetric base with one feature off its axis, or an angle plate."""
    import trimesh

    base_kind = rng.choice(["shaft", "bushing", "plate"])
    if base_kind == "plate":
        a, b, t = R, R * rng.uniform(0.3, 0.6), R * rng.uniform(0.1, 0.2)
        xe = [-a, -a * 0.6, a * 0.4, a]
        plate = _plate(xe, [-b, b], {(2, 0): 0.5 * min(0.6 * a, 2 * b) * rng.uniform(0.4, 0.8)}, 0.0, t)
        wall = _box((-a, -b, t), (-a + t, b, t + R * rng.uniform(0.4, 0.9)))
        boss = trimesh.creation.cylinder(radius=0.15 * R, height=0.3 * R, sections=SECTIONS)
        boss.apply_translation((rng.uniform(-0.3, 0.1) * a, rng.uniform(0.2, 0.5) * b, t + 0.15 * R))
        return _union(plate, wall, boss)
    base = _shaft(rng, R * 0.7) if base_kind == "shaft" else _bushing(rng, R)
    zmax = float(base.vertices[:, 2].max())
    r = float(np.hypot(base.vertices[:, 0], base.vertices[:, 1]).max())
    if rng.random() < 0.5:  # a key / lug sticking out sideways
        h = zmax * rng.uniform(0.2, 0.5)
        z0 = zmax * rng.uniform(0.1, 0.4)
        feat = _box((0.6 * r, -0.12 * R, z0), (r + 0.4 * R, 0.12 * R, z0 + h))
    else:  # an off-axis pin on the top face
        feat = trimesh.creation.cylinder(radius=0.12 * R, height=0.4 * R, sections=SECTIONS)
        feat.apply_translation((0.6 * r, 0.0, zmax + 0.2 * R - 1e-3))
    return _union(base, feat)


def _canonical(rng: np.random.Generator, order: int):
    """(family, mesh) with symmetry ``order`` about z through the origin (canonical frame)."""
    R = float(rng.uniform(25.0, 80.0))
    if order == 0:
        return ("shaft", _shaft(rng, R)) if rng.random() < 0.5 else ("bushing", _bushing(rng, R))
    if order == 1:
        return "lever", _lever(rng, R)
    families = ["bolt flange"] + (["prism"] if order in (3, 4, 6) else []) + (["plate"] if order in (2, 4) else [])
    family = str(rng.choice(families))
    make = {"bolt flange": _bolt_flange, "prism": _prism, "plate": _plate_part}[family]
    return family, make(rng, R, order)


# ----------------------------------------------------------------------------------------------
# Placement in the model frame, drawing, verification


def _axis_rotation(rng: np.random.Generator) -> np.ndarray:
    """(3, 3) rotation taking the canonical z axis to the model's axis (a random spin about it first)."""
    from scipy.spatial.transform import Rotation

    spin = Rotation.from_rotvec(_Z * rng.uniform(0, 2 * math.pi))
    mode = rng.choice(list(AXIS_MIX), p=list(AXIS_MIX.values()))
    if mode == "z":
        tilt = Rotation.identity() if rng.random() < 0.8 else Rotation.from_rotvec([math.pi, 0, 0])
    elif mode == "x or y":
        tilt = Rotation.from_rotvec([0, math.pi / 2, 0]) if rng.random() < 0.5 else Rotation.from_rotvec(
            [-math.pi / 2, 0, 0])
    else:
        tilt = Rotation.random(random_state=int(rng.integers(2**31)))
    return (tilt * spin).as_matrix()


def _signed(axis: np.ndarray) -> np.ndarray:
    """The axis with its largest component positive (SymmetrySpec's convention)."""
    a = axis / np.linalg.norm(axis)
    return -a if a[int(np.argmax(np.abs(a)))] < 0 else a


def draw_part(seed: int, index: int, attempt: int = 1, order: int | None = None) -> RandomPart:
    """Part ``index`` (obj_id index + 1) of seed ``seed``, draw number ``attempt``, unverified.
    ``order``: force a symmetry class (0 continuous, 1 none, n-fold) instead of drawing it."""
    rng = np.random.default_rng([seed, index, attempt])
    if order is None:
        order = int(rng.choice(list(CLASS_MIX), p=list(CLASS_MIX.values())))
    else:
        rng.random()  # keep the stream of a forced draw like a drawn one
    family, mesh = _canonical(rng, order)
    lo, hi = mesh.bounds
    mesh.apply_translation((0.0, 0.0, -(lo[2] + hi[2]) / 2))  # origin on the axis, mid-height
    R = _axis_rotation(rng)
    T = np.eye(4)
    T[:3, :3] = R
    axis = R @ _Z
    shift = np.zeros(3)
    if order != 1 and rng.random() < OFFSET_SHARE:
        perp = np.cross(axis, rng.normal(size=3))
        perp /= np.linalg.norm(perp)
        shift = perp * rng.uniform(0.05, 0.2) * float(np.linalg.norm(hi - lo))
    elif order == 1:
        c = (lo + hi) / 2
        shift = -(R @ np.array([c[0], c[1], 0.0]))  # a part without symmetry: origin at its box centre
    T[:3, 3] = shift
    mesh.apply_transform(T)
    sym = SymmetrySpec() if order == 1 else SymmetrySpec(order, _signed(axis), shift - np.dot(shift, axis) * axis)
    return RandomPart(index + 1, family, sym, mesh, attempt)


def verified_part(seed: int, index: int, order: int | None = None) -> RandomPart:
    """The first draw of part ``index`` whose mesh has exactly its stated symmetry group (the check
    of `cslpose models info --check`). GeometryError after MAX_ATTEMPTS failed draws."""
    from .symmetry import check_mesh

    for attempt in range(1, MAX_ATTEMPTS + 1):
        part = draw_part(seed, index, attempt, order)
        _, _, problems = check_mesh(part.mesh.vertices, part.mesh.faces, part.model_info())
        if not problems:
            return part
    raise GeometryError(f"part {index + 1} of seed {seed}: no draw had its stated symmetry in {MAX_ATTEMPTS} attempts")


def _work(args: tuple[int, int, str]) -> tuple[int, dict]:
    """Worker job: make, verify and write part ``index`` (mesh file + its record); returns (obj_id, record)."""
    seed, index, models_dir = args
    part = verified_part(seed, index)
    d = Path(models_dir)
    write_model(model_path(d, part.obj_id), part.mesh)
    rec = {"seed": seed, "info": _info_json(part.model_info()), "part": part.manifest_entry()}
    write_text_atomic(_record_path(d, part.obj_id), json.dumps(rec))
    return part.obj_id, rec


def _record_path(models_dir: Path, obj_id: int) -> Path:
    return models_dir / ".cslpose_records" / f"obj_{obj_id:06d}.json"


def _info_json(info: ModelInfo) -> dict:
    return {"diameter": info.diameter, "min_xyz": list(map(float, info.min_xyz)),
            "size_xyz": list(map(float, info.size_xyz)),
            "symmetries_discrete": [np.asarray(M, float).tolist() for M in info.symmetries_discrete],
            "symmetries_continuous": [[list(map(float, a)), list(map(float, o))] for a, o in info.symmetries_continuous]}


def _info_from_json(d: dict) -> ModelInfo:
    return ModelInfo(d["diameter"], np.array(d["min_xyz"]), np.array(d["size_xyz"]),
                     [np.array(M) for M in d["symmetries_discrete"]],
                     [(np.array(a), np.array(o)) for a, o in d["symmetries_continuous"]])


def write_random_parts(n: int, out_dir: str | Path, seed: int, workers: int = 1) -> Iterator[int]:
    """Write ``n`` verified random parts as a BOP models folder ``OUT/models/`` (obj_000001.ply ...,
    models_info.json) plus ``OUT/models/random_parts.json`` (family and symmetry of each part),
    yielding obj_ids as parts finish. Resumable: a part whose mesh and record exist is kept
    (``models/.cslpose_records/``); the JSON files are written last, atomically."""
    from ..batch import run_jobs

    models = Path(out_dir) / "models"
    models.mkdir(parents=True, exist_ok=True)
    records: dict[int, dict] = {}
    todo = []
    for index in range(n):
        rp = _record_path(models, index + 1)
        if rp.is_file() and model_path(models, index + 1).is_file():
            records[index + 1] = json.loads(rp.read_text(encoding="utf-8"))
            if records[index + 1].get("seed") != seed:
                raise FormatError(f"holds parts of seed {records[index + 1].get('seed')}, not {seed}: choose another "
                                  "--out (or the same seed to resume)", path=models)
        else:
            todo.append((seed, index, str(models)))
    for obj_id in records:
        yield obj_id
    for obj_id, rec in run_jobs(todo, _work, _noop, (), workers):
        records[obj_id] = rec
        yield obj_id
    write_models_info(models / "models_info.json", {i: _info_from_json(records[i]["info"]) for i in sorted(records)})
    manifest = {"seed": seed, "count": n, "class_mix": {str(k): v for k, v in CLASS_MIX.items()},
                "parts": {str(i): records[i]["part"] for i in sorted(records)}}
    write_text_atomic(models / MANIFEST, json.dumps(manifest, indent=1))


def _noop() -> None:
    pass


def class_name(order: int) -> str:
    """A symmetry order as a class name: "continuous" (0), "none" (1), "4-fold"."""
    return {0: "continuous", 1: "none"}.get(order, f"{order}-fold")


def contact_sheet(models_dir: str | Path, path: str | Path, count: int = 24, tile: int = 160) -> Path:
    """A PNG grid of the first ``count`` parts of a random models folder, each rendered shaded from
    an oblique view and labelled with its obj_id, family and symmetry (from random_parts.json)."""
    import cv2

    from .. import bop
    from ..render.renderer import Instance, Renderer

    models_dir = Path(models_dir)
    manifest = json.loads((models_dir / MANIFEST).read_text(encoding="utf-8"))["parts"]
    ids = sorted(int(k) for k in manifest)[:count]
    cols = min(6, len(ids))
    rows = (len(ids) + cols - 1) // cols
    sheet = np.full((rows * tile, cols * tile), 255, np.uint8)
    r = Renderer(tile, tile)
    from scipy.spatial.transform import Rotation

    R = Rotation.from_euler("xz", [-60, 30], degrees=True).as_matrix()
    for k, obj_id in enumerate(ids):
        mesh = bop.read_model(bop.model_path(models_dir, obj_id))
        r.add_model(obj_id, mesh)
        c = mesh.bounds.mean(0)
        d = float(np.linalg.norm(mesh.extents))
        f = tile * 1.2
        K = np.array([[f, 0, tile / 2], [0, f, tile / 2], [0, 0, 1]])
        t = np.array([0.0, 0.0, 1.4 * d]) - R @ c
        img = r.render_scene(K, [Instance(obj_id, R, t)], shade=True).gray
        e = manifest[str(obj_id)]
        label = f"{obj_id} {e['family']}, {class_name(e['order'])}"
        img = img.copy()
        cv2.putText(img, label, (3, tile - 6), cv2.FONT_HERSHEY_SIMPLEX, 0.36, 255, 1, cv2.LINE_AA)
        y, x = divmod(k, cols)
        sheet[y * tile:(y + 1) * tile, x * tile:(x + 1) * tile] = img
    bop.write_image(path, sheet)
    return Path(path)


__all__ = ["RandomPart", "draw_part", "verified_part", "write_random_parts", "contact_sheet", "class_name",
           "CLASS_MIX", "MANIFEST"]
