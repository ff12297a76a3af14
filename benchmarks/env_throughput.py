"""Env throughput on the CPU: our batched-env layer against gymnasium's AsyncVectorEnv.

Prints env-steps/s for obs=state and obs=rgb at N=1 and N=2 with our `make_env(backend="cpu")`,
the N=2/N=1 speed-up, and the peer a ManiSkill user would pick instead on the CPU: gymnasium
`AsyncVectorEnv` (context "spawn") over ManiSkill's `CPUGymWrapper`, at N=2, measured in the same
run. Medians over `--repeats` timed windows after a warm-up.

    .venv/bin/python benchmarks/env_throughput.py [--task PushCube-v1] [--image-size 128]
"""

from __future__ import annotations

import argparse
import statistics
import time

import numpy as np
import torch


def time_ours(task: str, n: int, obs: str, steps: int, repeats: int, image_size: int) -> float:
    from hifvla_ms.envs import make_env

    env = make_env(
        task,
        num_envs=n,
        backend="cpu",
        obs=obs,
        image_size=image_size,
        seed=0,
        control_mode="pd_joint_delta_pos",
    )
    try:
        td = env.reset()
        rates = []
        for r in range(repeats + 1):
            t0 = time.perf_counter()
            for _ in range(steps):
                td = env.rand_step(td)["next"]
            if r > 0:  # first window is warm-up
                rates.append(steps * n / (time.perf_counter() - t0))
        return statistics.median(rates)
    finally:
        env.close()


def _make_peer_env(task: str, obs: str, image_size: int):
    import gymnasium as gym
    import mani_skill.envs  # noqa: F401
    from mani_skill.utils.wrappers import CPUGymWrapper

    def thunk():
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


def time_peer(task: str, n: int, obs: str, steps: int, repeats: int, image_size: int) -> float:
    from gymnasium.vector import AsyncVectorEnv

    venv = AsyncVectorEnv([_make_peer_env(task, obs, image_size) for _ in range(n)], context="spawn")
    try:
        venv.reset(seed=0)
        rates = []
        for r in range(repeats + 1):
            t0 = time.perf_counter()
            for _ in range(steps):
                venv.step(venv.action_space.sample())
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
    parser.add_argument("--state-steps", type=int, default=200)
    parser.add_argument("--rgb-steps", type=int, default=40)
    parser.add_argument("--repeats", type=int, default=3)
    args = parser.parse_args()
    torch.set_num_threads(1)
    np.random.seed(0)
    rows = []
    for obs, steps in (("state", args.state_steps), ("rgb", args.rgb_steps)):
        one = time_ours(args.task, 1, obs, steps, args.repeats, args.image_size)
        two = time_ours(args.task, 2, obs, steps, args.repeats, args.image_size)
        peer = time_peer(args.task, 2, obs, steps, args.repeats, args.image_size)
        rows.append((obs, one, two, peer))
    print(f"\n{args.task}, CPU, {args.image_size} px, medians of {args.repeats} windows (env-steps/s)")
    print(f"{'obs':<6} {'ours N=1':>9} {'ours N=2':>9} {'N=2/N=1':>8} {'AsyncVec N=2':>13} {'ours/peer':>10}")
    for obs, one, two, peer in rows:
        print(f"{obs:<6} {one:>9.1f} {two:>9.1f} {two / one:>7.2f}x {peer:>13.1f} {two / peer:>9.2f}x")


if __name__ == "__main__":
    main()
