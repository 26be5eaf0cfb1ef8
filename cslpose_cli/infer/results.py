"""What ``infer`` writes: an estimate or a skipped detection per detection, the output files'
names (one place: :class:`InferOutputs`), and the BOP results CSV with poses.json beside it
(temporary files renamed at the end).
"""

from __future__ import annotations

import contextlib
import json
import os
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .. import bop
from ..fileio import file_mode, write_error
from .decode import Decoded, InferConfig


@dataclass
class Estimate:
    """One pose: R (3, 3), t (3,) mm, cov (6, 6) of (omega rad, v mm) in the camera frame."""

    scene_id: int
    im_id: int
    obj_id: int
    det_index: int
    score: float
    R: np.ndarray
    t: np.ndarray
    cov: np.ndarray
    n_points: int
    n_inliers: int
    time: float = -1.0
    timings: dict = field(default_factory=dict)
    refine: dict = field(default_factory=dict)
    category: dict | None = None  # --categories pose: {"detector", "candidates", "probabilities"} (docs/formats.md)

    def as_dict(self) -> dict:
        return {"scene_id": self.scene_id, "im_id": self.im_id, "obj_id": self.obj_id, "det_index": self.det_index,
                "score": float(self.score), "R": [float(x) for x in self.R.ravel()],
                "t": [float(x) for x in self.t], "cov": [[float(x) for x in row] for row in self.cov],
                "n_points": self.n_points, "n_inliers": self.n_inliers, "time": float(self.time),
                "timings_ms": {k: round(1e3 * v, 3) for k, v in self.timings.items()},
                **({"refine": self.refine} if self.refine else {}),
                **({"category": self.category} if self.category else {})}


@dataclass
class Skip:
    """A detection without a pose, and why."""

    scene_id: int
    im_id: int
    obj_id: int
    det_index: int
    reason: str
    image: bool = False  # the whole image was skipped (unreadable image or depth, wrong size)

    def as_dict(self) -> dict:
        d = {"scene_id": self.scene_id, "im_id": self.im_id, "obj_id": self.obj_id, "det_index": self.det_index,
             "reason": self.reason}
        return {**d, "image_skipped": True} if self.image else d


def make_estimate(scene_id: int, im_id: int, obj_id: int, det_index: int, det_score: float, dec: Decoded,
              cfg: InferConfig, timings: dict, *, category: dict | None = None,
              probability: float | None = None) -> Estimate:
    """An :class:`Estimate` from a decoded instance; its score by ``cfg.score_mode`` (docs/formats.md):
    under "auto", the category model's ``probability`` when the pose networks chose the category
    (``category``: the poses.json record of that choice), else det score x agreement."""
    score = det_score
    if cfg.score_mode == "det*conf":
        score *= dec.n_inliers / max(dec.n_points, 1)
    elif cfg.score_mode == "auto" and probability is not None:
        score = probability
    elif cfg.score_mode == "auto" and dec.agreement is not None:
        score *= dec.agreement
    return Estimate(scene_id, im_id, obj_id, det_index, score, dec.R, dec.t, dec.cov, dec.n_points, dec.n_inliers,
                    timings=timings, refine=dec.refine, category=category)


def output_stem(method: str, *, dataset: Path | None = None, split: str = "test", image: Path | None = None) -> str:
    """The name every output of one infer run starts with (before any shard): ``METHOD_DATASET-SPLIT``
    for a split (DATASET the folder's name, SPLIT the BOP split without its type, each '_' as '-'),
    else ``METHOD_IMAGE-image`` for one image (IMAGE its file name without the suffix, '_' as '-'),
    else METHOD. No '_' allowed in METHOD (BOP splits the results file name at the first '_')."""
    if dataset is not None:
        return f"{method}_{Path(dataset).resolve().name.replace('_', '-')}-{split.split('_')[0]}"
    if image is not None:
        return f"{method}_{Path(image).stem.replace('_', '-')}-image"
    return method


def results_name(dataset: Path, split: str, method: str = "csl") -> str:
    """BOP results file name ``METHOD_DATASET-SPLIT.csv`` (no '_' allowed in METHOD). SPLIT is the
    BOP split without its type, as the BOP toolkit and site expect: folder test_primesense of T-LESS
    -> ``csl_tless-test.csv``."""
    return output_stem(method, dataset=dataset, split=split) + ".csv"


@dataclass(frozen=True)
class InferOutputs:
    """The files of one ``cslpose infer`` run, named here and nowhere else (docs/formats.md).

    folder: the --out folder; base: :func:`output_stem`; split: the split (the maps' folder);
    shard: (K, N) of ``--shard K/N``, which every output but the detector's detections carries
    (``_shardKofN``: the shards of a split run side by side into one folder).
    """

    folder: Path
    base: str
    split: str = "test"
    shard: tuple[int, int] | None = None

    @classmethod
    def of(cls, folder: Path, method: str, *, dataset: Path | None = None, split: str = "test",
           image: Path | None = None, shard: tuple[int, int] | None = None) -> "InferOutputs":
        """The outputs of a run on ``dataset``'s split (when given), else on ``image``."""
        return cls(Path(folder), output_stem(method, dataset=dataset, split=split, image=image), split, shard)

    @property
    def stem(self) -> str:
        """``base`` plus the shard: ``METHOD_DATASET-SPLIT[_shardKofN]``."""
        return self.base if self.shard is None else f"{self.base}_shard{self.shard[0]}of{self.shard[1]}"

    @property
    def csv(self) -> Path:
        """The BOP results CSV."""
        return self.folder / f"{self.stem}.csv"

    @property
    def poses(self) -> Path:
        """Every pose with its covariance, and every skip (``ResultsWriter``)."""
        return self.folder / f"{self.stem}.poses.json"

    @property
    def progress(self) -> Path:
        """A split's finished images, so that a rerun continues (``infer.progress.ProgressLog``)."""
        return self.folder / f"{self.stem}.progress.jsonl"

    @property
    def lock(self) -> Path:
        """Held while the run writes (``fileio.output_lock``), beside the progress file."""
        return self.folder / f".{self.stem}.lock"

    @property
    def detections(self) -> Path:
        """What ``--detector`` found (the whole split or image: no shard)."""
        return self.folder / f"{self.base}.detections.json"

    @property
    def maps(self) -> Path:
        """The root of ``--save-maps``'s NPZ files (``SCENE/csl/IM_K.npz`` under it)."""
        return self.folder / "maps" / self.split

    @property
    def vis(self) -> Path:
        """The folder of ``--vis``'s overlays (``SCENE_IM.png``)."""
        return self.folder / "vis"


class ResultsWriter:
    """Streams a split's results, image by image in (scene, image) order, into the BOP results CSV
    and the poses.json beside it, so memory does not grow with the number of images.

    Both are written to temporary files and renamed by :meth:`commit` (nothing appears before, and
    :meth:`abort` leaves nothing); poses.json is ``{"schema": "cslpose.poses/1", "estimates":
    [...], "skipped": [...]}`` with one estimate per line. Kept in memory: the skips, counts and
    the per-stage timing sums. ``keep``: also keep the estimates (for overlays).
    """

    def __init__(self, csv_path: Path, poses_path: Path, keep: bool = False):
        import tempfile

        self.csv_path, self.poses_path = Path(csv_path), Path(poses_path)
        self._files = []
        with self._writing():
            self.csv_path.parent.mkdir(parents=True, exist_ok=True)
            for final in (self.csv_path, self.poses_path):
                fd, tmp = tempfile.mkstemp(prefix=f".{final.stem}.", suffix=".tmp", dir=final.parent)
                self._files.append((open(fd, "w", encoding="utf-8"), Path(tmp), final))
            self._csv, self._poses = self._files[0][0], self._files[1][0]
            self._csv.write(bop.RESULTS_HEADER + "\n")
            self._poses.write('{"schema": "cslpose.poses/1", "estimates": [\n')
        self.count, self.skips, self.kept = 0, [], [] if keep else None
        self.timing_sums: dict[str, list[float]] = {}  # stage -> [sum s, count]

    def add(self, ests: list[Estimate], skips: list[Skip]) -> None:
        """One image's estimates (any order: written sorted by obj_id, then score high to low) and
        skips. A failed write (e.g. a full disk) removes the temporary files and raises WriteError."""
        with self._writing():
            ests = sorted(ests, key=lambda e: (e.scene_id, e.im_id, e.obj_id, -e.score))
            rows = [bop.PoseEstimate(e.scene_id, e.im_id, e.obj_id, e.score, e.R, e.t, e.time) for e in ests]
            self._csv.write(bop.format_results(rows, header=False))
            for e in ests:
                self._poses.write(("" if self.count == 0 else ",\n") + json.dumps(e.as_dict()))
                self.count += 1
                for k, v in e.timings.items():
                    acc = self.timing_sums.setdefault(k, [0.0, 0])
                    acc[0] += v
                    acc[1] += 1
            self.skips += skips
            if self.kept is not None:
                self.kept += ests

    @contextlib.contextmanager
    def _writing(self):
        """An OSError in the block removes the temporary files and becomes a WriteError."""
        try:
            yield
        except OSError as err:
            self.abort()
            raise write_error(self.csv_path, err) from None

    def commit(self) -> None:
        with self._writing():
            self._poses.write("\n], \"skipped\": [\n" + ",\n".join(json.dumps(s.as_dict()) for s in self.skips)
                              + "\n]}\n")
            for f, _, _ in self._files:
                f.close()
            for _, tmp, final in self._files:
                os.chmod(tmp, file_mode())
                os.replace(tmp, final)

    def abort(self) -> None:
        for f, tmp, _ in self._files:
            with contextlib.suppress(OSError):  # closing flushes, which fails again on a full disk
                f.close()
            tmp.unlink(missing_ok=True)

    def mean_ms(self) -> dict[str, float]:
        """Mean time per detection of each stage that ran (crop, network, destar, pnp, refine, verify), ms."""
        stages = ("crop", "network", "destar", "pnp", "refine", "verify")
        return {k: 1e3 * self.timing_sums[k][0] / self.timing_sums[k][1] for k in stages
                if self.timing_sums.get(k, [0, 0])[1]}
