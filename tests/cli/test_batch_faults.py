"""Batch jobs under contention and faults: a lock per output, full disks, crowded images, and the
one-line errors of the paths that used to end in a traceback or a silent wrong result."""

from __future__ import annotations

import errno
import json
import os
import shutil
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import numpy as np
import pytest

from cslpose_cli import bop
from cslpose_cli.demo import SHIPPED_RUN
from cslpose_cli.detections import gt_detections
from cslpose_cli.errors import BusyError, FormatError, WriteError
from cslpose_cli.fileio import append_record, atomic_path, output_lock
from conftest import REPO

ENV = dict(os.environ, COLUMNS="200", NO_COLOR="1")
CSLPOSE = [sys.executable, "-m", "cslpose_cli"]


def _infer(ds, dets, out, *extra):
    return [*CSLPOSE, "infer", "--dataset", str(ds), "--split", "train_synth", "--detections", str(dets),
            "--model", str(SHIPPED_RUN), "--out", str(out), "--threads", "1", "--hypotheses", "1", *map(str, extra)]


def _rows(csv: Path) -> list[str]:
    """The results without the time column."""
    return [line.rsplit(",", 1)[0] for line in csv.read_text().splitlines()]


def _wait_for(pattern_dir: Path, pattern: str, proc: subprocess.Popen, timeout: float = 120) -> Path:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline and proc.poll() is None:
        found = list(pattern_dir.glob(pattern))
        if found:
            return found[0]
        time.sleep(0.01)
    pytest.fail(f"no {pattern} in {pattern_dir} while the first process ran (exit {proc.poll()})")


def _one_line_error(proc, *parts: str) -> None:
    assert proc.returncode == 1, (proc.stdout, proc.stderr)
    err = proc.stderr.strip()
    assert "Traceback" not in err and len(err.splitlines()) == 1, err
    for p in parts:
        assert p in err, err


# ------------------------------------------------------------------------------------------------
# One process per output


def test_a_second_infer_on_the_same_output_stops_at_once_and_the_first_is_unharmed(rendered8, tmp_path):
    dets = tmp_path / "dets.json"
    bop.write_detections(dets, [d for k in range(4) for d in gt_detections(rendered8, "train_synth", jitter=0.02,
                                                                               seed=k)])
    out = tmp_path / "out"
    first = subprocess.Popen(_infer(rendered8, dets, out), stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                             env=ENV)
    _wait_for(out, "*.progress.jsonl", first)
    second = subprocess.run(_infer(rendered8, dets, out), capture_output=True, text=True, env=ENV)
    _one_line_error(second, f"another cslpose process (PID {first.pid})", str(out), "rerun the same command")
    assert first.poll() is None, "the first run ended before the second was refused: give it more work"
    stdout, stderr = first.communicate(timeout=600)
    assert first.returncode == 0, stderr
    assert "resuming" not in stdout and "other inputs" not in stderr
    assert not list(out.glob("*.progress.jsonl")) and not list(out.glob(".*.lock"))
    (csv,) = out.glob("*.csv")
    reference = _rows(csv)
    rerun = subprocess.run(_infer(rendered8, dets, out), capture_output=True, text=True, env=ENV)
    assert rerun.returncode == 0, rerun.stderr
    assert _rows(csv) == reference and len(reference) > 8


def test_render_gt_locks_its_split_per_shard(tmp_path):
    models = tmp_path / "ds" / "models"
    subprocess.run([*CSLPOSE, "models", "builtin", tmp_path / "ds"], check=True, capture_output=True, env=ENV)
    base = [*CSLPOSE, "render-gt", str(models), "--out", str(tmp_path / "ds"), "--size", "96x72", "--distance",
            "250-350", "-j", "1", "-n", "40", "--images-per-scene", "10"]
    first = subprocess.Popen([*base, "--shard", "1/2"], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                             env=ENV)
    _wait_for(tmp_path / "ds", ".train_synth.render-gt.shard1of2.lock", first)
    again = subprocess.run([*base, "--shard", "1/2"], capture_output=True, text=True, env=ENV)
    _one_line_error(again, f"(PID {first.pid})", "split train_synth")
    other = subprocess.run([*base, "--shard", "2/2"], capture_output=True, text=True, env=ENV)  # another shard runs
    assert other.returncode == 0, other.stderr
    assert first.wait(timeout=600) == 0, first.stderr.read()
    assert len(list((tmp_path / "ds" / "train_synth").glob("*/rgb/*"))) == 40
    assert not list((tmp_path / "ds").glob(".*.lock"))


def test_a_lock_left_by_a_killed_process_is_taken_over(tmp_path):
    lock = tmp_path / ".x.lock"
    dead = subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"], capture_output=True, text=True)
    lock.write_text(f"{dead.stdout.strip()}@{os.uname().nodename}\n")
    with output_lock(lock, "x"):
        assert lock.read_text().split("@")[0] == str(os.getpid())
    assert not lock.exists()


def test_a_live_holder_is_named_by_pid(tmp_path):
    lock = tmp_path / ".x.lock"
    code = textwrap.dedent(f"""
        import sys, time
        from cslpose_cli.fileio import output_lock
        with output_lock({str(lock)!r}, "x"):
            print("held", flush=True)
            sys.stdin.read()
    """)
    holder = subprocess.Popen([sys.executable, "-c", code], stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
    try:
        assert holder.stdout.readline().strip() == "held"
        with pytest.raises(BusyError, match=f"PID {holder.pid}"):
            with output_lock(lock, "these results"):
                pass
    finally:
        holder.communicate("", timeout=60)
    with output_lock(lock, "x"):  # released when the holder ended
        pass


def test_without_flock_the_recorded_pid_decides(tmp_path, monkeypatch):
    """Some network filesystems have no flock: a lock file naming a live process is then busy, one
    naming a dead process is stale."""
    import fcntl

    def no_flock(fd, op):
        raise OSError(errno.ENOLCK, "No locks available")

    monkeypatch.setattr(fcntl, "flock", no_flock)
    lock = tmp_path / ".x.lock"
    sleeper = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(60)"])
    try:
        lock.write_text(f"{sleeper.pid}@{os.uname().nodename}\n")
        with pytest.raises(BusyError, match=f"PID {sleeper.pid}"):
            with output_lock(lock, "x"):
                pass
    finally:
        sleeper.kill()
        sleeper.wait()
    with output_lock(lock, "x"):
        assert lock.read_text().startswith(f"{os.getpid()}@")


# ------------------------------------------------------------------------------------------------
# Full disks


def test_a_failed_append_leaves_no_torn_record(tmp_path, monkeypatch):
    path = tmp_path / "log.jsonl"
    path.write_bytes(b'{"a": 1}\n')

    def full(fd):
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(os, "fsync", full)
    with pytest.raises(WriteError, match=f"no space left on device while writing {path}; free space and rerun"):
        append_record(path, b'{"b": 2}\n')
    assert path.read_bytes() == b'{"a": 1}\n'


def test_a_failed_atomic_write_keeps_the_old_file(tmp_path):
    path = tmp_path / "scores.json"
    path.write_text("old")
    with pytest.raises(WriteError, match="no space left on device while writing"):
        with atomic_path(path) as tmp:
            tmp.write_text("half")
            raise OSError(errno.ENOSPC, "No space left on device")
    assert path.read_text() == "old" and sorted(p.name for p in tmp_path.iterdir()) == ["scores.json"]


def _small_filesystem(tmp_path: Path, script: str) -> subprocess.CompletedProcess:
    """Run a bash ``script`` with $MNT a fresh 2 MB tmpfs (in a private mount namespace); skipped
    where this machine cannot make one."""
    probe = subprocess.run(["unshare", "-rm", "sh", "-c", f"mount -t tmpfs -o size=64k tmpfs {tmp_path}"],
                           capture_output=True, text=True) if shutil.which("unshare") else None
    if probe is None or probe.returncode != 0:
        pytest.skip("cannot mount a small filesystem here (needs unshare and user namespaces): "
                    + (probe.stderr.strip() if probe else "no unshare"))
    mnt = tmp_path / "mnt"
    mnt.mkdir()
    full = f"set -u\nmount -t tmpfs -o size=2m tmpfs {mnt}\nMNT={mnt}\nPY={sys.executable}\n" + textwrap.dedent(script)
    return subprocess.run(["unshare", "-rm", "bash", "-c", full], capture_output=True, text=True, env=ENV,
                          cwd=tmp_path, timeout=900)


def _outcome(folder: Path, name: str) -> subprocess.CompletedProcess:
    """A command's exit code and output, as the script of :func:`_small_filesystem` saved them."""
    return subprocess.CompletedProcess([], int((folder / f"{name}.rc").read_text()),
                                       (folder / f"{name}.out").read_text(), (folder / f"{name}.err").read_text())


def test_infer_on_a_full_disk_stops_in_one_line_and_resumes(rendered8, tmp_path):
    dets = tmp_path / "dets.json"
    bop.write_detections(dets, [d for k in range(3) for d in gt_detections(rendered8, "train_synth", jitter=0.02,
                                                                               seed=k)])
    reference = tmp_path / "ref"
    subprocess.run(_infer(rendered8, dets, reference), check=True, capture_output=True, env=ENV)
    cmd = " ".join(f"'{a}'" for a in _infer(rendered8, dets, "$MNT/out")).replace("'$MNT/out'", "\"$MNT/out\"")
    proc = _small_filesystem(tmp_path, f"""
        # leave room for the progress file's header and about two images
        head -c $(( $(df --output=avail -B1 "$MNT" | tail -1) - 150000 )) /dev/zero > "$MNT/filler"
        {cmd} > first.out 2> first.err; echo $? > first.rc
        cp "$MNT"/out/*.progress.jsonl progress.jsonl
        rm "$MNT/filler"
        {cmd} > second.out 2> second.err; echo $? > second.rc
        cp -r "$MNT/out" after
    """)
    assert proc.returncode == 0, proc.stderr
    first = _outcome(tmp_path, "first")
    _one_line_error(first, "no space left on device while writing", "free space and rerun the same command")
    lines = (tmp_path / "progress.jsonl").read_bytes().splitlines(keepends=True)
    assert all(line.endswith(b"\n") and json.loads(line) for line in lines)  # none torn
    assert 2 <= len(lines) < 9  # the header and some images, not all 8
    assert int((tmp_path / "second.rc").read_text()) == 0, (tmp_path / "second.err").read_text()
    assert f"resuming: {len(lines) - 1} of 8 images" in (tmp_path / "second.out").read_text()
    (csv,) = (tmp_path / "after").glob("*.csv")
    assert _rows(csv) == _rows(next(reference.glob("*.csv")))


def test_encode_on_a_full_disk_stops_in_one_line_and_resumes(rendered8, tmp_path):
    src = tmp_path / "src"
    # encode's inputs only (models_info, the scenes' JSON, obj_coords, mask_visib), whatever other
    # tests have added to the shared dataset: about 1 MB of the 2 MB filesystem.
    shutil.copytree(rendered8, src, ignore=shutil.ignore_patterns(
        "csl", "cslpose-cache", "rgb", "gray", "mask", "depth", "models_eval", "overview", ".*", "*.png"))
    want = sorted(p.relative_to(rendered8) for p in rendered8.glob("train_synth/*/csl/*.npz"))
    proc = _small_filesystem(tmp_path, f"""
        cp -r {src} "$MNT/ds" || {{ echo "the inputs do not fit: $(du -sh {src})" >&2; exit 3; }}
        head -c $(( $(df --output=avail -B1 "$MNT" | tail -1) - 150000 )) /dev/zero > "$MNT/filler"
        "$PY" -m cslpose_cli encode "$MNT/ds" --split train_synth -j 1 > first.out 2> first.err; echo $? > first.rc
        find "$MNT/ds" -name '.*tmp*' > leftovers.txt
        ls "$MNT"/ds/train_synth/*/csl/ | grep -c npz > first.count
        rm "$MNT/filler"
        "$PY" -m cslpose_cli encode "$MNT/ds" --split train_synth -j 1 > second.out 2> second.err; echo $? > second.rc
        cp -r "$MNT/ds" after
    """)
    assert proc.returncode == 0, proc.stderr
    first = _outcome(tmp_path, "first")
    _one_line_error(first, "no space left on device while writing", ".npz")
    assert (tmp_path / "leftovers.txt").read_text() == ""  # no temporary file left behind
    assert 0 < int((tmp_path / "first.count").read_text()) < len(want)
    assert int((tmp_path / "second.rc").read_text()) == 0, (tmp_path / "second.err").read_text()
    assert sorted(p.relative_to(tmp_path / "after") for p in (tmp_path / "after").glob("train_synth/*/csl/*.npz")) \
        == want
    from cslpose_cli.maps import read_encoded

    for p in (tmp_path / "after").glob("train_synth/*/csl/*.npz"):
        read_encoded(p)  # every map whole


def test_a_crop_cache_bigger_than_the_disk_stops_in_one_line_and_leaves_nothing(rendered8, tmp_path):
    # 8 variants of a 64 px crop and its maps for every instance of 8 images: one cache per part's
    # network, more in all than the 2 MB disk holds. Its files are memory-mapped, so an unreserved
    # (sparse) cache dies of SIGBUS while being cut (exit 135).
    sets = ["train.unit=steps", "train.pretrain=2", "train.finetune=2", "train.batch_size=2", "train.threads=1",
            "data.workers=0", "data.cache=true", "data.crop_variants=8", "val.every=0", "train.init=scratch"]
    cmd = " ".join(f"'{a}'" for a in [*CSLPOSE, "train", REPO / "configs" / "cpu.yaml", "--out", tmp_path / "run",
                                       "--dataset", rendered8, *(x for s in sets for x in ("--set", s))])
    proc = _small_filesystem(tmp_path, f"""
        {cmd} --set "data.cache_dir=$MNT/cache" > first.out 2> first.err; echo $? > first.rc
        find "$MNT" -mindepth 1 > leftovers.txt
    """)
    assert proc.returncode == 0, proc.stderr
    _one_line_error(_outcome(tmp_path, "first"), "no space left on device while writing", "/cache/train_synth-",
                    ".npy")
    # One network per part: the caches that fitted are whole (and reused by the rerun), the one that did
    # not is gone.
    left = [Path(p) for p in (tmp_path / "leftovers.txt").read_text().splitlines()]
    caches = [p for p in left if p.parent.name == "cache"]
    assert caches and all(".tmp-" not in p.name and p / "meta.json" in left for p in caches), left


# ------------------------------------------------------------------------------------------------
# Crowded images


def test_top_detections_keeps_the_best_per_image_and_object_with_file_indices():
    from cslpose_cli.infer.jobs import top_detections

    d = [bop.Detection(1, 0, 5, s, (0, 0, 10, 10)) for s in (0.2, 0.9, 0.5)] + \
        [bop.Detection(1, 0, 6, 0.1, (0, 0, 10, 10)), bop.Detection(1, 1, 5, 0.3, (0, 0, 10, 10))]
    assert [k for k, _ in top_detections(d, 2)] == [1, 2, 3, 4]
    assert [k for k, _ in top_detections(d, None)] == [0, 1, 2, 3, 4]


def test_an_image_with_too_many_detections_is_warned_about_and_can_be_capped(rendered8, tmp_path):
    good = gt_detections(rendered8, "train_synth")[0]
    far = bop.Detection(good.scene_id, good.im_id, good.obj_id, 0.01, (5000.0, 5000.0, 10.0, 10.0))
    dets = tmp_path / "dets.json"
    bop.write_detections(dets, [good] + [far] * 1100)
    proc = subprocess.run(_infer(rendered8, dets, tmp_path / "a"), capture_output=True, text=True, env=ENV)
    assert proc.returncode == 0, proc.stderr
    assert f"1 image(s) with more than 1000 detections (scene {good.scene_id} image {good.im_id}: 1101)" in proc.stderr
    assert "--max-detections" in proc.stderr
    poses = json.loads(next((tmp_path / "a").glob("*.poses.json")).read_text())
    assert len(poses["estimates"]) == 1 and len(poses["skipped"]) == 1100
    proc = subprocess.run(_infer(rendered8, dets, tmp_path / "b", "--max-detections", "1"), capture_output=True,
                          text=True, env=ENV)
    assert proc.returncode == 0 and "more than 1000" not in proc.stderr, proc.stderr
    poses = json.loads(next((tmp_path / "b").glob("*.poses.json")).read_text())
    assert [e["det_index"] for e in poses["estimates"]] == [0] and poses["skipped"] == []


def test_a_kill_within_a_long_image_loses_at_most_one_part(rendered8, tmp_path):
    """An image with more detections than a part (infer.progress.PART_SIZE) is recorded part by part."""
    from cslpose_cli.infer.progress import PART_SIZE

    base = [d for d in gt_detections(rendered8, "train_synth", jitter=0.02) if (d.scene_id, d.im_id) == (0, 0)]
    rng = np.random.default_rng(0)
    many = [bop.Detection(d.scene_id, d.im_id, d.obj_id, d.score,
                          tuple(float(round(v, 2)) for v in np.asarray(d.bbox) + rng.normal(0, 1.0, 4) * [1, 1, 0, 0]))
            for _ in range(PART_SIZE // len(base) + 1) for d in base]
    assert PART_SIZE < len(many) < 2 * PART_SIZE
    dets = tmp_path / "dets.json"
    bop.write_detections(dets, many)
    subprocess.run(_infer(rendered8, dets, tmp_path / "ref"), check=True, capture_output=True, env=ENV)
    out = tmp_path / "out"
    proc = subprocess.Popen(_infer(rendered8, dets, out), stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                            env=ENV)
    log = _wait_for(out, "*.progress.jsonl", proc)
    deadline = time.monotonic() + 300
    def a_whole_part_line() -> bool:  # the marker, and the end of its line (a long line lands in pieces)
        data = log.read_bytes()
        at = data.find(b'"part": true')
        return at >= 0 and b"\n" in data[at:]

    while proc.poll() is None and time.monotonic() < deadline and not a_whole_part_line():
        time.sleep(0.005)
    proc.kill()
    proc.wait()
    assert log.read_bytes().count(b'"part": true') == 1 and not list(out.glob("*.csv"))
    rerun = subprocess.run(_infer(rendered8, dets, out), capture_output=True, text=True, env=ENV)
    assert rerun.returncode == 0, rerun.stderr
    assert "resuming: 0 of 1 images done before, 1 in part" in rerun.stdout
    assert _rows(next(out.glob("*.csv"))) == _rows(next((tmp_path / "ref").glob("*.csv")))
    times = {line.rsplit(",", 1)[1] for line in next(out.glob("*.csv")).read_text().splitlines()[1:]}
    assert len(times) == 1  # one time per image, as BOP requires


# ------------------------------------------------------------------------------------------------
# One-line errors


@pytest.mark.parametrize("text, extra, message", [
    ("- a\n- b\n", ["--out", "o", "--minutes", "1", "--set", "train.lr=0.1"],
     "a config is a mapping of sections (data:, train:, ...), this file holds a list"),
    ("", ["--dataset", "d"], "the config is empty"),
    ("train:\n  lr: 0.1\n  batch_size: 4\n  lr: 0.2\n", [], "key 'lr' is given twice, at lines 2 and 4"),
])
def test_bad_configs_are_one_line_whatever_the_options(tmp_path, text, extra, message):
    cfg = tmp_path / "cfg.yaml"
    cfg.write_text(text)
    proc = subprocess.run([*CSLPOSE, "train", str(cfg), *extra], capture_output=True, text=True, env=ENV,
                          cwd=tmp_path)
    _one_line_error(proc, f"{cfg}: {message}")


def test_the_wording_of_bad_boxes_scenes_and_checkpoints(rendered8, tmp_path):
    from cslpose_cli.infer.jobs import check_detection, split_jobs
    from cslpose_cli.nn.run import read_checkpoint

    det = bop.Detection(0, 0, 1, 1.0, (10.0, 10.0, -5.0, 8.0))
    assert check_detection(det, 128, 96) == "box [10.0, 10.0, -5.0, 8.0] has a negative width"
    assert "zero area" in check_detection(bop.Detection(0, 0, 1, 1.0, (10.0, 10.0, 0.0, 8.0)), 128, 96)
    with pytest.raises(FormatError, match="no scene 99 in this split \\(detections name it, image 3\\)"):
        split_jobs(rendered8, "train_synth", [bop.Detection(99, 3, 1, 1.0, (1.0, 1.0, 5.0, 5.0))], use_depth=False)
    empty = tmp_path / "checkpoint.pt"
    empty.write_bytes(b"")
    with pytest.raises(FormatError, match="the checkpoint is empty \\(0 bytes\\)"):
        read_checkpoint(empty)
    cut = tmp_path / "cut.pt"
    cut.write_bytes((SHIPPED_RUN / "obj_000001" / "checkpoint.pt").read_bytes()[:5000])
    with pytest.raises(FormatError, match="cut off or corrupt"):
        read_checkpoint(cut)
