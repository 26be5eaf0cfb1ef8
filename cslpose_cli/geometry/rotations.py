"""Small rotation helpers: axis-angle matrices and a deterministic frame about an axis.

All functions accept any number of leading batch dimensions where stated.
"""

from __future__ import annotations

import numpy as np


def axis_angle_to_matrix(axis: np.ndarray, angle: np.ndarray | float) -> np.ndarray:
    """Rotation matrices about ``axis`` by ``angle`` (right-hand rule).

    axis: (..., 3) (normalised here); angle: (...) rad -> (..., 3, 3) float64.
    """
    axis = np.asarray(axis, dtype=np.float64)
    axis = axis / np.linalg.norm(axis, axis=-1, keepdims=True)
    angle = np.asarray(angle, dtype=np.float64)
    shape = np.broadcast_shapes(axis.shape[:-1], angle.shape)
    axis = np.broadcast_to(axis, shape + (3,))
    angle = np.broadcast_to(angle, shape)
    x, y, z = axis[..., 0], axis[..., 1], axis[..., 2]
    c, s = np.cos(angle), np.sin(angle)
    C = 1.0 - c
    R = np.empty(shape + (3, 3))
    R[..., 0, 0] = c + x * x * C
    R[..., 0, 1] = x * y * C - z * s
    R[..., 0, 2] = x * z * C + y * s
    R[..., 1, 0] = y * x * C + z * s
    R[..., 1, 1] = c + y * y * C
    R[..., 1, 2] = y * z * C - x * s
    R[..., 2, 0] = z * x * C - y * s
    R[..., 2, 1] = z * y * C + x * s
    R[..., 2, 2] = c + z * z * C
    return R


def matrix_to_axis_angle(R: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Axis (..., 3) unit and angle (...) in [0, pi] of rotation matrices (..., 3, 3).

    For angle 0 the axis is returned as z. Uses scipy's robust conversion.
    """
    from scipy.spatial.transform import Rotation

    R = np.asarray(R, dtype=np.float64)
    rv = Rotation.from_matrix(R.reshape(-1, 3, 3)).as_rotvec().reshape(R.shape[:-2] + (3,))
    angle = np.linalg.norm(rv, axis=-1)
    safe = np.where(angle[..., None] > 1e-12, rv / np.maximum(angle[..., None], 1e-300), [0.0, 0.0, 1.0])
    return safe, angle


def frame_about_axis(axis: np.ndarray) -> np.ndarray:
    """A deterministic right-handed orthonormal frame whose third column is ``axis``.

    axis: (3,) -> F (3, 3) with columns (u, v, a), u x v = a. For a = z this is the identity, for
    a = y it is (z, x, y), for a = x it is (y, z, x): the first column is the first coordinate
    axis (in the cyclic order after the axis' dominant one) projected onto the plane normal to a.
    """
    a = np.asarray(axis, dtype=np.float64)
    a = a / np.linalg.norm(a)
    dominant = int(np.argmax(np.abs(a)))
    ref = np.zeros(3)
    ref[(dominant + 1) % 3] = 1.0  # z -> x, x -> y, y -> z
    u = ref - np.dot(ref, a) * a
    u /= np.linalg.norm(u)
    v = np.cross(a, u)
    return np.stack([u, v, a], axis=1)


def canonical_axis(axis: np.ndarray) -> np.ndarray:
    """Unit axis with the sign chosen so that its largest-magnitude component is positive."""
    a = np.asarray(axis, dtype=np.float64)
    a = a / np.linalg.norm(a)
    return a if a[np.argmax(np.abs(a))] > 0 else -a
