"""The toy scene: a unit disc with a 6-fold symmetric perimeter texture, seen edge-on by a line camera.

Frames and units (everything is 2-D, in the disc plane; lengths in disc radii, angles in rad):

- world frame: disc centre at the origin, the disc rotates about the z axis (out of the plane);
- object frame: the disc's own frame; a world point is ``R(alpha) p_obj`` for disc angle ``alpha``;
- camera: pinhole line camera at ``(0, -distance)`` looking along +y; pixel ``u`` (0-based, centre
  ``(width - 1) / 2``) has the ray direction ``((u - cu) / f, 1)``.

The object point seen at a pixel is the first intersection of its ray with the unit circle, so
``p_obj`` lies on the unit circle (pixel errors of object-point images are in disc radii).
The perimeter albedo is a sum of harmonics of ``n * phi`` (n = 6), so the disc looks the same after
a turn by ``theta = 2 pi / n`` and by no smaller angle.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

# Harmonics of the perimeter albedo: (multiple of n, amplitude, phase). Three harmonics with
# unrelated phases: no mirror symmetry and no period shorter than theta.
TEXTURE_HARMONICS: tuple[tuple[int, float, float], ...] = ((1, 0.28, 0.4), (2, 0.12, 2.3), (3, 0.07, 4.4))


@dataclass(frozen=True)
class ToyScene:
    """The disc and the camera.

    order: symmetry order n of the texture (theta = 2 pi / n).
    width: number of pixels of the line camera.
    distance: camera centre to disc centre, in disc radii.
    fill: half field of view as a fraction of the disc's silhouette half angle (< 1: every pixel
        sees the disc).
    supersample: sub-pixel samples averaged for the intensity (box filter).
    ambient: shading = albedo * (ambient + (1 - ambient) * cos(incidence)).
    """

    order: int = 6
    width: int = 64
    distance: float = 3.0
    fill: float = 0.85
    supersample: int = 4
    ambient: float = 0.3

    @property
    def theta(self) -> float:
        """Angle of symmetry 2 pi / n (rad)."""
        return 2.0 * np.pi / self.order

    @property
    def focal(self) -> float:
        """Focal length in pixels."""
        half_fov = self.fill * np.arcsin(1.0 / self.distance)
        return ((self.width - 1) / 2.0 + 0.5) / np.tan(half_fov)

    @property
    def center_pixel(self) -> int:
        """Index of the pixel closest to the optical axis (its ray hits the world angle -pi/2)."""
        return self.width // 2


def texture(phi: np.ndarray, order: int = 6) -> np.ndarray:
    """Perimeter albedo in [0, 1] at object-frame angle ``phi`` (rad); any shape, float64."""
    phi = np.asarray(phi, dtype=np.float64)
    out = np.full(phi.shape, 0.5)
    for mult, amp, phase in TEXTURE_HARMONICS:
        out = out + amp * np.cos(mult * order * phi + phase)
    return out


def ray_hits(scene: ToyScene, u: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Where the rays of (sub-)pixel coordinates ``u`` (any shape) meet the unit circle.

    Returns ``beta`` (world angle of the hit, rad) and ``cos_inc`` (cosine of the angle between the
    surface normal and the direction back to the camera), both shaped like ``u``.
    """
    u = np.asarray(u, dtype=np.float64)
    cu = (scene.width - 1) / 2.0
    d = np.stack([(u - cu) / scene.focal, np.ones_like(u)], axis=-1)
    d = d / np.linalg.norm(d, axis=-1, keepdims=True)
    c = np.array([0.0, -scene.distance])
    # |c + s d|^2 = 1  ->  s^2 + 2 s (c.d) + |c|^2 - 1 = 0, nearest root
    b = d @ c
    disc = b * b - (c @ c - 1.0)
    if np.any(disc <= 0):
        raise AssertionError("a camera ray misses the disc (fill must be < 1)")
    s = -b - np.sqrt(disc)
    hit = c + s[..., None] * d
    beta = np.arctan2(hit[..., 1], hit[..., 0])
    cos_inc = -(hit * d).sum(-1)
    return beta, cos_inc


def pixel_beta(scene: ToyScene) -> np.ndarray:
    """World angle (rad) of the point seen at each pixel centre, ``(width,)`` float64."""
    return ray_hits(scene, np.arange(scene.width, dtype=np.float64))[0]


def render(scene: ToyScene, alpha: np.ndarray) -> np.ndarray:
    """1-D images of the disc at angles ``alpha`` ``(N,)`` rad: ``(N, width)`` float32 in [0, 1]."""
    alpha = np.asarray(alpha, dtype=np.float64).reshape(-1)
    k = scene.supersample
    sub = np.arange(scene.width)[:, None] + (np.arange(k) + 0.5) / k - 0.5  # (W, k)
    beta, cos_inc = ray_hits(scene, sub)
    phi = beta[None] - alpha[:, None, None]  # (N, W, k) object-frame angle
    shade = scene.ambient + (1.0 - scene.ambient) * cos_inc
    img = (texture(phi, scene.order) * shade[None]).mean(-1)
    return img.astype(np.float32)


def object_points(scene: ToyScene, alpha: np.ndarray) -> np.ndarray:
    """Object-point images p^O: ``(N, width, 2)`` float64 unit vectors (object frame, disc radii)."""
    alpha = np.asarray(alpha, dtype=np.float64).reshape(-1)
    phi = pixel_beta(scene)[None] - alpha[:, None]
    return np.stack([np.cos(phi), np.sin(phi)], axis=-1)


def star_points(p_obj: np.ndarray, order: int) -> np.ndarray:
    """csl image p^O*: the angle of each object point multiplied by ``order`` (radius kept).

    p_obj: ``(..., 2)`` -> ``(..., 2)``, same dtype.
    """
    phi = np.arctan2(p_obj[..., 1], p_obj[..., 0])
    rho = np.linalg.norm(p_obj, axis=-1)
    return np.stack([rho * np.cos(order * phi), rho * np.sin(order * phi)], axis=-1).astype(p_obj.dtype)


def angle_grid(step: float, period: float = 2.0 * np.pi) -> np.ndarray:
    """Angles ``0, step, 2 step, ...`` below ``period`` (float64); step must divide the period."""
    n = int(round(period / step))
    return np.arange(n) * (period / n)


def train_angles() -> np.ndarray:
    """Training angles: every pi/180 over a full turn (360 angles)."""
    return angle_grid(np.pi / 180)


def test_angles() -> np.ndarray:
    """Test angles: every pi/900 over a full turn (1,800 angles)."""
    return angle_grid(np.pi / 900)


def mod_diff(a: np.ndarray, b: np.ndarray, period: float) -> np.ndarray:
    """Absolute difference of angles modulo ``period``, in [0, period / 2]."""
    d = np.mod(np.asarray(a) - np.asarray(b), period)
    return np.minimum(d, period - d)
