"""Rendered ManiSkill rollouts for the motion benchmarks: real frames, and the cost of one env step.

Codec vectors behave differently on rendered scenes than on noise (REFERENCE.md section 8), so
the throughput and agreement figures are measured on frames like the ones users will feed in.
Needs a working SAPIEN render device (lavapipe on CPU machines).
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np


@dataclass
class Rollout:
    """Frames ``[T+1, S, S, 3]`` uint8 (reset frame first) and each step's wall time in seconds."""

    env_id: str
    frames: np.ndarray
    step_seconds: np.ndarray


def render_rollout(env_id: str, size: int, steps: int, seed: int = 0, smooth: float = 0.85) -> Rollout:
    """Run one ``physx_cpu`` env with one ``size`` px RGB camera under smoothed random actions.

    Actions follow ``a_t = smooth * a_{t-1} + (1 - smooth) * 3 * u_t`` with ``u_t`` uniform in the
    action box (then clipped), so the arm sweeps instead of jittering and blocks really move.
    """
    import gymnasium as gym
    import mani_skill.envs  # noqa: F401  (registers the built-in tasks)

    env = gym.make(
        env_id,
        obs_mode="rgb",
        sim_backend="physx_cpu",
        sensor_configs=dict(width=size, height=size),
        render_mode=None,
    )
    try:
        obs, _ = env.reset(seed=seed)
        rng = np.random.default_rng(seed)
        low, high = env.action_space.low, env.action_space.high
        action = np.zeros_like(low)
        frames, times = [_first_camera_rgb(obs)], []
        for _ in range(steps):
            action = np.clip(smooth * action + (1 - smooth) * 3 * rng.uniform(low, high), low, high)
            start = time.perf_counter()
            obs, *_ = env.step(action)
            times.append(time.perf_counter() - start)
            frames.append(_first_camera_rgb(obs))
    finally:
        env.close()
    return Rollout(env_id, np.stack(frames), np.asarray(times))


def _first_camera_rgb(obs: dict) -> np.ndarray:
    sensors = obs["sensor_data"]
    rgb = sensors[next(iter(sensors))]["rgb"]
    rgb = rgb.cpu().numpy() if hasattr(rgb, "cpu") else np.asarray(rgb)
    return rgb[0] if rgb.ndim == 4 else rgb
