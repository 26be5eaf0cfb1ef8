"""Shared test helpers: running the CLI as a user does (a real process, real exit codes)."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

#: The repository's root (tests live in folders that mirror the package's).
REPO = Path(__file__).resolve().parent.parent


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


@pytest.fixture(scope="session")
def rendered8(tmp_path_factory):
    """8 images of 128 x 96 of the built-in objects, rendered and encoded by the real commands."""
    root = tmp_path_factory.mktemp("rendered") / "ds"
    run_cli("models", "builtin", root, check=True)
    run_cli("render-gt", root / "models", "--out", root, "-n", "8", "--size", "128x96", "--distance", "250-350",
            "-j", "1", check=True)
    run_cli("encode", root, "--split", "train_synth", "-j", "1", check=True)
    return root
