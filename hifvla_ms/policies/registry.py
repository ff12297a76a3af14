"""`load_policy(spec, num_envs, task_id)`: one string names any policy the collector or evaluator runs.

"expert"                 the scripted expert of `task_id` (kwargs: noise_std, seed, device)
"expert-memoryless"      the same expert seeing only what the current frame reveals (memory certificate)
"random"                 uniform random actions (kwargs: seed)
<path>                   a checkpoint folder, a training run folder (uses RUN/ckpt) or a file in one
ws:// or wss://          a remote policy server (`python -m hifvla_ms.serve`), as `RemotePolicy`
openpi://HOST:PORT       any openpi-protocol policy server, as `OpenpiPolicy` (kwargs: obs_map, replan_steps)
<scheme>://...           any other scheme registered with `register_policy_scheme`
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

from hifvla_ms.policies.base import BatchedPolicy

PolicyFactory = Callable[..., BatchedPolicy]
BUILTIN_EXPERTS: tuple[str, ...] = ("expert", "expert-memoryless")
BUILTIN_POLICIES: tuple[str, ...] = (*BUILTIN_EXPERTS, "random")


def _remote(spec: str, num_envs: int, task_id: str | None = None, **kw) -> BatchedPolicy:
    from hifvla_ms.policies.client import RemotePolicy

    return RemotePolicy(spec, num_envs=num_envs, task_id=task_id, **kw)


def _openpi(spec: str, num_envs: int, task_id: str | None = None, **kw) -> BatchedPolicy:
    from hifvla_ms.policies.client import OpenpiPolicy

    return OpenpiPolicy(spec, num_envs=num_envs, task_id=task_id, **kw)


_SCHEMES: dict[str, PolicyFactory] = {"ws": _remote, "wss": _remote, "openpi": _openpi}


def register_policy_scheme(scheme: str, factory: PolicyFactory) -> None:
    """Make `load_policy("<scheme>://...")` call `factory(spec, num_envs=..., task_id=..., **kw)`."""
    _SCHEMES[scheme] = factory


def load_policy(spec: str, num_envs: int, task_id: str | None = None, **kw) -> BatchedPolicy:
    """The `BatchedPolicy` named by `spec` for `num_envs` envs (see the module docstring)."""
    spec = str(spec)
    if "://" in spec:
        scheme = spec.split("://", 1)[0]
        if scheme not in _SCHEMES:
            raise ValueError(
                f"no policy handler for {scheme}:// URLs ({spec!r}); remote policies are served by the "
                "evaluator, which registers one with hifvla_ms.policies.registry.register_policy_scheme"
            )
        return _SCHEMES[scheme](spec, num_envs=num_envs, task_id=task_id, **kw)
    if spec in BUILTIN_EXPERTS:
        if task_id is None:
            raise ValueError(f"load_policy({spec!r}) needs task_id (the expert is per task)")
        from hifvla_ms.policies.expert import ExpertPolicy

        return ExpertPolicy(task_id, num_envs=num_envs, memoryless=spec == "expert-memoryless", **kw)
    if spec == "random":
        from hifvla_ms.policies.random import RandomPolicy

        return RandomPolicy(num_envs=num_envs, **kw)
    if Path(spec).exists():
        from hifvla_ms.policies.checkpoint import CheckpointPolicy

        return CheckpointPolicy.from_checkpoint(spec, num_envs=num_envs, **kw)
    raise ValueError(
        f"unknown policy {spec!r}: use one of {', '.join(BUILTIN_POLICIES)}, a checkpoint folder or file, "
        f"or a URL with a registered scheme ({sorted(_SCHEMES) or 'none registered'})"
    )


def policy_builder(spec: str, task_id: str | None = None, **kw) -> Callable[[int], BatchedPolicy]:
    """A function n -> `load_policy(spec, n, task_id, **kw)` that loads a checkpoint's weights once.

    Servers build one policy per session; with this, a new session shares the loaded model (the
    network is only read at inference) instead of reading the checkpoint from disk again.
    """
    spec = str(spec)
    if "://" in spec or spec in BUILTIN_POLICIES or not Path(spec).exists():
        return lambda n: load_policy(spec, num_envs=n, task_id=task_id, **kw)
    from hifvla_ms.policies.checkpoint import CheckpointPolicy, load_checkpoint, resolve_checkpoint_dir

    path = resolve_checkpoint_dir(spec)
    model = load_checkpoint(path, **kw)
    return lambda n: CheckpointPolicy(model, n, policy_id=f"ckpt:{path}")


__all__ = ["BUILTIN_EXPERTS", "BUILTIN_POLICIES", "load_policy", "policy_builder", "register_policy_scheme"]
