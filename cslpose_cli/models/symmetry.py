"""Find an object's rotational symmetries from its mesh, and check a models_info annotation.

Everything is in the model frame, in mm. A symmetry is a rigid map p -> R p + t that maps the
*surface* onto itself within a tolerance ``tol`` (mm). How it is found (see docs/models_info.md):

1. Every symmetry fixes the area-weighted surface centroid ``c`` and commutes with the surface's
   second-moment tensor, so candidate axes pass through ``c`` and are its eigenvectors; where two
   eigenvalues (nearly) coincide the in-plane directions are swept, where all three do, directions
   from the convex hull (vertices, facet normals, edge midpoints) are tried.
2. About an axis, rotations by 2 pi / m (m = 2..MAX_ORDER) are tested; the order n is the lcm of the
   matching m; the axis is continuous when every one of a set of incommensurate angles matches.
   2-fold flips about axes perpendicular to the main one are found by an angular sweep.
3. Candidates are refined by point-to-plane ICP about ``c`` (the rotation angle kept exact), and the
   accepted generators are closed into a group whose every element is tested again.

The residual of a transform is the symmetric Hausdorff distance between the surface and its image,
estimated on dense surface samples (area samples plus mesh vertices) in both directions, each sample's
distance measured exactly to the triangles of its nearest reference samples (face centroids plus
area samples). The maximum is used, not a percentile: a small notch or hole is exactly what breaks a
symmetry, and a percentile would hide it.
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Iterator

import numpy as np

from ..bop import ModelInfo
from ..errors import GeometryError
from ..geometry.mesh import basic_model_info
from ..geometry.rotations import axis_angle_to_matrix, canonical_axis, matrix_to_axis_angle

#: Default tolerance, as a fraction of the diameter (1 % = 1 mm on a 100 mm object).
DEFAULT_TOLERANCE_REL = 0.01
#: Rotation orders tested directly about an axis; larger orders are found as lcm of their divisors.
MAX_ORDER = 24
#: Angles (rad) that must all match for a continuous symmetry: golden-angle multiples (no two
#: commensurate with a small-order group) plus 1 degree.
CONTINUOUS_ANGLES = np.concatenate([[math.radians(1.0)],
                                    2 * math.pi * np.mod(np.arange(1, 12) * 0.6180339887498949, 1.0)])
#: How many of CONTINUOUS_ANGLES are also tested on the dense sample set.
CONTINUOUS_FINE = 5
#: Step of the sweep of in-plane flip axes (rad); the best directions are then refined by ICP.
SWEEP_STEP = math.radians(2.0)
#: Distances estimated below this fraction of the tolerance are not measured exactly (residuals
#: reported below it are upper bounds).
EXACT_FLOOR_REL = 0.01
#: Largest group closed from found generators (the icosahedral group has 60 elements).
MAX_GROUP = 120


# ----------------------------------------------------------------------------------------------
# The surface: samples and exact-ish point-to-surface distances


class Surface:
    """A triangle mesh prepared for distance queries (model frame, mm).

    vertices (V, 3) float, faces (F, 3) int. Degenerate (zero-area) faces are dropped. Attributes:
    ``triangles`` (F', 3, 3), ``normals`` (F', 3) unit, ``area`` (total mm^2), ``centroid`` (3,)
    area-weighted, ``cov`` (3, 3) area-weighted covariance about the centroid (mm^2),
    ``coarse`` / ``fine`` (M, 3) query samples, ``refine`` (M, 3) samples for ICP.
    """

    def __init__(self, vertices: np.ndarray, faces: np.ndarray, *, n_fine: int = 8000, n_coarse: int = 512,
                 n_ref: int = 30000, max_vertices: int = 4000, seed: int = 0):
        from scipy.spatial import cKDTree

        V = np.asarray(vertices, dtype=np.float64)
        F = np.asarray(faces, dtype=np.int64)
        tri = V[F]
        cross = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
        dbl = np.linalg.norm(cross, axis=1)
        scale = float(np.ptp(V, axis=0).max()) if len(V) else 0.0
        keep = dbl > 1e-12 * max(scale, 1e-9) ** 2
        if not keep.any():
            raise GeometryError("every face of the mesh has zero area")
        self.n_degenerate = int((~keep).sum())
        self.triangles = tri[keep]
        self.normals = cross[keep] / dbl[keep, None]
        areas = 0.5 * dbl[keep]
        self.area = float(areas.sum())
        s = self.triangles.sum(axis=1)
        self.centroid = (areas[:, None] * s / 3.0).sum(0) / self.area
        # Exact second moment of each triangle: A / 12 (sum v v^T + s s^T).
        m2 = np.einsum("f,fki,fkj->ij", areas / 12.0, self.triangles, self.triangles)
        m2 += np.einsum("f,fi,fj->ij", areas / 12.0, s, s)
        self.cov = m2 / self.area - np.outer(self.centroid, self.centroid)

        rng = np.random.default_rng(seed)
        used = np.unique(F[keep])
        self.vertices = V[used]
        #: Largest distance of a vertex from the centroid (mm).
        self.rmax = float(np.linalg.norm(self.vertices - self.centroid, axis=1).max())
        ref_pts, ref_face = self._sample(rng, n_ref, areas)
        n_tri = len(self.triangles)
        self._ref_face = np.concatenate([np.arange(n_tri), ref_face])
        self._tree = cKDTree(np.concatenate([s / 3.0, ref_pts]))
        self._neighbours = self._face_neighbours(F[keep], V, scale)
        import igl  # exact point-to-mesh distances (an AABB tree in C++)

        self._aabb_V, self._aabb_F = np.ascontiguousarray(V), np.ascontiguousarray(F[keep])
        self._aabb = igl.AABB()
        self._aabb.init(self._aabb_V, self._aabb_F)
        self.coarse = np.concatenate([self._sample(rng, n_coarse, areas)[0], self._some_vertices(rng, n_coarse // 4)])
        self.fine = np.concatenate([self._sample(rng, n_fine, areas)[0], self._some_vertices(rng, max_vertices)])
        self.refine = self._sample(rng, 1000, areas)[0]

    @staticmethod
    def _face_neighbours(F: np.ndarray, V: np.ndarray, scale: float) -> np.ndarray:
        """(F, 3) indices of up to three edge-adjacent faces (the face itself where none), vertices merged
        by position first (PLY files often repeat vertices per face)."""
        from trimesh.graph import face_adjacency

        _, inv = np.unique(np.round(V / max(scale * 1e-7, 1e-12)), axis=0, return_inverse=True)
        pairs = face_adjacency(inv.reshape(-1)[F])
        out = np.repeat(np.arange(len(F))[:, None], 3, axis=1)
        if len(pairs):
            both = np.concatenate([pairs, pairs[:, ::-1]])
            both = both[np.argsort(both[:, 0], kind="stable")]
            first = np.searchsorted(both[:, 0], both[:, 0])
            slot = np.arange(len(both)) - first
            ok = slot < 3
            out[both[ok, 0], slot[ok]] = both[ok, 1]
        return out

    def _sample(self, rng, n: int, areas: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """n area-uniform surface points (n, 3) and the index of their face (n,)."""
        face = rng.choice(len(areas), size=n, p=areas / areas.sum())
        r1, r2 = np.sqrt(rng.random(n)), rng.random(n)
        w = np.stack([1 - r1, r1 * (1 - r2), r1 * r2], axis=1)
        return np.einsum("nk,nki->ni", w, self.triangles[face]), face

    def _some_vertices(self, rng, n: int) -> np.ndarray:
        if len(self.vertices) <= n:
            return self.vertices
        return self.vertices[rng.choice(len(self.vertices), size=n, replace=False)]

    def closest(self, points: np.ndarray, k: int = 3, cap: float | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Distance (M,) mm from points (M, 3) to the surface, the closest points (M, 3), their normals (M, 3).

        Measured exactly to the triangles of the k nearest reference samples and the edge neighbours
        of the nearest one's: an upper bound of the true distance that equals it wherever the nearest
        triangle is one of those.
        """
        from trimesh.triangles import closest_point

        # Points farther than ``cap`` (default: a fifth of the object's radius) from every reference sample
        # end the tree search early (far queries are slow); they are measured to an arbitrary face
        # instead, which keeps the result an upper bound.
        _, idx = self._tree.query(points, k=k, distance_upper_bound=0.2 * self.rmax if cap is None else cap)
        idx = idx.reshape(len(points), k)
        idx[idx >= len(self._ref_face)] = 0
        face = self._ref_face[idx]
        face = np.concatenate([face, self._neighbours[face[:, 0]]], axis=1)  # and the nearest one's neighbours
        k = face.shape[1]
        cp = closest_point(self.triangles[face.ravel()], np.repeat(points, k, axis=0)).reshape(len(points), k, 3)
        d = np.linalg.norm(cp - points[:, None], axis=2)
        best = d.argmin(axis=1)
        rows = np.arange(len(points))
        return d[rows, best], cp[rows, best], self.normals[face[rows, best]]

    def exact_distance(self, points: np.ndarray) -> np.ndarray:
        """Exact distance (M,) mm from points (M, 3) to the surface (libigl's AABB tree)."""
        d2, _, _ = self._aabb.squared_distance(self._aabb_V, self._aabb_F, np.ascontiguousarray(points, np.float64))
        return np.sqrt(np.maximum(d2, 0.0))

    def distance(self, points: np.ndarray, k: int = 3, *, floor: float = 0.0, stop_above: float | None = None,
                 batch: int = 64) -> float:
        """Max distance (mm) from points (M, 3) to the surface.

        The nearest-sample estimate (an upper bound) is made exact, worst first, for the points
        above ``floor`` (mm) whose estimate exceeds the largest exact distance so far (the others
        cannot raise the max, so the result is the exact max where it is above ``floor``); with ``stop_above`` it returns as soon as an exact distance
        exceeds it (then the value is a lower bound of the max, but above ``stop_above``).
        """
        est = self.closest(points, k, cap=None if stop_above is None else 2 * max(stop_above, floor))[0]
        order = np.argsort(-est)
        order = order[est[order] > floor]
        worst = float(est[est <= floor].max(initial=0.0))
        start = 0
        while start < len(order) and est[order[start]] > worst:  # the rest cannot raise the max
            sel = order[start:start + batch]
            start += len(sel)
            worst = max(worst, float(np.minimum(self.exact_distance(points[sel]), est[sel]).max()))
            if stop_above is not None and worst > stop_above:
                break
            batch = min(batch * 4, 8192)
        return worst

    def estimate(self, R: np.ndarray, t: np.ndarray, cap: float) -> np.ndarray:
        """Largest distance (mm) from the coarse samples' images (both directions) to the nearest
        reference sample, for K transforms at once: R (K, 3, 3), t (K, 3) -> (K,). A cheap score for
        ranking candidates (within about the sample spacing of the residual; not for decisions);
        distances beyond ``cap`` (mm) count as ``cap`` (which ends the tree search early)."""
        P = self.coarse[::2]
        fwd = np.einsum("kij,mj->kmi", R, P) + t[:, None]
        bwd = np.einsum("kji,kmj->kmi", R, P[None] - t[:, None])
        d = self._tree.query(np.concatenate([fwd, bwd], axis=1).reshape(-1, 3), distance_upper_bound=cap)[0]
        return np.minimum(d, cap).reshape(len(R), -1).max(axis=1)

    def residual(self, R: np.ndarray, t: np.ndarray, level: str = "fine", *, floor: float = 0.0,
                 stop_above: float | None = None) -> float:
        """Symmetric Hausdorff distance (mm) between the surface and its image under p -> R p + t.

        Both directions: max over samples p of d(R p + t, S) and of d(R^T (p - t), S).
        level: "coarse" (~640 samples, for screening) or "fine" (~16 k samples, for decisions).
        floor: distances estimated below it (mm) are not made exact (the result is then exact, or
        at most ``floor`` where every distance is below it); stop_above: stop measuring once the
        residual is known to exceed it (mm); the value returned is then a lower bound above it.
        """
        P = self.coarse if level == "coarse" else self.fine
        k = 1
        fwd = self.distance(P @ R.T + t, k, floor=floor, stop_above=stop_above)
        if stop_above is not None and fwd > stop_above:
            return fwd
        return max(fwd, self.distance((P - t) @ R, k, floor=floor, stop_above=stop_above))


# ----------------------------------------------------------------------------------------------
# Results


def _rotation_about(axis: np.ndarray, angle: float, point: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    R = axis_angle_to_matrix(np.asarray(axis, float), angle)
    return R, point - R @ point


def _closest_to_origin(axis: np.ndarray, point: np.ndarray) -> np.ndarray:
    return point - np.dot(point, axis) * axis


@dataclass(frozen=True)
class SymmetryElement:
    """One discrete symmetry p -> R p + t: R (3, 3), t (3,) mm, and its residual (mm)."""

    R: np.ndarray
    t: np.ndarray
    residual: float

    @property
    def axis_angle(self) -> tuple[np.ndarray, float]:
        """Canonical unit axis (largest component positive) and the angle (rad, in [0, 2 pi)) about it."""
        ax, ang = matrix_to_axis_angle(self.R)
        can = canonical_axis(ax)
        return can, float(ang if np.dot(can, ax) > 0 else 2 * np.pi - ang)

    @property
    def center(self) -> np.ndarray:
        """The point of the rotation axis closest to the model origin (mm)."""
        axis = self.axis_angle[0]
        c, *_ = np.linalg.lstsq(np.eye(3) - self.R, self.t, rcond=1e-9)
        return _closest_to_origin(axis, c)

    def matrix(self) -> np.ndarray:
        M = np.eye(4)
        M[:3, :3], M[:3, 3] = self.R, self.t
        return M


@dataclass(frozen=True)
class ContinuousSymmetry:
    """Rotation by any angle about the line through ``offset`` (closest point to the origin) along ``axis``."""

    axis: np.ndarray
    offset: np.ndarray
    residual: float  # max over the tested angles (mm)


@dataclass(frozen=True)
class AxisSummary:
    """The found symmetries grouped by axis line: order 0 = continuous, n = n-fold (2 = a flip)."""

    axis: np.ndarray
    center: np.ndarray
    order: int
    residual: float


@dataclass
class SymmetryFinding:
    """What :func:`detect_symmetries` found for one mesh (model frame, mm).

    continuous: continuous axes (one, or three for a sphere); discrete: the non-identity elements
    of the discrete part, main axis first (BOP order), with a continuous axis only the flip(s)
    perpendicular to it; group: a short name ("C1", "C4", "D2", "Cinf", "Dinf", "SO3", "G24");
    warnings: human-readable remarks about the mesh or the result.
    """

    tolerance: float
    centroid: np.ndarray
    continuous: list[ContinuousSymmetry] = field(default_factory=list)
    discrete: list[SymmetryElement] = field(default_factory=list)
    group: str = "C1"
    warnings: list[str] = field(default_factory=list)

    def axes(self) -> list[AxisSummary]:
        """Continuous axes, then each discrete axis line with its order and worst residual."""
        out = [AxisSummary(c.axis, c.offset, 0, c.residual) for c in self.continuous]
        lines: list[list[SymmetryElement]] = []
        for e in self.discrete:
            a, c = e.axis_angle[0], e.center
            for g in lines:
                a0, c0 = g[0].axis_angle[0], g[0].center
                if abs(np.dot(a, a0)) > math.cos(math.radians(0.5)) and np.linalg.norm(c - c0) < self.tolerance:
                    g.append(e)
                    break
            else:
                lines.append([e])
        out += [AxisSummary(g[0].axis_angle[0], g[0].center, len(g) + 1, max(e.residual for e in g)) for g in lines]
        return out

    def apply_to(self, info: ModelInfo) -> ModelInfo:
        """``info`` with its symmetries replaced by the found ones (BOP convention), rounded to 1e-9
        (rotations, axes) and 1e-6 mm (translations, offsets) so that files show 0 and 1 as such."""
        def clean(a, decimals):
            return np.round(a, decimals) + 0.0  # + 0.0 turns -0.0 into 0.0

        mats = []
        for e in self.discrete:
            M = e.matrix()
            M[:3, :3], M[:3, 3] = clean(M[:3, :3], 9), clean(M[:3, 3], 6)
            mats.append(M)
        return ModelInfo(info.diameter, info.min_xyz, info.size_xyz, mats,
                         [(clean(c.axis, 9), clean(c.offset, 6)) for c in self.continuous])


# ----------------------------------------------------------------------------------------------
# Searching


def _perp_basis(axis: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Two unit vectors spanning the plane normal to ``axis``; the first is the model x (or y) projected."""
    for ref in (np.array([1.0, 0, 0]), np.array([0, 1.0, 0])):
        u = ref - np.dot(ref, axis) * axis
        if np.linalg.norm(u) > 0.3:
            u /= np.linalg.norm(u)
            return u, np.cross(axis, u)
    raise AssertionError("unreachable")


def _refine(surf: Surface, axis: np.ndarray, angle: float, iters: int = 8) -> np.ndarray:
    """Axis (3,) of the rotation by ``angle`` about a line through the centroid that best maps the surface
    onto itself: point-to-plane ICP from ``axis`` (20 % worst matches trimmed), angle kept exact."""
    c = surf.centroid
    P = surf.refine - c
    R = axis_angle_to_matrix(axis, angle)
    for _ in range(iters):
        X = P @ R.T
        _, q, n = surf.closest(X + c, k=2)
        r = np.einsum("ij,ij->i", n, X + c - q)
        J = np.cross(X, n)
        keep = np.abs(r) <= np.quantile(np.abs(r), 0.8)
        omega = -np.linalg.lstsq(J[keep], r[keep], rcond=1e-6)[0]
        R = axis_angle_to_matrix(omega, np.linalg.norm(omega)) @ R if np.linalg.norm(omega) > 1e-12 else R
        ax, _ = matrix_to_axis_angle(R)
        R = axis_angle_to_matrix(ax, angle)  # back onto the exact angle
        if np.linalg.norm(omega) < 1e-7:
            break
    ax, _ = matrix_to_axis_angle(R)
    return ax if np.dot(ax, axis) >= 0 else -ax


class _Tester:
    """Residuals of rotations about lines through the centroid; fine ones cached by rotation matrix.

    Measurements stop once a residual is known to exceed the tolerance (then the value is a lower
    bound above it), so rejected candidates cost little.
    """

    def __init__(self, surf: Surface, tol: float):
        self.surf = surf
        self.tol = tol
        self.floor = EXACT_FLOOR_REL * tol
        self.cache: dict[tuple, float] = {}

    def rot(self, axis, angle) -> tuple[np.ndarray, np.ndarray]:
        return _rotation_about(axis, angle, self.surf.centroid)

    def coarse(self, axis, angle, gate: float | None = None) -> float:
        """Residual on the coarse samples, measured exactly up to ``gate`` (default: the tolerance)."""
        return self.surf.residual(*self.rot(axis, angle), level="coarse", floor=self.floor,
                                 stop_above=gate or self.tol)

    def fine_R(self, R: np.ndarray) -> float:
        key = tuple(np.round(R, 7).ravel())
        key_inv = tuple(np.round(R.T, 7).ravel())  # T and T^-1 have the same symmetric residual
        if key not in self.cache:
            if key_inv in self.cache:
                return self.cache[key_inv]
            c = self.surf.centroid
            self.cache[key] = self.surf.residual(R, c - R @ c, level="fine", floor=self.floor,
                                                  stop_above=self.tol)
        return self.cache[key]

    def fine(self, axis, angle) -> float:
        return self.fine_R(self.rot(axis, angle)[0])


def _continuous(tst: _Tester, axis: np.ndarray, tol: float) -> float | None:
    """Residual (mm) of a continuous symmetry about ``axis`` through the centroid, or None if it is not one."""
    if any(tst.coarse(axis, a) > tol for a in CONTINUOUS_ANGLES):
        return None
    worst = max(tst.fine(axis, a) for a in CONTINUOUS_ANGLES[:CONTINUOUS_FINE])
    return worst if worst <= tol else None


def _order(tst: _Tester, axis: np.ndarray, tol: float, max_order: int = MAX_ORDER) -> int:
    """Largest n such that every rotation by 2 pi k / n about ``axis`` (through the centroid) matches."""
    matches = [m for m in range(2, max_order + 1) if tst.coarse(axis, 2 * np.pi / m) <= tol]
    if not matches:
        return 1
    # n = lcm of the matching m (their common multiple); beyond 2 * max_order it is not believed
    # (every m matching means a near-continuous axis that failed the continuous test).
    tried = sorted({n for n in (math.lcm(*matches), *matches) if n <= 2 * max_order}, reverse=True)
    for n in tried:
        if all(tst.fine(axis, 2 * np.pi * k / n) <= tol for k in range(1, n // 2 + 1)):
            return n
    return 1


def _best_flip(tst: _Tester, axis: np.ndarray, period: float, tol: float) -> np.ndarray | None:
    """A 2-fold axis perpendicular to ``axis`` (through the centroid), searched over [0, period), or None."""
    u, v = _perp_basis(axis)
    thetas = np.arange(0.0, period, SWEEP_STEP) if period > SWEEP_STEP else np.array([0.0])
    dirs = np.cos(thetas)[:, None] * u + np.sin(thetas)[:, None] * v
    # A direction within step / 2 of a true flip axis moves points by at most 2 rmax sin(step / 2).
    gate = 3 * tol + 2 * tst.surf.rmax * SWEEP_STEP
    R = axis_angle_to_matrix(dirs, np.pi)
    c = tst.surf.centroid
    res = tst.surf.estimate(R, c - R @ c, cap=gate)
    if len(res) > 2:  # local minima on the circle of directions, best first
        is_min = (res <= np.roll(res, 1)) & (res <= np.roll(res, -1))
        order = [int(i) for i in np.argsort(res) if is_min[i]][:3]
    else:
        order = [int(np.argmin(res))]
    best = None
    for i in order:
        if res[i] >= gate:
            continue
        d = _refine(tst.surf, dirs[i], np.pi)
        d = d - np.dot(d, axis) * axis  # keep it exactly perpendicular to the main axis
        d /= np.linalg.norm(d)
        r = tst.fine(d, np.pi)
        if r <= tol and (best is None or r < best[0]):
            best = (r, d)
    return None if best is None else best[1]


def _hull_directions(surf: Surface, max_count: int = 120) -> list[np.ndarray]:
    """Candidate axis directions for an isotropic object: centroid to hull vertices, hull facet normals,
    centroid to hull edge midpoints; antipodes merged, near-duplicates (< 1 deg) removed."""
    from scipy.spatial import ConvexHull, QhullError

    try:
        hull = ConvexHull(surf.vertices)
    except (QhullError, ValueError):
        return []
    pts = surf.vertices
    simp = hull.simplices
    edges = np.unique(np.sort(np.concatenate([simp[:, [0, 1]], simp[:, [1, 2]], simp[:, [0, 2]]]), axis=1), axis=0)
    cands = np.concatenate([pts[hull.vertices] - surf.centroid, hull.equations[:, :3],
                            pts[edges].mean(axis=1) - surf.centroid])
    norms = np.linalg.norm(cands, axis=1)
    cands = cands[norms > 1e-9] / norms[norms > 1e-9, None]
    out: list[np.ndarray] = []
    cos_tol = math.cos(math.radians(1.0))
    for d in cands:
        if all(abs(np.dot(d, o)) < cos_tol for o in out):
            out.append(canonical_axis(d))
            if len(out) >= max_count:
                break
    return out


def _close_group(tst: _Tester, gens: list[np.ndarray], tol: float) -> list[np.ndarray] | None:
    """Every rotation generated by ``gens`` (about the centroid), identity excluded, or None when some
    element does not match within ``tol`` or the group exceeds MAX_GROUP elements."""
    elems = [np.eye(3)]
    frontier = [np.eye(3)]
    while frontier:
        new = []
        for A in frontier:
            for G in gens:
                B = G @ A
                if all(np.abs(B - E).max() > 1e-6 for E in elems):
                    if len(elems) >= MAX_GROUP or tst.fine_R(B) > tol:
                        return None
                    elems.append(B)
                    new.append(B)
        frontier = new
    return elems[1:]


def _axis_rank(axis: np.ndarray) -> tuple:
    """Sort key: axes closest to the model z first, then y, then x."""
    a = np.abs(axis)
    return (-round(a[2], 6), -round(a[1], 6), -round(a[0], 6))


def _sorted_elements(tst: _Tester, mats: list[np.ndarray]) -> list[SymmetryElement]:
    """Elements in BOP order: grouped by axis, highest order first (ties: the axis nearest z), angle ascending."""
    c = tst.surf.centroid
    elems = [SymmetryElement(R, c - R @ c, tst.fine_R(R)) for R in mats]
    groups: list[list[SymmetryElement]] = []
    for e in elems:
        a = e.axis_angle[0]
        for g in groups:
            if abs(np.dot(g[0].axis_angle[0], a)) > 1 - 1e-9:
                g.append(e)
                break
        else:
            groups.append([e])
    groups.sort(key=lambda g: (-len(g), *_axis_rank(g[0].axis_angle[0])))
    return [e for g in groups for e in sorted(g, key=lambda e: e.axis_angle[1])]


def _group_name(size: int, max_axis_order: int) -> str:
    """C_n (cyclic), D_n (dihedral) or G<size> (a polyhedral group) from the group size and largest axis order."""
    if size == 1:
        return "C1"
    if size == max_axis_order:
        return f"C{size}"
    if size == 2 * max_axis_order:
        return f"D{max_axis_order}"
    return f"G{size}"


def detect_symmetries(surf: Surface, tolerance: float, *, max_order: int = MAX_ORDER) -> SymmetryFinding:
    """Find the rotational symmetries of a surface within ``tolerance`` mm (see the module docstring).

    Returns a :class:`SymmetryFinding`; every listed element was tested on the dense samples.
    """
    tol = float(tolerance)
    if not tol > 0:
        raise GeometryError(f"the tolerance must be positive, got {tolerance}")
    tst = _Tester(surf, tol)
    c = surf.centroid
    evals, evecs = np.linalg.eigh(surf.cov)
    evecs = evecs.T  # rows, eigenvalues ascending
    scale = max(float(evals[-1]), 1e-12)
    radius = math.sqrt(max(float(np.trace(surf.cov)), 1e-12))
    # Eigenvalues closer than this may belong to a symmetric plane (a shift of the surface by tol
    # moves a variance r^2 by about 2 r tol).
    close = min(max(0.02, 3 * tol / radius), 0.1) * scale
    gap01, gap12 = evals[1] - evals[0], evals[2] - evals[1]
    det = SymmetryFinding(tolerance=tol, centroid=c.copy())

    def cont_symmetry(axis: np.ndarray, res: float) -> ContinuousSymmetry:
        a = canonical_axis(axis)
        return ContinuousSymmetry(a, _closest_to_origin(a, c), res)

    gens: list[np.ndarray] = []
    if gap01 < close and gap12 < close:  # isotropic: sphere, cube, regular polyhedra, or accidental
        r0 = _continuous(tst, evecs[2], tol)
        r1 = _continuous(tst, evecs[0], tol) if r0 is not None else None
        if r0 is not None and r1 is not None:
            det.continuous = [cont_symmetry(np.eye(3)[i], max(r0, r1)) for i in (2, 1, 0)]
            det.group = "SO3"
            det.warnings.append("every rotation about the centroid is a symmetry (a sphere); BOP cannot express "
                                "this, three continuous axes (z, y, x) are written")
            return det
        known: list[np.ndarray] = []  # axes of the group found so far: not searched again
        for d in [*evecs, *_hull_directions(surf)]:
            if any(abs(np.dot(d, a)) > math.cos(math.radians(1.0)) for a in known):
                continue
            best = None
            for m in range(min(max_order, 6), 1, -1):
                if tst.coarse(d, 2 * np.pi / m, 3 * tol) <= 3 * tol:
                    best = m
                    break
            if best is None:
                continue
            d = _refine(surf, d, 2 * np.pi / best)
            r = _continuous(tst, d, tol)
            if r is not None:  # an isotropic object of revolution
                main = d
                gens = []
                break
            n = _order(tst, d, tol, max_order)
            if n >= 2:
                gens.append(axis_angle_to_matrix(d, 2 * np.pi / n))
                group = _close_group(tst, gens, tol)
                if group is None:
                    gens.pop()
                else:
                    known = [matrix_to_axis_angle(M)[0] for M in group]
        else:
            main = None
        if main is None:
            mats = _close_group(tst, gens, tol) or []
            return _finish(det, tst, mats)
    else:
        if gap12 >= close and gap01 >= close:  # three distinct axes: only 2-fold rotations possible
            for d in evecs[::-1]:
                if tst.coarse(d, np.pi, 20 * tol) <= 20 * tol:
                    d = _refine(surf, d, np.pi)
                    if tst.fine(d, np.pi) <= tol:
                        gens.append(axis_angle_to_matrix(d, np.pi))
                        if _close_group(tst, gens, tol) is None:
                            gens.pop()
            return _finish(det, tst, _close_group(tst, gens, tol) or [])
        main = evecs[0] if gap12 < close else evecs[2]  # the eigenvector of the distinct eigenvalue

    r = _continuous(tst, main, tol)
    if r is not None:
        det.continuous = [cont_symmetry(main, r)]
        flip = _best_flip(tst, main, 0.0, tol)
        return _finish(det, tst, [] if flip is None else [axis_angle_to_matrix(flip, np.pi)])
    n = _order(tst, main, tol, max_order)
    if n >= 2:
        main = _refine(surf, main, 2 * np.pi / n)
        if any(tst.fine(main, 2 * np.pi * k / n) > tol for k in range(1, n // 2 + 1)):
            main = evecs[0] if gap12 < close else evecs[2]
        gens = [axis_angle_to_matrix(main, 2 * np.pi / n)]
    flip = _best_flip(tst, main, np.pi / max(n, 1), tol)
    if flip is not None:
        gens.append(axis_angle_to_matrix(flip, np.pi))
    mats = _close_group(tst, gens, tol)
    if mats is None:  # the composition failed: keep the rotations about the main axis
        mats = _close_group(tst, gens[:1], tol) or []
    return _finish(det, tst, mats)


def _finish(det: SymmetryFinding, tst: _Tester, mats: list[np.ndarray]) -> SymmetryFinding:
    det.discrete = _sorted_elements(tst, mats)
    if det.continuous:
        det.group = "Dinf" if det.discrete else "Cinf"
    else:
        orders = [a.order for a in det.axes()]
        det.group = _group_name(len(mats) + 1, max(orders, default=1))
    return det


# ----------------------------------------------------------------------------------------------
# The whole models_info entry, and checking an existing one


def mesh_warnings(vertices: np.ndarray, faces: np.ndarray, surf: Surface, diameter: float) -> list[str]:
    """Remarks about a mesh that may make its models_info entry unreliable (GeometryError when unusable)."""
    import trimesh

    out = []
    if diameter < 1.0:
        raise GeometryError(f"the diameter is {diameter:.4g} mm: the model looks like it is in metres "
                            "(BOP models are in mm; scale it by 1000)")
    if surf.n_degenerate:
        out.append(f"{surf.n_degenerate} degenerate (zero-area) faces ignored")
    mesh = trimesh.Trimesh(vertices=vertices, faces=faces, process=True, validate=False)
    if not mesh.is_watertight:
        out.append("the mesh is not watertight (holes or open edges): symmetries are judged on the surface "
                   "as it is, so a missing part counts as asymmetry")
    return out


def _analyse(vertices: np.ndarray, faces: np.ndarray, tolerance: float | None, seed: int):
    V = np.asarray(vertices, dtype=np.float64)
    F = np.asarray(faces)
    if F.ndim != 2 or F.shape[1] != 3 or len(F) == 0:
        raise GeometryError("the mesh has no triangle faces (a point cloud cannot be analysed)")
    if F.min() < 0 or F.max() >= len(V):
        raise GeometryError("the mesh's faces index vertices that do not exist")
    info = basic_model_info(V)
    surf = Surface(V, F, seed=seed)
    warnings = mesh_warnings(V, F, surf, info.diameter)
    tol = DEFAULT_TOLERANCE_REL * info.diameter if tolerance is None else float(tolerance)
    det = detect_symmetries(surf, tol)
    det.warnings[:0] = warnings
    return det.apply_to(info), det, surf


def analyse_mesh(vertices: np.ndarray, faces: np.ndarray, tolerance: float | None = None, *,
                 seed: int = 0) -> tuple[ModelInfo, SymmetryFinding]:
    """models_info entry (diameter, extents, symmetries) and the detection report of one mesh.

    vertices (V, 3) mm, faces (F, 3) int; tolerance in mm (None: DEFAULT_TOLERANCE_REL x diameter).
    Raises GeometryError for meshes that cannot be analysed (no faces, all degenerate, in metres).
    """
    info, det, _ = _analyse(vertices, faces, tolerance, seed)
    return info, det


def check_mesh(vertices: np.ndarray, faces: np.ndarray, listed: ModelInfo, tolerance: float | None = None, *,
               seed: int = 0) -> tuple[ModelInfo, SymmetryFinding, list["CheckProblem"]]:
    """:func:`analyse_mesh` plus :func:`check_model_info` of the ``listed`` entry against the mesh."""
    info, det, surf = _analyse(vertices, faces, tolerance, seed)
    return info, det, check_model_info(surf, listed, info, det)


@dataclass(frozen=True)
class CheckProblem:
    """One disagreement between a models_info entry and the mesh: kind is "not a symmetry",
    "missing" or "measure"; residual in mm where it applies."""

    kind: str
    message: str
    residual: float | None = None


def _describe(R: np.ndarray, t: np.ndarray) -> str:
    e = SymmetryElement(R, t, 0.0)
    a, ang = e.axis_angle
    return (f"{math.degrees(ang):.1f} deg about ({', '.join(f'{x:.3f}' for x in a)}) through "
            f"({', '.join(f'{x:.2f}' for x in e.center)}) mm")


def _in_listed(R: np.ndarray, t: np.ndarray, info: ModelInfo, tol: float) -> bool:
    """Is p -> R p + t an element of the group a models_info entry lists (its BOP expansion)?"""
    cos_tol = math.cos(math.radians(1.0))
    for M in [np.eye(4), *info.symmetries_discrete]:
        Rd, td = M[:3, :3], M[:3, 3]
        Rr = R @ Rd.T
        tr = t - Rr @ td  # (R, t) = (Rr, tr) o (Rd, td)
        ax, ang = matrix_to_axis_angle(Rr)
        if ang < math.radians(1.0) and np.linalg.norm(tr) < tol:
            return True
        for axis, offset in info.symmetries_continuous:
            a = np.asarray(axis, float) / np.linalg.norm(axis)
            o = np.asarray(offset, float)
            if abs(np.dot(ax, a)) > cos_tol and np.linalg.norm(Rr @ o + tr - o) < tol:
                return True
    return False


def check_model_info(surf: Surface, info: ModelInfo, computed: ModelInfo, det: SymmetryFinding) -> list[CheckProblem]:
    """Compare a listed models_info entry with the mesh: measures, listed transforms, missing symmetries.

    ``computed`` and ``det`` are :func:`analyse_mesh`'s result for the same mesh; the tolerance is det's.
    """
    tol = det.tolerance
    out: list[CheckProblem] = []
    mtol = max(0.01 * computed.diameter, 0.1)
    if abs(info.diameter - computed.diameter) > mtol:
        out.append(CheckProblem("measure", f"diameter {info.diameter:.3f} mm, the mesh has {computed.diameter:.3f} mm"))
    for name, a, b in (("min", info.min_xyz, computed.min_xyz), ("size", info.size_xyz, computed.size_xyz)):
        if np.abs(np.asarray(a) - b).max() > mtol:
            out.append(CheckProblem("measure", f"{name}_x/y/z {np.round(a, 3).tolist()} mm, the mesh has "
                                               f"{np.round(b, 3).tolist()} mm"))
    for i, M in enumerate(info.symmetries_discrete):
        r = surf.residual(M[:3, :3], M[:3, 3], level="fine", floor=EXACT_FLOOR_REL * tol)
        if r > tol:
            out.append(CheckProblem("not a symmetry", f"symmetries_discrete[{i}] ({_describe(M[:3, :3], M[:3, 3])}) "
                                                      f"moves the surface by up to {r:.3f} mm > {tol:.3f} mm", r))
    for i, (axis, offset) in enumerate(info.symmetries_continuous):
        a, o = np.asarray(axis, float) / np.linalg.norm(axis), np.asarray(offset, float)
        r = max(surf.residual(*_rotation_about(a, ang, o), level="fine", floor=EXACT_FLOOR_REL * tol) for ang in CONTINUOUS_ANGLES[:CONTINUOUS_FINE])
        if r > tol:
            out.append(CheckProblem("not a symmetry", f"symmetries_continuous[{i}] (axis {np.round(a, 3).tolist()} "
                                                      f"through {np.round(o, 2).tolist()} mm) moves the surface by up "
                                                      f"to {r:.3f} mm > {tol:.3f} mm", r))
    for cs in det.continuous:
        found = any(abs(np.dot(cs.axis, np.asarray(a, float) / np.linalg.norm(a))) > math.cos(math.radians(1.0))
                    and np.linalg.norm(np.cross(np.asarray(o, float) - cs.offset, cs.axis)) < tol
                    for a, o in info.symmetries_continuous)
        if not found:
            out.append(CheckProblem("missing", f"continuous symmetry about ({', '.join(f'{x:.3f}' for x in cs.axis)}) "
                                               f"through ({', '.join(f'{x:.2f}' for x in cs.offset)}) mm is not listed "
                                               f"(residual {cs.residual:.3f} mm)", cs.residual))
    for e in det.discrete:
        if not _in_listed(e.R, e.t, info, tol):
            out.append(CheckProblem("missing", f"{_describe(e.R, e.t)} is a symmetry (residual {e.residual:.3f} mm) "
                                               "but not listed", e.residual))
    return out


# ------------------------------------------------------------------------------------------------
# A models folder (``cslpose models info``)

_MODEL_NAME = re.compile(r"^obj_(\d{6})\.ply$")


def model_files(models_dir: Path) -> dict[int, Path]:
    """obj_id -> mesh of a BOP models folder (``obj_XXXXXX.ply``), by obj_id; FormatError when it
    is not a folder or holds no such mesh."""
    from ..errors import FormatError

    if not models_dir.is_dir():
        raise FormatError("not a folder (give a BOP models/ folder with obj_XXXXXX.ply files)", path=models_dir)
    files = {int(m.group(1)): p for p in sorted(models_dir.iterdir()) if (m := _MODEL_NAME.match(p.name))}
    if not files:
        raise FormatError("no obj_XXXXXX.ply meshes here", path=models_dir)
    return files


@dataclass
class ModelReport:
    """One object of :func:`analyse_models`: its models_info entry as computed from the mesh (the
    listed one where the mesh is missing), the symmetry detection (None without a mesh), and, when
    checking, the problems found ("kind: message" lines; none = it agrees)."""

    obj_id: int
    info: ModelInfo
    detection: SymmetryFinding | None
    problems: list[str] = field(default_factory=list)


def analyse_models(files: dict[int, Path], tolerance: float | None = None, *,
                   listed: dict[int, ModelInfo] | None = None, listed_name: str = "models_info.json",
                   track: Callable[..., Iterator] | None = None,
                   warn: Callable[[str], None] | None = None) -> list[ModelReport]:
    """:func:`analyse_mesh` of every mesh of ``files`` (:func:`model_files`), in that order; with
    ``listed`` (the entries of the file ``listed_name``) :func:`check_mesh` instead where an entry
    exists, a problem for a mesh without an entry, and a report (after the meshes', by obj_id) for
    each entry without a mesh. tolerance in mm (None: DEFAULT_TOLERANCE_REL x each diameter).
    ``warn`` gets each mesh's warnings ("PATH: warning"), ``track(items, description, total)`` is a
    progress bar. The project's errors from a mesh name its file."""
    from .. import bop
    from ..errors import CslposeError

    items = list(files.items())
    reports = []
    for obj_id, path in (track(items, "models", total=len(items)) if track is not None else items):
        mesh = bop.read_model(path)
        try:
            if listed is not None and obj_id in listed:
                info, det, problems = check_mesh(mesh.vertices, mesh.faces, listed[obj_id], tolerance)
            else:
                info, det = analyse_mesh(mesh.vertices, mesh.faces, tolerance)
                problems = []
        except CslposeError as err:
            if err.path is None:  # name the mesh in the one-line error
                err.path = str(path)
            raise
        for w in det.warnings if warn is not None else []:
            warn(f"{path}: {w}")
        msgs = [f"{p.kind}: {p.message}" for p in problems]
        if listed is not None and obj_id not in listed:
            msgs.append(f"missing: object {obj_id} has a mesh but no entry in {listed_name}")
        reports.append(ModelReport(obj_id, info, det, msgs))
    for obj_id in sorted(set(listed or ()) - set(files)):
        reports.append(ModelReport(obj_id, listed[obj_id], None,
                                   [f"missing: {listed_name} lists object {obj_id} but there is no mesh for it"]))
    return reports
