"""The progress file of ``cslpose infer`` on a split, so a killed run continues where it stopped.

``OUT/STEM.progress.jsonl``: a header line ``{"schema": "cslpose.infer-progress/1", "key": KEY}``
(KEY: a fingerprint of everything the results depend on: detections, model files, options), then
one line per finished image ``{"scene_id", "im_id", "estimates": [...], "skipped": [...]}`` in the
poses.json forms, appended and flushed as each image finishes. A run that finds the file with its
own KEY takes those images as done; a torn last line (a kill in the middle of a write) is ignored,
and a file with another KEY is started afresh. The infer command deletes the file once its outputs
are written. Estimates round-trip exactly (floats as JSON's shortest repr), so a resumed run writes
the results of an uninterrupted one, apart from the time column.
"""

from __future__ import annotations

import hashlib
import json
import os
from pathlib import Path

import numpy as np

from .infer import Estimate, Skip

SCHEMA = "cslpose.infer-progress/1"


def fingerprint(*parts) -> str:
    """A hex key of the given values; paths of files count with their size and modification time."""
    h = hashlib.sha256()
    for p in parts:
        if isinstance(p, Path) and p.exists():
            files = sorted(f for f in p.rglob("*") if f.is_file()) if p.is_dir() else [p]
            for f in files:
                st = f.stat()
                h.update(f"{f}:{st.st_size}:{st.st_mtime_ns};".encode())
        else:
            h.update(repr(p).encode())
        h.update(b"|")
    return h.hexdigest()[:32]


def estimate_from_dict(d: dict) -> Estimate:
    return Estimate(int(d["scene_id"]), int(d["im_id"]), int(d["obj_id"]), int(d["det_index"]), float(d["score"]),
                    np.asarray(d["R"], dtype=np.float64).reshape(3, 3), np.asarray(d["t"], dtype=np.float64),
                    np.asarray(d["cov"], dtype=np.float64), int(d["n_points"]), int(d["n_inliers"]), float(d["time"]),
                    {k: v / 1e3 for k, v in d.get("timings_ms", {}).items()}, d.get("refine", {}))


def skip_from_dict(d: dict) -> Skip:
    return Skip(int(d["scene_id"]), int(d["im_id"]), int(d["obj_id"]), int(d["det_index"]), str(d["reason"]),
                bool(d.get("image_skipped", False)))


class ProgressLog:
    """The finished images of one infer run (see the module docstring). Only where each image's
    line starts is kept in memory; :meth:`get` reads an image's results back."""

    def __init__(self, path: Path, key: str):
        self.path, self.key = Path(path), key
        self.done: dict[tuple[int, int], int] = {}  # (scene_id, im_id) -> byte offset of its line
        self.restarted = False
        header = None
        if self.path.is_file():
            with open(self.path, "rb") as f:
                first = f.readline()
                header = _load(first)
                if header is not None and header.get("schema") == SCHEMA and header.get("key") == key:
                    end = f.tell()
                    for line in iter(f.readline, b""):
                        row = _load(line) if line.endswith(b"\n") else None
                        if row is None:
                            break  # torn by a kill: that image is redone
                        self.done[(int(row["scene_id"]), int(row["im_id"]))] = end
                        end = f.tell()
                    os.truncate(self.path, end)  # drop a torn tail before appending
                    return
                self.restarted = first != b""
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self.path.write_text(json.dumps({"schema": SCHEMA, "key": key}) + "\n", encoding="utf-8")

    def record(self, scene_id: int, im_id: int, ests: list[Estimate], skips: list[Skip]) -> None:
        """Append one finished image (flushed to the disk before returning)."""
        with open(self.path, "ab") as f:
            offset = f.tell()
            f.write(_line(scene_id, im_id, ests, skips).encode("utf-8"))
            f.flush()
            os.fsync(f.fileno())
        self.done[(scene_id, im_id)] = offset

    def get(self, scene_id: int, im_id: int) -> tuple[list[Estimate], list[Skip]]:
        """The recorded (estimates, skips) of a finished image."""
        with open(self.path, "rb") as f:
            f.seek(self.done[(scene_id, im_id)])
            row = json.loads(f.readline())
        return [estimate_from_dict(e) for e in row["estimates"]], [skip_from_dict(s) for s in row["skipped"]]

    def remove(self) -> None:
        self.path.unlink(missing_ok=True)


def _line(scene_id: int, im_id: int, ests: list[Estimate], skips: list[Skip]) -> str:
    return json.dumps({"scene_id": scene_id, "im_id": im_id, "estimates": [e.as_dict() for e in ests],
                       "skipped": [s.as_dict() for s in skips]}) + "\n"


def _load(line: str | bytes) -> dict | None:
    try:
        return json.loads(line)
    except ValueError:  # JSONDecodeError, or bytes that are not UTF-8
        return None
