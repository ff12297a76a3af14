"""CoverAndStack-v1: contract checks plus hiding the cube, colours, and the wrong-bowl failure."""

from __future__ import annotations

import pytest
import torch
from task_helpers import (
    make_env,
)

from hifvla_ms.envs.tasks.base import FailReason
from hifvla_ms.envs.tasks.common import PALETTE_NAMES, PALETTE_RGBA
from hifvla_ms.experts import make_expert

TASK = "CoverAndStack-v1"


def _run_expert_until(env, num_subgoals: int, swap_roles: bool = False, success: bool = False) -> dict:
    """Step the expert until ``num_subgoals`` latch (and, with ``success``, the episode succeeds: a
    step after the last latch) or the episode ends; returns the last info."""
    base = env.unwrapped
    expert = make_expert(TASK, num_envs=1)
    expert.reset()
    info = base.evaluate()
    for _ in range(env._max_episode_steps):
        priv = base.privileged_state()
        if swap_roles:  # the expert then puts the stack bowl over the cube first
            priv["cover_bowl_pose"], priv["stack_bowl_pose"] = (
                priv["stack_bowl_pose"],
                priv["cover_bowl_pose"],
            )
        _, _, terminated, truncated, info = env.step(expert.act(priv))
        reached = int(info["num_subgoals_done"][0]) >= num_subgoals and (
            not success or bool(info["success"][0])
        )
        if reached or terminated.any() or truncated.any():
            break
    return info


def test_instruction_and_colours_follow_episode_parameters():
    env = make_env(TASK)
    base = env.unwrapped
    seen = set()
    for seed in range(6):
        env.reset(seed=seed)
        ids = base.colour_ids[0].tolist()
        assert len(set(ids)) == 3, "cube and bowls must have distinct colours"
        cover = int(base.cover_idx[0])
        cube, cover_c, stack_c = (PALETTE_NAMES[i] for i in (ids[0], ids[1 + cover], ids[2 - cover]))
        assert (
            base.instructions[0]
            == f"cover the {cube} cube with the {cover_c} bowl, then stack the {stack_c} bowl on it"
        )
        # The materials really carry the episode's colours (what the cameras see).
        assert list(base._cube_materials[0].base_color) == pytest.approx(PALETTE_RGBA[ids[0]])
        assert list(base._bowl_materials[1][0].base_color) == pytest.approx(PALETTE_RGBA[ids[2]])
        seen.add((tuple(ids), cover))
    assert len(seen) > 1, "colours / cover bowl are not randomised across seeds"
    # Restoring a recorded state brings its colours back (they are not physical state).
    env.reset(seed=0)
    saved, saved_ids = base.get_state_dict(), base.colour_ids.clone()
    env.reset(seed=1)
    assert not torch.equal(base.colour_ids, saved_ids)
    base.set_state_dict(saved)
    assert torch.equal(base.colour_ids, saved_ids)
    assert list(base._cube_materials[0].base_color) == pytest.approx(PALETTE_RGBA[int(saved_ids[0, 0])])
    env.close()


def test_same_seed_same_episode():
    env = make_env(TASK)
    base = env.unwrapped
    env.reset(seed=5)
    first = torch.stack([a.pose.p for a in (base.cube, *base.bowls)]).clone(), base.colour_ids.clone()
    env.reset(seed=6)
    env.reset(seed=5)
    assert torch.allclose(torch.stack([a.pose.p for a in (base.cube, *base.bowls)]), first[0])
    assert torch.equal(base.colour_ids, first[1])
    env.close()


def test_covering_hides_the_cube():
    """Cube pixels in the cameras' segmentation: > 0 at the start (base), 0 once covered and stacked."""
    seed = 1
    env = make_env(TASK)
    env.reset(seed=seed)
    info = _run_expert_until(env, num_subgoals=1)
    assert bool(info["subgoals"][0, 0]), "expert did not cover the cube"
    covered_state = env.unwrapped.get_state_dict()
    info = _run_expert_until(env, num_subgoals=2, success=True)
    assert bool(info["success"][0])
    stacked_state = env.unwrapped.get_state_dict()
    env.close()

    seg_env = make_env(TASK, obs_mode="rgb+segmentation", sensor_configs=dict(width=128, height=128))
    base = seg_env.unwrapped
    obs, _ = seg_env.reset(seed=seed)
    cube_id = int(base.cube.per_scene_id[0])

    def cube_pixels(obs: dict, cam: str = "base") -> int:
        return int((obs["sensor_data"][cam]["segmentation"] == cube_id).sum())

    assert cube_pixels(obs) > 0, "the cube must be visible before it is covered"
    for state in (covered_state, stacked_state):
        base.set_state_dict(state)
        obs = base.get_obs()
        assert cube_pixels(obs, "base") == 0 and cube_pixels(obs, "hand") == 0
    seg_env.close()


def test_wrong_bowl_over_cube_fails():
    env = make_env(TASK)
    env.reset(seed=0)
    info = _run_expert_until(env, num_subgoals=1, swap_roles=True)
    assert bool(info["fail"][0]) and not bool(info["subgoals"][0, 0])
    assert int(info["fail_reason"][0]) == FailReason.WRONG_ORDER
    env.close()
