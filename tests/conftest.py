"""Shared test helpers: running the CLI as a user does (a real process, real exit codes)."""

from __future__ import annotations

import os
import subprocess
import sys

import pytest


def run_cli(*args: str, cwd=None, timeout: float = 600, check: bool = False) -> subprocess.CompletedProcess:
    """Run ``cslpose ARGS`` in a subprocess; returns the completed process (text stdout/stderr)."""
    env = dict(os.environ, COLUMNS="200", NO_COLOR="1")
    proc = subprocess.run([sys.executable, "-m", "cslpose_cli", *map(str, args)], capture_output=True, text=True,
                          cwd=cwd, timeout=timeout, env=env)
    if check and proc.returncode != 0:
        raise AssertionError(f"cslpose {' '.join(map(str, args))} failed ({proc.returncode}):\n{proc.stdout}\n{proc.stderr}")
    return proc


@pytest.fixture
def cli():
    return run_cli
