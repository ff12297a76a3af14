"""The task contract, checked the same way for every registered task (one physx_cpu env each).

The task list is the registry: a new task module is checked here with no edit to this file.
"""

from __future__ import annotations

from pathlib import Path

import pytest
from task_helpers import (
    check_expert_solves,
    check_renders_both_cameras,
    check_replay_reproduces_success,
    check_reset_and_step,
    check_state_dict_round_trip,
    check_suite_entry,
)

from hifvla_ms.envs import our_task_ids
from hifvla_ms.envs.registry import task_info
from hifvla_ms.experts import EXPERTS
from hifvla_ms.specs import load_spec

ROOT = Path(__file__).resolve().parents[1]
IDS = our_task_ids()


@pytest.mark.parametrize("task", IDS)
def test_reset_and_step(task):
    check_reset_and_step(task)


@pytest.mark.parametrize("task", IDS)
def test_renders_both_cameras(task):
    check_renders_both_cameras(task)


@pytest.mark.parametrize("task", IDS)
def test_suite_entry_matches_env(task):
    check_suite_entry(task)


@pytest.mark.parametrize("task", IDS)
def test_state_dict_round_trip(task):
    check_state_dict_round_trip(task, min_subgoals=1)


@pytest.mark.parametrize("task", IDS)
def test_replay_reproduces_success(task):
    check_replay_reproduces_success(task, seed=0)


@pytest.mark.parametrize("task", IDS)
def test_expert_solves_fixed_seeds(task):
    check_expert_solves(task)


@pytest.mark.parametrize("task", IDS)
def test_every_task_is_one_unit(task):
    """Each registered task has its expert, a suite entry, a test file and a picture."""
    assert task in EXPERTS, f"no @register_expert class in hifvla_ms/experts/ for {task}"
    assert task in load_spec("tasks", str(ROOT / "tasks" / "hifvla_suite.toml"))["tasks"]
    module = task_info(task).module.rsplit(".", 1)[-1]
    assert (ROOT / "tests" / f"test_task_{module}.py").exists(), f"tests/test_task_{module}.py missing"
    assert (ROOT / "tasks" / "images" / f"{task}.png").exists(), f"tasks/images/{task}.png missing"


def test_registry_holds_exactly_our_modules():
    """Discovery registers one task per module of hifvla_ms.envs.tasks, and every expert has a task."""
    from hifvla_ms.envs.tasks import task_module_names

    assert sorted({task_info(t).module for t in IDS}) == task_module_names()
    assert sorted(EXPERTS) == sorted(IDS)
