"""What `torch.inference_mode()` saves a ManiSkill `physx_cpu` state step (why the CPU workers use it).

Two `ManiSkillSim`s of the same task in this process, one built and stepped with autograd's default
(grad mode on, as ManiSkill runs when nobody says otherwise, e.g. under gymnasium's AsyncVectorEnv)
and one built and stepped under `torch.inference_mode()`, as `hifvla_ms.envs.workers` runs every
CPU simulator. Both get the same pre-drawn actions from the same reset; the timed windows
alternate, one warm-up window each. Prints ms per step (medians of `--repeats` windows), the ratio,
and checks that both simulators produced the same observations (the mode changes no numbers).

    .venv/bin/python benchmarks/sim_inference_mode.py [--task PushCube-v1 PressButtonsInOrder-v1] [--repeats 7]
"""

from __future__ import annotations

import argparse
import statistics
import time
from collections.abc import Callable
from contextlib import AbstractContextManager

import numpy as np
import torch

from hifvla_ms.envs.sim import ManiSkillSim, SimConfig

MODES: dict[str, Callable[[], AbstractContextManager]] = {
    "grad mode (default)": torch.enable_grad,
    "inference_mode": torch.inference_mode,
}


def measure(task: str, steps: int, repeats: int) -> tuple[dict[str, list[float]], bool]:
    """ms per step for each mode, and whether both modes produced the same last observation."""
    sims = {}
    for name, mode in MODES.items():
        with mode():  # a simulator stays in the mode it was built in (ManiSkill updates tensors in place)
            cfg = SimConfig(task_id=task, obs="state", control_mode="pd_joint_delta_pos", privileged=False)
            sims[name] = ManiSkillSim(cfg)
    dim = len(next(iter(sims.values())).action_low)
    actions = torch.from_numpy(np.random.default_rng(0).uniform(-1, 1, (steps, 1, dim)).astype(np.float32))
    last: dict[str, torch.Tensor] = {}

    def window(name: str) -> float:
        with MODES[name]():
            sim = sims[name]
            sim.reset(np.zeros(1, dtype=np.int64))
            t0 = time.perf_counter()
            for a in actions:
                out = sim.step(a)
            elapsed = time.perf_counter() - t0
            last[name] = out[("observation",)].clone()
        return elapsed / steps * 1e3

    try:
        for name in MODES:
            window(name)
        times: dict[str, list[float]] = {name: [] for name in MODES}
        for _ in range(repeats):
            for name in MODES:
                times[name].append(window(name))
        a, b = last.values()
        return times, bool(torch.equal(a, b))
    finally:
        for sim in sims.values():
            sim.close()


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--task", nargs="+", default=["PushCube-v1", "PressButtonsInOrder-v1"])
    parser.add_argument("--steps", type=int, default=200, help="steps per timed window")
    parser.add_argument("--repeats", type=int, default=7, help="timed windows per mode (medians)")
    args = parser.parse_args()
    torch.set_num_threads(1)
    med = statistics.median
    print(f"{'task':<24} {'grad ms/step':>13} {'inference ms/step':>18} {'speed-up':>9}  same obs")
    for task in args.task:
        times, same = measure(task, args.steps, args.repeats)
        grad, inference = (med(t) for t in times.values())
        print(f"{task:<24} {grad:>13.3f} {inference:>18.3f} {grad / inference:>8.2f}x  {same}")


if __name__ == "__main__":
    main()
