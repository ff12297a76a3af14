"""The collection pipeline: scripted-expert demonstrations into a ManiSkill-compatible dataset.

`collect(CollectConfig(...))` is what `python -m hifvla_ms.collect`, the demo, the tests and the
benchmarks run. A TorchRL `Collector` drives the batched env (`hifvla_ms.envs.make_env`) with the
policy as a TensorDict module; finished episodes are written durably one by one (see
`hifvla_ms.data.writer`) and consolidated into `DIR/<task>.h5` + `DIR/<task>.json` at the end of
each task. With `ray` set, K Ray actors collect with disjoint seeds and stream their episodes to the
same writer (`hifvla_ms.data.ray_collect`). `CollectConfig`'s `flag(...)` fields are the CLI's
flags and the recipe keys (`collectors/*.toml`): their help and defaults are spelled only here.
"""

from __future__ import annotations

import json
import sys
import time
from collections.abc import Iterator
from dataclasses import asdict, dataclass, replace
from functools import partial
from pathlib import Path
from typing import Literal

import gymnasium as gym
import numpy as np
import torch
from tqdm import tqdm

from hifvla_ms.data.episode import EPISODE_INFO_KEYS, EpisodeBuilder, EpisodeRecord
from hifvla_ms.data.motion import MOTION_METHODS, attach_motion
from hifvla_ms.data.ray_collect import RayShardsFailed
from hifvla_ms.data.writer import DatasetWriter
from hifvla_ms.distributed import RayOptions, shard_backend
from hifvla_ms.flags import Backend, flag
from hifvla_ms.specs import expand_task_keys, resolve_task_key, task_file_stem

CONTROL_MODE = "pd_ee_delta_pose"
RENAMED_KEYS = {"num_episodes": "episodes_per_task"}  # old recipe key -> its name now (still read)


@dataclass
class CollectConfig(RayOptions):
    """One collection run. The `flag(...)` fields are `python -m hifvla_ms.collect`'s flags and the
    keys of a recipe's `[collect]` table."""

    tasks: list[str] = flag(
        default_factory=lambda: ["PressButtonsInOrder-v1"],
        name="--task",
        comma=True,
        help="task ids, comma-separated (Task-v1 or Task-v1:variant), or all",
    )
    episodes_per_task: int = flag(3, help="episodes kept per task", deprecated=("--num-episodes",))
    num_envs: int = flag(2, help="envs stepped together")
    backend: Backend = flag("auto", help="simulator (auto: the GPU where present)")
    obs: Literal["rgb", "state"] = flag("rgb", help="record camera images and state, or state only")
    cameras: list[str] = flag(
        default_factory=lambda: ["base", "hand"], comma=True, help="cameras recorded, comma-separated"
    )
    image_size: int = flag(128, help="camera images are this many pixels square")
    motion: str = flag(
        "mpeg4", choices=MOTION_METHODS, help="motion source of each kept episode's motion vectors"
    )
    seed: int = flag(0, help="first episode seed (the next ones follow it)")
    out: Path = flag(Path("outputs/collect"), help="dataset folder")
    resume: bool = flag(False, help="continue the dataset in --out to the requested count")
    keep_failed: bool = flag(False, help="keep the episodes that fail too")
    policy: Literal["expert", "random"] = flag(
        "expert", help="who acts: the task's scripted expert, or random"
    )
    expert_noise: float = flag(0.0, help="std of the Gaussian noise added to the expert's actions")
    max_attempts_factor: int = flag(
        3, help="give up on a task after episodes-per-task * factor + num-envs attempts"
    )
    exact_reset: bool = flag(
        False, help="rebuild the PhysX scene per episode (CPU): same seed, same episode whatever ran before"
    )
    frames_per_env_per_batch: int = flag(16, help="steps of each env in one TorchRL collector batch")

    def __post_init__(self) -> None:
        self.tasks = expand_task_keys(self.tasks)  # "all" -> every registered task
        self.out = Path(self.out)  # a recipe gives a string

    def validate(self) -> None:
        for t in self.tasks:
            resolve_task_key(t)  # unknown ids and variants are errors naming the known ones
        if self.episodes_per_task < 1 or self.num_envs < 1:
            raise ValueError("--episodes-per-task and --num-envs must be >= 1")
        if self.motion not in MOTION_METHODS:
            raise ValueError(f"--motion must be one of {MOTION_METHODS}, got {self.motion!r}")
        if self.obs == "state" and self.motion != "none":
            raise ValueError(
                "--obs state records no images, so motion vectors cannot be computed: add --motion none"
            )
        if self.policy not in ("expert", "random"):
            raise ValueError(f"--policy must be 'expert' or 'random', got {self.policy!r}")
        if self.policy == "expert":
            from hifvla_ms.experts import EXPERTS

            for t in self.tasks:
                task_id, _ = resolve_task_key(t)
                if task_id not in EXPERTS:
                    raise ValueError(
                        f"no scripted expert for {task_id}; experts exist for {', '.join(sorted(EXPERTS))} "
                        "(or collect it with --policy random)"
                    )
        self.check_ray()  # RayUnavailableError says how to install it


class SeedSchedule:
    """Episode seeds `base, base+stride, ...` in reset order, skipping seeds a previous run already used.

    Ray shard i of k uses `base + i` with stride k, so no two shards ever draw the same seed."""

    def __init__(self, base: int, used: set[int], stride: int = 1):
        self.next = base
        self.used = used
        self.stride = stride

    def __call__(self, count: int) -> np.ndarray:
        out = []
        while len(out) < count:
            if self.next not in self.used:
                out.append(self.next)
                self.used.add(self.next)
            self.next += self.stride
        return np.asarray(out, dtype=np.int64)


def _policy_class(cfg: CollectConfig) -> type:
    from hifvla_ms.policies import ExpertPolicy, RandomPolicy

    return ExpertPolicy if cfg.policy == "expert" else RandomPolicy


def _make_policy(cfg: CollectConfig, task_id: str, num_envs: int, device: torch.device):
    policy_class = _policy_class(cfg)
    if cfg.policy == "expert":
        return policy_class(
            task_id, num_envs=num_envs, noise_std=cfg.expert_noise, seed=cfg.seed, device=device
        )
    return policy_class(num_envs=num_envs, seed=cfg.seed)


def env_info(
    cfg: CollectConfig,
    task_id: str,
    max_episode_steps: int | None,
    sim_backend: str,
    task_kwargs: dict | None = None,
) -> dict:
    """RecordEpisode's `env_info`: what `gym.make` needs to rebuild the env for replay."""
    return dict(
        env_id=task_id,
        env_kwargs=dict(
            obs_mode=cfg.obs,
            control_mode=CONTROL_MODE,
            sim_backend=sim_backend,
            render_mode="rgb_array",
            sensor_configs=dict(width=cfg.image_size, height=cfg.image_size),
            **(task_kwargs or {}),
        ),
        max_episode_steps=max_episode_steps,
    )


def open_task_env(cfg: CollectConfig, task_key: str, schedule: SeedSchedule | None = None):
    """The batched env of `task_key` as collection records it (env states on), seeds from `schedule`."""
    from hifvla_ms.envs import make_env

    task_id, task_kwargs = resolve_task_key(task_key)
    env = make_env(
        task_id,
        num_envs=cfg.num_envs,
        backend=cfg.backend,
        obs=cfg.obs,
        cameras=tuple(cfg.cameras),
        image_size=cfg.image_size,
        control_mode=CONTROL_MODE,
        seed=cfg.seed,
        record_env_states=True,
        # of `info`, what the policy and the episode records read
        info_keys=_policy_class(cfg).requirements.env_info_keys(),
        optional_info_keys=EPISODE_INFO_KEYS,
        exact_reset=cfg.exact_reset,
        **task_kwargs,
    )
    if schedule is not None:
        env.set_seed_schedule(schedule)
    return env


def iter_attempts(cfg: CollectConfig, task_id: str, env, stats: dict) -> Iterator[list[EpisodeRecord]]:
    """The attempts of the policy on `env` that finish in each batch of a TorchRL `Collector`, in the
    order they end. `stats["env_steps"]` counts the steps taken. Closing the generator stops it."""
    from torchrl.collectors import Collector

    policy = _make_policy(cfg, task_id, cfg.num_envs, env.device)
    builders = [
        EpisodeBuilder(
            task_id, CONTROL_MODE, tuple(cfg.cameras) if cfg.obs == "rgb" else (), cfg.obs == "state"
        )
        for _ in range(cfg.num_envs)
    ]
    collector = Collector(
        env,
        policy,
        frames_per_batch=cfg.num_envs * cfg.frames_per_env_per_batch,
        total_frames=-1,
        # Each step's data goes to the CPU once, batched over envs (a no-op on the CPU
        # backend), so the per-env episode assembly below never reads device tensors.
        storing_device="cpu",
        auto_register_policy_transforms=False,
    )
    try:
        for batch in collector:
            n_env, n_t = batch.batch_size[:2]
            stats["env_steps"] = stats.get("env_steps", 0) + n_env * n_t
            records = [builders[i].add(batch[i, t]) for t in range(n_t) for i in range(n_env)]
            yield [r for r in records if r is not None]
    finally:
        collector.shutdown()


def shard_attempts(
    cfg: CollectConfig, task_key: str, shard: int, num_shards: int, used: set[int]
) -> Iterator[EpisodeRecord]:
    """The attempts of Ray shard `shard` of `num_shards` (runs inside its actor): its own env with
    seeds `cfg.seed + shard + k * num_shards` not in `used`; kept episodes get their motion here."""
    task_id, _ = resolve_task_key(task_key)
    env = open_task_env(
        replace(cfg, backend=shard_backend(cfg.backend)),
        task_key,
        SeedSchedule(cfg.seed + shard, set(used), stride=num_shards),
    )
    try:
        for batch in iter_attempts(cfg, task_id, env, {}):
            for record in batch:
                if record.succeeded or cfg.keep_failed:
                    attach_motion(record, tuple(cfg.cameras) if cfg.obs == "rgb" else (), cfg.motion)
                yield record
    finally:
        env.close()


def collect_task(cfg: CollectConfig, task_key: str) -> dict:
    """Collect `cfg.episodes_per_task` kept episodes of `task_key` (`Task-v1` or `Task-v1:variant`) into
    `cfg.out/<stem>.h5`; return its summary. With `cfg.ray` set, the attempts run on Ray shards."""
    out = Path(cfg.out)
    task_id, task_kwargs = resolve_task_key(task_key)
    stem = task_file_stem(task_key)
    h5_path = out / f"{stem}.h5"
    shard_dir = out / ".shards" / stem
    if not cfg.resume and (h5_path.exists() or any(shard_dir.glob("seed_*.h5"))):
        raise FileExistsError(
            f"{out} already holds episodes of {task_id}; pass --resume to continue that dataset, "
            "or choose another --out"
        )
    env = None if cfg.ray is not None else open_task_env(cfg, task_key)
    backend = shard_backend(cfg.backend) if env is None else env.backend
    writer = DatasetWriter(
        out,
        task_id,
        env_info(
            cfg,
            task_id,
            env.max_episode_steps if env is not None else gym.spec(task_id).max_episode_steps,
            "physx_cuda" if backend == "gpu" else "physx_cpu",
            task_kwargs,
        ),
        meta=dict(collect_config={k: str(v) if isinstance(v, Path) else v for k, v in asdict(cfg).items()}),
        name=stem,
    )
    if cfg.resume:
        writer.consolidate()  # absorb episodes a killed run left in shards
    attempts_log = writer.attempts()
    kept_seeds = writer.kept_seeds()
    used = writer.used_seeds()
    attempt = max([a["attempt"] for a in attempts_log], default=-1) + 1
    kept = len(kept_seeds)
    max_attempts = cfg.episodes_per_task * cfg.max_attempts_factor + cfg.num_envs
    stats: dict = {"env_steps": 0}
    per_node: dict[str, int] = {}
    new_attempts = successes = 0
    motion_s = 0.0
    t0 = time.perf_counter()
    bar = tqdm(
        total=cfg.episodes_per_task,
        initial=min(kept, cfg.episodes_per_task),
        desc=f"{task_id:<24}",
        unit="ep",
        dynamic_ncols=True,
        file=sys.stderr,
    )
    source = None
    try:
        if kept < cfg.episodes_per_task:
            if env is not None:
                env.set_seed_schedule(SeedSchedule(cfg.seed, used))
                source = iter_attempts(cfg, task_id, env, stats)
                batches = source
            else:
                from hifvla_ms.data.ray_collect import ray_attempts

                source = ray_attempts(
                    partial(shard_attempts, cfg, task_key),
                    used,
                    per_node,
                    backend=cfg.backend,
                    num_envs=cfg.num_envs,
                    **cfg.ray_kwargs(),
                )
                batches = ([record] for record in source)  # a Ray shard's episodes arrive one by one
            for batch in batches:
                for record in batch:
                    if env is None:
                        stats["env_steps"] += len(record.actions)
                    keep = record.succeeded or cfg.keep_failed
                    successes += record.succeeded
                    new_attempts += 1
                    written = keep and kept < cfg.episodes_per_task
                    if written:
                        m0 = time.perf_counter()
                        if not record.motion:  # Ray shards attach motion on their node
                            attach_motion(record, tuple(cfg.cameras) if cfg.obs == "rgb" else (), cfg.motion)
                        motion_s += time.perf_counter() - m0
                        writer.write_episode(record, attempt)
                        kept += 1
                        bar.update(1)
                    dropped = None if written else ("quota" if keep else "failed")
                    writer.log_attempt(record.seed, attempt, record.succeeded, written, dropped)
                    attempt += 1
                bar.set_postfix(
                    success=f"{successes / max(new_attempts, 1):.0%}",
                    steps_s=f"{stats['env_steps'] / (time.perf_counter() - t0):.1f}",
                )
                if kept >= cfg.episodes_per_task or new_attempts >= max_attempts:
                    break
    except RayShardsFailed as exc:  # what the other shards delivered is written; --resume goes on
        print(f"warning: {task_key}: Ray collection shards failed: {exc}", file=sys.stderr)
    finally:
        bar.close()
        if source is not None:
            source.close()
        if env is not None:
            env.close()
    env_steps = stats["env_steps"]
    total = writer.consolidate()
    wall = time.perf_counter() - t0
    if kept < cfg.episodes_per_task:
        print(
            f"warning: {task_id}: only {kept}/{cfg.episodes_per_task} episodes kept after {new_attempts} attempts "
            f"(success {successes / max(new_attempts, 1):.0%}); raise max_attempts_factor or check the policy",
            file=sys.stderr,
        )
    return dict(
        task=task_key,
        episodes=total,
        requested=cfg.episodes_per_task,
        attempts=new_attempts,
        success_rate=round(successes / new_attempts, 4) if new_attempts else None,
        env_steps=env_steps,
        wall_s=round(wall, 2),
        env_steps_per_s=round(env_steps / wall, 2) if wall else None,
        episodes_per_min=round(new_attempts / wall * 60, 2) if wall else None,
        motion_s=round(motion_s, 3),
        per_node=per_node or None,  # attempts per Ray node
        path=str(h5_path),
    )


def collect(cfg: CollectConfig) -> dict:
    """Run a whole collection (every task in turn); write and return `DIR/summary.json`."""
    cfg.validate()
    out = Path(cfg.out)
    out.mkdir(parents=True, exist_ok=True)
    summary_path = out / "summary.json"
    previous = (
        json.loads(summary_path.read_text()).get("tasks", {}) if summary_path.exists() and cfg.resume else {}
    )
    tasks = dict(previous)
    for task_id in cfg.tasks:
        tasks[task_id] = collect_task(cfg, task_id)
        summary = dict(
            config={k: str(v) if isinstance(v, Path) else v for k, v in asdict(cfg).items()}, tasks=tasks
        )
        tmp = summary_path.with_suffix(".json.tmp")
        tmp.write_text(json.dumps(summary, indent=2))
        tmp.replace(summary_path)
    return json.loads(summary_path.read_text())


def format_summary(summary: dict) -> str:
    rows = [
        f"{'task':<26} {'episodes':>8} {'attempts':>8} {'success':>8} {'steps/s':>8} {'ep/min':>7} {'motion s':>8}"
    ]
    for t in summary["tasks"].values():
        sr = "-" if t["success_rate"] is None else f"{t['success_rate']:.0%}"
        rows.append(
            f"{t['task']:<26} {t['episodes']:>8} {t['attempts']:>8} {sr:>8} {t['env_steps_per_s'] or 0:>8.1f} "
            f"{t['episodes_per_min'] or 0:>7.1f} {t['motion_s']:>8.2f}"
        )
    return "\n".join(rows)


def short_tasks(summary: dict) -> list[str]:
    """The tasks of a summary that kept fewer episodes than requested."""
    return [t["task"] for t in summary["tasks"].values() if t["episodes"] < t["requested"]]
