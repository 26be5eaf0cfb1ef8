"""Crops of an image around a box and the network input made from them, shared by training and
inference (no torch here: inference with ONNX Runtime uses them too).

A crop is a square of ``side`` image pixels centred at ``center`` = (u, v) (pixel-centre
coordinates of the ORIGINAL image). Its pixel (i, j) of an ``n x n`` grid has its centre at image
point (u0 + a j, v0 + a i) with a = side / n and (u0, v0) = center - side / 2 + a / 2
(:func:`crop_grid`). The network input is this crop at ``input_size``; its outputs lie on the same
square at ``input_size / 2``.
"""

from __future__ import annotations

import numpy as np

#: Image normalisation: gray in 0..255 -> (gray - 127.5) / 64 (about zero mean, unit spread).
NORM_MEAN, NORM_STD = 127.5, 64.0
#: ITU-R 601 luma weights (as OpenCV's RGB -> gray).
GRAY_WEIGHTS = np.array([0.299, 0.587, 0.114], dtype=np.float32)


def box_center_side(bbox: tuple[int, int, int, int]) -> tuple[np.ndarray, float]:
    """A BOP box [x, y, w, h] (pixels x..x+w-1) -> centre (2,) in pixel-centre coords, side max(w, h)."""
    x, y, w, h = (float(v) for v in bbox)
    return np.array([x + (w - 1) / 2.0, y + (h - 1) / 2.0]), max(w, h, 1.0)


def crop_grid(center: np.ndarray, side: float, n: int) -> tuple[float, float, float]:
    """Affine map of an n x n crop grid: returns (a, u0, v0) with pixel (i, j) at (u0 + a j, v0 + a i)."""
    a = float(side) / n
    return a, float(center[0]) - side / 2.0 + a / 2.0, float(center[1]) - side / 2.0 + a / 2.0


def crop_uv(center: np.ndarray, side: float, n: int) -> np.ndarray:
    """Image coordinates of the crop grid's pixel centres: (n, n, 2) float64 (u, v)."""
    a, u0, v0 = crop_grid(center, side, n)
    j = np.arange(n, dtype=np.float64)
    uu, vv = np.meshgrid(u0 + a * j, v0 + a * j)
    return np.stack([uu, vv], axis=-1)


def crop_image(img: np.ndarray, center: np.ndarray, side: float, n: int) -> np.ndarray:
    """Bilinear crop of an image (H, W[, C]) to (n, n[, C]) float32; outside the image = 0.
    (OpenCV interpolates at 1/32 px sub-pixel steps.)"""
    import cv2

    a, u0, v0 = crop_grid(center, side, n)
    M = np.array([[a, 0.0, u0], [0.0, a, v0]])
    img = np.asarray(img)
    if img.dtype != np.uint8:  # uint8 images are cropped as they are (no float copy of the whole image)
        img = img.astype(np.float32, copy=False)
    out = cv2.warpAffine(img, M, (n, n), flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP,
                         borderMode=cv2.BORDER_CONSTANT, borderValue=0)
    return out.astype(np.float32, copy=False)


def nearest_in_window(bbox: np.ndarray, mask: np.ndarray, center: np.ndarray, side: float, n: int):
    """Nearest map pixel of each crop-grid pixel.

    bbox [x, y, w, h] and mask (h, w) of a map window -> (ii, jj) (n, n) int indices into the window
    (clipped) and valid (n, n) bool (inside the window and the mask).
    """
    uv = crop_uv(center, side, n)
    jj = np.rint(uv[..., 0] - bbox[0]).astype(np.int64)
    ii = np.rint(uv[..., 1] - bbox[1]).astype(np.int64)
    h, w = mask.shape
    inside = (ii >= 0) & (ii < h) & (jj >= 0) & (jj < w)
    ii, jj = np.clip(ii, 0, max(h - 1, 0)), np.clip(jj, 0, max(w - 1, 0))
    valid = inside & (mask[ii, jj] if mask.size else False)
    return ii, jj, valid


def to_gray(img: np.ndarray, color: bool | None = None) -> np.ndarray:
    """(..., n, n, 3) RGB or (..., n, n) float -> (..., n, n) float32 gray (ITU-R 601 weights, as
    OpenCV). ``color``: whether the last axis is colour (default: a 2-D array is gray)."""
    if (img.ndim == 2) if color is None else not color:
        return img.astype(np.float32)
    return np.asarray(img, dtype=np.float32) @ GRAY_WEIGHTS


def normalise(gray: np.ndarray) -> np.ndarray:
    """Gray 0..255 (..., n, n) -> the network input (..., 1, n, n) float32."""
    return ((np.asarray(gray, dtype=np.float32) - NORM_MEAN) / NORM_STD)[..., None, :, :]
