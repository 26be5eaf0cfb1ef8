"""What scoring reads from a BOP dataset: models_eval, targets, and per scene GT, GT info, cameras.

Everything goes through :mod:`cslpose_cli.bop`; this module only decides which files to read
(models_eval/ or models/, test_targets_bop19.json or targets computed from scene_gt_info) and
collects the notices the CLI prints about such fall-backs.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path


from .. import bop
from ..errors import FormatError

TARGETS_FILE = "test_targets_bop19.json"
#: visib_fract threshold of the instances counted by computed targets (the BOP19 rule).
MIN_VISIB_FRACT = 0.1


@dataclass
class SceneData:
    """One scene's annotations: GT poses and visibility per image, cameras per image."""

    gt: dict[int, list[bop.GtPose]]
    gt_info: dict[int, list[bop.GtInfo]]
    camera: dict[int, bop.SceneCamera]


@dataclass
class EvalDataset:
    """A BOP dataset split as scoring needs it.

    root: DATASET folder; split: e.g. "test"; models_dir: models_eval/ (or models/);
    infos: models_info per obj_id; targets: BOP19 targets; targets_source: "file" or "computed";
    image_size: (width, height) from camera.json, or None when absent (then read from each image);
    notices: human-readable remarks. A scene's annotations are read when asked for (:meth:`scene`),
    so that scoring holds one scene at a time.
    """

    root: Path
    split: str
    models_dir: Path
    infos: dict[int, bop.ModelInfo]
    targets: list[bop.Target]
    targets_source: str
    image_size: tuple[int, int] | None
    notices: list[str] = field(default_factory=list)
    _sizes: dict[tuple[int, int], tuple[int, int]] = field(default_factory=dict, repr=False)
    _scene: tuple[int, SceneData] | None = field(default=None, repr=False)
    _by_scene: dict[int, list[bop.Target]] | None = field(default=None, repr=False)

    def targets_by_scene(self) -> dict[int, list[bop.Target]]:
        """The targets per scene_id (ascending), each scene's in the targets' order."""
        if self._by_scene is None:
            out: dict[int, list[bop.Target]] = {}
            for t in self.targets:
                out.setdefault(t.scene_id, []).append(t)
            self._by_scene = dict(sorted(out.items()))
        return self._by_scene

    def scene(self, scene_id: int) -> SceneData:
        """One scene's scene_gt, scene_gt_info and scene_camera, checked against its targets
        (FormatError naming the file). The last scene read is kept; another replaces it."""
        if self._scene is not None and self._scene[0] == scene_id:
            return self._scene[1]
        self._scene = None
        sdir = bop.scene_dir(self.root, self.split, scene_id)
        s = SceneData(bop.read_scene_gt(sdir / "scene_gt.json"), bop.read_scene_gt_info(sdir / "scene_gt_info.json"),
                      bop.read_scene_camera(sdir / "scene_camera.json"))
        for t in self.targets_by_scene().get(scene_id, []):
            if t.im_id not in s.gt:
                raise FormatError(f"a target names image {t.im_id}, which scene_gt.json does not list",
                                  path=sdir / "scene_gt.json")
            if t.im_id not in s.gt_info or len(s.gt_info[t.im_id]) != len(s.gt[t.im_id]):
                raise FormatError(f"image {t.im_id}: scene_gt_info does not list one entry per scene_gt instance",
                                  path=sdir / "scene_gt_info.json")
            if t.im_id not in s.camera:
                raise FormatError(f"a target names image {t.im_id}, which scene_camera.json does not list",
                                  path=sdir / "scene_camera.json")
        self._scene = (scene_id, s)
        return s

    def model_path(self, obj_id: int) -> Path:
        return bop.model_path(self.models_dir, obj_id)

    def depth_path(self, scene_id: int, im_id: int) -> Path:
        """The test depth image: depth/{im_id:06d}.png, or .tif where only that exists (ITODD)."""
        png = bop.image_path(self.root, self.split, scene_id, im_id, "depth")
        tif = png.with_suffix(".tif")
        return tif if not png.exists() and tif.exists() else png

    def image_width_height(self, scene_id: int, im_id: int) -> tuple[int, int]:
        """(width, height) px of an image: camera.json, else the image file's size."""
        if self.image_size is not None:
            return self.image_size
        key = (scene_id, im_id)
        if key not in self._sizes:
            from PIL import Image  # reads the header only (pillow comes with matplotlib)

            paths = [self.depth_path(scene_id, im_id)] + [bop.image_path(self.root, self.split, scene_id, im_id, kind)
                                                          for kind in ("rgb", "gray")]
            for path in paths:
                if path.is_file():
                    try:
                        with Image.open(path) as img:
                            self._sizes[key] = (int(img.size[0]), int(img.size[1]))
                    except OSError as err:
                        raise FormatError(f"cannot read the image size ({err})", path=path) from None
                    break
            else:
                raise FormatError(f"no camera.json and no depth/rgb image for scene {scene_id}, image {im_id} to "
                                  "take the image size from", path=self.root)
        return self._sizes[key]


def compute_targets(root: Path, split: str, min_visib_fract: float = MIN_VISIB_FRACT) -> list[bop.Target]:
    """BOP19 targets from scene_gt + scene_gt_info: per image and object, the number of instances
    with visib_fract >= ``min_visib_fract`` (targets with a count of 0 are left out)."""
    targets = []
    for scene_id in bop.scene_ids(root, split):
        sdir = bop.scene_dir(root, split, scene_id)
        gts = bop.read_scene_gt(sdir / "scene_gt.json")
        infos = bop.read_scene_gt_info(sdir / "scene_gt_info.json")
        for im_id in sorted(gts):
            if im_id not in infos or len(infos[im_id]) != len(gts[im_id]):
                raise FormatError(f"image {im_id}: scene_gt_info does not list one entry per scene_gt instance",
                                  path=sdir / "scene_gt_info.json")
            counts: dict[int, int] = {}
            for gt, info in zip(gts[im_id], infos[im_id]):
                if info.visib_fract >= min_visib_fract:
                    counts[gt.obj_id] = counts.get(gt.obj_id, 0) + 1
            targets += [bop.Target(scene_id, im_id, obj_id, n) for obj_id, n in sorted(counts.items())]
    return targets


def load_dataset(root: str | Path, split: str) -> EvalDataset:
    """Read what scoring needs from DATASET (``root``) and its SPLIT folder; raises FormatError."""
    root = Path(root)
    if not root.is_dir():
        raise FormatError("dataset folder not found", path=root)
    if not (root / split).is_dir():
        raise FormatError(f"split folder '{split}' not found (pass --split with a folder of the dataset)", path=root / split)
    notices: list[str] = []
    models_dir = root / "models_eval"
    if not (models_dir / "models_info.json").is_file():
        models_dir = root / "models"
        if not (models_dir / "models_info.json").is_file():
            raise FormatError("no models_eval/models_info.json (nor models/models_info.json)", path=root)
        notices.append(f"{root / 'models_eval'} not found: scoring with the models in {models_dir}")
    infos = bop.read_models_info(models_dir / "models_info.json")

    targets_path = root / TARGETS_FILE
    if targets_path.is_file():
        targets, source = bop.read_targets(targets_path), "file"
        seen: set[tuple[int, int, int]] = set()
        for i, t in enumerate(targets):
            key = (t.scene_id, t.im_id, t.obj_id)
            if key in seen:
                raise FormatError(f"duplicate target for scene {t.scene_id}, image {t.im_id}, object {t.obj_id}",
                                  path=targets_path, entry=f"target {i}")
            seen.add(key)
    else:
        targets, source = compute_targets(root, split), "computed"
        notices.append(f"{targets_path} not found: targets computed from scene_gt_info "
                       f"(instances with visib_fract >= {MIN_VISIB_FRACT})")
    for i, t in enumerate(targets):
        if t.obj_id not in infos:
            raise FormatError(f"target {i} names object {t.obj_id}, which is not in "
                              f"{models_dir / 'models_info.json'}", path=targets_path if source == "file" else root)

    for scene_id in sorted({t.scene_id for t in targets}):
        sdir = bop.scene_dir(root, split, scene_id)
        for name in ("scene_gt.json", "scene_gt_info.json", "scene_camera.json"):
            if not (sdir / name).is_file():
                raise FormatError(f"a target names scene {scene_id}, which has no {name}", path=sdir / name)

    image_size = None
    if (root / "camera.json").is_file():
        cam = bop.read_camera(root / "camera.json")
        image_size = (cam.width, cam.height)
    return EvalDataset(root, split, models_dir, infos, targets, source, image_size, notices)
