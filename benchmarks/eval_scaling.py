"""Evaluator throughput against the number of CPU env workers (N = 1, 2, 4), as ratios to N=1.

Runs the scripted expert on one task for a fixed set of suite seeds at each N and prints
episodes/min and env-steps/s (worker start-up excluded: it is timed separately), measured side by
side in one run. On a 2-core machine N=4 oversubscribes the cores: the ratio shows how much that
costs or gains.

    .venv/bin/python benchmarks/eval_scaling.py [--task PressButtonsInOrder-v1] [--episodes 8] [--obs state|rgb]
"""

from __future__ import annotations

import argparse
import time

from hifvla_ms.eval import EvalConfig, policy_factory, resolve_tasks
from hifvla_ms.evaluation.runner import run_task


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--task", default="PressButtonsInOrder-v1")
    parser.add_argument("--episodes", type=int, default=8)
    parser.add_argument("--envs", default="1,2,4")
    parser.add_argument("--video", action="store_true", help="render the base camera (rgb) as for videos")
    args = parser.parse_args()
    ((_, task_id, kwargs, seeds),) = resolve_tasks(
        EvalConfig(tasks=[args.task], episodes_per_task=args.episodes)
    )
    units = list(enumerate(seeds))
    rows = []
    for n in (int(x) for x in args.envs.split(",")):
        t0 = time.perf_counter()
        run = run_task(
            task_id,
            units,
            policy_factory("expert", task_id, 0),
            n,
            backend="cpu",
            env_kwargs=kwargs,
            video_indices=set(range(args.episodes)) if args.video else None,
        )
        total = time.perf_counter() - t0
        wall = run.timings.wall_s
        succ = sum(r.success_once for r in run.results) / len(run.results)
        rows.append((n, len(run.results) / wall * 60, run.timings.env_steps / wall, total - wall, succ))
    base = rows[0][1]
    print(
        f"\n{args.task}, expert, {args.episodes} episodes, CPU workers, obs={'rgb' if args.video else 'state'}"
    )
    print(
        f"{'N':>3} {'episodes/min':>12} {'env-steps/s':>11} {'vs N=1':>7} {'start-up s':>10} {'success':>8}"
    )
    for n, epm, sps, startup, succ in rows:
        print(f"{n:>3} {epm:>12.2f} {sps:>11.1f} {epm / base:>6.2f}x {startup:>10.1f} {succ:>8.0%}")


if __name__ == "__main__":
    main()
