"""Where a CPU step's time goes: our layer's pieces around ManiSkill's own step, and the camera frame.

Part 1 (state): one `make_env(backend="cpu", num_envs=1)` (env 0 runs in this process, so every
piece is timed where it runs) stepped by `step_and_maybe_reset` with random actions, as
`env_throughput.py` steps it. Each piece of the step path is wrapped in a timer (ManiSkill's
`env.step`, our read-out, the shared-row write, the snapshot, the instruction stack, step_mdp,
maybe_reset and the reset inside it), and the table prints microseconds per step for each,
nested pieces included in their callers. The wrappers themselves add ~1 us each.

Part 2 (RGB, `--rgb`): the time of a whole RGB step, and of one camera frame (`capture` +
`get_obs`, what ManiSkill's `get_obs` does per sensor) at several image sizes, with the process
CPU time over the frame (lavapipe's rasteriser threads included): a frame cost
that hardly shrinks with the size is geometry work (vertex processing and triangle set-up in
lavapipe), which a smaller picture cannot save and which is the same on every side.

    OMP_NUM_THREADS=1 .venv/bin/python benchmarks/cpu_step_breakdown.py [--task PushCube-v1] [--steps 2000] [--rgb]
"""

from __future__ import annotations

import argparse
import collections
import os
import time

import numpy as np
import torch


def _timer(inner, label: str, totals: dict):
    """`inner`, adding the seconds of each call to `totals[label]`."""

    def timed(*args, **kwargs):
        t0 = time.perf_counter()
        try:
            return inner(*args, **kwargs)
        finally:
            totals[label] += time.perf_counter() - t0

    return timed


def _timed(obj, name: str, label: str, totals: dict) -> None:
    setattr(obj, name, _timer(getattr(obj, name), label, totals))


def state_breakdown(task: str, steps: int) -> None:
    from hifvla_ms.envs import make_env
    from hifvla_ms.envs.batched import _FastStepMDP

    env = make_env(
        task,
        num_envs=1,
        backend="cpu",
        obs="state",
        seed=0,
        control_mode="pd_joint_delta_pos",
        privileged=False,
    )
    try:
        td = env.reset()
        pool, totals = env.sim, collections.defaultdict(float)
        _timed(pool._local.env, "step", "ManiSkill env.step", totals)
        _timed(pool._local, "step", "ManiSkillSim.step (env.step + read-out)", totals)
        _timed(pool._local_rows, "write", "shared-row write", totals)
        _timed(pool, "_step_snapshot", "snapshot", totals)
        _timed(pool, "step", "pool.step", totals)
        _timed(pool, "reset", "pool.reset", totals)
        _timed(env, "_with_instructions", "instruction stack", totals)
        _timed(env, "_step", "env._step", totals)
        _timed(env, "maybe_reset", "maybe_reset (resets included)", totals)
        # the env reads its step_mdp from here (`ManiSkillEnv._step_mdp`)
        env.__dict__["_fast_step_mdp"] = _timer(_FastStepMDP(env), "step_mdp", totals)
        rng = np.random.default_rng(0)
        actions = torch.from_numpy(
            rng.uniform(-1, 1, size=(steps, 1, env.action_spec.shape[-1])).astype(np.float32)
        )
        for a in actions[: steps // 5]:  # warm-up
            _, td = env.step_and_maybe_reset(td.set("action", a))
        totals.clear()
        t0 = time.perf_counter()
        for a in actions:
            _, td = env.step_and_maybe_reset(td.set("action", a))
        total = (time.perf_counter() - t0) / steps * 1e6
    finally:
        env.close()
    print(f"\n{task}, state, N=1, {steps} steps of step_and_maybe_reset: {total:.0f} us a step")
    print(f"{'piece':42s} {'us/step':>8s}")
    for label, seconds in sorted(totals.items(), key=lambda kv: -kv[1]):
        print(f"{label:42s} {seconds / steps * 1e6:8.1f}")
    others = total - (totals["ManiSkill env.step"] + totals["pool.reset"]) / steps * 1e6
    print(f"{'all but ManiSkill step and reset':42s} {others:8.1f}")


def frame_cost(task: str, sizes: list[int], frames: int = 20) -> None:
    from hifvla_ms.envs import make_env
    from hifvla_ms.envs.workers import _render_threads

    threads = os.environ.get("LP_NUM_THREADS", f"unset: make_env sets {_render_threads(1)} for N=1")
    print(f"\n{task}, one camera frame (capture + get_obs), LP_NUM_THREADS {threads}")
    print(f"{'px':>5s} {'step ms':>8s} {'frame ms':>9s} {'frame cpu ms':>13s} {'frame/step':>11s}")
    for size in sizes:
        env = make_env(
            task,
            num_envs=1,
            backend="cpu",
            obs="rgb",
            image_size=size,
            seed=0,
            control_mode="pd_joint_delta_pos",
            privileged=False,
        )
        try:
            td = env.reset()
            camera = next(iter(env.sim._local.base._sensors.values()))
            action = torch.zeros(1, env.action_spec.shape[-1])
            for _ in range(3):  # warm-up
                _, td = env.step_and_maybe_reset(td.set("action", action))
            t0 = time.perf_counter()
            for _ in range(frames):  # whole steps, one frame in each
                _, td = env.step_and_maybe_reset(td.set("action", action))
            step = (time.perf_counter() - t0) / frames

            def frame(camera=camera):
                camera.capture()
                camera.get_obs(rgb=True, depth=False, segmentation=False, position=False)

            with torch.inference_mode():  # as the workers run their simulators
                for _ in range(3):
                    frame()
                t0, c0 = time.perf_counter(), time.process_time()
                for _ in range(frames):
                    frame()
                wall, cpu = (time.perf_counter() - t0) / frames, (time.process_time() - c0) / frames
        finally:
            env.close()
        print(f"{size:5d} {step * 1e3:8.1f} {wall * 1e3:9.1f} {cpu * 1e3:13.1f} {wall / step:11.0%}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--task", default="PushCube-v1")
    ap.add_argument("--steps", type=int, default=2000)
    ap.add_argument("--rgb", action="store_true", help="also time one camera frame at 32, 128 and 512 px")
    args = ap.parse_args()
    state_breakdown(args.task, args.steps)
    if args.rgb:
        frame_cost(args.task, [32, 128, 512])


if __name__ == "__main__":
    main()
