"""Batched scripted experts, one per task id, built with ``make_expert``.

An expert is one module in this package whose class carries ``@register_expert`` (see ``base.py``);
modules are discovered (``pkgutil``), so adding one needs no edit here. ``base.py`` and
``pick_place.py`` hold the shared machinery.
"""

from __future__ import annotations

import importlib
import pkgutil

import torch

from hifvla_ms.experts.base import EXPERTS, ScriptedExpert, register_expert

SHARED_MODULES = frozenset({"base", "pick_place"})

for _m in sorted(pkgutil.iter_modules(__path__), key=lambda m: m.name):
    if _m.name not in SHARED_MODULES and not _m.name.startswith("_"):
        importlib.import_module(f"{__name__}.{_m.name}")


def make_expert(
    task_id: str,
    num_envs: int,
    device: str | torch.device = "cpu",
    noise_std: float = 0.0,
    seed: int = 0,
    memoryless: bool = False,
) -> ScriptedExpert:
    """Build the registered expert for ``task_id`` (KeyError naming the known ids otherwise).

    ``memoryless=True``: the expert sees only what the current frame reveals (see
    ``ScriptedExpert.memoryless_view``), for the memory certificate.
    """
    if task_id not in EXPERTS:
        raise KeyError(f"no expert for {task_id!r}; known: {sorted(EXPERTS)}")
    return EXPERTS[task_id](
        num_envs=num_envs, device=device, noise_std=noise_std, seed=seed, memoryless=memoryless
    )


__all__ = ["EXPERTS", "ScriptedExpert", "make_expert", "register_expert"]
