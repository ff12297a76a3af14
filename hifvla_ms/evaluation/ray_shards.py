"""Evaluation shards as Ray actors: each runs its episode units on its own batched env.

The driver cuts the units into `num_shards` shards the way `--shard i/k` does (unit j goes to shard
j mod k), starts one actor per shard with the resources its backend needs (`num_gpus=1` for a GPU
shard, `num_cpus=num_envs` for a CPU shard: one worker process per env), and calls the actor's
`run` as a streaming generator. Each finished episode travels back as soon as it ends, and the
driver hands it to `on_episode` (in `evaluate`, the durable `episodes.jsonl`), so a lost node loses
only the episodes it was running. The policy is built inside the actor by `make_policy_for(task_id)`
(a checkpoint path the cluster can see, or a `ws://` server), never shipped from the driver.

Failures: actors are created with Ray's `max_restarts=retries`. When a shard's call fails (its
actor or node died, or the env raised), the driver resubmits only the units of that shard not yet
reported, up to `retries` times; Ray's own task retry (`max_task_retries`) is left at 0 because it
would rerun the whole call, episodes already on record included. Units still missing after the last
try come back as episodes with reason `infra_error` and the error in `detail`: they are counted and
reported, never dropped, and `--resume` reruns them.

Layout: a unit's seed is fixed by the suite and each env is reset with it, so Ray adds no
difference of its own: K Ray shards give the per-episode outcomes of the same K-way split run by
hand with `--shard`, and one shard those of the in-process run (tests/test_eval_ray.py). Across
different shard counts, physx_cpu itself can move a subgoal step by one (a worker that ran other
episodes first drifts slightly; ManiSkill's maintainers say the same of its determinism).
"""

from __future__ import annotations

import queue
import threading
import uuid
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from functools import partial

from hifvla_ms.distributed import (
    describe_failure,
    init_ray,
    merge_streams,
    shard_backend,
    shard_resources,
    wait_until_alive,
)
from hifvla_ms.evaluation.durable import INFRA_ERROR, task_segment
from hifvla_ms.evaluation.runner import EpisodeResult

ACTOR_PREFIX = "hifvla-eval-shard-"  # actors are named PREFIX<run id>-<shard index>


@dataclass
class TaskUnits:
    """One task row's share of a shard: the row key, the env to build and the (seed index, seed) units."""

    key: str
    task_id: str
    env_kwargs: dict
    units: list[tuple[int, int]]


def split_shards(work: list[TaskUnits], num_shards: int) -> list[list[TaskUnits]]:
    """Cut the units into `num_shards` shards round-robin over the flattened unit list (as `--shard i/k`)."""
    flat = [(row, u) for row in work for u in row.units]
    shards: list[list[TaskUnits]] = []
    for i in range(num_shards):
        mine: dict[str, TaskUnits] = {}
        for row, u in flat[i::num_shards]:
            mine.setdefault(row.key, TaskUnits(row.key, row.task_id, row.env_kwargs, [])).units.append(u)
        if mine:
            shards.append(list(mine.values()))
    return shards


class ShardRunner:
    """The body of a shard actor (plain class, so it is testable without Ray)."""

    def __init__(self, make_policy_for: Callable, run_kwargs: dict):
        self.make_policy_for = make_policy_for
        self.run_kwargs = run_kwargs

    def ready(self) -> bool:
        return True

    def run(self, rows: list[TaskUnits]) -> Iterator[tuple[str, str, dict]]:
        """Yield ("episode", row key, EpisodeResult dict) as episodes finish, and ("segment", key, line)
        after each task row. `run_task` reports through a callback, so it runs in a thread here."""
        from hifvla_ms.evaluation.runner import run_task

        out: queue.Queue = queue.Queue()
        done = object()

        def work() -> None:
            try:
                for row in rows:
                    run = run_task(
                        row.task_id,
                        row.units,
                        self.make_policy_for(row.task_id),
                        env_kwargs=row.env_kwargs,
                        on_episode=lambda res, key=row.key: out.put(("episode", key, res.to_dict())),
                        **self.run_kwargs,
                    )
                    out.put(
                        (
                            "segment",
                            row.key,
                            task_segment(row.key, run.timings, len(run.results), env=run.env_info),
                        )
                    )
            except BaseException as exc:  # re-raised in the generator, where Ray reports it
                out.put(exc)
            finally:
                out.put(done)

        thread = threading.Thread(target=work, daemon=True)
        thread.start()
        while (item := out.get()) is not done:
            if isinstance(item, BaseException):
                raise item
            yield item
        thread.join()


def run_shards(
    work: list[TaskUnits],
    make_policy_for: Callable,
    run_kwargs: dict,
    on_episode: Callable[[str, EpisodeResult], None],
    on_segment: Callable[[dict], None],
    address: str | None = None,
    num_shards: int = 2,
    backend: str = "cpu",
    num_envs: int = 1,
    retries: int = 1,
) -> None:
    """Run `work` as `num_shards` Ray actors; stream every episode to `on_episode(row key, result)`.

    `address`: None or "local" starts (or reuses) a local Ray instance; `auto` or `ray://HOST:PORT` joins a
    cluster. `on_episode`/`on_segment` are called on the calling thread only, so they may write files.
    """
    ray = init_ray(address)
    remote_cls = ray.remote(ShardRunner)
    shards = split_shards(work, num_shards)
    run_id = uuid.uuid4().hex[:8]
    actors = [
        remote_cls.options(
            name=f"{ACTOR_PREFIX}{run_id}-{i}",
            max_restarts=retries,
            max_task_retries=0,
            **shard_resources(backend, num_envs),
        ).remote(make_policy_for, {**run_kwargs, "num_envs": num_envs, "backend": shard_backend(backend)})
        for i in range(len(shards))
    ]

    def drive(index: int, actor, rows: list[TaskUnits], put) -> None:
        pending = {(row.key, idx): seed for row in rows for idx, seed in row.units}
        error = ""
        for attempt in range(retries + 1):
            if attempt and not wait_until_alive(ray, actor):
                break  # the actor is gone for good: the rest are infra errors
            todo = [
                TaskUnits(r.key, r.task_id, r.env_kwargs, [u for u in r.units if (r.key, u[0]) in pending])
                for r in rows
            ]
            try:
                for ref in actor.run.remote([r for r in todo if r.units]):
                    kind, key, doc = ray.get(ref)
                    if kind == "episode" and pending.pop((key, doc["seed_index"]), None) is None:
                        continue  # already reported by an earlier try
                    put((kind, key, doc))
                if not pending:
                    break
            except Exception as exc:  # the actor or its node died, or the shard raised: retry the rest
                error = describe_failure(index, exc)
                if attempt < retries:
                    put(("segment", None, dict(kind="retry", shard=index, error=error)))
        for (key, idx), seed in sorted(pending.items()):
            res = EpisodeResult(task=key, seed_index=idx, seed=seed, reason=INFRA_ERROR, detail=error)
            put(("episode", key, res.to_dict()))

    try:
        drivers = [partial(drive, i, a, rows) for i, (a, rows) in enumerate(zip(actors, shards, strict=True))]
        for kind, key, doc in merge_streams(drivers):
            if kind == "episode":
                on_episode(key, EpisodeResult.from_dict(doc))
            else:
                on_segment(doc)
    finally:
        for actor in actors:
            ray.kill(actor)
