"""Task ids: which exist, what each of ours declares (`task_info`), and a clear error for unknown ones."""

from __future__ import annotations

import importlib.util
import inspect
from dataclasses import dataclass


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


def edit_distance(a: str, b: str) -> int:
    """Levenshtein distance (case-insensitive). difflib's ratio favours shared short suffixes
    ("-v1"), so "Bogus-v1" looked like "PushT-v1"; edit distance among our ids does not."""
    a, b = a.lower(), b.lower()
    row = list(range(len(b) + 1))
    for i, ca in enumerate(a, 1):
        prev, row[0] = row[0], i
        for j, cb in enumerate(b, 1):
            prev, row[j] = row[j], min(row[j] + 1, row[j - 1] + 1, prev + (ca != cb))
    return row[-1]


def suggest_task_ids(task_id: str, ours: list[str], others: list[str]) -> list[str]:
    """Close ids for a typo: ours within a quarter of the id's length (at least 2 edits), else
    ManiSkill's within 2 edits; nearest first."""
    for pool, limit in ((ours, max(2, len(task_id) // 4)), (others, 2)):
        scored = sorted((edit_distance(task_id, k), k) for k in pool)
        close = [k for d, k in scored if d <= limit][:3]
        if close:
            return close
    return []


def replayable_env_id(task_id: str) -> str:
    """The env id to write into a dataset's `env_info`, so tools that know nothing of us can `gym.make` it.

    For our tasks this is `"<module>:<task id>"`, e.g. `hifvla_ms.envs.tasks.press_buttons:PressButtonsInOrder-v1`.
    Why it works: `gymnasium.make` splits an id at `:` and imports the module before the registry
    lookup (`gymnasium.envs.registration._find_spec`), and importing our task module runs its
    `@register_env`, which registers the id with ManiSkill and gymnasium. Neither gymnasium 1.4 nor
    ManiSkill 3.0.1 loads plugin entry points, so this is what makes ManiSkill's CLIs
    (`python -m mani_skill.trajectory.replay_trajectory`) open our files in a fresh process.
    ManiSkill's own tasks (registered when the CLI imports `mani_skill.envs`), ids already in this
    form, and tasks whose module cannot be imported by name keep their id unchanged.
    """
    if ":" in task_id:
        return task_id
    spec = _register_all().get(task_id)
    if spec is None or spec.cls.__module__.startswith("mani_skill."):
        return task_id
    module = spec.cls.__module__
    if module == "__main__" or importlib.util.find_spec(module) is None:
        return task_id
    return f"{module}:{task_id}"


def task_id_of(env_id: str) -> str:
    """The registry id in a dataset's `env_info.env_id` (inverse of `replayable_env_id`)."""
    return env_id.rpartition(":")[2]


def check_task_id(task_id: str) -> None:
    """Raise `UnknownTaskError` listing our ids first (and the closest ones) if `task_id` is unknown."""
    known = known_task_ids()
    if task_id in known:
        return
    ours = our_task_ids()
    others = [k for k in known if k not in ours]
    close = suggest_task_ids(task_id, ours, others)
    hint = f" Did you mean {', '.join(repr(c) for c in close)}?" if close else ""
    raise UnknownTaskError(
        f"unknown task id {task_id!r}.{hint}\n"
        f"  hifvla-ms tasks: {', '.join(ours) if ours else '(none registered)'}\n"
        f"  ManiSkill tasks: {', '.join(others)}"
    )


@dataclass(frozen=True)
class TaskInfo:
    """What the env class of one of our tasks declares (the suite adds only seeds and kwargs)."""

    task_id: str
    module: str
    max_episode_steps: int
    subgoals: tuple[str, ...]
    instruction_template: str
    description: str  # first paragraph of the class docstring's "Task Description"


def task_info(task_id: str) -> TaskInfo:
    """The `TaskInfo` of one of our task ids (`UnknownTaskError` for others)."""
    if task_id not in our_task_ids():
        check_task_id(task_id)
        raise UnknownTaskError(
            f"{task_id!r} is a ManiSkill task, not one of ours: {', '.join(our_task_ids())}"
        )
    spec = _register_all()[task_id]
    cls = spec.cls
    doc = inspect.getdoc(cls) or ""
    body = doc.split("**Task Description:**", 1)[-1].strip()
    description = " ".join(body.split("\n\n", 1)[0].split())
    return TaskInfo(
        task_id=task_id,
        module=cls.__module__,
        max_episode_steps=int(spec.max_episode_steps),
        subgoals=tuple(cls.SUBGOAL_NAMES),
        instruction_template=cls.INSTRUCTION_TEMPLATE,
        description=description,
    )
