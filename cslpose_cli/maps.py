"""Our NPZ map formats, versioned and checked on load (the other half of the on-disk contract).

Two per-instance formats, both windows of the ORIGINAL image at full resolution:

* object coordinates (``render-gt``): ``SPLIT/SCENE/obj_coords/{im_id:06d}_{gt_id:06d}.npz``
  schema "cslpose.objcoords/1": obj_id int; bbox int32 [x, y, w, h] (image pixels, the window);
  mask bool (h, w) visible valid pixels; xyz float32 (h, w, 3) mm in the model frame (0 outside
  the mask).
* encoded star/dash (``encode``): ``SPLIT/SCENE/csl/{im_id:06d}_{gt_id:06d}.npz``
  schema "cslpose.encoded/1": obj_id int; bbox int32 [x, y, w, h]; mask bool (h, w);
  star, dash float32 (h, w, 3) mm; sym_order int (0 = continuous, 1 = none); sym_axis float (3,);
  sym_center float (3,) mm.

Pixel (i, j) of a map is image pixel (u, v) = (x + j, y + i); see ``geometry.camera.pixel_grid``.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .bop import scene_dir
from .errors import FormatError
from .fileio import atomic_path
from .geometry.symmetry import SymmetrySpec

OBJCOORDS_SCHEMA = "cslpose.objcoords/1"
ENCODED_SCHEMA = "cslpose.encoded/1"


def objcoords_path(dataset: str | Path, split: str, scene_id: int, im_id: int, gt_id: int) -> Path:
    return scene_dir(dataset, split, scene_id) / "obj_coords" / f"{im_id:06d}_{gt_id:06d}.npz"


def encoded_path(dataset: str | Path, split: str, scene_id: int, im_id: int, gt_id: int) -> Path:
    return scene_dir(dataset, split, scene_id) / "csl" / f"{im_id:06d}_{gt_id:06d}.npz"


@dataclass
class ObjCoords:
    """Object coordinates of one instance: bbox [x, y, w, h] window, mask (h, w) bool, xyz (h, w, 3)
    float32 mm model frame."""

    obj_id: int
    bbox: np.ndarray
    mask: np.ndarray
    xyz: np.ndarray


@dataclass
class EncodedMaps:
    """Star/dash maps of one instance (see the module docstring for the schema)."""

    obj_id: int
    bbox: np.ndarray
    mask: np.ndarray
    star: np.ndarray
    dash: np.ndarray
    sym: SymmetrySpec


def _save(path: str | Path, arrays: dict) -> None:
    """An NPZ (a zip of .npy files, as ``np.savez_compressed`` writes) at deflate level 1: about
    twice as fast to write as numpy's default level for ~2 % larger files."""
    import zipfile

    with atomic_path(path) as tmp:
        with zipfile.ZipFile(tmp, "w", compression=zipfile.ZIP_DEFLATED, compresslevel=1) as zf:
            for name, value in arrays.items():
                with zf.open(f"{name}.npy", "w", force_zip64=True) as f:
                    np.lib.format.write_array(f, np.asanyarray(value), allow_pickle=False)


def _load(path: str | Path, schema: str, keys: tuple[str, ...]) -> dict:
    path = Path(path)
    if not path.is_file():
        raise FormatError("map file not found", path=path)
    try:
        with np.load(path, allow_pickle=False) as z:
            data = {k: z[k] for k in z.files}
    except Exception as err:  # zipfile/pickle/value errors of a corrupt file
        raise FormatError(f"cannot read NPZ ({type(err).__name__}: {err})", path=path) from None
    got = str(data.get("schema", ""))
    if got != schema:
        raise FormatError(f"schema is {got!r}, expected {schema!r}", path=path)
    missing = [k for k in keys if k not in data]
    if missing:
        raise FormatError(f"missing arrays {missing}", path=path)
    bbox = data["bbox"]
    if bbox.shape != (4,) or bbox[2] < 0 or bbox[3] < 0:
        raise FormatError(f"bbox must be [x, y, w, h] with w, h >= 0, got {bbox.tolist()}", path=path)
    h, w = int(bbox[3]), int(bbox[2])
    if data["mask"].shape != (h, w) or data["mask"].dtype != bool:
        raise FormatError(f"mask must be bool of shape {(h, w)}, got {data['mask'].dtype} {data['mask'].shape}",
                          path=path)
    for k in keys:
        if k in ("xyz", "star", "dash") and (data[k].shape != (h, w, 3) or data[k].dtype != np.float32):
            raise FormatError(f"{k} must be float32 of shape {(h, w, 3)}, got {data[k].dtype} {data[k].shape}",
                              path=path)
    return data


def write_objcoords(path: str | Path, m: ObjCoords) -> None:
    _save(path, {"schema": np.array(OBJCOORDS_SCHEMA), "obj_id": np.int64(m.obj_id),
                 "bbox": np.asarray(m.bbox, dtype=np.int32), "mask": np.asarray(m.mask, dtype=bool),
                 "xyz": np.where(np.asarray(m.mask)[..., None], m.xyz, 0).astype(np.float32)})


def read_objcoords(path: str | Path) -> ObjCoords:
    d = _load(path, OBJCOORDS_SCHEMA, ("obj_id", "bbox", "mask", "xyz"))
    return ObjCoords(int(d["obj_id"]), d["bbox"].astype(np.int64), d["mask"], d["xyz"])


def write_encoded(path: str | Path, m: EncodedMaps) -> None:
    mask = np.asarray(m.mask, dtype=bool)
    _save(path, {"schema": np.array(ENCODED_SCHEMA), "obj_id": np.int64(m.obj_id),
                 "bbox": np.asarray(m.bbox, dtype=np.int32), "mask": mask,
                 "star": np.where(mask[..., None], m.star, 0).astype(np.float32),
                 "dash": np.where(mask[..., None], m.dash, 0).astype(np.float32),
                 "sym_order": np.int64(m.sym.order), "sym_axis": np.asarray(m.sym.axis, dtype=np.float64),
                 "sym_center": np.asarray(m.sym.center, dtype=np.float64)})


def read_encoded(path: str | Path) -> EncodedMaps:
    d = _load(path, ENCODED_SCHEMA, ("obj_id", "bbox", "mask", "star", "dash", "sym_order", "sym_axis", "sym_center"))
    order = int(d["sym_order"])
    if order < 0 or d["sym_axis"].shape != (3,) or d["sym_center"].shape != (3,):
        raise FormatError("sym_order must be >= 0 and sym_axis, sym_center 3-vectors", path=path)
    sym = SymmetrySpec(order, d["sym_axis"].astype(np.float64), d["sym_center"].astype(np.float64))
    return EncodedMaps(int(d["obj_id"]), d["bbox"].astype(np.int64), d["mask"], d["star"], d["dash"], sym)
