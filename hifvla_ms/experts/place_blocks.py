"""Scripted expert for PlaceBlocksOnPlates-v1: pick each block not yet on its plate and place it."""

from __future__ import annotations

from typing import ClassVar

import torch

from hifvla_ms.experts.base import register_expert, wrap_to_half_pi
from hifvla_ms.experts.pick_place import PickPlaceExpert


@register_expert
class PlaceBlocksExpert(PickPlaceExpert):
    """One pick-and-place move per block: the first block (in block order) not on its plate now.

    Reads ``tcp_pose``, ``gripper_width``, ``block_pose`` [N, 7B], ``plate_pos`` [N, 3B] and
    ``block_on_plate`` [N, B] and ``block_rest_height`` [N, 1]; B (2 or 3) is read from the shapes.

    Memoryless: nothing to forget. Every block and plate is in view, ``block_on_plate`` is the
    current state (not a latch) and the expert re-plans from it before every move, so the default
    ``memoryless_view`` (``priv`` itself) is exact.
    """

    READS_ONLY_CURRENT_FRAME = True

    TASK_ID = "PlaceBlocksOnPlates-v1"
    CARRY_Z_M = 0.12  # a held block's bottom clears the other blocks (4 cm tall) by ~6 cm
    RELEASE_HEIGHT_M: ClassVar[float] = 0.004  # block bottom above the plate top at release

    def _select_move(self, priv: dict[str, torch.Tensor]) -> torch.Tensor:
        todo = priv["block_on_plate"] < 0.5
        first = todo.float().argmax(dim=1)
        return torch.where(todo.any(dim=1), first, -1).long()

    def _move_targets(
        self, priv: dict[str, torch.Tensor], move: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
        n = move.shape[0]
        rows = torch.arange(n, device=self.device)
        block = priv["block_pose"].reshape(n, -1, 7)[rows, move]
        plate = priv["plate_pos"].reshape(n, -1, 3)[rows, move]
        q = block[:, 3:7]
        # Yaw of the block about world z (blocks lie flat); the gripper matches it modulo 90 deg.
        yaw = torch.atan2(2 * (q[:, 0] * q[:, 3] + q[:, 1] * q[:, 2]), 1 - 2 * (q[:, 2] ** 2 + q[:, 3] ** 2))
        rise = priv["block_rest_height"] + self.RELEASE_HEIGHT_M
        goal = plate + torch.cat([torch.zeros_like(rise), torch.zeros_like(rise), rise], dim=1)
        return block[:, :3], block[:, :3], wrap_to_half_pi(yaw), goal
