"""Scripted-expert success rates per task on physx_cpu (state obs), one env, fixed seeds.

    OMP_NUM_THREADS=1 python benchmarks/expert_success.py --episodes 100 --seed 0

Prints per task: success rate, failure reasons, mean episode length (steps) and control steps/s,
then a Markdown table for tasks/README.md. ``--images-dir tasks/images --episodes 0`` only writes
each task's first base-camera frame (seed 0, 256 px) as ``<dir>/<task>.png``.
"""

from __future__ import annotations

import argparse
import time
from collections import Counter
from pathlib import Path

import gymnasium as gym
import numpy as np
from PIL import Image

import hifvla_ms.envs.tasks  # noqa: F401  (registers the task ids)
from hifvla_ms.envs.tasks.base import FAIL_REASON_NAMES
from hifvla_ms.experts import EXPERTS, make_expert
from hifvla_ms.experts.base import rollout_expert
from hifvla_ms.specs import resolve_task_key


def benchmark_task(task_id: str, episodes: int, seed: int, noise_std: float = 0.0, **env_kwargs) -> dict:
    """Roll the task's expert over seeds ``seed .. seed + episodes - 1``; return summary stats."""
    env = gym.make(task_id, obs_mode="state", sim_backend="physx_cpu", num_envs=1, **env_kwargs)
    expert = make_expert(task_id, num_envs=1, noise_std=noise_std, seed=seed)
    results, failed_seeds = [], []
    start = time.perf_counter()
    for s in range(seed, seed + episodes):
        result = rollout_expert(env, expert, seed=s)
        results.append(result)
        if not result["success"]:
            failed_seeds.append(s)
    elapsed = time.perf_counter() - start
    env.close()
    steps = sum(r["length"] for r in results)
    reasons = Counter(
        FAIL_REASON_NAMES.get(r["fail_reason"], str(r["fail_reason"])) if r["fail"] else "timeout"
        for r in results
        if not r["success"]
    )
    successful = [r["length"] for r in results if r["success"]]
    return dict(
        task=task_id,
        episodes=episodes,
        success_rate=sum(r["success"] for r in results) / episodes,
        failures=dict(reasons),
        failed_seeds=failed_seeds,
        mean_length=steps / episodes,
        mean_success_length=sum(successful) / max(len(successful), 1),
        max_success_length=max(successful, default=0),
        steps_per_s=steps / elapsed,
    )


def save_first_frame(task_id: str, path: Path, seed: int = 0, size_px: int = 256) -> np.ndarray:
    """Render the base camera after ``reset(seed)`` and save it as a PNG; returns the frame."""
    env = gym.make(
        task_id, obs_mode="rgb", sim_backend="physx_cpu", sensor_configs=dict(width=size_px, height=size_px)
    )
    obs, _ = env.reset(seed=seed)
    frame = obs["sensor_data"]["base"]["rgb"][0].cpu().numpy()
    env.close()
    path.parent.mkdir(parents=True, exist_ok=True)
    Image.fromarray(frame).save(path)
    return frame


def main(argv: list[str] | None = None) -> list[dict]:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument(
        "--tasks",
        nargs="*",
        default=sorted(EXPERTS),
        help="task ids or Task-v1:variant keys (default: all experts)",
    )
    parser.add_argument("--episodes", type=int, default=100)
    parser.add_argument("--seed", type=int, default=0, help="first episode seed")
    parser.add_argument("--noise-std", type=float, default=0.0, help="Gaussian action noise of the expert")
    parser.add_argument("--images-dir", type=Path, default=None, help="also save first frames here")
    args = parser.parse_args(argv)
    rows = []
    for key in args.tasks:
        task_id, env_kwargs = resolve_task_key(key)  # the suite's env kwargs, variant applied
        if args.images_dir is not None:
            save_first_frame(task_id, args.images_dir / f"{task_id}.png")
        if args.episodes <= 0:
            continue
        row = benchmark_task(task_id, args.episodes, args.seed, args.noise_std, **env_kwargs)
        row["task"] = key
        rows.append(row)
        print(
            f"{key}: success {row['success_rate']:.1%} over {row['episodes']} seeds, "
            f"failures {row['failures']} (seeds {row['failed_seeds']}), mean length {row['mean_length']:.1f} "
            f"(successful: mean {row['mean_success_length']:.1f}, max {row['max_success_length']}), "
            f"{row['steps_per_s']:.0f} steps/s",
            flush=True,
        )
    if not rows:
        return rows
    print("\n| task | success | mean length (steps) | max successful length | steps/s |")
    print("|---|---|---|---|---|")
    for row in rows:
        print(
            f"| {row['task']} | {row['success_rate']:.0%} | {row['mean_length']:.1f} | "
            f"{row['max_success_length']} | {row['steps_per_s']:.0f} |"
        )
    return rows


if __name__ == "__main__":
    main()
