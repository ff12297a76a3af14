"""The task contract, checked the same way for every custom task (one physx_cpu env each)."""

from __future__ import annotations

import pytest
from task_helpers import (
    check_expert_solves,
    check_renders_both_cameras,
    check_replay_reproduces_success,
    check_reset_and_step,
    check_state_dict_round_trip,
    check_suite_entry,
)

# (task, subgoals reached before the round-trip snapshot, seed of the replay check)
TASKS = [
    ("PressButtonsInOrder-v1", 2, 1),
    ("StowCubeInDrawer-v1", 2, 1),
    ("CoverAndStack-v1", 1, 0),
    ("PlaceBlocksOnPlates-v1", 1, 0),
]
IDS = [t[0] for t in TASKS]


@pytest.mark.parametrize("task", IDS)
def test_reset_and_step(task):
    check_reset_and_step(task)


@pytest.mark.parametrize("task", IDS)
def test_renders_both_cameras(task):
    check_renders_both_cameras(task)


@pytest.mark.parametrize("task", IDS)
def test_suite_entry_matches_env(task):
    check_suite_entry(task)


@pytest.mark.parametrize(("task", "min_subgoals", "seed"), TASKS, ids=IDS)
def test_state_dict_round_trip(task, min_subgoals, seed):
    check_state_dict_round_trip(task, min_subgoals=min_subgoals)


@pytest.mark.parametrize(("task", "min_subgoals", "seed"), TASKS, ids=IDS)
def test_replay_reproduces_success(task, min_subgoals, seed):
    check_replay_reproduces_success(task, seed=seed)


@pytest.mark.parametrize("task", IDS)
def test_expert_solves_fixed_seeds(task):
    check_expert_solves(task)


def test_every_registered_task_is_covered():
    from hifvla_ms.envs import our_task_ids

    assert sorted(our_task_ids()) == sorted(IDS)
