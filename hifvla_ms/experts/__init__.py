"""Batched scripted experts, one per task id (``EXPERTS``), built with ``make_expert``."""

from __future__ import annotations

import torch

from hifvla_ms.experts.base import ScriptedExpert
from hifvla_ms.experts.cover_and_stack import CoverAndStackExpert
from hifvla_ms.experts.place_blocks import PlaceBlocksExpert
from hifvla_ms.experts.press_buttons import PressButtonsExpert
from hifvla_ms.experts.stow_drawer import StowDrawerExpert

EXPERTS: dict[str, type[ScriptedExpert]] = {
    cls.TASK_ID: cls
    for cls in (
        CoverAndStackExpert,
        PlaceBlocksExpert,
        PressButtonsExpert,
        StowDrawerExpert,
    )
}


def make_expert(
    task_id: str, num_envs: int, device: str | torch.device = "cpu", noise_std: float = 0.0, seed: int = 0
) -> ScriptedExpert:
    """Build the registered expert for ``task_id`` (KeyError naming the known ids otherwise)."""
    if task_id not in EXPERTS:
        raise KeyError(f"no expert for {task_id!r}; known: {sorted(EXPERTS)}")
    return EXPERTS[task_id](num_envs=num_envs, device=device, noise_std=noise_std, seed=seed)


__all__ = ["EXPERTS", "ScriptedExpert", "make_expert"]
