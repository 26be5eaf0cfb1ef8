"""docs/guide.md and docs/bop.md, run as a user would: every ```bash block of a page, in order, in one folder.

The pages' sizes are for real use; the test shrinks them with the replacements below (each must
still match the page, so an edit of the page cannot silently drop a command from the test). The
install block is the one thing not rerun: `make test` has just run `scripts/install.sh`. bop.md
runs on a miniature T-LESS-shaped dataset that the test makes from the built-in parts.
"""

from __future__ import annotations

import json
import os
import re
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
from conftest import REPO

TINY_TRAIN = (" --set train.unit=steps --set train.pretrain=1 --set train.finetune=1 --set train.batch_size=2"
              " --set data.workers=0 --set train.log_every=1 --set model.output_init=1")
# output_init=1: full-scale output layers, so that a 2-step network segments something (poses, overlays)
TINY_RENDER = " --size 200x150 --distance 300-400 -j 1"
#: (pattern, replacement, expected number of matches) per page
GUIDE = [
    (r"^scripts/install\.sh$", f"test -x {REPO}/scripts/install.sh", 1),
    (r'^export PATH="\$PWD/\.venv/bin:\$PATH"$', "true  # the test's PATH has the venv", 1),
    (r"(render-gt parts/models --out parts) -n 2000", r"\1 -n 6" + TINY_RENDER, 1),
    (r"(render-gt parts/models --out parts --split test) -n 50", r"\1 -n 2" + TINY_RENDER, 1),
    (r"(encode parts --split train_synth --show 6)", r"\1 -j 1", 1),
    (r"(train configs/cpu\.yaml --dataset parts --out runs/parts(-ddp)?)( --minutes \d+)?", r"\1" + TINY_TRAIN, 3),
    (r"(train configs/detect-cpu\.yaml --dataset parts --out runs/parts-detector) --minutes \d+",
     r"\1 --set train.steps=2 --set train.batch_size=2 --set val.every=0", 1),
]
BOP = [(r"(train configs/paper\.yaml .*)$", r"\1" + TINY_TRAIN, 1)]


def page_blocks(page: str, replacements) -> list[str]:
    """The page's bash blocks with the test's replacements applied."""
    text = (REPO / "docs" / page).read_text(encoding="utf-8")
    blocks = re.findall(r"^```bash\n(.*?)^```", text, flags=re.S | re.M)
    for pattern, repl, count in replacements:
        found = sum(len(re.findall(pattern, b, flags=re.M)) for b in blocks)
        assert found == count, f"{pattern!r} matches {found} times in docs/{page}, expected {count}"
        blocks = [re.sub(pattern, repl, b, flags=re.M) for b in blocks]
    return blocks


def run_page(page: str, replacements, cwd: Path, env: dict) -> int:
    """Run the page's blocks in ``cwd`` (exports of earlier blocks carry over, as in the reader's
    shell); returns the number of blocks."""
    (cwd / "configs").symlink_to(REPO / "configs")
    prologue = ""
    blocks = page_blocks(page, replacements)
    for block in blocks:
        proc = subprocess.run(["bash", "-euo", "pipefail", "-c", prologue + block], cwd=cwd, env=env,
                              capture_output=True, text=True, timeout=600)
        assert proc.returncode == 0, f"{page} block failed:\n{block}\n--- stdout\n{proc.stdout[-3000:]}\n--- stderr\n{proc.stderr[-3000:]}"
        prologue += "".join(line + "\n" for line in block.splitlines() if line.startswith("export "))
    return len(blocks)


def _env() -> dict:
    return dict(os.environ, PATH=f"{Path(sys.executable).parent}:{os.environ['PATH']}", COLUMNS="160", NO_COLOR="1")


def test_every_command_of_the_guide_runs(tmp_path):
    assert run_page("guide.md", GUIDE, tmp_path, _env()) >= 8
    # What the page says the commands leave behind.
    assert (tmp_path / "parts" / "models" / "models_info.json").is_file()
    assert list((tmp_path / "parts" / "train_synth" / "overview").glob("*.png"))
    assert list((tmp_path / "parts" / "train_synth").glob("*/csl/*.png"))  # encode --show
    assert list((tmp_path / "runs" / "parts").glob("obj_*/curves.png"))
    # The targets eval scored: every test instance at least 10 % visible (BOP's rule), counted here
    # from the split's own scene_gt_info. (The guide's networks train a few steps only: their
    # poses are the benchmarks' business, not this test's.)
    visible = sum(info["visib_fract"] >= 0.1 for f in (tmp_path / "parts" / "test").glob("*/scene_gt_info.json")
                  for infos in json.loads(f.read_text()).values() for info in infos)
    assert visible > 0
    for stem in ("csl_parts-test", "csl-rgbd_parts-test"):
        scores = json.loads((tmp_path / "results" / f"{stem}_scores_bop19.json").read_text())
        classes = scores["recall_per_symmetry_class"].values()
        assert sum(c["targets"] for c in classes) == visible and 0.0 <= scores["bop19_average_recall"] <= 1.0
        assert (tmp_path / "results" / f"{stem}_recall.png").is_file()
    assert list((tmp_path / "results" / "vis").glob("*.png")) and list((tmp_path / "single").glob("*.csv"))
    assert list((tmp_path / "results-onnx").glob("*.csv"))


def _mini_tless(root: Path) -> None:
    """A BOP dataset laid out as T-LESS ships: models_cad/ + models_eval/, camera_primesense.json,
    train_pbr/ and test_primesense/ with masks and scene_gt_info but no object coordinates, and
    test_targets_bop19.json."""
    from conftest import run_cli

    run_cli("models", "builtin", root, "--objects", "1,2,4", check=True)
    (root / "models").rename(root / "models_cad")
    for split, n in (("train_pbr", 6), ("test_primesense", 2)):
        run_cli("render-gt", root / "models_cad", "--out", root, "--split", split, "-n", n, "--size", "200x150",
                "--distance", "300-400", "--seed", len(split), "-j", "1", check=True)
        for folder in (root / split).glob("*/obj_coords"):
            shutil.rmtree(folder)
    (root / "camera.json").rename(root / "camera_primesense.json")
    run_cli("render-gt", "--dataset", root, "--split", "test_primesense", "--models", root / "models_cad",
            "--camera", root / "camera_primesense.json", "--no-obj-coords", "--targets", check=True)
    assert (root / "test_targets_bop19.json").is_file()


def test_every_command_of_the_bop_page_runs(tmp_path):
    _mini_tless(tmp_path / "tless")
    assert run_page("bop.md", BOP, tmp_path, _env()) == 5
    assert list((tmp_path / "tless" / "train_pbr").glob("*/obj_coords/*.npz"))
    assert list((tmp_path / "tless" / "train_pbr").glob("*/csl/*.npz"))
    scores = json.loads((tmp_path / "results" / "csl_tless-test_scores_bop19.json").read_text())
    assert 0.0 <= scores["bop19_average_recall"] <= 1.0


@pytest.mark.parametrize("name", ["guide.md", "bop.md"])
def test_pictures_of_the_pages_exist(name):
    text = (REPO / "docs" / name).read_text(encoding="utf-8")
    for target in re.findall(r"!\[[^\]]*\]\(([^)]+)\)", text):
        assert (REPO / "docs" / target).is_file(), f"{name} shows {target}, which is missing"
