"""Category by the pose networks (``infer --categories pose``).

A detector of grey, textureless parts finds the boxes well but often names the wrong part
(docs/results/detect.md). Here its boxes are merged across categories (:func:`merge_categories`:
class-agnostic, the best-scoring box of each group of boxes that overlap by IoU >= ``iou``), and
each merged box keeps the few categories the detector gave its group, best first. ``infer`` runs
every candidate's pose network on the box's crop and verifies each pose against the image
(:func:`geometry.refine.agreement`); :func:`category_probabilities` turns what each network found
into the probability that the box is its part, and :func:`choose` keeps the most probable
candidate, whose category, pose and probability become the box's estimate. A network trained with
``data.negatives`` leaves another part unsegmented, so its pose of a wrong part fails, covers few
pixels or agrees poorly.
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np

from .. import bop

#: ``--categories`` modes: the detector's category per box; the pose networks' choice (one estimate
#: per box); their choice followed by the box's other candidates with a pose (for BOP scoring).
CATEGORY_MODES = ("detector", "pose", "pose-all")

#: Candidate categories tried per merged box when ``--candidates`` is not given: six measured better
#: than three in AP50 and AR on the built-in and on six random parts, at no more time per image than
#: the detector's own categories (docs/results/detect.md, 2026-12-24).
DEFAULT_CANDIDATES = 6


def box_iou(a: tuple[float, float, float, float], b: tuple[float, float, float, float]) -> float:
    """IoU of two boxes [x, y, w, h] (pixels)."""
    iw = min(a[0] + a[2], b[0] + b[2]) - max(a[0], b[0])
    ih = min(a[1] + a[3], b[1] + b[3]) - max(a[1], b[1])
    inter = max(iw, 0.0) * max(ih, 0.0)
    union = a[2] * a[3] + b[2] * b[3] - inter
    return inter / union if union > 0 else 0.0


def merge_categories(detections: list[tuple[int, bop.Detection]], served: set[int], *, iou: float = 0.5,
                     top: int = DEFAULT_CANDIDATES
                     ) -> tuple[list[tuple[int, bop.Detection]], dict[int, list[tuple[int, float]]]]:
    """Class-agnostic merging of one image's detections (index in the file, detection).

    Best score first, a detection joins the first kept box of its image that it overlaps by IoU >=
    ``iou``, else it is kept as a new box. Returns the kept boxes (in file order) and, per kept
    box's index, its candidates: (obj_id, the best score of that category in its group) for at most
    ``top`` categories among ``served``, best first. A kept box none of whose categories is served
    keeps no candidates (``infer`` then skips it as before)."""
    order = sorted(range(len(detections)), key=lambda i: -detections[i][1].score)
    kept: list[int] = []
    groups: dict[int, dict[int, float]] = {}
    for i in order:
        det = detections[i][1]
        home = next((j for j in kept if detections[j][1].scene_id == det.scene_id and detections[j][1].im_id ==
                     det.im_id and box_iou(detections[j][1].bbox, det.bbox) >= iou), None)
        if home is None:
            kept.append(i)
            home = i
        if det.obj_id in served:
            groups.setdefault(home, {}).setdefault(det.obj_id, det.score)  # best first: the first is the best
    boxes = [detections[i] for i in sorted(kept)]
    candidates = {detections[i][0]: sorted(groups[i].items(), key=lambda c: -c[1])[:top] for i in kept if i in groups}
    return boxes, candidates


def candidate_detections(det: bop.Detection, candidates: list[tuple[int, float]] | None) -> list[bop.Detection]:
    """The detection once per candidate category (its box, the candidate's category and score);
    the detection itself when it has none."""
    if not candidates:
        return [det]
    return [replace(det, obj_id=obj_id, score=score) for obj_id, score in candidates]


#: What each candidate's pose network found, the category model's features
#: (:func:`category_features`): the log of the detection score, the verified pose's agreement (1
#: when unverified), the network's valid pixels over the most any candidate of the box had, an
#: inlier fraction (ICP's with ICP, else PnP's) and the agreement over the best agreement among the
#: box's candidates.
FEATURES = ("log_score", "agreement", "points", "inliers", "agreement_ratio")

#: The category model: the probability that a candidate is its box's part, a logistic function
#: ("bias" and a weight per feature it uses) of what the candidate's pose network found there;
#: "icp" for poses refined by ICP (depth), else "image". Fitted by benchmarks/category_model.py on
#: held-out splits of the built-in parts and of six random ones (docs/results/detect.md, "A category
#: model" and "The agreement over the box's best").
CATEGORY_MODEL = {
    "image": {"bias": -3.318, "log_score": 3.157, "agreement": 0.458, "points": 3.287, "inliers": 3.115},
    "icp": {"bias": -6.153, "log_score": 2.116, "agreement": -0.266, "points": -0.671, "inliers": 3.285,
            "agreement_ratio": 6.25},
}


def category_features(options: list[tuple[bop.Detection, object]], icp: bool) -> list[dict[str, float] | None]:
    """The :data:`FEATURES` per candidate among (detection, :class:`decode.Decoded` or None); None for
    a candidate without a pose. icp: the poses were refined by ICP (a pose whose ICP did not run has
    an ICP inlier fraction of 0)."""
    agreements = [None if dec is None else 1.0 if dec.agreement is None else float(dec.agreement)
                  for _, dec in options]
    most = max((dec.n_points for _, dec in options if dec is not None), default=1) or 1
    best = max((a for a in agreements if a is not None), default=1.0) or 1.0
    out: list[dict[str, float] | None] = []
    for (det, dec), agreement in zip(options, agreements):
        if dec is None:
            out.append(None)
            continue
        inliers = dec.refine.get("inlier_fraction", 0.0) if icp else dec.n_inliers / max(dec.n_points, 1)
        out.append({"log_score": float(np.log(max(det.score, 1e-4))), "agreement": agreement,
                    "points": dec.n_points / most, "inliers": float(inliers), "agreement_ratio": agreement / best})
    return out


def logistic(weights: dict[str, float], features: dict[str, float]) -> float:
    """The probability of a logistic model ({"bias": b, feature: weight...}) for one candidate's
    features (a dict with at least the model's)."""
    z = weights["bias"] + sum(w * features[k] for k, w in weights.items() if k != "bias")
    return float(1.0 / (1.0 + np.exp(-z)))


def category_probabilities(options: list[tuple[bop.Detection, object]], icp: bool) -> list[float | None]:
    """:data:`CATEGORY_MODEL`'s probability per candidate (None without a pose); icp as
    :func:`category_features`."""
    w = CATEGORY_MODEL["icp" if icp else "image"]
    return [None if f is None else logistic(w, f) for f in category_features(options, icp)]


def choose(probabilities: list[float | None]) -> int:
    """Index of the candidate to keep: the highest probability (:func:`category_probabilities`),
    the detector's order on ties; -1 when no candidate has a pose."""
    best, best_p = -1, float("-inf")
    for i, p in enumerate(probabilities):
        if p is not None and p > best_p:
            best, best_p = i, p
    return best


def detections_by_pose(detections: list[bop.Detection], estimates: list[dict]) -> list[bop.Detection]:
    """``cslpose detect --pose-model``: the merged boxes as detections, from the estimates of an
    ``infer --categories pose`` run on ``detections`` (poses.json dicts). Each estimate's box (its
    ``det_index``) is written once per candidate category with a verified pose, scored by that
    category's probability (:func:`category_probabilities`): the chosen
    category leads, and the others stay behind it (COCO AP counts a box in every category it is
    written with, so a second candidate keeps a box whose first choice was wrong). A box without
    candidates keeps its estimate's category and score; a box for which no candidate gave a pose
    is left out."""
    out = []
    for e in estimates:
        det = replace(detections[e["det_index"]], time=float(e["time"]))
        cat = e.get("category")
        if not cat:
            out.append(replace(det, obj_id=int(e["obj_id"]), score=float(e["score"])))
            continue
        out.extend(replace(det, obj_id=int(o), score=p)
                   for (o, _, _), p in zip(cat["candidates"], cat["probabilities"]) if p is not None)
    return sorted(out, key=lambda d: (d.scene_id, d.im_id, -d.score))


def categorise_by_pose(detections: list[bop.Detection], pose_model, *, image=None, K_text: str | None = None,
                       camera=None, dataset=None, split: str = "test", use_depth: bool = False, models=None,
                       candidates: int = DEFAULT_CANDIDATES, device: str | None = None, threads: int = 1,
                       hooks=None) -> list[bop.Detection]:
    """Run ``infer --categories pose`` with the pose run ``pose_model`` on ``detections`` (of one
    image with its camera, or of a split) in a temporary folder; returns :func:`detections_by_pose`."""
    import json
    import tempfile
    from pathlib import Path

    from .run import InferOptions, run_infer

    with tempfile.TemporaryDirectory(prefix="cslpose-categories-") as tmp:
        raw = Path(tmp) / "detections.json"
        bop.write_detections(raw, detections)
        opt = InferOptions(out=Path(tmp), name="categories", image=image, detections=raw, model=pose_model,
                           camera=camera, K_text=K_text, dataset=dataset, split=split, use_depth=use_depth,
                           models=models, categories="pose", candidates=candidates, device=device, threads=threads)
        res = run_infer(opt, hooks)
        estimates = json.loads(res.outputs.poses.read_text())["estimates"]
    return detections_by_pose(detections, estimates)
