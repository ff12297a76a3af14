"""PlaceBlocksOnPlates-v1: contract checks plus per-block subgoals and colour matching."""

from __future__ import annotations

import pytest
import torch
from mani_skill.utils.structs import Pose
from task_helpers import (
    make_env,
    run_expert,
)

TASK = "PlaceBlocksOnPlates-v1"


def _put_block(base, block: int, plate: int | None) -> None:
    """Teleport ``block`` onto ``plate``'s top face (or to a free spot off the plates when None)."""
    if plate is None:
        p = torch.tensor([[-0.2, 0.3, base.BLOCK_HALF_SIZE_M]])
    else:
        p = base.plates[plate].pose.p.clone()
        p[:, 2] = base.plate_top_z + base.BLOCK_HALF_SIZE_M
    base.blocks[block].set_pose(Pose.create_from_pq(p=p))
    base.blocks[block].set_linear_velocity(torch.zeros(1, 3))
    base.blocks[block].set_angular_velocity(torch.zeros(1, 3))


def _settle(env, steps: int = 8) -> dict:
    info = {}
    for _ in range(steps):
        _, _, _, _, info = env.step(torch.tensor([[0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0]]))
    return info


def test_colours_distinct_and_randomised():
    env = make_env(TASK)
    base = env.unwrapped
    seen = set()
    for seed in range(5):
        env.reset(seed=seed)
        ids = tuple(base.colour_ids[0].tolist())
        assert len(set(ids)) == 3
        seen.add(ids)
    assert len(seen) > 1
    assert base.instructions == ["put each block on the plate of the same colour"]
    env.close()


def test_block_on_wrong_plate_does_not_count():
    env = make_env(TASK)
    base = env.unwrapped
    env.reset(seed=0)
    assert int(base.colour_ids[0, 0]) != int(base.colour_ids[0, 1])
    _put_block(base, block=0, plate=1)
    info = _settle(env)
    assert not info["subgoals"].any() and int(info["num_subgoals_done"][0]) == 0
    assert info["on_wrong_plate"][0].tolist() == [True, False, False]
    _put_block(base, block=0, plate=0)  # now its own colour: counts, other blocks still open
    info = _settle(env)
    assert info["subgoals"][0].tolist() == [True, False, False]
    assert not info["on_wrong_plate"].any() and not info["success"].any()
    env.close()


def test_subgoals_are_per_block_in_any_order_and_success_needs_all_on_plates():
    env = make_env(TASK)
    base = env.unwrapped
    env.reset(seed=1)
    _put_block(base, block=2, plate=2)  # last block first: order does not matter
    info = _settle(env)
    assert info["subgoals"][0].tolist() == [False, False, True]
    _put_block(base, block=2, plate=None)  # knocked off again: stays latched, but no success
    _put_block(base, block=0, plate=0)
    _put_block(base, block=1, plate=1)
    info = _settle(env)
    assert info["subgoals"][0].all() and int(info["num_subgoals_done"][0]) == 3
    assert not info["success"].any()
    _put_block(base, block=2, plate=2)
    info = _settle(env, steps=3)
    assert bool(info["success"][0]) and not bool(info["fail"][0])
    env.close()


def test_two_blocks_variant():
    env = make_env(TASK, num_blocks=2)
    base = env.unwrapped
    env.reset(seed=0)
    assert base.SUBGOAL_NAMES == ("block_0_on_plate", "block_1_on_plate")
    assert base.privileged_state()["block_pose"].shape == (1, 14)
    env.close()
    assert run_expert(TASK, seed=3, num_blocks=2)["success"]
    with pytest.raises(ValueError):
        make_env(TASK, num_blocks=4)


def test_success_comes_a_step_after_the_last_block_settles():
    """ManiSkill's env-state replay judges success one step off a restored state (the class
    docstring): success waits one step after the last latch, so the replayed step needs only the
    blocks' positions, not a velocity threshold crossed on that very step."""
    env = make_env(TASK, num_blocks=2)
    base = env.unwrapped
    env.reset(seed=0)
    for block in range(2):
        _put_block(base, block=block, plate=block)
    infos = [_settle(env, steps=1) for _ in range(8)]
    latched = [bool(i["subgoals"][0].all()) for i in infos]
    success = [bool(i["success"][0]) for i in infos]
    first = latched.index(True)
    assert not success[first] and success[first + 1], (latched, success)
    assert int(base.subgoal_steps[0].max()) == int(base.elapsed_steps[0]) - (len(infos) - 1 - first)
    env.close()
