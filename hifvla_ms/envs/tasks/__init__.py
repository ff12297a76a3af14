"""hifvla-ms custom ManiSkill tasks: importing this package registers every task id.

Each module registers one env with ``@register_env``; shared logic lives in ``base.py``.
"""

from hifvla_ms.envs.tasks.base import FAIL_REASON_NAMES, FailReason, SubgoalTask
from hifvla_ms.envs.tasks.cover_and_stack import CoverAndStackEnv
from hifvla_ms.envs.tasks.place_blocks import PlaceBlocksOnPlatesEnv
from hifvla_ms.envs.tasks.press_buttons import PressButtonsInOrderEnv
from hifvla_ms.envs.tasks.stow_drawer import StowCubeInDrawerEnv

__all__ = [
    "CoverAndStackEnv",
    "FAIL_REASON_NAMES",
    "FailReason",
    "PlaceBlocksOnPlatesEnv",
    "PressButtonsInOrderEnv",
    "StowCubeInDrawerEnv",
    "SubgoalTask",
]
