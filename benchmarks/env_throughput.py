"""Env throughput on the CPU: our batched-env layer against gymnasium's AsyncVectorEnv.

Prints env-steps/s for obs=state and obs=rgb with our `make_env(backend="cpu")` at N=1 and at each
`--num-envs`, the speed-up over N=1, and the peer a ManiSkill user would pick instead on the CPU:
gymnasium `AsyncVectorEnv` (context "spawn", shared memory) over ManiSkill's `CPUGymWrapper`, at
the same N, measured in the same run. Both sides get the same pre-drawn random actions (no action
sampling inside the timed loop) and the same control mode, obs mode and image size. Ours reads out
what a non-expert policy gets (`privileged=False`); `--privileged` reads the experts' privileged
state too. Both sides reset an env whose episode ended, as a collector does: the peer through
AsyncVectorEnv's autoreset, ours through TorchRL's `step_and_maybe_reset` (the call TorchRL's
collectors make). `env.step` alone would skip the resets and TorchRL's move of "next" to the root.

Side by side: for each (obs, N) both vector envs are open at once (an idle side's workers block on
their pipes and use no CPU) and the timed windows alternate ours, peer, ours, peer, ... after one
warm-up window each, so load from other processes on a shared machine hits both sides alike. The
table shows the median of `--repeats` windows per side, the ratio of the medians and the range of
the per-round ratios.

    .venv/bin/python benchmarks/env_throughput.py [--task PushCube-v1] [--image-size 128] [--num-envs 2 4] [--repeats 5]

On a 2-core machine N=4 cannot beat N=2: four simulators share two cores.
"""

from __future__ import annotations

import argparse
import statistics
import time
from collections.abc import Callable
from functools import partial

import numpy as np
import torch


def _actions(n: int, dim: int, count: int, seed: int = 0) -> np.ndarray:
    return np.random.default_rng(seed).uniform(-1, 1, size=(count, n, dim)).astype(np.float32)


class Ours:
    """Our `make_env(backend="cpu")`; `window()` times `steps` `step_and_maybe_reset` calls in env-steps/s."""

    def __init__(self, args, n: int, obs: str, steps: int):
        from hifvla_ms.envs import make_env

        self.n = n
        self.env = make_env(
            args.task,
            num_envs=n,
            backend="cpu",
            obs=obs,
            image_size=args.image_size,
            seed=0,
            control_mode="pd_joint_delta_pos",
            privileged=args.privileged,
        )
        self.td = self.env.reset()
        self.actions = torch.from_numpy(_actions(n, self.env.action_spec.shape[-1], steps))

    def window(self) -> float:
        env, td = self.env, self.td
        t0 = time.perf_counter()
        for a in self.actions:
            _, td = env.step_and_maybe_reset(td.set("action", a))
        rate = len(self.actions) * self.n / (time.perf_counter() - t0)
        self.td = td
        return rate

    def close(self) -> None:
        self.env.close()


def _make_peer_env(task: str, obs: str, image_size: int):
    import gymnasium as gym
    from mani_skill.utils.wrappers import CPUGymWrapper

    def thunk():
        from hifvla_ms.envs.registry import check_task_id

        check_task_id(task)  # registers ManiSkill's tasks and ours in the worker
        env = gym.make(
            task,
            obs_mode=obs,
            sim_backend="physx_cpu",
            control_mode="pd_joint_delta_pos",
            render_backend="cpu" if obs == "rgb" else "none",
            sensor_configs=dict(width=image_size, height=image_size),
        )
        return CPUGymWrapper(env)

    return thunk


class Peer:
    """gymnasium `AsyncVectorEnv(shared_memory=True)` over `CPUGymWrapper`; same `window()`."""

    def __init__(self, args, n: int, obs: str, steps: int):
        from gymnasium.vector import AsyncVectorEnv

        self.n = n
        self.venv = AsyncVectorEnv(
            [_make_peer_env(args.task, obs, args.image_size) for _ in range(n)],
            context="spawn",
            shared_memory=True,
        )
        self.venv.reset(seed=0)
        self.actions = _actions(n, self.venv.single_action_space.shape[0], steps)

    def window(self) -> float:
        venv = self.venv
        t0 = time.perf_counter()
        for a in self.actions:
            venv.step(a)
        return len(self.actions) * self.n / (time.perf_counter() - t0)

    def close(self) -> None:
        self.venv.close()


def side_by_side(make: list[Callable], repeats: int) -> list[list[float]]:
    """Open every side, one warm-up window each, then `repeats` rounds of one window per side."""
    sides = []
    try:
        for m in make:
            sides.append(m())
        for side in sides:
            side.window()
        rates: list[list[float]] = [[] for _ in sides]
        for _ in range(repeats):
            for side, got in zip(sides, rates, strict=True):
                got.append(side.window())
        return rates
    finally:
        for side in sides:
            side.close()


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--task", default="PushCube-v1")
    parser.add_argument("--image-size", type=int, default=128)
    parser.add_argument("--num-envs", type=int, nargs="+", default=[2], help="N values (>= 2) to compare")
    parser.add_argument("--obs", nargs="+", default=["state", "rgb"], choices=["state", "rgb"])
    parser.add_argument("--state-steps", type=int, default=200, help="env.step calls per timed window")
    parser.add_argument("--rgb-steps", type=int, default=40, help="env.step calls per timed window")
    parser.add_argument("--repeats", type=int, default=5, help="timed windows per side (medians)")
    parser.add_argument("--privileged", action="store_true", help="ours also reads privileged state")
    args = parser.parse_args()
    if min(args.num_envs) < 2:
        parser.error("--num-envs values must be >= 2 (N=1 is always measured as the baseline)")
    if args.repeats < 1:
        parser.error("--repeats must be >= 1")
    torch.set_num_threads(1)
    rows = []
    for obs in args.obs:
        steps = args.state_steps if obs == "state" else args.rgb_steps
        (one,) = side_by_side([partial(Ours, args, 1, obs, steps)], args.repeats)
        for n in args.num_envs:
            sides = [partial(Ours, args, n, obs, steps), partial(Peer, args, n, obs, steps)]
            ours, peer = side_by_side(sides, args.repeats)
            rows.append((obs, n, one, ours, peer))
    print(
        f"\n{args.task}, CPU, {args.image_size} px, privileged={args.privileged}, medians of "
        f"{args.repeats} alternating windows (env-steps/s)"
    )
    print(
        f"{'obs':<6} {'N':>2} {'ours N=1':>9} {'ours N':>9} {'N/N=1':>7} {'AsyncVec N':>11} "
        f"{'ours/peer':>10} {'per-round ratios':>17}"
    )
    med = statistics.median
    for obs, n, one, ours, peer in rows:
        ratios = [a / b for a, b in zip(ours, peer, strict=True)]
        print(
            f"{obs:<6} {n:>2} {med(one):>9.1f} {med(ours):>9.1f} {med(ours) / med(one):>6.2f}x "
            f"{med(peer):>11.1f} {med(ours) / med(peer):>9.2f}x {min(ratios):>8.2f}-{max(ratios):.2f}x"
        )


if __name__ == "__main__":
    main()
