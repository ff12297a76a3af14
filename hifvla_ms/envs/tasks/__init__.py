"""hifvla-ms custom ManiSkill tasks: importing this package registers every task id.

A task is one module in this package that registers one env with ``@register_env``. Modules are
discovered (``pkgutil`` over this folder), so adding a task needs no edit here; ``base.py`` (the
``SubgoalTask`` hooks) and ``common.py`` (samplers, builders, palette) are the shared code, and a
module whose name starts with ``_`` is skipped.
"""

from __future__ import annotations

import importlib
import pkgutil

from hifvla_ms.envs.tasks.base import FAIL_REASON_NAMES, FailReason, SubgoalTask

SHARED_MODULES = frozenset({"base", "common"})


def task_module_names() -> list[str]:
    """The task modules of this package (``hifvla_ms.envs.tasks.<name>``), sorted."""
    return sorted(
        f"{__name__}.{m.name}"
        for m in pkgutil.iter_modules(__path__)
        if m.name not in SHARED_MODULES and not m.name.startswith("_")
    )


for _name in task_module_names():
    importlib.import_module(_name)

__all__ = ["FAIL_REASON_NAMES", "FailReason", "SubgoalTask", "task_module_names"]
