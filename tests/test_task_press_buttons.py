"""PressButtonsInOrder-v1: contract checks plus wrong-order failure and the latch cue."""

from __future__ import annotations

import pytest
import torch
from task_helpers import (
    make_env,
)

from hifvla_ms.envs.tasks.base import FailReason
from hifvla_ms.envs.tasks.press_buttons import COLOUR_NAMES, PressButtonsInOrderEnv
from hifvla_ms.experts import make_expert

TASK = "PressButtonsInOrder-v1"


def test_instruction_names_the_order():
    env = make_env(TASK)
    env.reset(seed=3)
    base = env.unwrapped
    names = [COLOUR_NAMES[c] for c in base.order[0].tolist()]
    assert sorted(names) == sorted(COLOUR_NAMES)
    assert (
        base.instructions[0]
        == f"press the {names[0]} button, then the {names[1]} button, then the {names[2]} button"
    )
    env.close()


def test_same_seed_same_episode():
    env = make_env(TASK)
    base = env.unwrapped
    env.reset(seed=11)
    first = (base.order.clone(), torch.stack([b.pose.p for b in base.buttons]).clone())
    env.reset(seed=12)
    env.reset(seed=11)
    assert torch.equal(base.order, first[0])
    assert torch.allclose(torch.stack([b.pose.p for b in base.buttons]), first[1])
    env.close()


def test_invalid_cue_rejected():
    with pytest.raises(ValueError):
        make_env(TASK, cue="blink")


def test_wrong_order_press_fails():
    """An expert told a rotated order presses the instructed 2nd button first: WRONG_ORDER."""
    env = make_env(TASK)
    base = env.unwrapped
    expert = make_expert(TASK, num_envs=1)
    env.reset(seed=0)
    expert.reset()
    info = {}
    for _ in range(env._max_episode_steps):
        priv = base.privileged_state()
        priv["order"] = priv["order"].roll(-1, dims=1)
        _, _, terminated, _, info = env.step(expert.act(priv))
        if terminated.any():
            break
    assert bool(terminated[0]) and bool(info["fail"][0]) and not bool(info["success"][0])
    assert int(info["fail_reason"][0]) == FailReason.WRONG_ORDER
    assert not info["subgoals"].any()
    wrong_colour = int(base.order[0, 1])
    assert info["buttons_pressed"][0].tolist() == [c == wrong_colour for c in range(3)]
    env.close()


def _depth_after_first_press(cue: str, wait_steps: int = 25) -> tuple[float, float]:
    """Press the first button with the expert, let it lift away; return the (pressed, unpressed) cap depths."""
    env = make_env(TASK, cue=cue)
    base = env.unwrapped
    expert = make_expert(TASK, num_envs=1)
    env.reset(seed=4)
    expert.reset()
    for _ in range(env._max_episode_steps):
        env.step(expert.act(base.privileged_state()))
        if base.subgoals[0, 0]:
            break
    assert base.subgoals[0, 0]
    for _ in range(wait_steps):  # the expert lifts and travels towards the 2nd button
        env.step(expert.act(base.privileged_state()))
    first, third = int(base.order[0, 0]), int(base.order[0, 2])
    tcp_to_first = (base.agent.tcp.pose.p[0] - base.buttons[first].pose.p[0]).norm()
    assert tcp_to_first > 0.05, "gripper still on the pressed button"
    cap_z = [float(b.links_map["cap"].pose.p[0, 2]) for b in base.buttons]
    depth = base._button_depth()[0]
    # The cap's world height tells the same story as the joint position.
    assert cap_z[third] - cap_z[first] == pytest.approx(float(depth[first] - depth[third]), abs=1e-4)
    env.close()
    return float(depth[first]), float(depth[third])


def test_latch_cue_keeps_pressed_button_lower():
    pressed, unpressed = _depth_after_first_press("latch")
    latch = PressButtonsInOrderEnv.LATCH_DEPTH_M
    assert unpressed < 0.001
    assert pressed == pytest.approx(latch, abs=0.0015)
    assert pressed < PressButtonsInOrderEnv.PRESS_THRESHOLD_M


def test_no_cue_springs_back():
    pressed, unpressed = _depth_after_first_press("none")
    assert abs(pressed - unpressed) < 0.001


def test_latch_restored_from_state_dict():
    """set_state_dict re-applies the latched spring targets (they are not physical state)."""
    env = make_env(TASK)
    base = env.unwrapped
    env.reset(seed=5)
    colour = int(base.order[0, 0])
    saved = base.get_state_dict()
    saved["task"]["pressed"][0, colour] = True
    env.reset(seed=5)
    base.set_state_dict(saved)
    for _ in range(20):
        env.step(torch.zeros(1, 7))
    depth = base._button_depth()[0]
    assert depth[colour] == pytest.approx(PressButtonsInOrderEnv.LATCH_DEPTH_M, abs=0.0015)
    assert bool(base.subgoals[0, 0]) and not base.subgoals[0, 1:].any()
    env.close()
