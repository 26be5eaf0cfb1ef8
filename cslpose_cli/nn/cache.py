"""The crop cache: every instance's fixed crop variants, cut once, memory-mapped from disk.

A training run with ``data.cache: true`` reads no image and no map file: the raw crops of
:meth:`CropDataset.raw_variants` (the image crop before augmentation and the maps at the output
resolution) lie in one folder per (split, crop settings, instances) and are memory-mapped, so a
split much larger than the RAM trains at the same speed. Photometric augmentation is still drawn
afresh for every sample. Later runs with the same settings reuse the folder.

Layout (``ROOT`` = ``data.cache_dir``, default ``DATASET/cslpose-cache``; N = instances x V rows,
row = instance index x V + variant; S = input size, n = S / 2)::

    ROOT/SPLIT-KEY/meta.json    {"schema": "cslpose.crop-cache/1", "key", "fields", "rows",
                                 "instances", "variants", "arrays": {name: [shape, dtype]}}
    ROOT/SPLIT-KEY/image.npy    (N, S, S, 3) or (N, S, S) uint8
    ROOT/SPLIT-KEY/mask.npy     (N, n, n) bool
    ROOT/SPLIT-KEY/xyz.npy      (N, n, n, 3) float32 mm, model frame (star.npy, dash.npy for csl)
    ROOT/SPLIT-KEY/center.npy   (N, 2) float64 px;  side.npy (N,) float64 px

KEY is the first 16 hex digits of the SHA-256 of ``fields``: the schema, dataset, split, method,
image kind, crop settings, variants, seed, and the instances with the size and modification time
of their image and map files (re-rendering or re-encoding makes a new cache; with ``data.negatives``
also whose maps each negative shows). A cache is built in ``SPLIT-KEY.tmp-PID`` and renamed when
complete, so a killed build leaves no cache that looks finished (and is removed by the next build);
two runs building the same cache do not collide. The disk space of the whole cache is reserved
before the first crop is cut: a disk too small for it is a one-line error, and the partial build
is removed.
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
from pathlib import Path
from typing import Callable

import numpy as np

from ..errors import FormatError
from ..fileio import reserve, write_error, write_text_atomic

CACHE_SCHEMA = "cslpose.crop-cache/1"


def cache_fields(ds, dataset: str, split: str, models_info: str = "") -> dict:
    """What a cache's content depends on (``ds`` a CropDataset with crop_variants > 0; ``models_info``
    the file the symmetries come from, if any: else they are in the maps' headers)."""
    def stat(path: str) -> list[int]:
        st = os.stat(path)
        return [st.st_size, st.st_mtime_ns]

    crop = ds.crop
    return {"schema": CACHE_SCHEMA, "dataset": str(Path(dataset).resolve()), "split": split, "method": ds.method,
            "gray": ds.gray, "input_size": crop.input_size, "box": crop.box, "scale_mean": crop.scale_mean,
            "scale_std": crop.scale_std, "scale_min": crop.scale_min, "shift_std": crop.shift_std,
            "variants": ds.variants, "seed": ds.seed, "train": ds.train,
            "instances": [[i.scene_id, i.im_id, i.gt_id, i.obj_id, *stat(i.image_path), *stat(i.map_path)]
                          for i in ds.instances],
            # data.negatives: whose maps each negative's crops show (an instance above, or none)
            **({"shown": [s and [s.scene_id, s.im_id, s.gt_id, *stat(s.map_path)] for s in ds.shown[ds.positives:]]}
               if len(ds.instances) > ds.positives else {}),
            **({"models_info": [str(Path(models_info).resolve()), *stat(models_info)]} if models_info else {})}


def cache_key(fields: dict) -> str:
    return hashlib.sha256(json.dumps(fields, sort_keys=True).encode()).hexdigest()[:16]


class CropCache:
    """A built cache, memory-mapped read-only. ``get(idx, variant)`` -> the raw crop dict of
    :func:`cut_crops` for row ``idx * variants + variant``."""

    def __init__(self, folder: Path):
        self.folder = Path(folder)
        meta_path = self.folder / "meta.json"
        try:
            self.meta = json.loads(meta_path.read_text(encoding="utf-8"))
        except (OSError, json.JSONDecodeError) as err:
            raise FormatError(f"cannot read the crop cache ({err}); delete the folder to rebuild it",
                              path=meta_path) from None
        if self.meta.get("schema") != CACHE_SCHEMA:
            raise FormatError(f"schema is {self.meta.get('schema')!r}, expected {CACHE_SCHEMA!r}", path=meta_path)
        self.variants = int(self.meta["variants"])
        self.arrays = {}
        for name, (shape, dtype) in self.meta["arrays"].items():
            path = self.folder / f"{name}.npy"
            try:
                a = np.load(path, mmap_mode="r")
            except (OSError, ValueError) as err:
                raise FormatError(f"cannot map the crop cache ({err}); delete the folder to rebuild it",
                                  path=path) from None
            if list(a.shape) != shape or str(a.dtype) != dtype:
                raise FormatError(f"{name}.npy is {list(a.shape)} {a.dtype}, meta.json says {shape} {dtype}; "
                                  "delete the folder to rebuild it", path=path)
            self.arrays[name] = a

    def __getstate__(self) -> dict:  # DataLoader workers reopen the maps instead of copying them
        return {"folder": str(self.folder)}

    def __setstate__(self, state: dict) -> None:
        self.__init__(Path(state["folder"]))

    @property
    def rows(self) -> int:
        return int(self.meta["rows"])

    def get(self, idx: int, variant: int) -> dict[str, np.ndarray]:
        row = idx * self.variants + variant
        return {name: np.array(a[row]) for name, a in self.arrays.items()}


def open_or_build(ds, dataset: str, split: str, root: str | Path | None = None,
                  progress: Callable[[int, int], None] | None = None, models_info: str = "") -> CropCache:
    """The cache of CropDataset ``ds`` (``ds.variants`` > 0), built first if it does not exist.

    root: the caches' folder (default ``DATASET/cslpose-cache``); progress(done, total) is called
    per instance while building; models_info: as in :func:`cache_fields`. Returns the opened cache
    (``ds.cache`` is not set).
    """
    if ds.variants <= 0:
        raise ValueError("a crop cache needs crop_variants > 0")  # programming error: config.check refuses it
    fields = cache_fields(ds, dataset, split, models_info)
    key = cache_key(fields)
    root = Path(root) if root else Path(dataset) / "cslpose-cache"
    folder = root / f"{split}-{key}"
    if (folder / "meta.json").is_file():
        return CropCache(folder)
    root.mkdir(parents=True, exist_ok=True)
    for old in root.glob(f"{split}-{key}.tmp-*"):  # builds that were killed
        if not _alive(old.name.rsplit("-", 1)[1]):
            shutil.rmtree(old, ignore_errors=True)
    tmp = root / f"{split}-{key}.tmp-{os.getpid()}"
    shutil.rmtree(tmp, ignore_errors=True)
    tmp.mkdir()
    try:
        _build(ds, key, fields, tmp, progress)
    except BaseException:  # a full disk, a bad file, ^C: nothing half-built stays behind
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    try:
        os.replace(tmp, folder)
    except OSError:  # another process finished the same cache first
        shutil.rmtree(tmp, ignore_errors=True)
    return CropCache(folder)


def _build(ds, key: str, fields: dict, tmp: Path, progress: Callable[[int, int], None] | None) -> None:
    """Cut every variant of every instance of ``ds`` into the arrays and meta.json in ``tmp``."""
    V, N = ds.variants, len(ds.instances) * ds.variants
    first = ds.raw_variants(0)[0]
    arrays = {}
    for name, value in first.items():
        value, path = np.asarray(value), tmp / f"{name}.npy"
        try:
            arrays[name] = np.lib.format.open_memmap(path, mode="w+", dtype=value.dtype, shape=(N, *value.shape))
        except OSError as err:
            raise write_error(path, err) from None
        reserve(path)  # a disk too small fails here, in one line, not later with SIGBUS
    for idx in range(len(ds.instances)):
        for v, raw in enumerate(ds.raw_variants(idx)):
            for name, a in arrays.items():
                a[idx * V + v] = raw[name]
        if progress is not None:
            progress(idx + 1, len(ds.instances))
    meta = {"schema": CACHE_SCHEMA, "key": key, "rows": N, "instances": len(ds.instances), "variants": V,
            "arrays": {name: [list(a.shape), str(a.dtype)] for name, a in arrays.items()}, "fields": fields}
    for a in arrays.values():
        a.flush()
    del arrays
    write_text_atomic(tmp / "meta.json", json.dumps(meta))


def _alive(pid: str) -> bool:
    try:
        os.kill(int(pid), 0)
    except (ValueError, ProcessLookupError):
        return False
    except PermissionError:
        return True
    return True
