"""Shared checks for the custom task tests (one env on physx_cpu; small renders)."""

from __future__ import annotations

from pathlib import Path

import gymnasium as gym
import numpy as np
import torch

import hifvla_ms.envs.tasks  # noqa: F401  (registers the task ids)
from hifvla_ms.experts import make_expert
from hifvla_ms.experts.base import rollout_expert
from hifvla_ms.specs import SUITE_ENTRY_KEYS, load_spec

SUITE_PATH = Path(__file__).resolve().parents[1] / "tasks" / "hifvla_suite.toml"
MIN_PIXEL_STD = 10.0  # a blank or single-colour frame has std ~0


def make_env(task_id: str, obs_mode: str = "state", **kwargs) -> gym.Env:
    """One physx_cpu env of ``task_id`` (close it when done)."""
    return gym.make(task_id, obs_mode=obs_mode, sim_backend="physx_cpu", num_envs=1, **kwargs)


def check_reset_and_step(task_id: str, steps: int = 5) -> None:
    """Reset and step with zero actions: info has the contract keys and shapes, nothing latches."""
    env = make_env(task_id)
    base = env.unwrapped
    k = len(base.SUBGOAL_NAMES)
    _, info = env.reset(seed=0)
    for _ in range(steps):
        _, reward, terminated, truncated, info = env.step(torch.zeros(1, 7))
    assert info["subgoals"].shape == (1, k) and info["subgoals"].dtype == torch.bool
    assert not info["success"].any() and not info["fail"].any()
    assert int(info["num_subgoals_done"][0]) == 0 and int(info["fail_reason"][0]) == 0
    assert reward.shape == (1,) and torch.isfinite(reward).all()
    assert not terminated.any() and not truncated.any()
    instructions = base.instructions
    assert len(instructions) == 1 and len(instructions[0]) > 10
    priv = base.privileged_state()
    assert priv["tcp_pose"].shape == (1, 7) and priv["gripper_width"].shape == (1, 1)
    assert all(v.ndim == 2 and v.shape[0] == 1 and v.dtype == torch.float32 for v in priv.values())
    env.close()


def check_renders_both_cameras(task_id: str, size_px: int = 64) -> dict[str, np.ndarray]:
    """Both cameras give non-blank frames of the requested size; returns them."""
    env = make_env(task_id, obs_mode="rgb", sensor_configs=dict(width=size_px, height=size_px))
    obs, _ = env.reset(seed=0)
    frames = {}
    for cam in ("base", "hand"):
        rgb = obs["sensor_data"][cam]["rgb"][0].cpu().numpy()
        assert rgb.shape == (size_px, size_px, 3), (cam, rgb.shape)
        assert rgb.astype(np.float32).std() > MIN_PIXEL_STD, f"{cam} frame looks blank"
        frames[cam] = rgb
    env.close()
    return frames


def run_expert(task_id: str, seed: int, record_states: bool = False, **env_kwargs) -> dict:
    env = make_env(task_id, **env_kwargs)
    result = rollout_expert(env, make_expert(task_id, num_envs=1), seed=seed, record_states=record_states)
    env.close()
    return result


def check_expert_solves(task_id: str, seeds: tuple[int, ...] = (0, 1, 2)) -> None:
    for seed in seeds:
        result = run_expert(task_id, seed)
        assert result["success"], f"expert failed {task_id} seed {seed}: {result}"
        steps = result["subgoal_steps"]
        assert all(s > 0 for s in steps) and steps == sorted(steps), steps


def check_state_dict_round_trip(task_id: str, seed: int = 0, min_subgoals: int = 1) -> None:
    """Run the expert until ``min_subgoals`` latch, save the state, reset, restore: flags come back."""
    env = make_env(task_id)
    base = env.unwrapped
    expert = make_expert(task_id, num_envs=1)
    env.reset(seed=seed)
    expert.reset()
    for _ in range(env._max_episode_steps):
        env.step(expert.act(base.privileged_state()))
        if int(base.subgoals.sum()) >= min_subgoals:
            break
    assert int(base.subgoals.sum()) >= min_subgoals, "expert never reached the first subgoal"
    saved = base.get_state_dict()
    saved_subgoals, saved_steps = base.subgoals.clone(), base.subgoal_steps.clone()
    assert "task" in saved and torch.equal(saved["task"]["subgoals"], saved_subgoals)
    env.reset(seed=seed + 1)
    assert not base.subgoals.any()
    base.set_state_dict(saved)
    info = base.evaluate()
    assert torch.equal(info["subgoals"], saved_subgoals)
    assert torch.equal(base.subgoal_steps, saved_steps)
    env.close()


def check_replay_reproduces_success(task_id: str, seed: int = 0) -> None:
    """States recorded each step, set in a fresh env and evaluated, give the recorded outcome."""
    result = run_expert(task_id, seed, record_states=True)
    assert result["success"]
    env = make_env(task_id)
    base = env.unwrapped
    env.reset(seed=seed + 7)  # a different episode: everything must come from the states
    done_per_step = []
    for state in result["states"]:
        base.set_state_dict(state)
        done_per_step.append(int(base.evaluate()["num_subgoals_done"][0]))
    final = base.evaluate()
    assert bool(final["success"][0]) and not bool(final["fail"][0])
    assert done_per_step[0] == 0 and done_per_step == sorted(done_per_step)
    env.close()


def check_suite_entry(task_id: str) -> None:
    """The suite entry holds only seeds, variants and env kwargs; 50 distinct seeds; its env kwargs
    and every variant make the env (templates, horizon and subgoals are the class's)."""
    entry = load_spec("tasks", str(SUITE_PATH))["tasks"][task_id]
    assert set(entry) <= SUITE_ENTRY_KEYS, sorted(entry)
    seeds = entry["eval_seeds"]
    assert len(seeds) == 50 and len(set(seeds)) == 50 and all(isinstance(s, int) for s in seeds)
    kwargs = dict(entry.get("env_kwargs", {}))
    for extra in [{}, *entry.get("variants", {}).values()]:
        env = make_env(task_id, **{**kwargs, **extra})
        base = env.unwrapped
        assert base.INSTRUCTION_TEMPLATE and len(base.SUBGOAL_NAMES) > 0
        env.close()
