"""Evaluator throughput against the number of CPU env workers (N = 1, 2, 4), as ratios to N=1.

Runs the scripted expert on one task for a fixed set of suite seeds at each N and prints
episodes/min and env-steps/s (worker start-up excluded: it is timed separately), measured side by
side in one run. On a 2-core machine N=4 oversubscribes the cores: the ratio shows how much that
costs or gains.

    .venv/bin/python benchmarks/eval_scaling.py [--task PressButtonsInOrder-v1] [--episodes 8] [--obs state|rgb]
        [--ray-shards 1,2 --ray-envs 2]

With `--ray-shards`, a second table: the whole `evaluate()` call (env start-up included, results
written) on a local Ray instance with 1 and 2 shards against the in-process evaluator, all with
the same total number of envs (`--ray-envs`, split over the shards). Ray's own start-up
(`ray.init`) is timed apart; the overhead ratio is Ray wall time / in-process wall time.
"""

from __future__ import annotations

import argparse
import time

from hifvla_ms.evaluation.pipeline import EvalConfig, policy_factory, resolve_tasks
from hifvla_ms.evaluation.runner import run_task


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--task", default="PressButtonsInOrder-v1")
    parser.add_argument("--episodes", type=int, default=8)
    parser.add_argument("--envs", default="1,2,4")
    parser.add_argument("--video", action="store_true", help="render the base camera (rgb) as for videos")
    parser.add_argument("--ray-shards", default="", help="e.g. 1,2: add the Ray table (needs hifvla-ms[ray])")
    parser.add_argument("--ray-envs", type=int, default=2, help="total envs of each Ray-table row")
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

    if args.ray_shards:
        ray_table(args.task, args.episodes, args.ray_envs, [int(x) for x in args.ray_shards.split(",")])


def ray_table(task: str, episodes: int, total_envs: int, shard_counts: list[int]) -> None:
    """In-process `evaluate` against `--ray` with each shard count, the same total envs, side by side."""
    import tempfile
    from pathlib import Path

    from hifvla_ms.distributed import require_ray
    from hifvla_ms.evaluation.pipeline import evaluate

    ray = require_ray()
    t0 = time.perf_counter()
    ray.init(num_cpus=max(total_envs, max(shard_counts)), include_dashboard=False, log_to_driver=False)
    init_s = time.perf_counter() - t0
    layouts = [("in-process", None, 1, total_envs)]
    layouts += [(f"ray {k} shard{'s' * (k > 1)}", "local", k, total_envs // k) for k in shard_counts]
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for i, (label, address, shards, envs) in enumerate(layouts):
            cfg = EvalConfig(
                policy="expert",
                tasks=[task],
                episodes_per_task=episodes,
                num_envs=envs,
                backend="cpu",
                out=Path(tmp) / f"run{i}",
                ray=address,
                ray_shards=shards,
            )
            t0 = time.perf_counter()
            res = evaluate(cfg)
            wall = time.perf_counter() - t0
            rows.append((label, shards, envs, res["overall"]["episodes"] / wall * 60, wall, res["overall"]))
    ray.shutdown()
    base_wall, base_overall = rows[0][4], rows[0][5]
    print(
        f"\n{task}, expert, {episodes} episodes, {total_envs} envs in total, whole evaluate() incl. start-up"
    )
    print(f"ray.init (local instance): {init_s:.1f} s, not counted below")
    print(
        f"{'layout':<14} {'shards':>6} {'envs/shard':>10} {'episodes/min':>12} {'wall s':>7} {'overhead':>8} same"
    )
    for label, shards, envs, epm, wall, overall in rows:
        same = "yes" if overall == base_overall else "NO"
        print(
            f"{label:<14} {shards:>6} {envs:>10} {epm:>12.2f} {wall:>7.1f} {wall / base_wall:>7.2f}x {same}"
        )


if __name__ == "__main__":
    main()
