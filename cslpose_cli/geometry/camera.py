"""Pinhole camera helpers in OpenCV's convention.

Camera frame: x right, y down, z forward; pixel (u, v) = (column, row), pixel centres at integer
coordinates; ``s [u, v, 1]^T = K X_c``. K is (3, 3) float in pixels; points are in mm.
"""

from __future__ import annotations

import numpy as np

from ..errors import GeometryError


def check_K(K: np.ndarray, *, name: str = "K") -> np.ndarray:
    """Validate an intrinsic matrix and return it as (3, 3) float64."""
    K = np.asarray(K, dtype=np.float64)
    if K.shape != (3, 3):
        raise GeometryError(f"{name} must be 3x3, got shape {K.shape}")
    if not np.all(np.isfinite(K)) or K[0, 0] <= 0 or K[1, 1] <= 0 or abs(K[2, 2] - 1) > 1e-9 or np.any(K[2, :2] != 0):
        raise GeometryError(f"{name} is not an intrinsic matrix [fx s cx; 0 fy cy; 0 0 1]")
    return K


def pixel_grid(bbox: tuple[int, int, int, int]) -> np.ndarray:
    """Pixel coordinates of a window: bbox [x, y, w, h] -> uv (h, w, 2) float64, uv[i, j] = (x + j, y + i)."""
    x, y, w, h = (int(v) for v in bbox)
    jj, ii = np.meshgrid(np.arange(w, dtype=np.float64), np.arange(h, dtype=np.float64))
    return np.stack([x + jj, y + ii], axis=-1)


def pixel_rays(uv: np.ndarray, K: np.ndarray) -> np.ndarray:
    """Unit viewing rays of pixels: uv (..., 2) px -> (..., 3) unit vectors in the camera frame."""
    K = check_K(K)
    uv = np.asarray(uv, dtype=np.float64)
    y = (uv[..., 1] - K[1, 2]) / K[1, 1]
    x = (uv[..., 0] - K[0, 2] - K[0, 1] * y) / K[0, 0]
    r = np.stack([x, y, np.ones_like(x)], axis=-1)
    return r / np.linalg.norm(r, axis=-1, keepdims=True)


def ray_rotations(uv: np.ndarray, K: np.ndarray) -> np.ndarray:
    """R_ray of the paper: the rotation taking the z axis onto the viewing ray of each pixel.

    uv (..., 2) px -> (..., 3, 3). Axis z x ray, angle = angle(z, ray): for a unit ray (x, y, z),
    R = I + [k]x + [k]x^2 / (1 + z) with k = (-y, x, 0). Rays are always in front (z > 0).
    """
    r = pixel_rays(uv, K)
    x, y, z = r[..., 0], r[..., 1], r[..., 2]
    f = 1.0 / (1.0 + z)
    R = np.empty(r.shape[:-1] + (3, 3))
    R[..., 0, 0] = 1.0 - x * x * f
    R[..., 0, 1] = -x * y * f
    R[..., 0, 2] = x
    R[..., 1, 0] = -x * y * f
    R[..., 1, 1] = 1.0 - y * y * f
    R[..., 1, 2] = y
    R[..., 2, 0] = -x
    R[..., 2, 1] = -y
    R[..., 2, 2] = z
    return R


def project(points_cam: np.ndarray, K: np.ndarray) -> np.ndarray:
    """Project camera-frame points (..., 3) mm -> pixels (..., 2). Points must have z > 0."""
    K = check_K(K)
    p = np.asarray(points_cam, dtype=np.float64)
    q = p @ K.T
    return q[..., :2] / q[..., 2:3]


def backproject(depth: np.ndarray, uv: np.ndarray, K: np.ndarray) -> np.ndarray:
    """Camera-frame points from depth along z: depth (...) mm at pixels uv (..., 2) -> (..., 3) mm."""
    K = check_K(K)
    uv = np.asarray(uv, dtype=np.float64)
    d = np.asarray(depth, dtype=np.float64)
    y = (uv[..., 1] - K[1, 2]) / K[1, 1]
    x = (uv[..., 0] - K[0, 2] - K[0, 1] * y) / K[0, 0]
    return np.stack([x * d, y * d, d], axis=-1)
