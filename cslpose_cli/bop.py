"""BOP-format I/O: one typed reader/writer pair per format, in one place.

Conventions (as the BOP toolkit): model units and translations in mm; rotations 3x3 row-major;
OpenCV camera (x right, y down, z forward); ``s [u, v, 1]^T = K (R p + t)``; pixel (u, v) = (column,
row) with pixel centres at integer coordinates. Every reader validates what it reads and raises
:class:`~cslpose_cli.errors.FormatError` naming the file, the entry and what is wrong. Every writer
writes atomically (temporary file, then rename).

Folder layout helpers (:func:`scene_dir` and friends) follow the toolkit's names:
``DATASET/SPLIT/{scene_id:06d}/rgb/{im_id:06d}.png`` and so on.
"""

from __future__ import annotations

import io
import json
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterable, Sequence

import numpy as np

from .errors import FormatError, GeometryError
from .fileio import atomic_path, write_error, write_text_atomic

PathLike = str | Path

# ----------------------------------------------------------------------------------------------
# Small validation helpers


def _read_text(path: Path) -> str:
    """A UTF-8 text file, with or without a BOM (spreadsheet programs write one); FormatError when
    it is missing or unreadable."""
    try:
        return path.read_text(encoding="utf-8-sig")
    except FileNotFoundError:
        raise FormatError("file not found", path=path) from None
    except OSError as err:
        raise FormatError(f"cannot read ({err.strerror})", path=path) from None
    except UnicodeDecodeError as err:
        raise FormatError(f"not UTF-8 text (byte {err.start})", path=path) from None


def _load_json(path: PathLike) -> Any:
    path = Path(path)
    text = _read_text(path)
    try:
        return json.loads(text)
    except json.JSONDecodeError as err:
        raise FormatError(f"invalid JSON at line {err.lineno}, column {err.colno}: {err.msg}", path=path) from None


def _dump_json(path: PathLike, data: Any, *, compact_lists: bool = True) -> None:
    text = json.dumps(data, indent=2, sort_keys=False)
    if compact_lists:  # keep number lists on one line, as the toolkit writes them
        import re

        text = re.sub(r"\[\s+([^\[\]{}]*?)\s+\]", lambda m: "[" + " ".join(m.group(1).split()) + "]", text)
    write_text_atomic(path, text + "\n")


def _shown(value: Any) -> str:
    """``repr`` of a bad value for an error message, cut to 60 characters."""
    text = repr(value)
    return text if len(text) <= 60 else text[:57] + "..."


def _is_number(v: Any) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool)


def _number(value: Any, path: PathLike, entry: str, key: str) -> float:
    """Validate one finite number (e.g. "score must be a number, got 'high'")."""
    if not _is_number(value):
        raise FormatError(f"{key} must be a number, got {_shown(value)}", path=path, entry=entry)
    if not np.isfinite(value):
        raise FormatError(f"{key} must be finite, got {value!r}", path=path, entry=entry)
    return float(value)


def _numbers(value: Any, n: int | None, path: PathLike, entry: str, key: str) -> np.ndarray:
    """Validate a flat list of ``n`` finite numbers and return it as float64."""
    if not isinstance(value, (list, tuple)) or not all(_is_number(v) for v in value):
        what = f"a list of {n} numbers" if n is not None else "a list of numbers"
        raise FormatError(f"{key} must be {what}, got {_shown(value)}", path=path, entry=entry)
    if n is not None and len(value) != n:
        raise FormatError(f"'{key}' must have {n} numbers, got {len(value)}", path=path, entry=entry)
    arr = np.asarray(value, dtype=np.float64)
    if not np.all(np.isfinite(arr)):
        raise FormatError(f"'{key}' contains NaN or infinity", path=path, entry=entry)
    return arr


def _require(d: Any, key: str, path: PathLike, entry: str) -> Any:
    if not isinstance(d, dict):
        raise FormatError("must be a JSON object", path=path, entry=entry)
    if key not in d:
        raise FormatError(f"missing key '{key}'", path=path, entry=entry)
    return d[key]


def _int(value: Any, path: PathLike, entry: str, key: str) -> int:
    if isinstance(value, bool) or not isinstance(value, (int, float)) or value != int(value):
        raise FormatError(f"'{key}' must be an integer, got {value!r}", path=path, entry=entry)
    return int(value)


def _int_key(key: str, path: PathLike) -> int:
    try:
        return int(key)
    except ValueError:
        raise FormatError(f"key {key!r} is not an integer image id", path=path) from None


def check_rotation(R: np.ndarray, *, tol: float = 1e-4) -> str | None:
    """Return None if ``R`` (3, 3) is a rotation within ``tol``, else a short reason."""
    if R.shape != (3, 3) or not np.all(np.isfinite(R)):
        return "is not a finite 3x3 matrix"
    err = np.abs(R.T @ R - np.eye(3)).max()
    if err > tol:
        return f"is not orthonormal (max |R^T R - I| = {err:.2g})"
    if np.linalg.det(R) < 0:
        return "is a reflection (det < 0)"
    return None


def _rotation(value: Any, path: PathLike, entry: str, key: str, tol: float = 1e-4) -> np.ndarray:
    R = _numbers(value, 9, path, entry, key).reshape(3, 3)
    reason = check_rotation(R, tol=tol)
    if reason:
        raise FormatError(f"'{key}' {reason}", path=path, entry=entry)
    return R


def _flat(a: np.ndarray) -> list[float]:
    return [float(x) for x in np.asarray(a, dtype=np.float64).ravel()]


def _intrinsics(value: Any, path: PathLike, entry: str, key: str = "cam_K") -> np.ndarray:
    K = _numbers(value, 9, path, entry, key).reshape(3, 3)
    if K[0, 0] <= 0 or K[1, 1] <= 0 or K[2, 2] != 1 or np.any(K[2, :2] != 0) or K[1, 0] != 0:
        raise FormatError(f"'{key}' is not an intrinsic matrix [fx 0 cx; 0 fy cy; 0 0 1]", path=path, entry=entry)
    return K


# ----------------------------------------------------------------------------------------------
# camera.json


@dataclass
class Camera:
    """Dataset-level sensor defaults (``camera.json``).

    K: (3, 3) float64 intrinsics in pixels; width, height: image size in pixels;
    depth_scale: mm per unit of the uint16 depth PNGs.
    """

    K: np.ndarray
    width: int
    height: int
    depth_scale: float = 1.0


def read_camera(path: PathLike) -> Camera:
    d = _load_json(path)
    e = "camera"
    for key in ("fx", "fy", "cx", "cy", "width", "height"):
        _require(d, key, path, e)
    fx, fy, cx, cy = (_number(d[k], path, e, k) for k in ("fx", "fy", "cx", "cy"))
    if fx <= 0 or fy <= 0:
        raise FormatError("focal lengths must be positive", path=path, entry=e)
    width, height = _int(d["width"], path, e, "width"), _int(d["height"], path, e, "height")
    if width <= 0 or height <= 0:
        raise FormatError("width and height must be positive", path=path, entry=e)
    depth_scale = _number(d.get("depth_scale", 1.0), path, e, "depth_scale")
    K = np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])
    return Camera(K=K, width=width, height=height, depth_scale=depth_scale)


def write_camera(path: PathLike, cam: Camera) -> None:
    K = np.asarray(cam.K, dtype=np.float64)
    _dump_json(path, {"cx": float(K[0, 2]), "cy": float(K[1, 2]), "depth_scale": float(cam.depth_scale),
                      "fx": float(K[0, 0]), "fy": float(K[1, 1]), "height": int(cam.height), "width": int(cam.width)})


def parse_intrinsics(text: str) -> np.ndarray:
    """``"fx,fy,cx,cy"`` -> (3, 3) K (for the ``--K`` options of the CLI)."""
    try:
        fx, fy, cx, cy = (float(v) for v in text.split(","))
    except ValueError:
        raise FormatError(f"expected four numbers 'fx,fy,cx,cy', got {text!r}", entry="--K") from None
    if fx <= 0 or fy <= 0:
        raise FormatError("focal lengths must be positive", entry="--K")
    return np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])


# ----------------------------------------------------------------------------------------------
# scene_camera.json


@dataclass
class SceneCamera:
    """Per-image camera (``scene_camera.json``): K (3, 3), depth_scale (mm per depth unit), and the
    optional world-to-camera pose (R_w2c (3, 3), t_w2c (3,) mm)."""

    K: np.ndarray
    depth_scale: float = 1.0
    R_w2c: np.ndarray | None = None
    t_w2c: np.ndarray | None = None


def read_scene_camera(path: PathLike) -> dict[int, SceneCamera]:
    d = _load_json(path)
    if not isinstance(d, dict):
        raise FormatError("must be a JSON object {im_id: {...}}", path=path)
    out: dict[int, SceneCamera] = {}
    for key, v in d.items():
        im_id = _int_key(key, path)
        e = f"image {im_id}"
        K = _intrinsics(_require(v, "cam_K", path, e), path, e)
        depth_scale = _number(v.get("depth_scale", 1.0), path, e, "depth_scale")
        R = _rotation(v["cam_R_w2c"], path, e, "cam_R_w2c") if "cam_R_w2c" in v else None
        t = _numbers(v["cam_t_w2c"], 3, path, e, "cam_t_w2c") if "cam_t_w2c" in v else None
        out[im_id] = SceneCamera(K=K, depth_scale=depth_scale, R_w2c=R, t_w2c=t)
    return out


def write_scene_camera(path: PathLike, cams: dict[int, SceneCamera]) -> None:
    data = {}
    for im_id in sorted(cams):
        c = cams[im_id]
        entry: dict[str, Any] = {"cam_K": _flat(c.K), "depth_scale": float(c.depth_scale)}
        if c.R_w2c is not None:
            entry["cam_R_w2c"] = _flat(c.R_w2c)
        if c.t_w2c is not None:
            entry["cam_t_w2c"] = _flat(c.t_w2c)
        data[str(im_id)] = entry
    _dump_json(path, data)


# ----------------------------------------------------------------------------------------------
# scene_gt.json


@dataclass
class GtPose:
    """One ground-truth instance (``scene_gt.json``): model-to-camera R (3, 3), t (3,) mm."""

    obj_id: int
    R_m2c: np.ndarray
    t_m2c: np.ndarray


def read_scene_gt(path: PathLike) -> dict[int, list[GtPose]]:
    d = _load_json(path)
    if not isinstance(d, dict):
        raise FormatError("must be a JSON object {im_id: [...]}", path=path)
    out: dict[int, list[GtPose]] = {}
    for key, items in d.items():
        im_id = _int_key(key, path)
        if not isinstance(items, list):
            raise FormatError("must be a list of instances", path=path, entry=f"image {im_id}")
        poses = []
        for gt_id, v in enumerate(items):
            e = f"image {im_id}, gt {gt_id}"
            obj_id = _int(_require(v, "obj_id", path, e), path, e, "obj_id")
            R = _rotation(_require(v, "cam_R_m2c", path, e), path, e, "cam_R_m2c")
            t = _numbers(_require(v, "cam_t_m2c", path, e), 3, path, e, "cam_t_m2c")
            poses.append(GtPose(obj_id=obj_id, R_m2c=R, t_m2c=t))
        out[im_id] = poses
    return out


def write_scene_gt(path: PathLike, gts: dict[int, list[GtPose]]) -> None:
    data = {str(im_id): [{"cam_R_m2c": _flat(g.R_m2c), "cam_t_m2c": _flat(g.t_m2c), "obj_id": int(g.obj_id)}
                         for g in gts[im_id]] for im_id in sorted(gts)}
    _dump_json(path, data)


# ----------------------------------------------------------------------------------------------
# scene_gt_info.json


@dataclass
class GtInfo:
    """Per-instance visibility statistics (``scene_gt_info.json``), parallel to scene_gt.

    bbox_obj: [x, y, w, h] of the full silhouette (may extend outside the image);
    bbox_visib: [x, y, w, h] of the visible part ([-1]*4 when nothing is visible);
    px_count_all / px_count_valid / px_count_visib: pixel counts; visib_fract = visib / all.
    """

    bbox_obj: tuple[int, int, int, int]
    bbox_visib: tuple[int, int, int, int]
    px_count_all: int
    px_count_valid: int
    px_count_visib: int
    visib_fract: float


_GT_INFO_KEYS = ("bbox_obj", "bbox_visib", "px_count_all", "px_count_valid", "px_count_visib", "visib_fract")


def read_scene_gt_info(path: PathLike) -> dict[int, list[GtInfo]]:
    d = _load_json(path)
    if not isinstance(d, dict):
        raise FormatError("must be a JSON object {im_id: [...]}", path=path)
    out: dict[int, list[GtInfo]] = {}
    for key, items in d.items():
        im_id = _int_key(key, path)
        if not isinstance(items, list):
            raise FormatError("must be a list of instances", path=path, entry=f"image {im_id}")
        infos = []
        for gt_id, v in enumerate(items):
            e = f"image {im_id}, gt {gt_id}"
            for k in _GT_INFO_KEYS:
                _require(v, k, path, e)
            bo = tuple(int(x) for x in _numbers(v["bbox_obj"], 4, path, e, "bbox_obj"))
            bv = tuple(int(x) for x in _numbers(v["bbox_visib"], 4, path, e, "bbox_visib"))
            counts = [_int(v[k], path, e, k) for k in ("px_count_all", "px_count_valid", "px_count_visib")]
            vf = _number(v["visib_fract"], path, e, "visib_fract")
            if not 0.0 <= vf <= 1.0 + 1e-9:
                raise FormatError(f"'visib_fract' must be in [0, 1], got {vf}", path=path, entry=e)
            infos.append(GtInfo(bo, bv, *counts, vf))  # type: ignore[arg-type]
        out[im_id] = infos
    return out


def write_scene_gt_info(path: PathLike, infos: dict[int, list[GtInfo]]) -> None:
    data = {str(im_id): [{"bbox_obj": [int(x) for x in g.bbox_obj], "bbox_visib": [int(x) for x in g.bbox_visib],
                          "px_count_all": int(g.px_count_all), "px_count_valid": int(g.px_count_valid),
                          "px_count_visib": int(g.px_count_visib), "visib_fract": float(g.visib_fract)}
                         for g in infos[im_id]] for im_id in sorted(infos)}
    _dump_json(path, data)


# ----------------------------------------------------------------------------------------------
# models_info.json


@dataclass
class ModelInfo:
    """One object's entry of ``models_info.json`` (mm, model frame).

    symmetries_discrete: list of (4, 4) [R t; 0 1] (identity not listed), each p -> R p + t;
    symmetries_continuous: list of (axis (3,), offset (3,)): rotation about the line through
    ``offset`` with direction ``axis``.
    """

    diameter: float
    min_xyz: np.ndarray
    size_xyz: np.ndarray
    symmetries_discrete: list[np.ndarray] = field(default_factory=list)
    symmetries_continuous: list[tuple[np.ndarray, np.ndarray]] = field(default_factory=list)


def read_models_info(path: PathLike) -> dict[int, ModelInfo]:
    d = _load_json(path)
    if not isinstance(d, dict):
        raise FormatError("must be a JSON object {obj_id: {...}}", path=path)
    out: dict[int, ModelInfo] = {}
    for key, v in d.items():
        obj_id = _int_key(key, path)
        e = f"object {obj_id}"
        diameter = _number(_require(v, "diameter", path, e), path, e, "diameter")
        if diameter <= 0:
            raise FormatError("'diameter' must be positive", path=path, entry=e)
        min_xyz = np.array([_number(v.get(f"min_{a}", 0.0), path, e, f"min_{a}") for a in "xyz"])
        size_xyz = np.array([_number(v.get(f"size_{a}", 0.0), path, e, f"size_{a}") for a in "xyz"])
        disc = []
        sym_d = v.get("symmetries_discrete", [])
        if not isinstance(sym_d, list):
            raise FormatError("'symmetries_discrete' must be a list", path=path, entry=e)
        for i, m in enumerate(sym_d):
            M = _numbers(m, 16, path, f"{e}, symmetries_discrete[{i}]", "matrix").reshape(4, 4)
            reason = check_rotation(M[:3, :3], tol=1e-3)
            if reason:
                raise FormatError(f"rotation part {reason}", path=path, entry=f"{e}, symmetries_discrete[{i}]")
            if np.abs(M[3] - [0, 0, 0, 1]).max() > 1e-6:
                raise FormatError("last row must be [0, 0, 0, 1]", path=path, entry=f"{e}, symmetries_discrete[{i}]")
            disc.append(M)
        cont = []
        sym_c = v.get("symmetries_continuous", [])
        if not isinstance(sym_c, list):
            raise FormatError("'symmetries_continuous' must be a list", path=path, entry=e)
        for i, s in enumerate(sym_c):
            ei = f"{e}, symmetries_continuous[{i}]"
            axis = _numbers(_require(s, "axis", path, ei), 3, path, ei, "axis")
            offset = _numbers(s.get("offset", [0, 0, 0]), 3, path, ei, "offset")
            if np.linalg.norm(axis) < 1e-9:
                raise FormatError("'axis' must be non-zero", path=path, entry=ei)
            cont.append((axis, offset))
        out[obj_id] = ModelInfo(diameter, min_xyz, size_xyz, disc, cont)
    return out


def write_models_info(path: PathLike, infos: dict[int, ModelInfo]) -> None:
    data = {}
    for obj_id in sorted(infos):
        m = infos[obj_id]
        entry: dict[str, Any] = {"diameter": float(m.diameter)}
        for i, a in enumerate("xyz"):
            entry[f"min_{a}"] = float(m.min_xyz[i])
        for i, a in enumerate("xyz"):
            entry[f"size_{a}"] = float(m.size_xyz[i])
        if m.symmetries_discrete:
            entry["symmetries_discrete"] = [_flat(M) for M in m.symmetries_discrete]
        if m.symmetries_continuous:
            entry["symmetries_continuous"] = [{"axis": _flat(a), "offset": _flat(o)} for a, o in m.symmetries_continuous]
        data[str(obj_id)] = entry
    _dump_json(path, data)


# ----------------------------------------------------------------------------------------------
# test_targets_bop19.json


@dataclass(frozen=True)
class Target:
    """One evaluation target: ``inst_count`` instances of ``obj_id`` in image (scene_id, im_id)."""

    scene_id: int
    im_id: int
    obj_id: int
    inst_count: int


def read_targets(path: PathLike) -> list[Target]:
    d = _load_json(path)
    if not isinstance(d, list):
        raise FormatError("must be a JSON list of targets", path=path)
    out = []
    for i, v in enumerate(d):
        e = f"target {i}"
        vals = [_int(_require(v, k, path, e), path, e, k) for k in ("scene_id", "im_id", "obj_id", "inst_count")]
        if vals[3] < 1:
            raise FormatError("'inst_count' must be >= 1", path=path, entry=e)
        out.append(Target(*vals))
    return out


def write_targets(path: PathLike, targets: Iterable[Target]) -> None:
    _dump_json(path, [{"im_id": t.im_id, "inst_count": t.inst_count, "obj_id": t.obj_id, "scene_id": t.scene_id}
                      for t in targets])


# ----------------------------------------------------------------------------------------------
# Results CSV (scene_id,im_id,obj_id,score,R,t,time)


@dataclass
class PoseEstimate:
    """One pose estimate of a results CSV: R (3, 3), t (3,) mm, time in seconds (< 0 = unknown)."""

    scene_id: int
    im_id: int
    obj_id: int
    score: float
    R: np.ndarray
    t: np.ndarray
    time: float = -1.0
    line: int = 0  # 1-based line of the results CSV it was read from (0 = not read from a file)


RESULTS_HEADER = "scene_id,im_id,obj_id,score,R,t,time"


def read_results(path: PathLike, *, check_rotations: bool = True) -> list[PoseEstimate]:
    """Read a BOP results CSV, validated as the BOP toolkit does.

    Each line has 7 fields; R has 9 and t 3 space-separated numbers; all estimates of one image
    carry the same time. Errors name the line number (1-based, the header is line 1).
    """
    path = Path(path)
    text = _read_text(path)
    if not text.strip():
        raise FormatError(f"the file is empty, without even the header line {RESULTS_HEADER} (a results file "
                          "with no estimates has it); did the step that wrote it fail?", path=path)
    lines = text.splitlines()
    out: list[PoseEstimate] = []
    times: dict[tuple[int, int], float] = {}
    for lineno, line in enumerate(lines, start=1):
        if not line.strip():
            continue
        if lineno == 1 and line.strip().startswith("scene_id"):
            continue
        e = f"line {lineno}"
        fields = line.split(",")
        if len(fields) != 7:
            raise FormatError(f"expected 7 comma-separated fields, got {len(fields)}", path=path, entry=e)
        try:
            scene_id, im_id, obj_id = (int(f) for f in fields[:3])
            score = float(fields[3])
            R = np.array([float(x) for x in fields[4].split()], dtype=np.float64)
            t = np.array([float(x) for x in fields[5].split()], dtype=np.float64)
            time = float(fields[6])
        except ValueError as err:
            raise FormatError(f"not a number ({err})", path=path, entry=e) from None
        if R.size != 9:
            raise FormatError(f"R must have 9 numbers, got {R.size}", path=path, entry=e)
        if t.size != 3:
            raise FormatError(f"t must have 3 numbers, got {t.size}", path=path, entry=e)
        if not (np.all(np.isfinite(R)) and np.all(np.isfinite(t)) and math.isfinite(score) and math.isfinite(time)):
            raise FormatError("NaN or infinity", path=path, entry=e)
        R = R.reshape(3, 3)
        if check_rotations:
            reason = check_rotation(R, tol=1e-3)
            if reason:
                raise FormatError(f"R {reason}", path=path, entry=e)
        key = (scene_id, im_id)
        if key in times and times[key] != time:
            raise FormatError(f"time {time} differs from the time {times[key]} of an earlier estimate of scene "
                              f"{scene_id}, image {im_id} (the time is per image)", path=path, entry=e)
        times[key] = time
        out.append(PoseEstimate(scene_id, im_id, obj_id, score, R, t, time, line=lineno))
    return out


def format_results(estimates: Sequence[PoseEstimate], *, header: bool = True) -> str:
    """Results CSV text (``header=False`` for shards that are appended to a file with a header)."""
    buf = io.StringIO()
    if header:
        buf.write(RESULTS_HEADER + "\n")
    for est in estimates:
        R = " ".join(f"{x:.9g}" for x in np.asarray(est.R).ravel())
        t = " ".join(f"{x:.9g}" for x in np.asarray(est.t).ravel())
        buf.write(f"{est.scene_id},{est.im_id},{est.obj_id},{est.score:.9g},{R},{t},{est.time:.9g}\n")
    return buf.getvalue()


def write_results(path: PathLike, estimates: Sequence[PoseEstimate], *, header: bool = True) -> None:
    write_text_atomic(path, format_results(estimates, header=header))


# ----------------------------------------------------------------------------------------------
# Detections JSON (BOP default detections)


@dataclass
class Detection:
    """A 2D detection in the BOP default form: bbox [x, y, w, h] in pixels, optional COCO RLE
    ``segmentation`` ({size: [h, w], counts}), ``time`` in seconds (< 0 = unknown)."""

    scene_id: int
    im_id: int
    obj_id: int
    score: float
    bbox: tuple[float, float, float, float]
    segmentation: dict | None = None
    time: float = -1.0


def read_detections(path: PathLike) -> list[Detection]:
    d = _load_json(path)
    if not isinstance(d, list):
        raise FormatError("must be a JSON list of detections", path=path)
    out = []
    for i, v in enumerate(d):
        e = f"detection {i}"
        scene_id = _int(_require(v, "scene_id", path, e), path, e, "scene_id")
        im_id = _int(_require(v, "image_id", path, e), path, e, "image_id")
        obj_id = _int(_require(v, "category_id", path, e), path, e, "category_id")
        score = _number(_require(v, "score", path, e), path, e, "score")
        bbox = tuple(float(x) for x in _numbers(_require(v, "bbox", path, e), 4, path, e, "bbox"))
        seg = v.get("segmentation")
        if seg is not None and not (isinstance(seg, dict) and "counts" in seg and "size" in seg):
            raise FormatError("'segmentation' must be COCO RLE {size, counts}", path=path, entry=e)
        time = _number(v.get("time", -1.0), path, e, "time")
        out.append(Detection(scene_id, im_id, obj_id, score, bbox, seg, time))  # type: ignore[arg-type]
    return out


def write_detections(path: PathLike, detections: Iterable[Detection]) -> None:
    data = []
    for det in detections:
        entry: dict[str, Any] = {"scene_id": det.scene_id, "image_id": det.im_id, "category_id": det.obj_id,
                                 "score": float(det.score), "bbox": [float(x) for x in det.bbox], "time": float(det.time)}
        if det.segmentation is not None:
            entry["segmentation"] = det.segmentation
        data.append(entry)
    _dump_json(path, data)


# ----------------------------------------------------------------------------------------------
# Images, depth, masks


def read_image(path: PathLike, *, gray: bool = False) -> np.ndarray:
    """Read an image: (H, W, 3) uint8 RGB, or (H, W) uint8 when ``gray`` (or the file is single-channel)."""
    import cv2

    path = Path(path)
    if not path.is_file():
        raise FormatError("image not found", path=path)
    flag = cv2.IMREAD_GRAYSCALE if gray else cv2.IMREAD_UNCHANGED
    img = cv2.imread(str(path), flag)
    if img is None:
        raise FormatError("cannot decode image", path=path)
    if img.dtype != np.uint8:
        img = (img / 257).astype(np.uint8) if img.dtype == np.uint16 else img.astype(np.uint8)
    if img.ndim == 3:
        img = cv2.cvtColor(img[..., :3], cv2.COLOR_BGR2RGB)
    return img


def image_size(path: PathLike) -> tuple[int, int]:
    """(width, height) of an image file (decoded: OpenCV has no header-only read)."""
    img = read_image(path, gray=True)
    return img.shape[1], img.shape[0]


def write_image(path: PathLike, img: np.ndarray, *, jpeg_quality: int = 95) -> None:
    """Write (H, W, 3) uint8 RGB or (H, W) uint8 gray as PNG/JPEG (by suffix)."""
    import cv2

    img = np.asarray(img)
    if img.ndim == 3:
        img = cv2.cvtColor(img, cv2.COLOR_RGB2BGR)
    with atomic_path(path) as tmp:
        params = [cv2.IMWRITE_JPEG_QUALITY, jpeg_quality] if tmp.suffix.lower() in (".jpg", ".jpeg") else []
        if not cv2.imwrite(str(tmp), img, params):
            raise write_error(path)


def read_depth(path: PathLike, depth_scale: float) -> np.ndarray:
    """Read a uint16 depth PNG -> (H, W) float32 depth in mm (0 = no measurement)."""
    import cv2

    path = Path(path)
    if not path.is_file():
        raise FormatError("depth image not found", path=path)
    d = cv2.imread(str(path), cv2.IMREAD_ANYDEPTH)
    if d is None:
        raise FormatError("cannot decode depth image", path=path)
    if d.ndim != 2:
        raise FormatError("depth image must have one channel", path=path)
    return d.astype(np.float32) * np.float32(depth_scale)


def write_depth(path: PathLike, depth_mm: np.ndarray, depth_scale: float) -> None:
    """Write (H, W) depth in mm as a uint16 PNG with ``png = round(depth / depth_scale)``."""
    import cv2

    q = np.round(np.asarray(depth_mm, dtype=np.float64) / depth_scale)
    if q.max(initial=0) > 65535:
        raise FormatError(f"depth {q.max() * depth_scale:.0f} mm exceeds the uint16 range at depth_scale "
                          f"{depth_scale}; use a larger depth_scale", path=path)
    with atomic_path(path) as tmp:
        if not cv2.imwrite(str(tmp), q.astype(np.uint16)):
            raise write_error(path)


def read_mask(path: PathLike) -> np.ndarray:
    """Read a mask PNG -> (H, W) bool (non-zero = set)."""
    import cv2

    path = Path(path)
    if not path.is_file():
        raise FormatError("mask not found", path=path)
    m = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE)
    if m is None:
        raise FormatError("cannot decode mask", path=path)
    return m > 0


def write_mask(path: PathLike, mask: np.ndarray) -> None:
    """Write (H, W) bool as a uint8 PNG with values 0 / 255 (as the toolkit)."""
    import cv2

    with atomic_path(path) as tmp:
        if not cv2.imwrite(str(tmp), np.asarray(mask, dtype=np.uint8) * 255):
            raise write_error(path)


def encode_rle(mask: np.ndarray) -> dict:
    """(H, W) bool mask -> COCO RLE ``{"size": [h, w], "counts": str}``: the JSON form of a
    detection's ``segmentation`` (docs/formats.md)."""
    from pycocotools import mask as mask_util

    rle = mask_util.encode(np.asfortranarray(np.asarray(mask, dtype=np.uint8)))
    return {"size": [int(v) for v in rle["size"]], "counts": rle["counts"].decode("ascii")}


def decode_rle(segmentation: dict, shape: tuple[int, int]) -> np.ndarray:
    """A detection's COCO RLE segmentation ({size: [h, w], counts}) -> (H, W) bool mask."""
    from pycocotools import mask as mask_util

    rle = dict(segmentation)
    if isinstance(rle.get("counts"), str):
        rle["counts"] = rle["counts"].encode("ascii")
    try:
        m = mask_util.decode(rle).astype(bool)
    except Exception as err:  # pycocotools raises bare exceptions on malformed RLE
        raise GeometryError(f"cannot decode the detection's segmentation ({err})") from None
    if m.shape != tuple(shape):
        raise GeometryError(f"the detection's segmentation is {m.shape[1]} x {m.shape[0]}, the image "
                            f"{shape[1]} x {shape[0]}")
    return m


# ----------------------------------------------------------------------------------------------
# PLY models


def read_model(path: PathLike):
    """Read a PLY mesh (or any mesh format trimesh reads, chosen by the suffix) through trimesh,
    keeping the vertex order (``process=False``).

    Returns a ``trimesh.Trimesh`` with the file's vertices (mm, model frame, for BOP models).
    """
    import trimesh

    path = Path(path)
    if not path.is_file():
        raise FormatError("model not found", path=path)
    try:
        mesh = trimesh.load(str(path), file_type=path.suffix.lstrip(".").lower() or "ply", process=False, force="mesh")
    except Exception as err:  # trimesh raises many types on malformed files
        raise FormatError(f"cannot read mesh ({type(err).__name__}: {err})", path=path) from None
    if not isinstance(mesh, trimesh.Trimesh) or len(mesh.vertices) == 0:
        raise FormatError("file holds no triangle mesh", path=path)
    if not np.all(np.isfinite(mesh.vertices)):
        raise FormatError("mesh has NaN or infinite vertices", path=path)
    return mesh


def write_model(path: PathLike, mesh) -> None:
    """Write a trimesh mesh as binary PLY (vertex order kept; vertex colours/normals if present)."""
    with atomic_path(path) as tmp:
        mesh.export(str(tmp), file_type="ply")


# ----------------------------------------------------------------------------------------------
# Folder layout


def model_path(models_dir: PathLike, obj_id: int) -> Path:
    return Path(models_dir) / f"obj_{obj_id:06d}.ply"


def scene_dir(dataset: PathLike, split: str, scene_id: int) -> Path:
    return Path(dataset) / split / f"{scene_id:06d}"


def scene_ids(dataset: PathLike, split: str) -> list[int]:
    """Sorted scene ids of a split (folders named with 6 digits)."""
    root = Path(dataset) / split
    if not root.is_dir():
        raise FormatError("split folder not found", path=root)
    return sorted(int(p.name) for p in root.iterdir() if p.is_dir() and p.name.isdigit())


def image_path(dataset: PathLike, split: str, scene_id: int, im_id: int, kind: str = "rgb") -> Path:
    """Path of an image of kind rgb/gray/depth; falls back to .jpg for rgb/gray when no .png exists."""
    d = scene_dir(dataset, split, scene_id) / kind
    png = d / f"{im_id:06d}.png"
    if kind != "depth" and not png.exists():
        jpg = d / f"{im_id:06d}.jpg"
        if jpg.exists():
            return jpg
    return png


def mask_path(dataset: PathLike, split: str, scene_id: int, im_id: int, gt_id: int, visib: bool = False) -> Path:
    kind = "mask_visib" if visib else "mask"
    return scene_dir(dataset, split, scene_id) / kind / f"{im_id:06d}_{gt_id:06d}.png"
