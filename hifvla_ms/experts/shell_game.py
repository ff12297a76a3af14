"""Scripted expert for ShellGame-v1: wait out the shuffle, put the right cup aside, touch the cube."""

from __future__ import annotations

from typing import ClassVar

import torch

from hifvla_ms.experts.base import gripper_action, register_expert
from hifvla_ms.experts.pick_place import PickPlaceExpert


@register_expert
class ShellGameExpert(PickPlaceExpert):
    """Hold still while ``script_steps_left > 0``; then one pick-and-place move (the cup over the cube
    by its knob to ``ASIDE_M`` towards the robot, which latches ``lifted_cup`` on the way), then
    touch the cube's top face from above with closed fingers.

    Reads ``tcp_pose``, ``gripper_width``, ``subgoals`` [N, 2], ``target_cup_pose`` and ``cube_pose``
    [N, 7], ``script_steps_left``, ``knob_top_z`` and ``cube_half_size`` [N, 1]. The privileged ``target_cup_pose`` is
    what a policy has to infer from the shuffle it saw.

    Memoryless (``memoryless_view``): while the cube is hidden (``cube_hidden``), a frame shows
    three identical cups. The best single-frame guess is the cup in the hand if one is raised, else
    the middle cup by y (the cube is equally likely under each after the shuffle, so any fixed
    choice is as good). ``target_cup_pose`` and ``cube_pose`` become that guess, and ``lifted_cup``
    becomes what the frame shows (``cube_uncovered`` after the shuffle). A wrong guess lifts the
    wrong cup and the episode fails (``wrong_object``): about a third of the episodes succeed.
    """

    TASK_ID = "ShellGame-v1"
    CARRY_Z_M = 0.2
    GRASP_BELOW_KNOB_TOP_M: ClassVar[float] = 0.01
    RELEASE_HEIGHT_M: ClassVar[float] = 0.004  # cup rim above the table at release
    ASIDE_M: ClassVar[tuple[float, float]] = (-0.14, 0.0)  # where the cup goes, from where it stood (xy)
    TOUCH_ABOVE_M: ClassVar[float] = 0.005  # TCP target above the cube's top face
    TOUCH_HOVER_M: ClassVar[float] = 0.06  # come down vertically from this height
    TOUCH_XY_TOL_M: ClassVar[float] = 0.01

    def __init__(self, *args, **kwargs):
        super().__init__(*args, **kwargs)
        self.aside = torch.zeros((self.num_envs, 3), device=self.device)

    def memoryless_view(self, priv: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
        """The cup over the cube, the cube and ``lifted_cup`` as one frame shows them (class docstring)."""
        n = priv["cup_poses"].shape[0]
        rows = torch.arange(n, device=self.device)
        cups = priv["cup_poses"].reshape(n, 3, 7)
        raised = cups[..., 2] > 2 * priv["cube_half_size"]  # a cup off the table: the one in the hand
        middle = cups[..., 1].argsort(dim=1)[:, 1]
        guess = cups[rows, torch.where(raised.any(dim=1), raised.float().argmax(dim=1), middle)]
        hidden = priv["cube_hidden"][:, 0] > 0.5
        cube = priv["cube_pose"]
        cube_guess = torch.cat([guess[:, :2], priv["cube_half_size"], cube[:, 3:]], dim=1)
        lifted = (priv["cube_uncovered"][:, 0] > 0.5) & (priv["script_steps_left"][:, 0] <= 0)
        return {
            **priv,
            "target_cup_pose": torch.where(hidden[:, None], guess, priv["target_cup_pose"]),
            "cube_pose": torch.where(hidden[:, None], cube_guess, cube),
            "subgoals": torch.stack([lifted.float(), priv["subgoals"][:, 1].float()], dim=1),
        }

    def _select_move(self, priv: dict[str, torch.Tensor]) -> torch.Tensor:
        return torch.where(priv["subgoals"][:, 0] > 0.5, -1, 0).long()

    def _move_targets(
        self, priv: dict[str, torch.Tensor], move: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
        cup = priv["target_cup_pose"][:, :3]
        zeros = torch.zeros_like(cup[:, :2])
        grasp = cup + torch.cat([zeros, priv["knob_top_z"] - self.GRASP_BELOW_KNOB_TOP_M], dim=1)
        # The goal is fixed while the cup still stands where the shuffle left it (not once it moves).
        offset = torch.tensor([*self.ASIDE_M, self.RELEASE_HEIGHT_M], device=self.device)
        standing = (self.phase <= self.CLOSE)[:, None]
        self.aside = torch.where(standing, cup + offset, self.aside)
        yaw = torch.zeros_like(move, dtype=torch.float32)  # the knob is round: any yaw grasps it
        return cup, grasp, yaw, self.aside

    def _act(self, priv: dict[str, torch.Tensor]) -> torch.Tensor:
        waiting = priv["script_steps_left"][:, 0] > 0
        action = super()._act(priv)
        self.advance(waiting, self.APPROACH)  # the task moves the cups: start over once it stops
        hold = torch.cat([torch.zeros_like(action[:, :6]), gripper_action(torch.zeros_like(waiting))], dim=1)
        action = torch.where(waiting[:, None], hold, action)

        tcp = priv["tcp_pose"]
        up = torch.tensor([0.0, 0.0, 1.0], device=self.device)
        cube_top = priv["cube_pose"][:, :3] + priv["cube_half_size"] * up
        above = cube_top + torch.tensor([0.0, 0.0, self.TOUCH_HOVER_M], device=self.device)
        over = (tcp[:, :2] - cube_top[:, :2]).norm(dim=1) < self.TOUCH_XY_TOL_M
        touch = cube_top + torch.tensor([0.0, 0.0, self.TOUCH_ABOVE_M], device=self.device)
        target = torch.where(over[:, None], touch, above)
        touching = (self.phase == self.DONE) & (priv["subgoals"][:, 0] > 0.5) & ~waiting
        step = torch.where(over, self.FINE_STEP_M, self.MAX_POS_STEP_M)
        arm = self.move_action(tcp, target, max_step_m=step)
        touch_action = torch.cat([arm, gripper_action(torch.ones_like(touching))], dim=1)
        return torch.where(touching[:, None], touch_action, action)
