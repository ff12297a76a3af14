"""What the CPU pool's shared-memory step signals save over pipe messages, side by side with the peer.

`hifvla_ms.envs.workers` tells a worker to step, and learns that it has, through counters in the
shared block while both processes spin (a pipe message goes only to a side that sleeps), on x86.
Elsewhere, or with `workers._SHM_SIGNALS` off, every step is a pipe message each way, as in
gymnasium's AsyncVectorEnv. This opens three vector envs of the same task at once: ours with the
counters (the default), ours with pipe messages only, and the peer of `env_throughput.py`
(AsyncVectorEnv over ManiSkill's CPUGymWrapper), and times alternating windows of `step_and_maybe_reset`
/ `step` with the same pre-drawn actions. Prints env-steps/s (medians) and each side's ratio to the
peer and to pipe-only.

    OMP_NUM_THREADS=1 .venv/bin/python benchmarks/step_signals.py [--task PushCube-v1] [--num-envs 2] [--repeats 9]
"""

from __future__ import annotations

import argparse
import statistics
from functools import partial

import torch
from env_throughput import Ours, Peer, side_by_side

from hifvla_ms.envs import workers


class PipeOnly(Ours):
    """Ours, with the step signals off for this pool (read when the pool starts)."""

    def __init__(self, args, n: int, obs: str, steps: int):
        before = workers._SHM_SIGNALS
        workers._SHM_SIGNALS = False
        try:
            super().__init__(args, n, obs, steps)
        finally:
            workers._SHM_SIGNALS = before


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--task", default="PushCube-v1")
    parser.add_argument("--num-envs", type=int, default=2)
    parser.add_argument("--obs", default="state", choices=["state", "rgb"])
    parser.add_argument("--image-size", type=int, default=128)
    parser.add_argument("--steps", type=int, default=200, help="steps per timed window")
    parser.add_argument("--repeats", type=int, default=9, help="timed windows per side (medians)")
    args = parser.parse_args()
    args.privileged = False  # what env_throughput's sides read
    if not workers._SHM_SIGNALS:
        parser.error(
            "this machine is not x86: the pool uses pipe messages only, so there is nothing to compare"
        )
    torch.set_num_threads(1)
    names = ["ours (counters)", "ours (pipe only)", "AsyncVectorEnv"]
    sides = [partial(cls, args, args.num_envs, args.obs, args.steps) for cls in (Ours, PipeOnly, Peer)]
    rates = side_by_side(sides, args.repeats)
    med = [statistics.median(r) for r in rates]
    print(f"\n{args.task}, {args.obs}, N={args.num_envs}, medians of {args.repeats} alternating windows")
    print(f"{'side':<18} {'env-steps/s':>12} {'vs peer':>8} {'vs pipe only':>13}")
    for name, m in zip(names, med, strict=True):
        print(f"{name:<18} {m:>12.1f} {m / med[2]:>7.2f}x {m / med[1]:>12.2f}x")


if __name__ == "__main__":
    main()
