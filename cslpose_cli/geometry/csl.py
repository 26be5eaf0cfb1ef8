"""The csl core: star, dash and the reverse operation (destar). Pure, vectorised numpy.

Frames and units: object points ``p_obj`` are in the model frame, mm; camera vectors in the OpenCV
camera frame, mm; pixels ``uv`` are (column, row) of the ORIGINAL image (crop offsets already
added), pixel centres at integers. A :class:`~cslpose_cli.geometry.symmetry.SymmetrySpec` gives
the order n, the axis a and the axis point c. Star angles are measured in the spec's frame
(u, v, a) about c.

* star:  p* = c + F cart(n * phi, rho, h), where (phi, rho, h) are the cylindrical coordinates of
  F^T (p - c). n = 1: p* = p. Continuous (n = 0): phi* = 0. Symmetric twins map to one value.
* dash:  p' = R_ray(u, v)^-1 R_m2c (p - c). Rotating p - c (not p) keeps the dash of a pose T and
  of its symmetric twin T S identical also when the axis misses the model origin (T-LESS 25/26).
* destar: star + dash (+ pixels, K) -> object points consistent up to one symmetry.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..errors import GeometryError
from .camera import ray_rotations
from .rotations import frame_about_axis
from .symmetry import SymmetrySpec

TWO_PI = 2.0 * np.pi


def _to_axis_frame(p: np.ndarray, spec: SymmetrySpec) -> np.ndarray:
    """Model-frame points (..., 3) -> coordinates in the spec's frame centred on the axis."""
    return (np.asarray(p, dtype=np.float64) - spec.center) @ spec.frame


def _from_axis_frame(q: np.ndarray, spec: SymmetrySpec) -> np.ndarray:
    return q @ spec.frame.T + spec.center


def star(p_obj: np.ndarray, spec: SymmetrySpec) -> np.ndarray:
    """Star (p^O*) of object points.

    p_obj: (..., 3) mm, model frame -> (..., 3) mm, same dtype (float32 stays float32).
    Angle about the axis times n, radius and axial coordinate kept; identity for n = 1; angle 0
    for continuous symmetry.
    """
    p_obj = np.asarray(p_obj)
    out_dtype = p_obj.dtype if np.issubdtype(p_obj.dtype, np.floating) else np.float64
    if spec.order == 1:
        return p_obj.astype(out_dtype, copy=True)
    q = _to_axis_frame(p_obj, spec)
    rho = np.hypot(q[..., 0], q[..., 1])
    if spec.order == 0:
        qs = np.stack([rho, np.zeros_like(rho), q[..., 2]], axis=-1)
    else:
        phi = spec.order * np.arctan2(q[..., 1], q[..., 0])
        qs = np.stack([rho * np.cos(phi), rho * np.sin(phi), q[..., 2]], axis=-1)
    return _from_axis_frame(qs, spec).astype(out_dtype)


def star_candidates(p_star: np.ndarray, spec: SymmetrySpec) -> np.ndarray:
    """The equivalence class of each star point (discrete or none).

    p_star: (..., 3) mm -> (..., n, 3) mm model frame, candidate k at angle psi / n + 2 pi k / n.
    For n = 1 the single candidate is the point itself. Not defined for continuous symmetry.
    """
    if spec.order == 0:
        raise GeometryError("a continuous symmetry has infinitely many candidates; use destar()")
    n = max(spec.order, 1)
    q = _to_axis_frame(p_star, spec)
    rho = np.hypot(q[..., 0], q[..., 1])[..., None]
    phi = np.arctan2(q[..., 1], q[..., 0])[..., None] / n + TWO_PI * np.arange(n) / n
    qc = np.stack([rho * np.cos(phi), rho * np.sin(phi), np.broadcast_to(q[..., 2:3], phi.shape)], axis=-1)
    return _from_axis_frame(qc, spec)


def dash(p_obj: np.ndarray, R_m2c: np.ndarray, uv: np.ndarray, K: np.ndarray, spec: SymmetrySpec) -> np.ndarray:
    """Dash (p^O') of object points seen at pixels ``uv``.

    p_obj (..., 3) mm model frame; R_m2c (3, 3); uv (..., 2) px original image; K (3, 3)
    -> (..., 3) mm: R_ray(uv)^T R_m2c (p_obj - c), same float dtype as p_obj.
    """
    p_obj = np.asarray(p_obj)
    out_dtype = p_obj.dtype if np.issubdtype(p_obj.dtype, np.floating) else np.float64
    w = (np.asarray(p_obj, dtype=np.float64) - spec.center) @ np.asarray(R_m2c, dtype=np.float64).T
    Rr = ray_rotations(uv, K)
    return np.einsum("...ji,...j->...i", Rr, w).astype(out_dtype)


def undash(p_dash: np.ndarray, uv: np.ndarray, K: np.ndarray) -> np.ndarray:
    """Inverse of the ray normalisation: dash (..., 3) at pixels uv (..., 2) -> camera-frame vectors
    R_m2c (p - c) (..., 3) mm, float64."""
    Rr = ray_rotations(uv, K)
    return np.einsum("...ij,...j->...i", Rr, np.asarray(p_dash, dtype=np.float64))


@dataclass
class DestarResult:
    """Output of :func:`destar`.

    points: (..., 3) float64 mm, model frame, consistent up to one symmetry; NaN where not valid.
    valid: (...) bool, the pixels that were used (mask and finite inputs).
    R_m2c: (3, 3) the rotation implied by dash and the chosen points (a symmetric twin of the true
    one), a by-product usable as a PnP initialisation.
    """

    points: np.ndarray
    valid: np.ndarray
    R_m2c: np.ndarray


def _unit_constrained_lstsq(A: np.ndarray, y: np.ndarray) -> np.ndarray:
    """argmin |A b - y|^2 subject to |b| = 1 (A (N, 3), y (N,)) -> b (3,).

    Solved through the secular equation of the Lagrangian on the eigenbasis of A^T A; covers the
    'hard case' y ~ 0 (the smallest eigenvector). The sign ambiguity of the hard case is resolved by
    the caller, which also tries the mirrored solution.
    """
    lam, Q = np.linalg.eigh(A.T @ A)
    g = Q.T @ (A.T @ y)
    gn = float(np.linalg.norm(g))
    if gn < 1e-12 * max(lam[-1], 1e-300):
        return Q[:, 0]
    lo, hi = lam[0] - gn, lam[0]
    for _ in range(80):  # bisection on f(mu) = sum g^2 / (lam - mu)^2 - 1, increasing on (-inf, lam0)
        mu = 0.5 * (lo + hi)
        if mu >= hi or mu <= lo:
            break
        if np.sum((g / (lam - mu)) ** 2) > 1.0:
            hi = mu
        else:
            lo = mu
    b = Q @ (g / (lam - lo))
    nb = np.linalg.norm(b)
    if nb < 1.0 - 1e-6:  # hard case: complete with the smallest eigenvector
        b = b + np.sqrt(max(0.0, 1.0 - nb * nb)) * Q[:, 0]
    return b / np.linalg.norm(b)


def _kabsch(P: np.ndarray, W: np.ndarray) -> np.ndarray:
    """Rotation R minimising sum |R P_i - W_i|^2 (P, W (N, 3)) -> (3, 3)."""
    H = P.T @ W
    U, _, Vt = np.linalg.svd(H)
    d = np.sign(np.linalg.det(Vt.T @ U.T)) or 1.0
    return Vt.T @ np.diag([1.0, 1.0, d]) @ U.T


def _assign(ls: np.ndarray, W: np.ndarray, b: np.ndarray, n: int) -> tuple[np.ndarray, np.ndarray, float]:
    """Choose each point's symmetric equivalent given the camera-frame axis b.

    ls: (N, 3) star in the axis frame (sx, sy, h); W: (N, 3) camera vectors; n: order (0 = cont.).
    Returns object points in the axis frame (N, 3), the rotation R_af2c from the axis frame to the
    camera, and the residual sum |R q - W|^2.
    """
    G = frame_about_axis(b)
    wc = W @ G  # camera vectors in a frame (u', v', b)
    theta = np.arctan2(wc[:, 1], wc[:, 0])
    rho = np.hypot(ls[:, 0], ls[:, 1])
    if n == 0:
        phi = theta  # every angle is equivalent: read it from the dash (gamma = 0)
        gamma = 0.0
    else:
        psi = np.arctan2(ls[:, 1], ls[:, 0])
        weight = rho * np.hypot(wc[:, 0], wc[:, 1])
        z = np.sum(weight * np.exp(1j * (n * theta - psi)))
        gamma = float(np.angle(z)) / n if abs(z) > 0 else 0.0
        step = TWO_PI / n
        k = np.round((theta - gamma - psi / n) / step)
        phi = psi / n + k * step
    q = np.stack([rho * np.cos(phi), rho * np.sin(phi), ls[:, 2]], axis=-1)
    c, s = np.cos(gamma), np.sin(gamma)
    R = G @ np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    res = float(np.sum((q @ R.T - W) ** 2))
    return q, R, res


def _triplet_assign(ls: np.ndarray, W: np.ndarray, n: int, rng: np.random.Generator, n_triplets: int = 15):
    """The paper's reverse operation for discrete symmetry (the baseline).

    15 random reference triples; per triple, all n^3 candidate combinations are scored by the
    summed squared differences of pairwise angles (object candidates vs. dash vectors, both about
    the axis point); each pixel then takes the candidate with the smallest sum of absolute angle
    errors to the three references; the triple with the smallest total error wins.
    Returns object points in the axis frame (N, 3).
    """
    N = len(ls)
    rho = np.hypot(ls[:, 0], ls[:, 1])
    psi = np.arctan2(ls[:, 1], ls[:, 0])
    phis = psi[:, None] / n + TWO_PI * np.arange(n) / n  # (N, n)
    cand = np.stack([rho[:, None] * np.cos(phis), rho[:, None] * np.sin(phis),
                     np.broadcast_to(ls[:, 2:3], phis.shape)], axis=-1)  # (N, n, 3)
    cu = cand / np.maximum(np.linalg.norm(cand, axis=-1, keepdims=True), 1e-12)
    wu = W / np.maximum(np.linalg.norm(W, axis=-1, keepdims=True), 1e-12)

    def ang(a, b):
        return np.arccos(np.clip(np.sum(a * b, axis=-1), -1.0, 1.0))

    tri = np.stack([rng.choice(N, 3, replace=False) for _ in range(n_triplets)])  # (T, 3)
    # Best combination of candidates per triple: (T, n, n, n).
    ca, cb, cc = cu[tri[:, 0]], cu[tri[:, 1]], cu[tri[:, 2]]  # (T, n, 3)
    wa, wb, wc = wu[tri[:, 0]], wu[tri[:, 1]], wu[tri[:, 2]]
    e_ab = (ang(ca[:, :, None, None], cb[:, None, :, None]) - ang(wa, wb)[:, None, None, None]) ** 2
    e_ac = (ang(ca[:, :, None, None], cc[:, None, None, :]) - ang(wa, wc)[:, None, None, None]) ** 2
    e_bc = (ang(cb[:, None, :, None], cc[:, None, None, :]) - ang(wb, wc)[:, None, None, None]) ** 2
    best = np.argmin((e_ab + e_ac + e_bc).reshape(n_triplets, -1), axis=1)
    ka, kb, kc = np.unravel_index(best, (n, n, n))
    t_idx = np.arange(n_triplets)
    refs = np.stack([ca[t_idx, ka], cb[t_idx, kb], cc[t_idx, kc]], axis=1)  # (T, 3, 3)
    refw = np.stack([wa, wb, wc], axis=1)  # (T, 3, 3)
    # Per pixel and candidate: sum over references of |angle(cand, ref) - angle(dash, ref dash)|.
    a_obj = ang(cu[None, :, :, None, :], refs[:, None, None, :, :])  # (T, N, n, 3)
    a_cam = ang(wu[None, :, None, :], refw[:, None, :, :])  # (T, N, 3)
    err = np.abs(a_obj - a_cam[:, :, None, :]).sum(-1)  # (T, N, n)
    k = np.argmin(err, axis=-1)  # (T, N)
    total = np.take_along_axis(err, k[..., None], -1)[..., 0].sum(-1)
    t_best = int(np.argmin(total))
    return cand[np.arange(N), k[t_best]]


def destar(p_star: np.ndarray, p_dash: np.ndarray, mask: np.ndarray, uv: np.ndarray, K: np.ndarray,
           spec: SymmetrySpec, *, method: str = "axis", seed: int = 0) -> DestarResult:
    """Reverse operation: star + dash -> object points consistent up to one symmetry.

    p_star, p_dash: (..., 3) mm (e.g. (H, W, 3) maps); mask: (...) bool; uv: (..., 2) px of the
    original image for every element; K: (3, 3). Returns a :class:`DestarResult`.

    Methods (discrete symmetry; continuous always uses the axis scheme, n = 1 returns the star):

    * ``"axis"`` (default): undash to camera vectors w_i = R (p_i - c); the camera-frame axis b
      solves w_i . b = h_i (the axial star coordinate) in least squares with |b| = 1; about b the
      camera angle theta_i of w_i and the star angle psi_i satisfy n theta_i - psi_i = n gamma
      (mod 2 pi) for one unknown gamma, estimated as a weighted circular mean over all pixels; each
      pixel then takes the candidate k closest to theta_i - gamma. The axis is refined once by
      Kabsch on the chosen points, and the mirrored axis solution is tried too (it matters when h
      carries no sign, e.g. a flat part). Every pixel votes, so no unlucky reference triple can
      spoil the result, and the cost is O(N) with no n^3 search. Continuous: the angle of each
      point on its circle is read from the dash about b.
    * ``"triplet"``: the paper's procedure (15 random reference triples, pairwise angle tests),
      kept as the baseline; ``benchmarks/bench_destar.py`` compares both under noise.

    Degenerate input raises :class:`GeometryError` with the reason: fewer than 3 valid pixels, or
    valid camera vectors that are collinear. NaN/inf pixels are dropped from ``valid``.
    """
    p_star = np.asarray(p_star, dtype=np.float64)
    p_dash = np.asarray(p_dash, dtype=np.float64)
    uv = np.asarray(uv, dtype=np.float64)
    mask = np.asarray(mask, dtype=bool)
    if p_star.shape != p_dash.shape or p_star.shape[-1] != 3:
        raise GeometryError(f"star and dash must both be (..., 3), got {p_star.shape} and {p_dash.shape}")
    if mask.shape != p_star.shape[:-1] or uv.shape != p_star.shape[:-1] + (2,):
        raise GeometryError(f"mask {mask.shape} and uv {uv.shape} must match the maps {p_star.shape[:-1]}")
    if method not in ("axis", "triplet"):
        raise GeometryError(f"unknown destar method {method!r} (axis or triplet)")
    valid = (mask & np.all(np.isfinite(p_star), -1) & np.all(np.isfinite(p_dash), -1)
             & np.all(np.isfinite(uv), -1))
    n_valid = int(valid.sum())
    if n_valid < 3:
        raise GeometryError(f"only {n_valid} valid pixels (need >= 3)")
    points = np.full(p_star.shape, np.nan)
    W = undash(p_dash[valid], uv[valid], K)
    sv = np.linalg.svd(W, compute_uv=False)
    if sv[1] <= 1e-6 * max(sv[0], 1e-12):
        raise GeometryError("the valid points are collinear (dash vectors span a line)")

    ls = _to_axis_frame(p_star[valid], spec)
    F = spec.frame
    if spec.order == 1:
        q = ls
        R_af2c = _kabsch(q, W)
    else:
        n = spec.order
        b0 = _unit_constrained_lstsq(W, ls[:, 2])
        best = None
        for b in (b0, -b0):
            q, R_af2c, res = _assign(ls, W, b, n)
            # One refinement: the rotation fitted to all chosen points gives a better axis.
            if n == 0 or method == "axis":
                q, R_af2c, res = _assign(ls, W, _kabsch(q, W)[:, 2], n)
            if best is None or res < best[2]:
                best = (q, R_af2c, res)
        q, R_af2c, _ = best
        if method == "triplet" and n >= 2:
            q = _triplet_assign(ls, W, n, np.random.default_rng(seed))
            R_af2c = _kabsch(q, W)
    points[valid] = q @ F.T + spec.center
    return DestarResult(points=points, valid=valid, R_m2c=R_af2c @ F.T)
