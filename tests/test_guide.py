"""docs/guide.md, run as a user would: every ```bash block of the page, in order, in one folder.

The page's sizes are for real use; the test shrinks them with the replacements below (each must
still match the page, so an edit of the page cannot silently drop a command from the test). The
install block is the one thing not rerun: `make test` has just run `scripts/install.sh`.
"""

from __future__ import annotations

import json
import os
import re
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
GUIDE = REPO / "docs" / "guide.md"
TINY_TRAIN = (" --set train.unit=steps --set train.pretrain=1 --set train.finetune=1 --set train.batch_size=2"
              " --set data.workers=0 --set train.log_every=1")
TINY_RENDER = " --size 200x150 --distance 300-400 -j 1"
#: (pattern, replacement, expected number of matches)
REPLACEMENTS = [
    (r"^scripts/install\.sh$", f"test -x {REPO}/scripts/install.sh", 1),
    (r'^export PATH="\$PWD/\.venv/bin:\$PATH"$', f'export PATH="{Path(sys.executable).parent}:$PATH"', 1),
    (r"(render-gt parts/models --out parts) -n 2000", r"\1 -n 6" + TINY_RENDER, 1),
    (r"(render-gt parts/models --out parts --split test) -n 50", r"\1 -n 2" + TINY_RENDER, 1),
    (r"(encode parts --split train_synth --show 6)", r"\1 -j 1", 1),
    (r"(train configs/cpu\.yaml --dataset parts --out runs/parts(-ddp)?)", r"\1" + TINY_TRAIN, 3),
]


def guide_blocks() -> list[str]:
    """The page's bash blocks with the test's replacements applied."""
    text = GUIDE.read_text(encoding="utf-8")
    blocks = re.findall(r"^```bash\n(.*?)^```", text, flags=re.S | re.M)
    for pattern, repl, count in REPLACEMENTS:
        found = sum(len(re.findall(pattern, b, flags=re.M)) for b in blocks)
        assert found == count, f"{pattern!r} matches {found} times in docs/guide.md, expected {count}"
        blocks = [re.sub(pattern, repl, b, flags=re.M) for b in blocks]
    return blocks


def test_every_command_of_the_guide_runs(tmp_path):
    (tmp_path / "configs").symlink_to(REPO / "configs")
    env = dict(os.environ, COLUMNS="160", NO_COLOR="1")
    blocks = guide_blocks()
    assert len(blocks) >= 8
    prologue = ""  # exports of earlier blocks carry over, as in the reader's shell
    for block in blocks:
        proc = subprocess.run(["bash", "-euo", "pipefail", "-c", prologue + block], cwd=tmp_path, env=env,
                              capture_output=True, text=True, timeout=600)
        assert proc.returncode == 0, f"guide block failed:\n{block}\n--- stdout\n{proc.stdout[-3000:]}\n--- stderr\n{proc.stderr[-3000:]}"
        prologue += "".join(line + "\n" for line in block.splitlines() if line.startswith("export "))
    # What the page says the commands leave behind.
    assert (tmp_path / "parts" / "models" / "models_info.json").is_file()
    assert list((tmp_path / "parts" / "train_synth" / "overview").glob("*.png"))
    assert list((tmp_path / "parts" / "train_synth").glob("*/csl/*.png"))  # encode --show
    assert list((tmp_path / "runs" / "parts").glob("obj_*/curves.png"))
    for stem in ("csl_parts-test", "csl-rgbd_parts-test"):
        scores = json.loads((tmp_path / "results" / f"{stem}_scores_bop19.json").read_text())
        assert 0.0 <= scores["bop19_average_recall"] <= 1.0 and "recall_per_symmetry_class" in scores
        assert (tmp_path / "results" / f"{stem}_recall.png").is_file()
    assert list((tmp_path / "results" / "vis").glob("*.png")) and list((tmp_path / "single").glob("*.csv"))
    assert list((tmp_path / "results-onnx").glob("*.csv"))


@pytest.mark.parametrize("name", ["guide.md", "bop.md"])
def test_pictures_of_the_pages_exist(name):
    text = (REPO / "docs" / name).read_text(encoding="utf-8")
    for target in re.findall(r"!\[[^\]]*\]\(([^)]+)\)", text):
        assert (REPO / "docs" / target).is_file(), f"{name} shows {target}, which is missing"
