"""Collection attempts from Ray shards, streamed to the driver's crash-safe `DatasetWriter`.

Each of `num_shards` actors runs `source(shard, num_shards, used_seeds)`: its own batched env and
policy, with episode seeds `seed + shard + k * num_shards` (never a seed in `used_seeds`), so no two
shards ever record the same seed. Finished attempts come back one by one as Ray streams the
actor's generator; the caller keeps or drops each and writes it through the same writer as a local
run (per-seed shard files, then one consolidation), so a lost node costs only its running episodes.

An actor that dies (or whose source raises) is restarted by Ray (`max_restarts`) and its source is
called again, `retries` times at most, with every seed seen so far marked used. A shard that fails
again is reported by `RayShardsFailed` once the other shards are exhausted or the caller stops.
"""

from __future__ import annotations

import platform
import threading
from collections.abc import Callable, Iterator
from functools import partial

from hifvla_ms.data.episode import EpisodeRecord
from hifvla_ms.distributed import describe_failure, init_ray, merge_streams, shard_resources, wait_until_alive

ACTOR_PREFIX = "hifvla-collect-shard-"


class RayShardsFailed(RuntimeError):
    """Every try of at least one collection shard failed."""


class AttemptSource:
    """The body of a collection actor (a plain class, so it is testable without Ray)."""

    def __init__(self, source: Callable[[int, int, set[int]], Iterator[EpisodeRecord]]):
        self.source = source

    def ready(self) -> bool:
        return True

    def run(self, shard: int, num_shards: int, used: set[int]) -> Iterator[tuple[str, EpisodeRecord]]:
        for record in self.source(shard, num_shards, used):
            yield platform.node(), record


def ray_attempts(
    source: Callable[[int, int, set[int]], Iterator[EpisodeRecord]],
    used: set[int],
    per_node: dict[str, int],
    address: str | None = None,
    num_shards: int = 2,
    backend: str = "cpu",
    num_envs: int = 1,
    retries: int = 1,
) -> Iterator[EpisodeRecord]:
    """Finished attempts of `num_shards` Ray actors, in arrival order; `per_node` counts them per node.

    Closing the generator (the caller has enough episodes) kills the actors.
    """
    import uuid

    ray = init_ray(address)
    actor_cls = ray.remote(AttemptSource)
    run_id = uuid.uuid4().hex[:8]
    actors = [
        actor_cls.options(
            name=f"{ACTOR_PREFIX}{run_id}-{i}",
            max_restarts=retries,
            max_task_retries=0,
            **shard_resources(backend, num_envs),
        ).remote(source)
        for i in range(num_shards)
    ]
    stop = threading.Event()
    seen = set(used)
    lock = threading.Lock()
    errors: list[str] = []

    def drive(index: int, actor, put) -> None:
        err = ""
        for attempt in range(retries + 1):
            if attempt and not wait_until_alive(ray, actor):
                break
            with lock:
                skip = set(seen)
            try:
                for ref in actor.run.remote(index, num_shards, skip):
                    node, record = ray.get(ref)
                    with lock:
                        if record.seed in seen:  # a retried shard redrew a seed already recorded
                            continue
                        seen.add(record.seed)
                    put((node, record))
                    if stop.is_set():
                        return
                return
            except Exception as exc:  # the actor or its node died, or the source raised
                if stop.is_set():
                    return
                err = describe_failure(index, exc)
        errors.append(err)

    try:
        for node, record in merge_streams([partial(drive, i, a) for i, a in enumerate(actors)]):
            per_node[node] = per_node.get(node, 0) + 1
            yield record
        if errors:
            raise RayShardsFailed("; ".join(errors))
    finally:
        stop.set()
        for actor in actors:
            ray.kill(actor)
