"""`cslpose demo`: the whole pipeline with the shipped network, and with --train (tiny sizes)."""

from __future__ import annotations

import json

from cslpose_cli.demo import SHIPPED_DETECTOR, SHIPPED_RUN


def test_shipped_network_is_a_finished_run_and_small():
    from cslpose_cli.nn.run import load_run

    run = load_run(SHIPPED_RUN, "cpu", require_finished=True)
    assert sorted(run.obj_ids) == [1, 2, 3, 4, 5, 6] and run.method == "csl"
    assert sum(p.stat().st_size for p in SHIPPED_RUN.rglob("*") if p.is_file()) < 20e6


def test_shipped_detector_is_finished_and_small():
    from cslpose_cli.detect.run import load_detector

    det = load_detector(SHIPPED_DETECTOR, "cpu")
    assert det.finished and det.categories == [1, 2, 3, 4, 5, 6]
    assert sum(p.stat().st_size for p in SHIPPED_DETECTOR.rglob("*") if p.is_file()) < 15e6


def test_demo_runs_end_to_end(cli, tmp_path):
    out = tmp_path / "demo"
    proc = cli("demo", "--out", out, "--test-images", "2", check=True)
    assert "cslpose demo" in proc.stdout and "RGB-D" in proc.stdout and "$ cslpose infer" in proc.stdout
    assert "AR with our detections / AR with GT boxes" in proc.stdout and "bbox AP" in proc.stdout
    coco = json.loads((out / "test_detector_coco.json").read_text())
    assert coco["bbox"]["AP"] >= 0.6 and coco["bbox"]["instances"] == 7  # 0.854 measured
    # Floors well below what the shipped networks score on these 2 images (measured: RGB 0.469,
    # RGB-D 0.724, RGB-D without refinement 0.579, from our detections 0.412 / 0.707), and far above
    # what a broken stage gives (a wrong decoding, frame or metric scores about 0).
    floors = {"csl_data-test": 0.3, "csl-rgbd_data-test": 0.55, "csl-rgbd-fusion_data-test": 0.4,
              "csl-det_data-test": 0.25, "csl-det-rgbd_data-test": 0.5}
    ar = {}
    for name, floor in floors.items():
        scores = json.loads((out / f"{name}_scores_bop19.json").read_text())
        ar[name] = scores["bop19_average_recall"]
        assert ar[name] >= floor and scores["num_estimates"] >= 7, (name, ar[name])
        assert (out / f"{name}_recall.png").exists()
    assert ar["csl-rgbd_data-test"] > ar["csl-rgbd-fusion_data-test"]  # the refinement helps
    assert list((out / "rgb" / "vis").glob("*.png"))


def test_demo_train_from_scratch(cli, tmp_path):
    out = tmp_path / "demo"
    cli("demo", "--train", "--out", out, "--train-images", "12", "--train-steps", "3", "--test-images", "1",
        check=True)
    assert len(list((out / "run").glob("obj_*/checkpoint.pt"))) == 6  # one network per built-in object
    assert (out / "detector" / "detector" / "checkpoint.pt").exists()
    assert (out / "csl_data-test_scores_bop19.json").exists()


def test_a_run_of_the_other_kind_is_named():
    import pytest

    from cslpose_cli.detect.run import load_detector
    from cslpose_cli.errors import FormatError
    from cslpose_cli.nn.run import load_run

    with pytest.raises(FormatError, match=r"a detector run: pass it as --detector"):
        load_run(SHIPPED_DETECTOR, "cpu")
    with pytest.raises(FormatError, match=r"a pose run: pass it as --model"):
        load_detector(SHIPPED_RUN, "cpu")
