"""Collection throughput on the CPU: N=1 vs N=2 workers, with and without motion extraction.

For each configuration it runs a real collection (scripted expert, RGB at `--image-size`, both
cameras) into a temporary folder and prints env-steps/s, episodes/min, and the share of collection
time spent extracting motion vectors (measured inside the same run, so machine noise between runs
does not enter it). Bar: motion extraction adds at most 10% at 128 px.

    .venv/bin/python benchmarks/collect_throughput.py [--task PressButtonsInOrder-v1] [--episodes 4]
"""

from __future__ import annotations

import argparse
import tempfile
from pathlib import Path

from hifvla_ms.collection import CollectConfig, collect


def run(task: str, n: int, motion: str, episodes: int, image_size: int) -> dict:
    with tempfile.TemporaryDirectory() as tmp:
        cfg = CollectConfig(
            tasks=[task],
            episodes_per_task=episodes,
            num_envs=n,
            backend="cpu",
            image_size=image_size,
            cameras=["base", "hand"],
            motion=motion,
            out=Path(tmp),
            seed=0,
        )
        return collect(cfg)["tasks"][task]


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--task", default="PressButtonsInOrder-v1")
    parser.add_argument("--episodes", type=int, default=4)
    parser.add_argument("--image-size", type=int, default=128)
    args = parser.parse_args()
    rows = []
    for n in (1, 2):
        for motion in ("none", "mpeg4"):
            r = run(args.task, n, motion, args.episodes, args.image_size)
            rows.append((n, motion, r))
    print(f"\n{args.task}, CPU, {args.image_size} px, 2 cameras, {args.episodes} episodes per run")
    print(f"{'N':>2} {'motion':<7} {'env-steps/s':>11} {'episodes/min':>12} {'motion share':>12}")
    for n, motion, r in rows:
        share = r["motion_s"] / r["wall_s"]
        print(
            f"{n:>2} {motion:<7} {r['env_steps_per_s']:>11.1f} {r['episodes_per_min']:>12.2f} {share:>11.1%}"
        )
    base = {n: r["env_steps_per_s"] for n, m, r in rows if m == "none"}
    with_mv = {n: r["env_steps_per_s"] for n, m, r in rows if m == "mpeg4"}
    print(f"N=2/N=1 speed-up (no motion): {base[2] / base[1]:.2f}x; (mpeg4): {with_mv[2] / with_mv[1]:.2f}x")
    for n in (1, 2):
        print(f"N={n}: throughput with mpeg4 / without: {with_mv[n] / base[n]:.2f}x (across runs: noisy)")


if __name__ == "__main__":
    main()
