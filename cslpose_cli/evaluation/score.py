"""BOP19 recalls and average recall from per-target matches (as the toolkit's score.py and
eval_bop19_pose.py): recall per threshold = matched valid GT instances / all valid GT instances
(0 when there are none); AR_X = mean of X's recalls; AR = mean of AR_VSD, AR_MSSD, AR_MSPD.
Also per object and per symmetry class (continuous, discrete, none), and the time per image.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .. import bop
from ..errors import SymmetryError
from ..geometry.symmetry import symmetry_from_info

#: Thresholds and tolerances exactly as the toolkit builds them (np.arange, so 0.15000000000000002).
VSD_TAUS = np.arange(0.05, 0.51, 0.05)
VSD_THRESHOLDS = np.arange(0.05, 0.51, 0.05)
MSSD_THRESHOLDS = np.arange(0.05, 0.51, 0.05)
MSPD_THRESHOLDS = np.arange(5, 51, 5).astype(np.float64)
VSD_DELTA = 15.0  # mm (the toolkit uses 5 mm for ITODD only)
ERROR_TYPES = ("vsd", "mssd", "mspd")
SYMMETRY_CLASSES = ("continuous", "discrete", "none")


def symmetry_class(info: bop.ModelInfo) -> str:
    """"continuous", "discrete" or "none" (csl's symmetry model; raw annotation if it is invalid)."""
    try:
        return symmetry_from_info(info).kind
    except SymmetryError:
        return "continuous" if info.symmetries_continuous else ("discrete" if info.symmetries_discrete else "none")


def average_time_per_image(estimates: list[bop.PoseEstimate]) -> float:
    """Mean over images of the per-image time (s); -1 when any estimate's time is unknown (< 0)
    or there are no estimates (the toolkit's rule)."""
    times: dict[tuple[int, int], float] = {}
    for est in estimates:
        if est.time < 0:
            return -1.0
        times.setdefault((est.scene_id, est.im_id), est.time)
    return float(np.mean(list(times.values()))) if times else -1.0


@dataclass
class Counts:
    """Match counts, one row per target or (summed, :meth:`combine`) per object: obj_ids (N,);
    n_valid (N,) valid GT instances; tp[type] (N, C) matched ones for each threshold setting (VSD:
    C = taus x thresholds, tau-major); targets (N,) how many targets a row sums (1 per target)."""

    obj_ids: np.ndarray
    n_valid: np.ndarray
    tp: dict[str, np.ndarray]
    targets: np.ndarray

    @staticmethod
    def combine(parts: list["Counts"]) -> "Counts":
        """The rows of ``parts`` summed per object (exact integer sums: the scores do not change)."""
        obj_ids = np.concatenate([p.obj_ids for p in parts]) if parts else np.zeros(0, np.int64)
        objs, inv = np.unique(obj_ids, return_inverse=True)

        def total(rows: list[np.ndarray], width: tuple = ()) -> np.ndarray:
            out = np.zeros((len(objs), *width), dtype=np.int64)
            if parts:
                np.add.at(out, inv, np.concatenate(rows))
            return out

        return Counts(objs.astype(np.int64), total([p.n_valid for p in parts]),
                      {k: total([p.tp[k] for p in parts], (len(thresholds(k)),)) for k in ERROR_TYPES},
                      total([p.targets for p in parts]))


def thresholds(kind: str) -> np.ndarray:
    """The threshold settings of an error type (VSD: taus x thresholds, tau-major)."""
    return {"vsd": np.tile(VSD_THRESHOLDS, len(VSD_TAUS)), "mssd": MSSD_THRESHOLDS, "mspd": MSPD_THRESHOLDS}[kind]


def _recalls(tp: np.ndarray, n_valid: np.ndarray) -> np.ndarray:
    total = int(n_valid.sum())
    return tp.sum(axis=0) / float(total) if total > 0 else np.zeros(tp.shape[1])


def summarise(counts: Counts, infos: dict[int, bop.ModelInfo]) -> dict:
    """The scores dictionary: toolkit keys, recall per threshold, per object, per symmetry class."""
    rec = {k: _recalls(counts.tp[k], counts.n_valid) for k in ERROR_TYPES}
    ar = {k: float(np.mean(rec[k])) for k in ERROR_TYPES}
    out: dict = {f"bop19_average_recall_{k}": ar[k] for k in ERROR_TYPES}
    out["bop19_average_recall"] = float(np.mean([ar[k] for k in ERROR_TYPES]))
    T, K = len(VSD_TAUS), len(VSD_THRESHOLDS)
    out["recall_per_threshold"] = {
        "vsd": {"taus": [float(x) for x in VSD_TAUS], "thresholds": [float(x) for x in VSD_THRESHOLDS],
                "recall": rec["vsd"].reshape(T, K).tolist()},
        "mssd": {"thresholds": [float(x) for x in MSSD_THRESHOLDS], "recall": rec["mssd"].tolist()},
        "mspd": {"thresholds": [float(x) for x in MSPD_THRESHOLDS], "recall": rec["mspd"].tolist()},
    }

    def group(mask: np.ndarray) -> dict:
        r = {k: _recalls(counts.tp[k][mask], counts.n_valid[mask]) for k in ERROR_TYPES}
        g = {"instances": int(counts.n_valid[mask].sum()), "targets": int(counts.targets[mask].sum())}
        g.update({f"ar_{k}": float(np.mean(r[k])) for k in ERROR_TYPES})
        g["ar"] = float(np.mean([g[f"ar_{k}"] for k in ERROR_TYPES]))
        return g

    out["recall_per_object"] = {str(o): group(counts.obj_ids == o) for o in sorted(set(counts.obj_ids.tolist()))}
    classes = {o: symmetry_class(infos[o]) for o in set(counts.obj_ids.tolist())}
    per_class = {}
    for c in SYMMETRY_CLASSES:
        objs = sorted(o for o, k in classes.items() if k == c)
        if objs:
            per_class[c] = {**group(np.isin(counts.obj_ids, objs)), "objects": objs}
    out["recall_per_symmetry_class"] = per_class
    for o, g in out["recall_per_object"].items():
        g["symmetry_class"] = classes[int(o)]
    return out
