"""The examples run as the README shows them (a few hundred steps here, one thread)."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

pytest.importorskip("gymnasium")

ROOT = Path(__file__).resolve().parents[1]


def _run(tmp: Path, *args: str) -> subprocess.CompletedProcess:
    # (TMPDIR: Stable-Baselines3 makes a log folder in the temporary directory on every learn())
    env = {**os.environ, "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1", "TMPDIR": str(tmp)}
    return subprocess.run([sys.executable, *args], cwd=ROOT, env=env, capture_output=True, text=True, timeout=300)


def test_the_sb3_example_trains_under_the_supervisor_without_a_crash(tmp_path):
    pytest.importorskip("stable_baselines3")
    out = _run(tmp_path, "examples/sb3_td3.py", "--steps", "150")
    assert "crashes 0" in out.stdout, out.stdout + out.stderr
    # so short a run may or may not lap without the supervisor; either way it says so and ends cleanly
    assert (out.returncode == 0 and "a lap without the supervisor" in out.stdout) or "no lap:" in out.stderr, \
        out.stdout + out.stderr


def test_the_cleanrl_style_example_runs(tmp_path):
    out = _run(tmp_path, "examples/cleanrl_td3.py", "--steps", "200", "--learning-starts", "100")
    assert out.returncode == 0, out.stderr
    assert "0 crashes" in out.stdout
