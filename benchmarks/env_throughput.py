"""Env throughput on the CPU: our batched-env layer against gymnasium's AsyncVectorEnv.

Prints env-steps/s for obs=state and obs=rgb with our `make_env(backend="cpu")` at N=1 and at each
`--num-envs`, the speed-up over N=1, and the peer a ManiSkill user would pick instead on the CPU:
gymnasium `AsyncVectorEnv` (context "spawn", shared memory) over ManiSkill's `CPUGymWrapper`, at
the same N, measured in the same run. Both sides get the same pre-drawn random actions (no action
sampling inside the timed loop) and the same control mode, obs mode and image size. Ours reads out
what a non-expert policy gets (`privileged=False`); `--privileged` reads the experts' privileged
state too. Medians over `--repeats` timed windows after a warm-up.

    .venv/bin/python benchmarks/env_throughput.py [--task PushCube-v1] [--image-size 128] [--num-envs 2 4]

On a 2-core machine N=4 cannot beat N=2: four simulators share two cores.
"""

from __future__ import annotations

import argparse
import statistics
import time

import numpy as np
import torch


def _actions(n: int, dim: int, count: int, seed: int = 0) -> np.ndarray:
    return np.random.default_rng(seed).uniform(-1, 1, size=(count, n, dim)).astype(np.float32)


def time_ours(args, n: int, obs: str, steps: int) -> float:
    from hifvla_ms.envs import make_env

    env = make_env(
        args.task,
        num_envs=n,
        backend="cpu",
        obs=obs,
        image_size=args.image_size,
        seed=0,
        control_mode="pd_joint_delta_pos",
        privileged=args.privileged,
    )
    try:
        td = env.reset()
        actions = torch.from_numpy(_actions(n, env.action_spec.shape[-1], steps))
        rates = []
        for r in range(args.repeats + 1):
            t0 = time.perf_counter()
            for a in actions:
                td = env.step(td.set("action", a))["next"]
            if r > 0:  # first window is warm-up
                rates.append(steps * n / (time.perf_counter() - t0))
        return statistics.median(rates)
    finally:
        env.close()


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


def time_peer(args, n: int, obs: str, steps: int) -> float:
    from gymnasium.vector import AsyncVectorEnv

    venv = AsyncVectorEnv(
        [_make_peer_env(args.task, obs, args.image_size) for _ in range(n)],
        context="spawn",
        shared_memory=True,
    )
    try:
        venv.reset(seed=0)
        actions = _actions(n, venv.single_action_space.shape[0], steps)
        rates = []
        for r in range(args.repeats + 1):
            t0 = time.perf_counter()
            for a in actions:
                venv.step(a)
            if r > 0:
                rates.append(steps * n / (time.perf_counter() - t0))
        return statistics.median(rates)
    finally:
        venv.close()


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--task", default="PushCube-v1")
    parser.add_argument("--image-size", type=int, default=128)
    parser.add_argument("--num-envs", type=int, nargs="+", default=[2], help="N values (>= 2) to compare")
    parser.add_argument("--obs", nargs="+", default=["state", "rgb"], choices=["state", "rgb"])
    parser.add_argument("--state-steps", type=int, default=200)
    parser.add_argument("--rgb-steps", type=int, default=40)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--privileged", action="store_true", help="ours also reads privileged state")
    args = parser.parse_args()
    if min(args.num_envs) < 2:
        parser.error("--num-envs values must be >= 2 (N=1 is always measured as the baseline)")
    torch.set_num_threads(1)
    rows = []
    for obs in args.obs:
        steps = args.state_steps if obs == "state" else args.rgb_steps
        one = time_ours(args, 1, obs, steps)
        for n in args.num_envs:
            rows.append((obs, n, one, time_ours(args, n, obs, steps), time_peer(args, n, obs, steps)))
    print(
        f"\n{args.task}, CPU, {args.image_size} px, privileged={args.privileged}, "
        f"medians of {args.repeats} windows (env-steps/s)"
    )
    print(
        f"{'obs':<6} {'N':>2} {'ours N=1':>9} {'ours N':>9} {'N/N=1':>7} {'AsyncVec N':>11} {'ours/peer':>10}"
    )
    for obs, n, one, ours, peer in rows:
        print(
            f"{obs:<6} {n:>2} {one:>9.1f} {ours:>9.1f} {ours / one:>6.2f}x {peer:>11.1f} {ours / peer:>9.2f}x"
        )


if __name__ == "__main__":
    main()
