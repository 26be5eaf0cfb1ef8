"""The symmetry model: BOP symmetry annotations -> one cyclic group about one axis.

Two views of an object's symmetries live here, and nowhere else:

* :class:`SymmetrySpec` — what csl needs: the order n (1 = none, n >= 2 discrete, 0 = continuous),
  a unit axis and a point on it, in the model frame (mm). Built by :func:`symmetry_from_info` from a
  ``models_info.json`` entry with any axis direction and any offset.
* :func:`eval_symmetry_transforms` — what BOP scoring needs: the toolkit's expansion (identity +
  listed discrete, continuous sampled at ceil(pi / step) angles, all compositions).

Conventions: a BOP discrete symmetry (R, t) maps p -> R p + t and is a rotation about the line
through c with (I - R) c = t; we take c as the point of that line closest to the model origin.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from ..bop import ModelInfo
from ..errors import SymmetryError
from .rotations import axis_angle_to_matrix, canonical_axis, frame_about_axis, matrix_to_axis_angle

#: Tolerances for validating annotations (BOP files store values rounded to ~6 digits).
ANGLE_TOL = 2e-3  # rad, for axis directions and rotation angles
CENTER_TOL_REL = 2e-3  # times the diameter, for axis offsets


@dataclass(frozen=True)
class SymmetrySpec:
    """A cyclic rotational symmetry about one axis (model frame, mm).

    order: 1 = no symmetry, n >= 2 = n-fold discrete, 0 = continuous.
    axis: (3,) unit direction (sign: largest component positive); z when order is 1.
    center: (3,) mm, the point of the axis closest to the model origin; 0 when order is 1.
    notes: human-readable remarks (e.g. symmetries dropped because the group was not cyclic).
    """

    order: int = 1
    axis: np.ndarray = field(default_factory=lambda: np.array([0.0, 0.0, 1.0]))
    center: np.ndarray = field(default_factory=lambda: np.zeros(3))
    notes: tuple[str, ...] = ()

    @property
    def kind(self) -> str:
        """"none", "discrete" or "continuous"."""
        return "continuous" if self.order == 0 else ("none" if self.order == 1 else "discrete")

    @property
    def frame(self) -> np.ndarray:
        """(3, 3) columns (u, v, a): the deterministic frame in which star angles are measured."""
        return frame_about_axis(self.axis)

    def transforms(self) -> tuple[np.ndarray, np.ndarray]:
        """The group's elements as BOP transforms p -> R p + t: R (n, 3, 3), t (n, 3) mm.

        Identity first. For continuous symmetry this is empty beyond identity (use
        :func:`sample_continuous`); for order 1 it is just the identity.
        """
        n = self.order if self.order >= 2 else 1
        angles = 2.0 * np.pi * np.arange(n) / n
        R = axis_angle_to_matrix(self.axis, angles)
        t = self.center - R @ self.center
        return R, t

    def sample_continuous(self, count: int) -> tuple[np.ndarray, np.ndarray]:
        """``count`` rotations about the axis at angles 2 pi i / count: R (count, 3, 3), t (count, 3)."""
        angles = 2.0 * np.pi * np.arange(count) / count
        R = axis_angle_to_matrix(self.axis, angles)
        return R, self.center - R @ self.center

    def as_dict(self) -> dict:
        return {"class": self.kind, "order": int(self.order), "axis": [float(x) for x in self.axis],
                "point": [float(x) for x in self.center]}


NO_SYMMETRY = SymmetrySpec()


def _closest_point_on_axis(axis: np.ndarray, point: np.ndarray) -> np.ndarray:
    """The point of the line (point + s * axis) closest to the origin."""
    return point - np.dot(point, axis) * axis


def _center_from_transform(R: np.ndarray, t: np.ndarray, axis: np.ndarray) -> np.ndarray:
    """Min-norm solution c of (I - R) c = t, i.e. the axis point closest to the origin.

    (I - R) is singular along the axis; the least-squares min-norm solution lies in the plane
    normal to the axis through the origin.
    """
    c, *_ = np.linalg.lstsq(np.eye(3) - R, t, rcond=1e-9)
    return _closest_point_on_axis(axis, c)


def symmetry_from_info(info: ModelInfo, *, obj_id: int | None = None, path: str | None = None) -> SymmetrySpec:
    """Derive the :class:`SymmetrySpec` of a ``models_info.json`` entry.

    * continuous symmetries win over discrete ones (the continuous axis; other entries are noted);
      several continuous axes (a sphere) -> the first, with a note;
    * discrete symmetries must be rotations (a translation ``t`` means an offset axis) forming a
      closed cyclic group about one axis: the angles must be exactly {2 pi k / n, k = 1..n-1} and
      all axes and centres must agree within the tolerances above, else :class:`SymmetryError`;
    * a group that is not cyclic about one axis (a cube, a box with three 2-fold axes) is reduced
      to its largest single-axis subgroup (ties: the axis listed first), and the dropped
      transforms are listed in ``notes``. csl can only close one symmetry loop per object.

    Raises SymmetryError naming ``path`` and the object when the annotation is inconsistent.
    """
    entry = f"object {obj_id}" if obj_id is not None else None
    tol_c = CENTER_TOL_REL * info.diameter
    notes: list[str] = []

    if info.symmetries_continuous:
        axis, offset = info.symmetries_continuous[0]
        axis = canonical_axis(axis)
        if len(info.symmetries_continuous) > 1:
            notes.append(f"{len(info.symmetries_continuous) - 1} further continuous symmetries ignored "
                         "(csl closes one loop about one axis)")
        if info.symmetries_discrete:
            notes.append(f"{len(info.symmetries_discrete)} discrete symmetries ignored beside the continuous one "
                         "(the group is not cyclic about one axis)")
        return SymmetrySpec(0, axis, _closest_point_on_axis(axis, np.asarray(offset, float)), tuple(notes))

    if not info.symmetries_discrete:
        return NO_SYMMETRY

    # Axis, angle and centre of every listed transform; signed angles about a canonical axis.
    items = []
    for i, M in enumerate(info.symmetries_discrete):
        R, t = M[:3, :3], M[:3, 3]
        ax, ang = matrix_to_axis_angle(R)
        if ang < ANGLE_TOL:
            raise SymmetryError(f"symmetries_discrete[{i}] is the identity (BOP does not list it)", path=path, entry=entry)
        can = canonical_axis(ax)
        if np.dot(can, ax) < 0:
            ang = 2 * np.pi - ang
        # For a pure rotation about a line, t must be normal to the axis.
        if abs(np.dot(t, can)) > tol_c:
            raise SymmetryError(f"symmetries_discrete[{i}] translates along its own rotation axis by "
                                f"{np.dot(t, can):.3g} mm: it is not a rotation, so it cannot be a symmetry",
                                path=path, entry=entry)
        items.append((i, can, float(ang), _center_from_transform(R, t, can)))

    # Group the transforms by axis line (direction and centre).
    groups: list[list[tuple[int, np.ndarray, float, np.ndarray]]] = []
    for it in items:
        for g in groups:
            a0, c0 = g[0][1], g[0][3]
            if np.arccos(np.clip(np.dot(a0, it[1]), -1, 1)) < ANGLE_TOL * 5 and np.linalg.norm(it[3] - c0) < tol_c * 5:
                g.append(it)
                break
        else:
            groups.append([it])
    best = max(groups, key=len)  # max() keeps the first of equal lengths
    if len(groups) > 1:
        dropped = sorted(i for g in groups if g is not best for (i, *_rest) in g)
        notes.append(f"not cyclic about one axis: kept the {len(best) + 1}-fold subgroup about axis "
                     f"{np.round(best[0][1], 4).tolist()}, dropped symmetries_discrete {dropped}")

    n = len(best) + 1
    expected = 2 * np.pi * np.arange(1, n) / n
    got = np.sort([a for (_, _, a, _) in best])
    if np.abs(got - expected).max() > ANGLE_TOL * n:
        raise SymmetryError(f"the rotations about axis {np.round(best[0][1], 4).tolist()} have angles "
                            f"{np.round(np.degrees(got), 2).tolist()} deg, which is not a closed {n}-fold group "
                            f"(expected {np.round(np.degrees(expected), 2).tolist()}); list every non-identity "
                            "element, e.g. 90, 180 and 270 deg for a 4-fold symmetry", path=path, entry=entry)
    axis = canonical_axis(np.mean([a for (_, a, _, _) in best], axis=0))
    center = _closest_point_on_axis(axis, np.mean([c for (*_, c) in best], axis=0))
    return SymmetrySpec(n, axis, center, tuple(notes))


def symmetries_from_models_info(infos: dict[int, ModelInfo], *, path: str | None = None) -> dict[int, SymmetrySpec]:
    """:func:`symmetry_from_info` for every object of a models_info dict."""
    return {obj_id: symmetry_from_info(info, obj_id=obj_id, path=path) for obj_id, info in infos.items()}


def spec_to_bop(spec: SymmetrySpec) -> tuple[list[np.ndarray], list[tuple[np.ndarray, np.ndarray]]]:
    """The BOP annotation of a spec: (symmetries_discrete [(4, 4), ...], symmetries_continuous)."""
    if spec.order == 0:
        return [], [(spec.axis.copy(), spec.center.copy())]
    R, t = spec.transforms()
    mats = []
    for k in range(1, len(R)):
        M = np.eye(4)
        M[:3, :3], M[:3, 3] = R[k], t[k]
        mats.append(M)
    return mats, []


def eval_symmetry_transforms(info: ModelInfo, max_sym_disc_step: float = 0.01) -> tuple[np.ndarray, np.ndarray]:
    """BOP's evaluation expansion of an object's symmetries (as ``get_symmetry_transformations``).

    Discrete set D = identity + listed transforms; every continuous symmetry is sampled at
    m = ceil(pi / max_sym_disc_step) angles 2 pi i / m (i = 0..m-1, identity included) with
    t_i = offset - R_i offset; with continuous symmetries the result is every composition
    (R_c R_d, R_c t_d + t_c) in the toolkit's order, else D.

    Returns R (K, 3, 3) and t (K, 3) in mm, float64; transforms map p -> R p + t.
    """
    Rd = [np.eye(3)] + [np.asarray(M, float)[:3, :3] for M in info.symmetries_discrete]
    td = [np.zeros(3)] + [np.asarray(M, float)[:3, 3] for M in info.symmetries_discrete]
    Rc_list, tc_list = [], []
    for axis, offset in info.symmetries_continuous:
        m = int(math.ceil(math.pi / max_sym_disc_step))
        R = axis_angle_to_matrix(np.asarray(axis, float), 2.0 * math.pi * np.arange(m) / m)
        Rc_list.append(R)
        tc_list.append(np.asarray(offset, float) - R @ np.asarray(offset, float))
    Rd_a, td_a = np.stack(Rd), np.stack(td)
    if not Rc_list:
        return Rd_a, td_a
    Rc, tc = np.concatenate(Rc_list), np.concatenate(tc_list)
    # For each discrete d (outer loop), each continuous c (inner loop): (Rc Rd, Rc td + tc).
    R = np.einsum("cij,djk->dcik", Rc, Rd_a).reshape(-1, 3, 3)
    t = (np.einsum("cij,dj->dci", Rc, td_a) + tc[None]).reshape(-1, 3)
    return R, t


def is_symmetry_of_points(points: np.ndarray, R: np.ndarray, t: np.ndarray, tol: float) -> tuple[bool, float]:
    """Does p -> R p + t map the point set onto itself? Returns (ok, max nearest-neighbour distance mm).

    points: (N, 3) mm, dense surface samples; R (3, 3); t (3,). Checked in one direction, which
    suffices for a bijective map of a finite set of equal size.
    """
    from scipy.spatial import cKDTree

    moved = points @ np.asarray(R).T + np.asarray(t)
    dist, _ = cKDTree(points).query(moved)
    worst = float(dist.max())
    return worst <= tol, worst
