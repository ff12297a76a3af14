"""What `exact_reset=True` costs, and what it buys: expert episodes on one CPU env, side by side.

For each mode (default, exact_reset) it runs the scripted expert on seeds A, B, S in one env
worker and on S alone in a fresh worker, and prints the max |action difference| for seed S
(0 means the seed reproduces whatever ran before), the median reset time and the env-steps/s
of the whole run, and the exact/default ratios.

    .venv/bin/python benchmarks/exact_reset.py [--task PressButtonsInOrder-v1] [--obs state|rgb]
"""

from __future__ import annotations

import argparse
import statistics
import time

import numpy as np
import torch


def run(task: str, seeds: list[int], obs: str, exact: bool) -> tuple[list[np.ndarray], list[float], float]:
    """(actions per episode, reset seconds per episode, env-steps/s) of the expert on `seeds`."""
    from hifvla_ms.envs import make_env
    from hifvla_ms.policies import ExpertPolicy

    env = make_env(task, num_envs=1, backend="cpu", obs=obs, image_size=128, seed=0, exact_reset=exact)
    try:
        queue = iter(seeds)
        env.set_seed_schedule(lambda n: np.array([next(queue) for _ in range(n)]))
        policy = ExpertPolicy(task, num_envs=1)
        actions, resets, steps = [], [], 0
        t_all = time.perf_counter()
        for _ in seeds:
            t0 = time.perf_counter()
            td = env.reset()
            resets.append(time.perf_counter() - t0)
            rollout = env.rollout(1000, policy, tensordict=td, auto_reset=False, break_when_any_done=True)
            actions.append(rollout["action"].reshape(-1, rollout["action"].shape[-1]).numpy())
            steps += rollout.batch_size[-1]
        return actions, resets, steps / (time.perf_counter() - t_all)
    finally:
        env.close()


def max_diff(a: np.ndarray, b: np.ndarray) -> float:
    if a.shape != b.shape:
        return float("inf")
    return float(np.abs(a - b).max())


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--task", default="PressButtonsInOrder-v1")
    parser.add_argument("--obs", default="state", choices=("state", "rgb"))
    parser.add_argument("--seeds", default="3,4,7", help="A,B,S: S is compared fresh vs after A and B")
    args = parser.parse_args()
    torch.set_num_threads(1)
    seeds = [int(s) for s in args.seeds.split(",")]
    rows = {}
    for mode, exact in (("default", False), ("exact_reset", True)):
        after, resets, rate = run(args.task, seeds, args.obs, exact)
        fresh, _, _ = run(args.task, seeds[-1:], args.obs, exact)
        rows[mode] = dict(
            diff=max_diff(fresh[0], after[-1]), reset_ms=1000 * statistics.median(resets), rate=rate
        )
        print(
            f"{mode:<12} seed {seeds[-1]} fresh vs after {seeds[:-1]}: max |action diff| {rows[mode]['diff']:.3g}; "
            f"reset median {rows[mode]['reset_ms']:.1f} ms; {rate:.1f} env-steps/s ({args.task}, obs={args.obs})"
        )
    d, e = rows["default"], rows["exact_reset"]
    print(
        f"exact_reset / default: reset time x{e['reset_ms'] / d['reset_ms']:.2f}, env-steps/s x{e['rate'] / d['rate']:.2f}"
    )


if __name__ == "__main__":
    main()
