"""Ray support shared by evaluation and collection shards: the lazy import and the resource requests.

Ray is an optional extra (`pip install 'hifvla-ms[ray]'`): nothing imports it until `--ray` is used,
and then `require_ray` says how to install it when it is missing.
"""

from __future__ import annotations

import queue
import threading
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from typing import Any

from hifvla_ms.flags import flag

INSTALL_HINT = "--ray needs Ray, an optional extra: pip install 'hifvla-ms[ray]' (or pip install ray)"


class RayUnavailableError(RuntimeError):
    """`--ray` was asked for but Ray is not installed."""


def require_ray():
    """The `ray` module, or `RayUnavailableError` saying how to install it."""
    try:
        import ray
    except ImportError as exc:
        raise RayUnavailableError(INSTALL_HINT) from exc
    return ray


def init_ray(address: str | None):
    """Join the cluster at `address` (`auto`, `ray://HOST:10001`), or start a local instance for
    None / "local" (`ray.init()`); reuse an instance already started in this process."""
    ray = require_ray()
    if not ray.is_initialized():
        ray.init(address=None if address in (None, "local") else address)
    return ray


def shard_backend(backend: str) -> str:
    """The backend a Ray shard runs: `gpu` only when asked for (it then requests a GPU), else `cpu`.
    `auto` would let a shard on a GPU node take a GPU it never reserved."""
    return "gpu" if backend == "gpu" else "cpu"


def shard_resources(backend: str, num_envs: int) -> dict:
    """Ray resource request of one shard: one GPU for a GPU shard, one CPU per env worker otherwise."""
    if shard_backend(backend) == "gpu":
        return dict(num_gpus=1, num_cpus=1)
    return dict(num_cpus=num_envs)


@dataclass
class RayOptions:
    """The Ray flags that collect and eval share: a base class of their config dataclasses."""

    ray: str | None = flag(
        None,
        help="run on Ray shards: alone, a local Ray instance (ray.init()); or auto | ray://HOST:10001",
        nargs="?",
        const="local",
        metavar="ADDRESS",
        show=lambda _: "in-process, no Ray",
    )
    ray_shards: int = flag(2, help="number of Ray shards, each --num-envs envs")
    ray_retries: int = flag(1, help="tries of a failed Ray shard after its first")

    def ray_kwargs(self) -> dict:
        """`address`, `num_shards`, `retries`, as `ray_attempts` and `run_shards` take them."""
        return dict(address=self.ray, num_shards=self.ray_shards, retries=self.ray_retries)

    def check_ray(self) -> None:
        """ValueError for impossible shard counts; `RayUnavailableError` (how to install) without Ray."""
        if self.ray is None:
            return
        if self.ray_shards < 1 or self.ray_retries < 0:
            raise ValueError("--ray-shards must be >= 1 and --ray-retries >= 0")
        require_ray()


def describe_failure(shard: int, exc: BaseException) -> str:
    """One line naming a failed shard and its error (Ray's messages run to many lines)."""
    lines = str(exc).splitlines() or [""]
    return f"shard {shard}: {type(exc).__name__}: {lines[0][:300]}"


def merge_streams(drivers: list[Callable[[Callable[[Any], None]], None]]) -> Iterator[Any]:
    """Run each `driver(put)` in its own thread; yield what they put, in arrival order, on the calling
    thread (so the consumer alone writes files), until every driver has returned."""
    inbox: queue.Queue = queue.Queue()
    finished = object()

    def run(driver) -> None:
        try:
            driver(inbox.put)
        finally:
            inbox.put(finished)

    threads = [threading.Thread(target=run, args=(d,), daemon=True) for d in drivers]
    for t in threads:
        t.start()
    running = len(threads)
    while running:
        item = inbox.get()
        if item is finished:
            running -= 1
        else:
            yield item


def wait_until_alive(ray, actor, timeout_s: float = 300.0) -> bool:
    """Block until a restarting actor answers `ready()`: True, or False once it is dead for good
    (restarts used up) or `timeout_s` passed. A call sent while Ray restarts the actor fails at once
    with `ActorUnavailableError`, which would burn a retry without running anything."""
    import time

    from ray.exceptions import ActorUnavailableError, GetTimeoutError, RayActorError

    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        try:
            return bool(ray.get(actor.ready.remote(), timeout=30))
        except (ActorUnavailableError, GetTimeoutError):
            time.sleep(0.5)
        except RayActorError:
            return False
    return False
