"""`cslpose infer` on a split survives kill -9: the rerun continues from the progress file and ends
with the results of an uninterrupted run (apart from the time column)."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time

import pytest

from cslpose_cli import bop
from cslpose_cli.demo import SHIPPED_RUN


def _many_detections(ds, path, per_instance=6):
    """GT boxes, each repeated with small shifts: enough work per image to kill the run between images."""
    from cslpose_cli.detections import gt_detections

    dets = []
    for k in range(per_instance):
        dets += gt_detections(ds, "train_synth", jitter=0.02, seed=k)
    bop.write_detections(path, dets)


def _rows(csv):
    """The results without the time column."""
    return [line.rsplit(",", 1)[0] for line in csv.read_text().splitlines()]


def _cmd(ds, dets, out):
    return [sys.executable, "-m", "cslpose_cli", "infer", "--dataset", str(ds), "--split", "train_synth",
            "--detections", str(dets), "--model", str(SHIPPED_RUN), "--out", str(out), "--threads", "1"]


def test_kill_9_then_rerun_gives_the_uninterrupted_results(rendered8, tmp_path):
    dets = tmp_path / "dets.json"
    _many_detections(rendered8, dets)
    env = dict(os.environ, COLUMNS="200", NO_COLOR="1")
    subprocess.run(_cmd(rendered8, dets, tmp_path / "a"), check=True, capture_output=True, env=env)
    (reference,) = (tmp_path / "a").glob("*.csv")
    assert not list((tmp_path / "a").glob("*.progress.jsonl"))  # removed once the outputs are written

    out = tmp_path / "b"
    proc = subprocess.Popen(_cmd(rendered8, dets, out), stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, env=env)
    deadline = time.monotonic() + 300
    killed_after = None
    while time.monotonic() < deadline and proc.poll() is None:
        logs = list(out.glob("*.progress.jsonl"))
        lines = logs[0].read_text().count("\n") if logs else 0
        if lines >= 3:  # the header and two finished images
            proc.send_signal(signal.SIGKILL)
            killed_after = lines - 1
            break
        time.sleep(0.005)
    proc.wait()
    if killed_after is None:
        pytest.fail("the run finished before it could be killed")
    assert not list(out.glob("*.csv"))

    rerun = subprocess.run(_cmd(rendered8, dets, out), capture_output=True, text=True, env=env)
    assert rerun.returncode == 0, rerun.stderr
    done_before = int(rerun.stdout.split("resuming: ")[1].split(" ")[0])
    assert done_before >= killed_after
    (resumed,) = out.glob("*.csv")
    assert _rows(resumed) == _rows(reference) and len(_rows(reference)) > 8
    assert not list(out.glob("*.progress.jsonl"))
    poses = json.loads(next(out.glob("*.poses.json")).read_text())
    ref = json.loads(next((tmp_path / "a").glob("*.poses.json")).read_text())
    strip = lambda es: [{k: v for k, v in e.items() if k not in ("time", "timings_ms")} for e in es]  # noqa: E731
    assert strip(poses["estimates"]) == strip(ref["estimates"]) and poses["skipped"] == ref["skipped"]


def test_progress_of_other_inputs_is_not_reused(rendered8, tmp_path, cli):
    dets = tmp_path / "dets.json"
    _many_detections(rendered8, dets, per_instance=1)
    out = tmp_path / "out"
    from cslpose_cli.infer.results import results_name

    stale = out / (results_name(rendered8, "train_synth")[:-4] + ".progress.jsonl")
    stale.parent.mkdir(parents=True)
    stale.write_text('{"schema": "cslpose.infer-progress/1", "key": "other"}\n'
                     '{"scene_id": 0, "im_id": 0, "estimates": [], "skipped": []}\n')
    proc = cli("infer", "--dataset", rendered8, "--split", "train_synth", "--detections", dets, "--model", SHIPPED_RUN,
               "--out", out)
    assert proc.returncode == 0, proc.stderr
    assert "starting afresh" in proc.stderr
    poses = json.loads(next(out.glob("*.poses.json")).read_text())
    assert any(e["im_id"] == 0 for e in poses["estimates"] + poses["skipped"])  # redone, not taken from the stale file


def test_progress_log_keeps_offsets_reads_back_exactly_and_drops_a_torn_tail(tmp_path):
    import numpy as np

    from cslpose_cli.infer.results import Estimate, Skip
    from cslpose_cli.infer.progress import ProgressLog

    rng = np.random.default_rng(0)

    def est(im_id, k):
        return Estimate(1, im_id, 3, k, float(rng.random()), np.linalg.qr(rng.normal(size=(3, 3)))[0],
                        rng.normal(size=3) * 100, rng.normal(size=(6, 6)), 50, 40, 0.1, {"pnp": 0.002})

    path = tmp_path / "p.progress.jsonl"
    log = ProgressLog(path, "key1")
    written = {im: ([est(im, 0), est(im, 1)], [Skip(1, im, 3, 2, "too few pixels")]) for im in range(3)}
    for im, (e, s) in written.items():
        log.record(1, im, e, s)
    with open(path, "a") as f:
        f.write('{"scene_id": 1, "im_id": 3, "estim')  # a kill in the middle of a line
    again = ProgressLog(path, "key1")
    assert sorted(again.done) == [(1, 0), (1, 1), (1, 2)] and not again.restarted
    assert all(isinstance(v, int) for v in again.done.values())  # offsets, not results, in memory
    for im, (e, s) in written.items():
        got_e, got_s = again.get(1, im)
        assert [x.as_dict() for x in got_e] == [x.as_dict() for x in e]
        assert [x.as_dict() for x in got_s] == [x.as_dict() for x in s]
    again.record(1, 3, [est(3, 0)], [])  # appended after the torn tail was dropped
    assert sorted(ProgressLog(path, "key1").done) == [(1, 0), (1, 1), (1, 2), (1, 3)]
    other = ProgressLog(path, "key2")
    assert other.restarted and not other.done
