"""StowCubeInDrawer-v1: contract checks plus the subgoal chain and the off-table failure."""

from __future__ import annotations

import torch
from mani_skill.utils.structs import Pose
from task_helpers import (
    make_env,
    run_expert,
)

from hifvla_ms.envs.tasks.base import FailReason

TASK = "StowCubeInDrawer-v1"


def _place_cube_in_drawer(base) -> None:
    """Teleport the cube onto the tray floor, wherever the drawer is."""
    local = Pose.create_from_pq(
        p=torch.tensor([[base.tray_front_x + 0.06, 0.0, base.TRAY_FLOOR_TOP_Z_M + 0.021]])
    )
    base.cube.set_pose(base.drawer_link.pose * local)


def _set_drawer_with_cube(env, opening_m: float, settle_steps: int = 5) -> dict:
    """Teleport the drawer to ``opening_m`` with the cube in its tray, then let things settle."""
    base = env.unwrapped
    base.cabinet.set_qpos(torch.tensor([[opening_m]]))
    _place_cube_in_drawer(base)
    for _ in range(settle_steps):
        _, _, _, _, info = env.step(torch.zeros(1, 7))
    return info


def test_chain_blocks_out_of_order_subgoals():
    """A cube already inside the shut drawer satisfies the last condition, but nothing latches
    before the drawer has been opened; opening and closing it then latches the chain in order."""
    env = make_env(TASK)
    base = env.unwrapped
    env.reset(seed=0)
    info = _set_drawer_with_cube(env, 0.0)
    assert bool(info["cube_inside"][0]) and float(info["drawer_opening"][0]) < base.CLOSED_THRESHOLD_M
    assert not info["subgoals"].any()
    info = _set_drawer_with_cube(env, 0.13)
    assert info["subgoals"][0].tolist() == [True, True, False]
    info = _set_drawer_with_cube(env, 0.0, settle_steps=1)
    assert info["subgoals"][0].all() and not bool(info["success"][0])  # success comes a step later
    _, _, _, _, info = env.step(torch.zeros(1, 7))
    assert bool(info["success"][0])
    steps = base.subgoal_steps[0].tolist()
    assert 0 < steps[0] <= steps[1] < steps[2]
    env.close()


def test_expert_latches_subgoals_in_order():
    result = run_expert(TASK, seed=5)
    assert result["success"]
    opened, inside, closed = result["subgoal_steps"]
    assert 0 < opened < inside < closed == result["length"] - 1  # success one step after the last latch


def test_cube_off_table_fails():
    env = make_env(TASK)
    base = env.unwrapped
    env.reset(seed=0)
    base.cube.set_pose(Pose.create_from_pq(p=torch.tensor([[0.0, -2.0, -0.5]])))
    _, _, terminated, _, info = env.step(torch.zeros(1, 7))
    assert bool(info["fail"][0]) and bool(terminated[0])
    assert int(info["fail_reason"][0]) == FailReason.OBJECT_OFF_TABLE
    env.close()
