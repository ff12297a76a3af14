"""Synthetic collected datasets without a simulator: a textured square sliding over 64 px frames,
written by `DatasetWriter` with real motion from `attach_motion`."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from hifvla_ms.data.episode import EpisodeRecord
from hifvla_ms.data.motion import attach_motion
from hifvla_ms.data.writer import DatasetWriter

TASK = "PressButtonsInOrder-v1"
STEPS, SIZE = 12, 64


def sliding_frames(seed: int) -> np.ndarray:
    """[STEPS+1, 64, 64, 3] uint8: random texture, a square moving 2 px right per frame."""
    rng = np.random.default_rng(seed)
    base = rng.integers(0, 60, (SIZE, SIZE, 3), dtype=np.uint8)
    patch = rng.integers(100, 255, (20, 20, 3), dtype=np.uint8)
    frames = np.repeat(base[None], STEPS + 1, axis=0)
    for t in range(STEPS + 1):
        frames[t, 20:40, 4 + 2 * t : 24 + 2 * t] = patch
    return frames


def synthetic_episode(seed: int, source: str) -> EpisodeRecord:
    rng = np.random.default_rng(seed)
    ep = EpisodeRecord(
        task_id=TASK,
        seed=seed,
        instruction="press the red button, then the green button, then the blue button",
        control_mode="pd_ee_delta_pose",
        obs={
            "agent/qpos": rng.normal(size=(STEPS + 1, 9)).astype(np.float32),
            "agent/qvel": rng.normal(size=(STEPS + 1, 9)).astype(np.float32),
            "extra/tcp_pose": rng.normal(size=(STEPS + 1, 7)).astype(np.float32),
            "sensor_data/base/rgb": sliding_frames(seed),
        },
        env_states={},
        actions=rng.uniform(-1, 1, (STEPS, 7)).astype(np.float32),
        rewards=np.zeros(STEPS, np.float32),
        terminated=np.eye(STEPS, dtype=bool)[-1],
        truncated=np.zeros(STEPS, bool),
        success=np.eye(STEPS, dtype=bool)[-1],
        fail=np.zeros(STEPS, bool),
    )
    attach_motion(ep, ("base",), source)
    return ep


def write_dataset(out: Path, source: str, episodes: int = 2) -> Path:
    writer = DatasetWriter(out, TASK, {"env_id": TASK, "env_kwargs": {}})
    for i in range(episodes):
        writer.write_episode(synthetic_episode(i, source), i)
    writer.consolidate()
    return out
