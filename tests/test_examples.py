"""The batch scripts of examples/, run in a reduced mode: same steps, tiny sizes (environment)."""

from __future__ import annotations

import csv
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from cslpose_cli.models.builtin import builtin_object
from conftest import REPO

EXAMPLES = REPO / "examples"
TINY = {
    "UNITS": "m", "CONFIG": str(REPO / "configs" / "cpu.yaml"), "TRAIN_IMAGES": "6", "TEST_IMAGES": "3", "JOBS": "1",
    "RENDER_ARGS": "--size 200x150 --distance 300-400",
    "TRAIN_ARGS": "--set train.unit=steps --set train.pretrain=1 --set train.finetune=1 --set train.batch_size=2 "
                  "--set data.workers=0 --set train.share_objects=true --set model.output_init=1",
}  # output_init=1: full-scale output layers, so that a 2-step network segments something to draw


def run(script: str, *args, env_extra: dict | None = None, cwd: Path | None = None) -> subprocess.CompletedProcess:
    env = dict(os.environ, PATH=f"{Path(sys.executable).parent}:{os.environ['PATH']}", COLUMNS="160", NO_COLOR="1",
               EXAMPLES=str(EXAMPLES))
    for key in ("SLURM_ARRAY_TASK_ID", "SLURM_ARRAY_TASK_COUNT", "TASK", "SHARDS"):
        env.pop(key, None)
    env.update(env_extra or {})
    return subprocess.run(["bash", str(EXAMPLES / script), *map(str, args)], capture_output=True, text=True, env=env,
                          cwd=cwd, timeout=600)


def _results(path: Path) -> dict[tuple, np.ndarray]:
    with open(path, newline="") as f:
        rows = list(csv.DictReader(f))
    return {(r["scene_id"], r["im_id"], r["obj_id"], r["score"]): np.array(r["R"].split() + r["t"].split(), float)
            for r in rows}


@pytest.fixture(scope="module")
def pipeline(tmp_path_factory):
    """pipeline.sh on two built-in parts exported as a CAD tool would: STL, metres."""
    root = tmp_path_factory.mktemp("examples")
    cad = root / "cad"
    cad.mkdir()
    for obj_id in (2, 4):
        mesh = builtin_object(obj_id).mesh()
        mesh.apply_scale(0.001)
        mesh.export(str(cad / f"part{obj_id}.stl"))
    proc = run("pipeline.sh", cad, root / "work", env_extra=TINY)
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    return root, proc


def test_pipeline_runs_every_step_and_skips_them_when_rerun(pipeline):
    root, first = pipeline
    work = root / "work"
    for step in ("import", "info", "render", "encode", "train", "test-split", "detections", "infer-rgb",
                 "infer-rgbd", "eval"):
        assert f"== {step}: " in first.stdout and (work / ".done" / step).exists(), step
    assert "4-fold" in first.stdout and "2-fold" in first.stdout  # models info found the symmetries
    for name in ("csl_data-test", "csl-rgbd_data-test"):
        assert (work / "results" / f"{name}_scores_bop19.json").is_file()
    assert list((work / "results" / "vis").glob("*.png"))
    again = run("pipeline.sh", root / "cad", work, env_extra=TINY)
    assert again.returncode == 0 and again.stdout.count("done before, skipped") == 11, again.stdout


def test_pipeline_stops_at_the_first_error_with_its_message(tmp_path):
    empty = tmp_path / "cad"
    empty.mkdir()
    proc = run("pipeline.sh", empty, tmp_path / "work", env_extra=TINY)
    assert proc.returncode != 0 and "no mesh files" in proc.stderr and "stopped" in proc.stderr
    assert not (tmp_path / "work" / ".done").exists()
    (empty / "broken.stl").write_text("solid nothing\nendsolid\n")
    proc = run("pipeline.sh", empty, tmp_path / "work", env_extra=TINY)
    assert proc.returncode != 0 and "broken.stl" in proc.stderr and "Traceback" not in proc.stderr
    assert "== info" not in proc.stdout  # nothing after the failed step ran
    assert run("pipeline.sh", env_extra=TINY).returncode == 2  # usage


def test_shards_in_a_loop_and_as_array_tasks_match_one_run(pipeline, tmp_path):
    root, _ = pipeline
    data, runs = root / "work" / "data", root / "work" / "run"
    whole = _results(data.parent / "results" / "csl_data-test.csv")
    # infer in 2 shards, 2 at a time, merged and scored
    proc = run("shards-loop.sh", "infer", data, runs, env_extra={"SHARDS": "2", "PARALLEL": "2",
                                                                 "RESULTS": str(tmp_path / "loop")})
    assert proc.returncode == 0, proc.stdout + proc.stderr
    merged = _results(tmp_path / "loop" / "csl_data-test.csv")
    assert merged.keys() == whole.keys() and all(np.allclose(merged[k], whole[k], atol=1e-3) for k in whole)
    assert (tmp_path / "loop" / "csl_data-test_scores_bop19.json").is_file()
    rerun = run("shards-loop.sh", "infer", data, runs, env_extra={"SHARDS": "2", "RESULTS": str(tmp_path / "loop")})
    assert rerun.returncode == 0 and rerun.stdout.count("exists, skipped") == 2 and "merge: " in rerun.stdout
    # the same as array tasks (what SLURM sets), then the merge step
    array_env = {"RESULTS": str(tmp_path / "array")}
    assert "not an array task" in run("shards-array.sh", "infer", data, runs, env_extra=array_env).stderr
    for task in (1, 2, 3):
        proc = run("shards-array.sh", "infer", data, runs,
                   env_extra={**array_env, "SLURM_ARRAY_TASK_ID": str(task), "SLURM_ARRAY_TASK_COUNT": "3"})
        assert proc.returncode == 0 and f"task {task} of 3" in proc.stdout, proc.stderr
    assert not (tmp_path / "array" / "csl_data-test.csv").exists()  # tasks do not merge
    proc = run("shards-array.sh", "merge", data, runs, env_extra=array_env)
    assert proc.returncode == 0 and "merged 3 shards" in proc.stdout, proc.stderr
    arr = _results(tmp_path / "array" / "csl_data-test.csv")
    assert arr.keys() == whole.keys() and all(np.allclose(arr[k], whole[k], atol=1e-3) for k in whole)


def test_render_shards_give_the_files_of_one_run(pipeline, tmp_path):
    root, _ = pipeline
    models = root / "work" / "data" / "models"
    settings = {"TRAIN_IMAGES": "4", "IMAGES_PER_SCENE": "1", "RENDER_ARGS": TINY["RENDER_ARGS"]}
    for name, extra in (("loop", {"SHARDS": "2", "PARALLEL": "2"}), ("one", {"SHARDS": "1"})):
        data = tmp_path / name
        (data / "models").mkdir(parents=True)
        for f in models.iterdir():
            (data / "models" / f.name).write_bytes(f.read_bytes())
        proc = run("shards-loop.sh", "render", data, env_extra={**settings, **extra})
        assert proc.returncode == 0, proc.stdout + proc.stderr
    for scene in range(4):
        a, b = (tmp_path / n / "train_synth" / f"{scene:06d}" for n in ("loop", "one"))
        assert (a / "scene_gt.json").read_text() == (b / "scene_gt.json").read_text()
        assert sorted(p.name for p in (a / "csl").glob("*.npz")) == sorted(p.name for p in (b / "csl").glob("*.npz"))
        assert (b / "csl").is_dir() and list((b / "csl").glob("*.npz"))
