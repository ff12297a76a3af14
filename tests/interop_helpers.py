"""Run outside tools on our files the way a user does: in a fresh interpreter."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path


def maniskill_replay(h5_path: Path, *args: str) -> str:
    """Run ManiSkill's replay CLI on `h5_path` in a fresh interpreter; return its stdout."""
    # The child imports nothing of ours up front; this checkout is on the path only so that the
    # `module:TaskId` in the JSON can be imported by name, as an installed package would be.
    env = dict(os.environ, PYTHONPATH=str(Path(__file__).resolve().parents[1]))
    cmd = [sys.executable, "-m", "mani_skill.trajectory.replay_trajectory", "--traj-path", str(h5_path)]
    proc = subprocess.run(
        [*cmd, *args, "-b", "physx_cpu"], capture_output=True, text=True, env=env, timeout=300, check=False
    )
    assert proc.returncode == 0, f"{h5_path.name}: {proc.stderr[-2000:]}"
    return proc.stdout
