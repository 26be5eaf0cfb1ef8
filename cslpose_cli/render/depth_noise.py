"""Sensor-like depth: a noise model of a structured-light camera such as T-LESS's Primesense Carmine.

``add_depth_noise(depth, K, "primesense", rng)`` turns a perfect rendered z-depth image into one
that looks like the sensor's, in four documented steps (docs/formats.md, "depth noise"):

1. **Axial Gaussian noise** growing with the square of the distance and with the incidence angle
   theta: sigma_z = 1.2 mm + 1.9e-6 mm^-1 (z - 400 mm)^2 + 0.1 mm / sqrt(z / 1 m) theta^2 /
   (pi / 2 - theta)^2 (Nguyen, Izadi and Lovell, 3DIMPVT 2012, fitted to a Kinect: 1.3 mm at 0.6 m,
   1.9 mm at 1 m facing the camera, 0.4 mm more at 60 degrees);
2. **Disparity quantisation**: the sensor measures disparity d = f b / z in 1/8 px steps with a
   focal length f of about 580 px and a 75 mm baseline b, so depth takes the values f b / d on that
   lattice, steps of about z^2 / (8 f b) (1.4 mm at 0.7 m);
3. **Missing pixels at depth edges**: within 2 px of a jump of more than 20 mm, pixels drop out with
   probability 0.6 (the projected pattern is lost there; T-LESS's depth shows the same seams);
4. **Missing pixels on grazing surfaces**: incidence beyond 70 degrees drops out with a probability
   rising to 1 at 85 degrees; and 0.5 % of all pixels drop out at random.

Depth is z in mm, 0 = none, in the OpenCV camera frame; K (3, 3) px. Pure numpy + OpenCV; the
result depends only on the depth, K and the generator.
"""

from __future__ import annotations

import numpy as np

from ..errors import ConfigError
from ..geometry.camera import backproject, pixel_grid

#: The noise models ``render-gt --depth-noise`` knows.
DEPTH_NOISE_MODELS = ("none", "primesense")

# Primesense-like constants (see the module docstring).
SIGMA0_MM, SIGMA2_PER_MM, Z0_MM, ANGLE_MM = 1.2, 1.9e-6, 400.0, 0.1
FOCAL_PX, BASELINE_MM, SUBPIXEL = 580.0, 75.0, 8.0
EDGE_JUMP_MM, EDGE_RADIUS_PX, EDGE_DROP = 20.0, 2, 0.6
GRAZE_START_DEG, GRAZE_FULL_DEG, RANDOM_DROP = 70.0, 85.0, 0.005


def axial_sigma(z: np.ndarray, theta: np.ndarray | float = 0.0) -> np.ndarray:
    """Axial noise sigma (mm) at z-depth z (mm) and incidence angle theta (rad, < pi / 2)."""
    z = np.asarray(z, dtype=np.float64)
    theta = np.minimum(np.asarray(theta, dtype=np.float64), np.radians(GRAZE_FULL_DEG))
    angular = ANGLE_MM / np.sqrt(np.maximum(z, 1.0) * 1e-3) * theta**2 / (np.pi / 2 - theta) ** 2
    return SIGMA0_MM + SIGMA2_PER_MM * (z - Z0_MM) ** 2 + angular


def quantisation_step(z: np.ndarray) -> np.ndarray:
    """Depth step (mm) of 1/8 px of disparity at z-depth z (mm)."""
    return np.asarray(z, dtype=np.float64) ** 2 / (SUBPIXEL * FOCAL_PX * BASELINE_MM)


def incidence_cos(depth: np.ndarray, K: np.ndarray) -> np.ndarray:
    """|cos| of the angle between each pixel's surface normal (from the depth's gradients) and its
    viewing ray: (H, W) in [0, 1]; 1 where there is no depth."""
    H, W = depth.shape
    z = depth.astype(np.float64)
    X = backproject(z, pixel_grid((0, 0, W, H)), K)
    du = np.zeros_like(X)
    dv = np.zeros_like(X)
    du[:, 1:-1] = X[:, 2:] - X[:, :-2]
    dv[1:-1] = X[2:] - X[:-2]
    n = np.cross(du, dv)
    norm = np.linalg.norm(n, axis=-1)
    ray = X / np.maximum(np.linalg.norm(X, axis=-1, keepdims=True), 1e-9)
    with np.errstate(invalid="ignore", divide="ignore"):
        c = np.abs(np.einsum("hwk,hwk->hw", n, ray)) / norm
    return np.where((z > 0) & (norm > 0) & np.isfinite(c), np.clip(c, 0.0, 1.0), 1.0)


def depth_edges(depth: np.ndarray, jump_mm: float = EDGE_JUMP_MM, radius: int = EDGE_RADIUS_PX) -> np.ndarray:
    """(H, W) bool: pixels within ``radius`` px of a depth jump larger than ``jump_mm`` (or of a
    pixel without depth)."""
    import cv2

    z = depth.astype(np.float32)
    k = cv2.getStructuringElement(cv2.MORPH_RECT, (3, 3))
    big = np.where(z > 0, z, np.float32(1e6))
    jump = (cv2.dilate(z, k) - cv2.erode(big, k)) > jump_mm
    jump |= cv2.erode((z > 0).astype(np.uint8), k) == 0  # next to a pixel without depth (far background)
    if radius > 1:
        jump = cv2.dilate(jump.astype(np.uint8), cv2.getStructuringElement(
            cv2.MORPH_ELLIPSE, (2 * radius - 1, 2 * radius - 1))) > 0
    return jump & (depth > 0)


def add_depth_noise(depth: np.ndarray, K: np.ndarray, model: str, rng: np.random.Generator) -> np.ndarray:
    """A perfect z-depth image (H, W) mm -> the same as the sensor ``model`` would see it (float32 mm,
    0 = missing). ``"none"`` returns the depth unchanged."""
    if model not in DEPTH_NOISE_MODELS:
        raise ConfigError(f"unknown depth noise model {model!r} (known: {', '.join(DEPTH_NOISE_MODELS)})",
                          entry="--depth-noise")
    depth = np.asarray(depth, dtype=np.float32)
    if model == "none":
        return depth
    has = depth > 0
    theta = np.arccos(incidence_cos(depth, K))
    z = depth.astype(np.float64)
    noisy = z + axial_sigma(z, theta) * rng.standard_normal(z.shape)
    disparity = np.round(FOCAL_PX * BASELINE_MM / np.maximum(noisy, 1.0) * SUBPIXEL) / SUBPIXEL
    noisy = FOCAL_PX * BASELINE_MM / np.maximum(disparity, 1.0 / SUBPIXEL)
    angle = np.degrees(theta)
    p_drop = np.clip((angle - GRAZE_START_DEG) / (GRAZE_FULL_DEG - GRAZE_START_DEG), 0.0, 1.0)
    p_drop = np.maximum(p_drop, np.where(depth_edges(depth), EDGE_DROP, 0.0))
    p_drop = np.maximum(p_drop, RANDOM_DROP)
    keep = has & (rng.random(z.shape) >= p_drop) & (noisy > 0)
    return np.where(keep, noisy, 0.0).astype(np.float32)
