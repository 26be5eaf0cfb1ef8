"""The progress file of ``cslpose infer`` on a split, so a killed run continues where it stopped.

``OUT/STEM.progress.jsonl``: a header line ``{"schema": "cslpose.infer-progress/1", "key": KEY}``
(KEY: a fingerprint of everything the results depend on: detections, model files, options), then
one line per finished image ``{"scene_id", "im_id", "estimates": [...], "skipped": [...]}`` in the
poses.json forms, appended and flushed as each image finishes. An image with more than
:data:`PART_SIZE` detections also gets a line per finished part of its detections (``"part": true``,
``"seconds"``, ``"det_indices"``), so an interrupt loses at most one part. A run that finds the file
with its own KEY takes those images (and parts) as done; a torn last line (a kill in the middle of
a write) is ignored, and a file with another KEY is started afresh. The infer command deletes the file once its outputs
are written. Estimates round-trip exactly (floats as JSON's shortest repr), so a resumed run writes
the results of an uninterrupted one, apart from the time column.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import os
import time
from pathlib import Path
from typing import Callable

import numpy as np

from ..fileio import append_record, write_text_atomic
from .jobs import ImageJob, detector_time
from .results import Estimate, Skip

SCHEMA = "cslpose.infer-progress/1"
#: Detections of one image above which it is inferred and recorded in parts of this many.
PART_SIZE = 256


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
                    {k: v / 1e3 for k, v in d.get("timings_ms", {}).items()}, d.get("refine", {}), d.get("category"))


def skip_from_dict(d: dict) -> Skip:
    return Skip(int(d["scene_id"]), int(d["im_id"]), int(d["obj_id"]), int(d["det_index"]), str(d["reason"]),
                bool(d.get("image_skipped", False)))


class ProgressLog:
    """The finished images of one infer run (see the module docstring). Only where each image's
    line starts is kept in memory; :meth:`get` reads an image's results back."""

    def __init__(self, path: Path, key: str):
        self.path, self.key = Path(path), key
        self.done: dict[tuple[int, int], int] = {}  # (scene_id, im_id) -> byte offset of its line
        self._parts: dict[tuple[int, int], list[int]] = {}  # an unfinished image -> offsets of its part lines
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
                            break  # torn by a kill: that image (or part) is redone
                        image = (int(row["scene_id"]), int(row["im_id"]))
                        if row.get("part"):
                            self._parts.setdefault(image, []).append(end)
                        else:
                            self.done[image] = end
                            self._parts.pop(image, None)
                        end = f.tell()
                    os.truncate(self.path, end)  # drop a torn tail before appending
                    return
                self.restarted = first != b""
        write_text_atomic(self.path, json.dumps({"schema": SCHEMA, "key": key}) + "\n")

    def record(self, scene_id: int, im_id: int, ests: list[Estimate], skips: list[Skip]) -> None:
        """Append one finished image (flushed to the disk before returning; on a failed write, e.g.
        a full disk, the line is not there at all and a WriteError is raised)."""
        self.done[(scene_id, im_id)] = append_record(self.path, _line(scene_id, im_id, ests, skips).encode("utf-8"))

    @property
    def unfinished(self) -> int:
        """Images of which some parts, not all, were recorded."""
        return len(self._parts)

    def get(self, scene_id: int, im_id: int) -> tuple[list[Estimate], list[Skip]]:
        """The recorded (estimates, skips) of a finished image."""
        return _results(self._read(self.done[(scene_id, im_id)]))

    def run_image(self, job: ImageJob, infer: Callable[[ImageJob], tuple[list[Estimate], list[Skip]]], *,
                  part: int = PART_SIZE, on_part: Callable[[int, int], None] | None = None) -> None:
        """Infer one image with ``infer`` and record it. An image with more than ``part`` detections
        is inferred ``part`` detections at a time, each part recorded as it finishes, so that a rerun
        after an interrupt redoes only the unrecorded parts; its final line joins them, with the sum
        of the parts' wall times (plus the detector's time) as the image's time.
        ``on_part(detections done, detections in all)`` after each part."""
        key = (job.scene_id, job.im_id)
        if len(job.detections) <= part and key not in self._parts:
            self.record(job.scene_id, job.im_id, *infer(job))
            return
        ests, skips, seconds, done = [], [], 0.0, set()
        for offset in self._parts.pop(key, []):
            row = self._read(offset)
            e, s = _results(row)
            ests.extend(e)
            skips.extend(s)
            seconds += float(row["seconds"])
            done.update(row["det_indices"])
        todo = [(k, d) for k, d in job.detections if k not in done]
        for i in range(0, len(todo), part):
            chunk = todo[i:i + part]
            t0 = time.perf_counter()
            e, s = infer(dataclasses.replace(job, detections=chunk))
            dt = time.perf_counter() - t0
            row = {"scene_id": job.scene_id, "im_id": job.im_id, "part": True, "seconds": dt,
                   "det_indices": [k for k, _ in chunk], "estimates": [x.as_dict() for x in e],
                   "skipped": [x.as_dict() for x in s]}
            append_record(self.path, (json.dumps(row) + "\n").encode("utf-8"))
            ests.extend(e)
            skips.extend(s)
            seconds += dt
            done.update(k for k, _ in chunk)
            if on_part is not None:
                on_part(len(done), len(job.detections))
        for e in ests:
            e.time = seconds + detector_time(job.detections)
        self.record(job.scene_id, job.im_id, ests, skips)

    def _read(self, offset: int) -> dict:
        with open(self.path, "rb") as f:
            f.seek(offset)
            return json.loads(f.readline())

    def remove(self) -> None:
        self.path.unlink(missing_ok=True)


def _line(scene_id: int, im_id: int, ests: list[Estimate], skips: list[Skip]) -> str:
    return json.dumps({"scene_id": scene_id, "im_id": im_id, "estimates": [e.as_dict() for e in ests],
                       "skipped": [s.as_dict() for s in skips]}) + "\n"


def _results(row: dict) -> tuple[list[Estimate], list[Skip]]:
    return [estimate_from_dict(e) for e in row["estimates"]], [skip_from_dict(s) for s in row["skipped"]]


def _load(line: str | bytes) -> dict | None:
    try:
        return json.loads(line)
    except ValueError:  # JSONDecodeError, or bytes that are not UTF-8
        return None
