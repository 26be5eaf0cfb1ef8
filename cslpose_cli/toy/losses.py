"""The losses of Table I (the paper's Eqs. 3-9), per sample, in torch.

Every function returns a ``(B,)`` tensor (one loss per sample); training minimises its mean.
Vectors and object points are 2-D (last dim 2); ``|.|`` is the Euclidean norm, as in the paper.
``order`` is the symmetry order n; the angle of symmetry is theta = 2 pi / n.
"""

from __future__ import annotations

import math

import torch

_EPS = 1e-12  # keeps the gradient of |v| finite at v = 0 (bias ~1e-6, far below every error here)


def _norm(v: torch.Tensor) -> torch.Tensor:
    """Euclidean norm over the last dim with a finite gradient at 0."""
    return torch.sqrt((v * v).sum(-1) + _EPS)


def rotations(order: int, dtype: torch.dtype = torch.float32) -> torch.Tensor:
    """The n rotations Rot(k theta), k = 0..n-1: ``(n, 2, 2)``."""
    k = torch.arange(order, dtype=torch.float64) * (2.0 * math.pi / order)
    c, s = torch.cos(k), torch.sin(k)
    return torch.stack([torch.stack([c, -s], -1), torch.stack([s, c], -1)], -2).to(dtype)


def _equivalents(y: torch.Tensor, order: int) -> torch.Tensor:
    """Symmetric equivalents Rot(k theta) y of 2-vectors: ``(B, ..., 2)`` -> ``(B, n, ..., 2)``."""
    R = rotations(order, y.dtype)  # (n, 2, 2)
    eq = torch.einsum("kij,b...j->bk...i", R, y)
    return eq


def ae(y_hat: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
    """Eq. 3 (normalized angle / ae): |y - y_hat|.  y_hat ``(B, 1)``, y ``(B,)`` (rad)."""
    return (y_hat[:, 0] - y).abs()


def angle_mos_ae(y_hat: torch.Tensor, y: torch.Tensor, order: int) -> torch.Tensor:
    """Eq. 4 (angle / mos-ae): min_k |y - y_hat + k theta|.  y_hat ``(B, 1)``, y ``(B,)`` (rad)."""
    theta = 2.0 * math.pi / order
    d = torch.remainder(y_hat[:, 0] - y, theta)
    return torch.minimum(d, theta - d)


def vector_mos_ae(y_hat: torch.Tensor, y: torch.Tensor, order: int) -> torch.Tensor:
    """Eq. 5 (vector / mos-ae): min_k |Rot(k theta) y - y_hat|.  y_hat, y ``(B, 2)``."""
    return _norm(_equivalents(y, order) - y_hat[:, None]).amin(1)


def vector_ae(y_hat: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
    """Eq. 6 (csl vector / ae): |y - y_hat|.  y_hat, y ``(B, 2)``."""
    return _norm(y - y_hat)


def pmos_mae(y_hat: torch.Tensor, y: torch.Tensor, order: int) -> torch.Tensor:
    """Eq. 7 (p^O image / pmos-mae): 1/m sum_i min_k |Rot(k theta) y_i - y_hat_i|.

    y_hat, y: ``(B, m, 2)`` object-point images (m pixels).
    """
    return _norm(_equivalents(y, order) - y_hat[:, None]).amin(1).mean(-1)


def imos_mae(y_hat: torch.Tensor, y: torch.Tensor, order: int) -> torch.Tensor:
    """Eq. 8 (p^O image / imos-mae): 1/m min_k sum_i |Rot(k theta) y_i - y_hat_i|.  ``(B, m, 2)``."""
    return _norm(_equivalents(y, order) - y_hat[:, None]).mean(-1).amin(1)


def image_mae(y_hat: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
    """Eq. 9 (csl image / mae): 1/m sum_i |y_i - y_hat_i|.  ``(B, m, 2)``."""
    return _norm(y - y_hat).mean(-1)
