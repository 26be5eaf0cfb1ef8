"""What the benchmarks share: the `cslpose` runner (one command, or several side by side, with a
command log), the machine line of a report, and the report writer (a Markdown table and its JSON,
written atomically, the hand-written analysis after ANALYSIS_MARK kept).

A benchmark is run as ``.venv/bin/python benchmarks/NAME.py`` from the repository root, so Python
puts ``benchmarks/`` on ``sys.path`` and ``import toolbox`` finds this file.
"""

from __future__ import annotations

import json
import os
import platform
import shlex
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path

from cslpose_cli.fileio import write_text_atomic

ROOT = Path(__file__).resolve().parents[1]
RESULTS = ROOT / "docs" / "results"
#: Everything after this line of an existing report is kept when the report is rewritten.
ANALYSIS_MARK = "<!-- analysis: written by hand, kept when the report is rewritten -->"


# -- running cslpose ------------------------------------------------------------------------------

def cslpose_argv(args) -> list[str]:
    """The child process of `cslpose ARGS`: this interpreter's ``python -m cslpose_cli``."""
    return [sys.executable, "-m", "cslpose_cli", *map(str, args)]


def command_text(args) -> str:
    return "cslpose " + " ".join(shlex.quote(str(a)) for a in args)


def cslpose(*args, log: Path | None = None, capture: bool = False) -> None:
    """Run `cslpose ARGS` in a child process; stop with its exit status and command line if it fails.

    Without ``log``, the command's standard output is dropped (its errors show), or with
    ``capture`` all its output is held back and shown only if it fails. With ``log`` (a command
    log, JSON lines) it is one step of a benchmark: printed after a "$", run in ROOT with its output
    shown, and appended to the log with its wall time (see log_command).
    """
    text = command_text(args)
    if log:
        print("$", text, flush=True)
    t0 = time.time()
    proc = subprocess.run(cslpose_argv(args), cwd=ROOT if log else None, text=True,
                          stdout=None if log else subprocess.PIPE if capture else subprocess.DEVNULL,
                          stderr=subprocess.STDOUT if capture and not log else None)
    if proc.returncode != 0:
        held = proc.stdout[-3000:] if proc.stdout else ""
        raise SystemExit(f"{held}failed ({proc.returncode}): {text}")
    if log:
        log_command(log, text, time.time() - t0)


def log_command(log: Path, text: str, seconds: float, **extra) -> None:
    """Append one command (paths under ROOT made relative) with its wall time to a command log."""
    with open(log, "a", encoding="utf-8") as f:
        f.write(json.dumps({"cmd": text.replace(str(ROOT) + "/", ""), "seconds": round(seconds, 1), **extra}) + "\n")


@dataclass
class _Running:
    """A command of cslpose_parallel while it runs."""

    proc: subprocess.Popen
    text: str
    start: float
    at_once: int = 0


def cslpose_parallel(commands: list[list], log: Path, parallel: int) -> None:
    """Run cslpose commands ``parallel`` at a time; stop at the first failure. Each is logged with its
    wall time and ``at_once``: the most commands that ran at the same time while it ran (itself included)."""
    pending = list(commands)
    running: list[_Running] = []
    while pending or running:
        while pending and len(running) < parallel:
            text = command_text(pending[0])
            print("$", text, flush=True)
            proc = subprocess.Popen(cslpose_argv(pending.pop(0)), cwd=ROOT, stdout=subprocess.DEVNULL)
            running.append(_Running(proc, text, time.time()))
        for r in running:
            r.at_once = max(r.at_once, len(running))
        time.sleep(2)
        for r in [r for r in running if r.proc.poll() is not None]:
            running.remove(r)
            if r.proc.returncode != 0:
                for other in running:
                    other.proc.terminate()
                raise SystemExit(f"failed ({r.proc.returncode}): {r.text}")
            log_command(log, r.text, time.time() - r.start, at_once=r.at_once)


# -- the machine line -----------------------------------------------------------------------------

def cpu_model() -> str:
    """The CPU's model name (/proc/cpuinfo), else what platform says, else "cpu"."""
    try:
        with open("/proc/cpuinfo", encoding="utf-8") as f:
            for line in f:
                if line.startswith("model name") and ":" in line:
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "cpu"


def machine() -> str:
    """The machine line of every report, e.g. "x86_64, 2 cores, AMD EPYC, Python 3.11.7"."""
    return f"{platform.machine()}, {os.cpu_count()} cores, {cpu_model()}, Python {platform.python_version()}"


# -- reports --------------------------------------------------------------------------------------

def table_row(cells) -> str:
    """One row of a Markdown table."""
    return "| " + " | ".join(str(c) for c in cells) + " |"


def kept_analysis(md: Path) -> str:
    """What follows ANALYSIS_MARK in an existing report ("" without the file or the mark)."""
    old = md.read_text(encoding="utf-8") if md.is_file() else ""
    return old.split(ANALYSIS_MARK, 1)[1].lstrip("\n") if ANALYSIS_MARK in old else ""


def save_report(md: Path, lines: list[str], rows) -> None:
    """Write a report, each file atomically: ``rows`` as JSON beside it (``md`` with suffix .json),
    then ``md``: ``lines``, ANALYSIS_MARK and the hand-written text that followed the mark before."""
    md = Path(md)
    write_text_atomic(md.with_suffix(".json"), json.dumps(rows, indent=1) + "\n")
    write_text_atomic(md, "\n".join([*lines, ANALYSIS_MARK, kept_analysis(md)]))


def with_earlier_rows(report_json: Path, rows: list[dict], key: tuple[str, ...]) -> list[dict]:
    """``rows`` plus the rows of the report already written (cells measured on an earlier machine,
    whose work folder is gone) whose ``key`` fields this run did not measure again, so that a grid
    can be filled over several sessions and a ``--report-only`` without the work folder loses
    nothing. (Rows of other settings written to the same report stay too: give other settings
    another report.)"""
    def k(r):
        return tuple(float(r[f]) if isinstance(r.get(f), (int, float)) else r.get(f) for f in key)

    new = {k(r) for r in rows}
    old = json.loads(report_json.read_text(encoding="utf-8")) if report_json.is_file() else []
    return [r for r in old if k(r) not in new] + rows


def report_commands(report: Path, log: Path) -> list[str]:
    """The command lines of the previous report (runs made before this work folder) and then the
    logged ones that it does not list yet."""
    old = report.read_text(encoding="utf-8").split("```") if report.is_file() else []
    listed = [x for x in old[1].splitlines() if x.strip()] if len(old) > 2 else []
    seen = {x.split("   # ")[0] for x in listed}
    return listed + [x for x in _command_lines(log) if x.split("   # ")[0] not in seen]


def _command_lines(log: Path) -> list[str]:
    """Each logged command once (its latest wall time), in the order first run."""
    runs: dict[str, float] = {}
    if log.is_file():
        for line in log.read_text(encoding="utf-8").splitlines():
            entry = json.loads(line)
            runs[entry["cmd"]] = entry["seconds"]
    return [f"{cmd.replace(str(ROOT) + '/', '')}   # {sec / 60:.1f} min" for cmd, sec in runs.items()]
