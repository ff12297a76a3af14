"""What building only the requested cameras saves: evaluation and collection with `base` only.

"all cameras" is the old behaviour: the task builds (and so renders) both `base` and `hand` at
every step although only `base` is read; "requested only" builds `base` alone (the default now).
Both run in this one process, alternating, `--repeats` times each, so machine noise hits both
alike; it prints medians and the ratio.

- env step: one in-process env stepping `--steps` zero actions (no workers, no policy);
- eval: `run_task` with the scripted expert asking for RGB from `base` (as an RGB policy would),
  `--episodes` episodes on `--num-envs` CPU workers, capped at `--steps` steps each;
- collect: `collect_task` with the expert, `--cameras base`, no motion, `--episodes` kept episodes.

Both figures are env-steps/s of stepping (worker start-up excluded).

    HEAVY_WHOLE=1 /work/tools/heavy .venv/bin/python benchmarks/camera_cost.py [--image-size 128]
"""

from __future__ import annotations

import argparse
import statistics
import tempfile
import time
from dataclasses import replace
from pathlib import Path

import hifvla_ms.collection.pipeline as collect_mod
from hifvla_ms.evaluation.runner import run_task
from hifvla_ms.policies import ExpertPolicy

ALL_CAMERAS = {"obs_cameras": ("base", "hand")}  # task kwarg: what every run built before the fix


def eval_steps_per_s(
    task: str, episodes: int, num_envs: int, steps: int, image_size: int, build_all: bool
) -> float:
    class RgbExpert(ExpertPolicy):
        requirements = replace(ExpertPolicy.requirements, obs="rgb", cameras=("base",), image_size=image_size)

    units = [(i, 1000 + i) for i in range(episodes)]
    run = run_task(
        task,
        units,
        lambda n: RgbExpert(task, num_envs=n),
        num_envs=num_envs,
        backend="cpu",
        max_episode_steps=steps,
        env_kwargs=ALL_CAMERAS if build_all else None,
    )
    return run.timings.env_steps / run.timings.wall_s  # stepping only: env start-up is not in wall_s


def sim_steps_per_s(task: str, steps: int, image_size: int, build_all: bool) -> float:
    """One in-process env (no workers, no policy): what the camera costs per step by itself."""
    import numpy as np

    from hifvla_ms.envs.sim import ManiSkillSim, SimConfig

    cfg = SimConfig(
        task, obs="rgb", cameras=("base",), image_size=image_size, env_kwargs=ALL_CAMERAS if build_all else {}
    )
    sim = ManiSkillSim(cfg)
    try:
        sim.reset(np.array([0]))
        action = np.zeros((1, len(sim.action_low)), dtype=np.float32)
        sim.step(action)  # warm-up
        t0 = time.perf_counter()
        for _ in range(steps):
            sim.step(action)
        return steps / (time.perf_counter() - t0)
    finally:
        sim.close()


def collect_steps_per_s(task: str, episodes: int, num_envs: int, image_size: int, build_all: bool) -> float:
    resolve = collect_mod.resolve_task_key

    def with_all_cameras(key: str):  # the old build: the task gets obs_cameras=("base", "hand")
        task_id, kwargs = resolve(key)
        return task_id, {**kwargs, **(ALL_CAMERAS if build_all else {})}

    with tempfile.TemporaryDirectory() as tmp:
        cfg = collect_mod.CollectConfig(
            tasks=[task],
            episodes_per_task=episodes,
            num_envs=num_envs,
            backend="cpu",
            cameras=["base"],
            image_size=image_size,
            motion="none",
            out=Path(tmp),
        )
        collect_mod.resolve_task_key = with_all_cameras
        try:
            summary = collect_mod.collect_task(cfg, task)
        finally:
            collect_mod.resolve_task_key = resolve
    return summary["env_steps_per_s"]


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--task", default="PressButtonsInOrder-v1")
    parser.add_argument("--episodes", type=int, default=2)
    parser.add_argument("--num-envs", type=int, default=2)
    parser.add_argument("--steps", type=int, default=60, help="eval episode cap")
    parser.add_argument("--image-size", type=int, default=128)
    parser.add_argument("--repeats", type=int, default=2)
    args = parser.parse_args()
    got: dict[tuple[str, bool], list[float]] = {}
    for _ in range(args.repeats):
        for build_all in (True, False):
            got.setdefault(("env step", build_all), []).append(
                sim_steps_per_s(args.task, args.steps, args.image_size, build_all)
            )
            got.setdefault(("eval", build_all), []).append(
                eval_steps_per_s(
                    args.task, args.episodes, args.num_envs, args.steps, args.image_size, build_all
                )
            )
            got.setdefault(("collect", build_all), []).append(
                collect_steps_per_s(args.task, args.episodes, args.num_envs, args.image_size, build_all)
            )
    print(
        f"\n{args.task}, CPU backend, N={args.num_envs} workers, {args.image_size} px, base camera read; "
        f"medians of {args.repeats} alternating runs"
    )
    print(f"{'pipeline':<8} {'all cameras':>12} {'requested only':>15} {'speed-up':>9}   (env-steps/s)")
    for pipeline in ("env step", "eval", "collect"):
        before = statistics.median(got[(pipeline, True)])
        after = statistics.median(got[(pipeline, False)])
        print(f"{pipeline:<8} {before:>12.1f} {after:>15.1f} {after / before:>8.2f}x")


if __name__ == "__main__":
    main()
