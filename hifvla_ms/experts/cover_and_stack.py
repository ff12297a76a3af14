"""Scripted expert for CoverAndStack-v1: cover bowl onto the cube, then stack bowl onto it."""

from __future__ import annotations

from typing import ClassVar

import torch

from hifvla_ms.experts.base import register_expert
from hifvla_ms.experts.pick_place import PickPlaceExpert


@register_expert
class CoverAndStackExpert(PickPlaceExpert):
    """Move 0: cover bowl by its knob onto the cube; move 1: stack bowl onto the cover bowl.

    Reads ``tcp_pose``, ``gripper_width``, ``subgoals`` [N, 2], ``cube_pose``, ``cover_bowl_pose``
    and ``stack_bowl_pose`` (each [N, 7]), ``knob_top_z`` and ``bowl_stack_offset`` ([N, 1]).

    Memoryless: a frame shows the bowls but not a covered cube. The best guess from one frame is
    that a cube out of sight lies under the cover bowl standing rim down on the table (under the
    stack bowl the episode would already have failed), so the latched subgoals are replaced by the
    conditions of the current state (``subgoals_now``: "the cover bowl rests rim down over the
    cube", "the stack bowl rests on it"), and a hidden cube's position by the cover bowl's axis.
    The expert plans every move from that guess.
    """

    TASK_ID = "CoverAndStack-v1"
    CARRY_Z_M = 0.22  # a held bowl's rim clears the other bowl's knob (0.096 m) by ~4 cm
    GRASP_BELOW_KNOB_TOP_M: ClassVar[float] = 0.01  # fingertips stay above the bowl's base
    RELEASE_HEIGHT_M: ClassVar[float] = 0.004  # bowl rim height above its support at release

    def _select_move(self, priv: dict[str, torch.Tensor]) -> torch.Tensor:
        covered, stacked = priv["subgoals"][:, 0] > 0.5, priv["subgoals"][:, 1] > 0.5
        move = torch.where(covered, 1, 0)
        return torch.where(covered & stacked, -1, move).long()

    def _move_targets(
        self, priv: dict[str, torch.Tensor], move: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
        cover, stack = priv["cover_bowl_pose"][:, :3], priv["stack_bowl_pose"][:, :3]
        stacking = (move == 1)[:, None]
        bowl = torch.where(stacking, stack, cover)
        zeros = torch.zeros_like(cover[:, :2])
        grasp = bowl + torch.cat([zeros, priv["knob_top_z"] - self.GRASP_BELOW_KNOB_TOP_M], dim=1)
        cube_goal = torch.cat([priv["cube_pose"][:, :2], torch.zeros_like(cover[:, :1])], dim=1)
        stack_goal = cover + torch.cat([zeros, priv["bowl_stack_offset"]], dim=1)
        goal = torch.where(stacking, stack_goal, cube_goal)
        goal = goal + torch.tensor([0.0, 0.0, self.RELEASE_HEIGHT_M], device=self.device)
        yaw = torch.zeros_like(move, dtype=torch.float32)  # the knob is round: any yaw grasps it
        return bowl, grasp, yaw, goal

    def memoryless_view(self, priv: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
        """``subgoals`` as the current state shows them, a hidden cube guessed under the cover bowl."""
        now = priv["subgoals_now"]
        hidden = now[:, 0] > 0.5  # the cover bowl stands rim down over the cube: it is out of sight
        cube, cover = priv["cube_pose"], priv["cover_bowl_pose"]
        guess = torch.cat([cover[:, :2], cube[:, 2:]], dim=1)  # on the table, on the bowl's axis
        return {**priv, "subgoals": now, "cube_pose": torch.where(hidden[:, None], guess, cube)}
