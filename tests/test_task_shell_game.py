"""ShellGame-v1: the shuffle the cameras see, the cube travelling with its cup, and the wrong-cup failure.

The contract checks (reset/step, renders, suite entry, state round trip, replay, expert) run for
this task in test_tasks_common.py, which reads the registry.
"""

from __future__ import annotations

import torch
from task_helpers import make_env

from hifvla_ms.envs.tasks.base import FailReason
from hifvla_ms.experts import make_expert

TASK = "ShellGame-v1"


def _cup_xy(base) -> torch.Tensor:
    return torch.stack([cup.pose.p[0, :2] for cup in base.cups])  # [3, 2]


def _slots_after_swaps(swaps: list[int]) -> list[int]:
    """Slot of each cup after the swaps (swap s exchanges whatever stands in slots s and s + 1)."""
    slot_of_cup = [0, 1, 2]
    for s in swaps:
        a, b = slot_of_cup.index(s), slot_of_cup.index(s + 1)
        slot_of_cup[a], slot_of_cup[b] = s + 1, s
    return slot_of_cup


def test_shuffle_is_seen_moves_the_cube_with_its_cup_and_ignores_the_robot():
    env = make_env(TASK, obs_mode="rgb+segmentation", sensor_configs=dict(width=96, height=96))
    base = env.unwrapped
    obs, _ = env.reset(seed=3)
    cube_id = int(base.cube.per_scene_id[0])
    assert int((obs["sensor_data"]["base"]["segmentation"] == cube_id).sum()) > 0, "the reveal shows the cube"
    generator = torch.Generator().manual_seed(0)
    moved, info = 0, {}
    previous = _cup_xy(base)
    for t in range(1, base.script_steps + 1):
        # Random actions during the shuffle: the scripted poses win, and nothing latches even while
        # the task itself holds the cube's cup up in the reveal.
        obs, _, _, _, info = env.step(torch.rand((1, 7), generator=generator) * 2 - 1)
        assert (
            not info["subgoals"].any()
            and not info["fail"].any()
            and bool(info["shuffling"][0]) == (t < base.script_steps)
        )
        if t == base.REVEAL_STEPS + base.LOWER_STEPS:
            hidden = int((obs["sensor_data"]["base"]["segmentation"] == cube_id).sum())
            assert hidden == 0, "once lowered, the cup hides the cube"
        now = _cup_xy(base)
        moved += int((now - previous).norm(dim=1).max() > 0.005)
        previous = now
        cup = int(base.cube_cup[0])
        assert torch.linalg.norm(base.cube.pose.p[0, :2] - now[cup]) < 1e-3, "the cube travels with its cup"
    assert moved >= base.NUM_SWAPS * (base.SWAP_STEPS - 2), "the swaps move cups on most scripted steps"
    slots = _slots_after_swaps(base.swaps[0].tolist())
    assert torch.allclose(_cup_xy(base), base.slot_xy[0, slots], atol=1e-3)
    env.close()


def test_static_cue_never_swaps():
    env = make_env(TASK, cue="static")
    base = env.unwrapped
    env.reset(seed=3)
    assert base.script_steps == base.REVEAL_STEPS + base.LOWER_STEPS
    for _ in range(base.script_steps + 3):
        env.step(torch.zeros(1, 7))
    assert torch.allclose(_cup_xy(base), base.slot_xy[0], atol=2e-3)
    env.close()


def test_same_seed_same_episode_and_seeds_vary():
    env = make_env(TASK)
    base = env.unwrapped
    episodes = set()
    for seed in (0, 1, 2, 3, 4, 5, 0):
        env.reset(seed=seed)
        episodes.add(
            (seed, int(base.cube_cup[0]), tuple(base.swaps[0].tolist()), float(base.slot_xy[0, 0, 0]))
        )
    assert len(episodes) == 6, "seed 0 twice must give the same episode"
    assert len({e[1:3] for e in episodes}) > 2, "cube cup and swaps are not randomised"
    env.close()


def test_lifting_another_cup_fails_with_wrong_object():
    env = make_env(TASK)
    base = env.unwrapped
    env.reset(seed=0)
    expert = make_expert(TASK, num_envs=1)
    expert.reset()
    wrong = (int(base.cube_cup[0]) + 1) % 3
    info = {}
    for _ in range(env._max_episode_steps):
        priv = base.privileged_state()
        priv["target_cup_pose"] = priv["cup_poses"][:, 7 * wrong : 7 * wrong + 7]  # as if it misremembered
        _, _, terminated, truncated, info = env.step(expert.act(priv))
        if terminated.any() or truncated.any():
            break
    assert bool(info["fail"][0]) and int(info["fail_reason"][0]) == int(FailReason.WRONG_OBJECT)
    assert not info["subgoals"].any()
    env.close()
