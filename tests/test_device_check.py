"""The device check's own logic (scripts/device_check.py), rehearsed on the CPU backend: the GPU
machine has no PyAV, so its block-matching check saves the rendered frames and the codec half runs
where PyAV is. A broken split would only show once device time is spent."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]
SCRIPT = ROOT / "scripts" / "device_check.py"


def _run(*args: str, hide_av: bool = False) -> subprocess.CompletedProcess:
    path = [str(ROOT)] + ([str(ROOT / "scripts" / "no_pyav")] if hide_av else [])
    env = {**os.environ, "PYTHONPATH": os.pathsep.join(path[::-1]), "OMP_NUM_THREADS": "1"}
    return subprocess.run(
        [sys.executable, str(SCRIPT), "--backend", "cpu", *args],
        capture_output=True,
        text=True,
        env=env,
        timeout=600,
    )


@pytest.mark.slow
def test_blockmatch_without_pyav_saves_frames_that_codec_compare_checks(tmp_path):
    frames = tmp_path / "blockmatch_frames.npz"
    got = _run("blockmatch", "--num-envs", "1", "--steps", "16", "--save", str(frames), hide_av=True)
    assert got.returncode == 0, got.stdout + got.stderr[-2000:]
    # PyAV hidden: the codec half is deferred, and says so, instead of being skipped silently.
    assert "run `codec-compare`" in got.stdout
    data = np.load(frames)
    assert data["frames"].shape[0] == 17 and data["blockmatch_px"].shape[0] == 16
    got = _run("codec-compare", str(frames))
    assert got.returncode == 0, got.stdout + got.stderr[-2000:]
    assert "cosine" in got.stdout

    # The comparison fails loudly on block matching that disagrees with the codec.
    np.savez_compressed(frames, frames=data["frames"], blockmatch_px=-data["blockmatch_px"])
    got = _run("codec-compare", str(frames))
    assert got.returncode == 1 and "FAIL: block matching vs codec" in got.stdout
