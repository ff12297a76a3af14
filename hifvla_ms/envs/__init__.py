"""ManiSkill tasks and the batched-env layer."""

from hifvla_ms.envs.batched import (
    BackendUnavailableError,
    ManiSkillEnv,
    NonFiniteActionError,
    make_env,
    resolve_backend,
)
from hifvla_ms.envs.registry import UnknownTaskError, known_task_ids, our_task_ids
from hifvla_ms.envs.workers import WorkerDiedError

__all__ = [
    "BackendUnavailableError",
    "ManiSkillEnv",
    "NonFiniteActionError",
    "UnknownTaskError",
    "WorkerDiedError",
    "known_task_ids",
    "make_env",
    "our_task_ids",
    "resolve_backend",
]
