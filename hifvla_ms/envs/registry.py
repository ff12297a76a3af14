"""Task ids: which exist, and a clear error for the ones that do not."""

from __future__ import annotations

import difflib
import importlib.util


class UnknownTaskError(ValueError):
    """Raised for a task id that neither hifvla-ms nor ManiSkill registers."""


def _register_all() -> dict:
    import mani_skill.envs  # noqa: F401  (registers ManiSkill's built-in tasks)
    from mani_skill.utils.registration import REGISTERED_ENVS

    if importlib.util.find_spec("hifvla_ms.envs.tasks") is not None:
        import hifvla_ms.envs.tasks  # noqa: F401  (registers our tasks)
    return REGISTERED_ENVS


def our_task_ids() -> list[str]:
    """The ids of the tasks this package defines (the subtle-state suite)."""
    registered = _register_all()
    return sorted(k for k, spec in registered.items() if spec.cls.__module__.startswith("hifvla_ms."))


def known_task_ids() -> list[str]:
    """Every task id that `make_env` accepts: ours first, then ManiSkill's."""
    ours = our_task_ids()
    return ours + sorted(k for k in _register_all() if k not in ours)


def check_task_id(task_id: str) -> None:
    """Raise `UnknownTaskError` naming the known ids (and the closest match) if `task_id` is unknown."""
    known = known_task_ids()
    if task_id in known:
        return
    close = difflib.get_close_matches(task_id, known, n=3)
    hint = f" Did you mean {', '.join(repr(c) for c in close)}?" if close else ""
    ours = our_task_ids()
    raise UnknownTaskError(
        f"unknown task id {task_id!r}.{hint}\n"
        f"  hifvla-ms tasks: {', '.join(ours) if ours else '(none registered)'}\n"
        f"  ManiSkill tasks: {', '.join(k for k in known if k not in ours)}"
    )
