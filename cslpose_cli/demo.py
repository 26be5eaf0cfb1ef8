"""The demo: the whole pipeline on the built-in objects, as a list of the suite's own commands.

``cslpose demo`` makes the built-in objects, renders a small test split, makes detections from the
ground truth (boxes with a 5 % jitter) and with the detector shipped in the package (``SHIPPED_DETECTOR``),
estimates poses with the network shipped in the package (trained by ``cslpose train`` on the
built-in objects; see ``SHIPPED_RUN``), from RGB and from RGB-D (refined with the depth; once more
without refinement, for comparison), from either detections, scores them
with ``cslpose eval`` (and the detector with COCO AP), and leaves overlays to look at. ``--train``
first renders a training split, encodes it and trains both networks anew with the shipped runs'
configs (the pose networks and the detector's encoder from the shipped pretrained trunk).

The demo is nothing but these commands, so a user can run each one by hand (the CLI prints them).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

#: The network shipped with the package: a `cslpose train` run folder (config.yaml, run.json, shared/).
SHIPPED_RUN = Path(__file__).resolve().parent / "data" / "demo-run"
#: The detector shipped with the package: a `cslpose train configs/detect-cpu.yaml` run folder.
SHIPPED_DETECTOR = Path(__file__).resolve().parent / "data" / "demo-detector"
#: Score threshold of the detections the demo estimates poses from.
DET_THRESHOLD = 0.3

#: Image size and camera distance of the demo's renders (the shipped network was trained on these).
IMAGE_SIZE = "400x300"
DISTANCE = "450-850"


@dataclass
class DemoOptions:
    """out: output folder; train: retrain both networks first; test_images: images in the test split;
    train_images / train_minutes: size of the training split and training time (with --train; the
    defaults are those of the shipped network); train_steps > 0: train this many steps instead of
    minutes; jitter: relative noise of the GT detection boxes; seed: test split seed."""

    out: Path
    train: bool = False
    test_images: int = 10
    train_images: int = 6000
    train_minutes: float = 60.0
    detector_minutes: float = 30.0
    train_steps: int = 0
    jitter: float = 0.05
    seed: int = 1000
    workers: int = 0


def demo_commands(opt: DemoOptions) -> list[tuple[str, list[str]]]:
    """The demo as (what, cslpose arguments) pairs, in order."""
    data = opt.out / "data"
    run = opt.out / "run" if opt.train else SHIPPED_RUN
    detector = opt.out / "detector" if opt.train else SHIPPED_DETECTOR
    j = ["-j", str(opt.workers)]
    cmds: list[tuple[str, list]] = [("the built-in objects", ["models", "builtin", data])]
    if opt.train:
        cmds += [
            ("a training split", ["render-gt", data / "models", "--out", data, "--split", "train_synth",
                                  "-n", opt.train_images, "--size", IMAGE_SIZE, "--distance", DISTANCE,
                                  "--seed", 1, *j]),
            ("its star/dash maps", ["encode", data, "--split", "train_synth", *j]),
            ("the pose networks, from the pretrained trunk",
             ["train", SHIPPED_RUN / "config.yaml", "--out", run, "--dataset", data,
              "--set", "data.split=train_synth", *_budget(opt)]),
            # Every core: the shipped detector's run trained on one thread beside other work.
            ("the detector, its encoder from the trunk",
             ["train", SHIPPED_DETECTOR / "config.yaml", "--out", detector, "--dataset", data,
              "--set", "data.split=train_synth", "--set", "train.threads=0", *_detector_budget(opt)]),
        ]
    dets = data / "test_detections.json"
    infer = ["infer", "--dataset", data, "--split", "test", "--detections", dets, "--model", run]
    infer_det = ["infer", "--dataset", data, "--split", "test", "--detector", detector, "--det-threshold",
                 DET_THRESHOLD, "--model", run]
    cmds += [
        ("a test split", ["render-gt", data / "models", "--out", data, "--split", "test", "-n", opt.test_images,
                          "--size", IMAGE_SIZE, "--distance", DISTANCE, "--objects-per-image", "3-5",
                          "--seed", opt.seed, *j]),
        ("detections (GT boxes, jittered)", ["gt-detections", data, "--split", "test", "--jitter", opt.jitter,
                                             "--out", dets]),
        ("poses from RGB", [*infer, "--out", opt.out / "rgb", "--vis"]),
        ("poses from RGB-D (depth placement, ICP, verified hypotheses)",
         [*infer, "--use-depth", "--name", "csl-rgbd", "--out", opt.out / "rgbd"]),
        ("poses from RGB-D without refinement (the paper's depth fusion only)",
         [*infer, "--use-depth", "--refine", "none", "--hypotheses", "1", "--name", "csl-rgbd-fusion",
          "--out", opt.out / "rgbd-fusion"]),
        ("poses from RGB, our detector", [*infer_det, "--name", "csl-det", "--out", opt.out / "rgb-det"]),
        ("poses from RGB-D, our detector", [*infer_det, "--use-depth", "--name", "csl-det-rgbd",
                                            "--out", opt.out / "rgbd-det"]),
        ("BOP scores", ["eval", *result_files(opt), "--dataset", data, "--split", "test", "--out", opt.out,
                        "--plot"]),
        ("the detector's COCO AP", ["detect", "--dataset", data, "--split", "test", "--model", detector,
                                    "--out", detector_file(opt)]),
        ("", ["eval", "--detections", detector_file(opt), "--dataset", data, "--split", "test", "--out", opt.out]),
    ]
    return [(what, [str(a) for a in args]) for what, args in cmds]


def _budget(opt: DemoOptions) -> list[str]:
    """The training budget options: minutes, or steps (split 2 : 3 between the phases)."""
    if opt.train_steps <= 0:
        return ["--minutes", str(opt.train_minutes)]
    pre = opt.train_steps * 2 // 5
    return ["--set", "train.minutes=0", "--set", "train.unit=steps", "--set", f"train.pretrain={pre}",
            "--set", f"train.finetune={opt.train_steps - pre}"]


def _detector_budget(opt: DemoOptions) -> list[str]:
    if opt.train_steps <= 0:
        return ["--minutes", str(opt.detector_minutes)]
    return ["--set", "train.minutes=0", "--set", f"train.steps={opt.train_steps}"]


def result_files(opt: DemoOptions) -> list[Path]:
    """The results CSVs the demo writes: RGB, RGB-D, RGB-D without refinement from GT boxes, then RGB,
    RGB-D from our detector."""
    from .infer.results import InferOutputs

    runs = [("rgb", "csl"), ("rgbd", "csl-rgbd"), ("rgbd-fusion", "csl-rgbd-fusion"), ("rgb-det", "csl-det"),
            ("rgbd-det", "csl-det-rgbd")]
    return [InferOutputs.of(opt.out / folder, name, dataset=opt.out / "data", split="test").csv
            for folder, name in runs]


def detector_file(opt: DemoOptions) -> Path:
    """The detections of the detector on the test split (all scores, for COCO AP)."""
    return opt.out / "data" / "test_detector.json"


def read_scores(opt: DemoOptions) -> tuple[list[dict], dict]:
    """What the demo's evaluations wrote: the BOP19 scores of each of :func:`result_files` (the
    ``{stem}_scores_bop19.json`` contents, in that order) and the detector's COCO bbox scores
    (``coco_ap``'s dict: AP, AP50, AP75, ...)."""
    import json

    from .evaluation.report import output_paths

    scores = [json.loads(output_paths(csv, opt.out)["json"].read_text()) for csv in result_files(opt)]
    coco = json.loads((opt.out / f"{detector_file(opt).stem}_coco.json").read_text())["bbox"]
    return scores, coco
