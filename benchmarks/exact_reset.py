"""What `exact_reset=True` costs, and what it buys: expert episodes on one CPU env, side by side.

For each mode it runs the scripted expert on seeds A, B, S in one env worker and on S alone in a
fresh worker, and prints the max |action difference| for seed S (0 means the seed reproduces
whatever ran before), the median reset time and the median env-steps/s over `--repeats` runs,
and the ratios to the default. The modes separate the two mechanisms `exact_reset` combines
(`hifvla_ms.envs.sim.EXACT_RESET`), to find which one removes the drift:

- default: neither;
- determinism_flag: PhysX's `enable_enhanced_determinism` only (scene kept across resets);
- scene_rebuild: ManiSkill's `reconfigure=True` at every reset only (flag off);
- exact_reset: both (what `--exact-reset` does).

    .venv/bin/python benchmarks/exact_reset.py [--task PressButtonsInOrder-v1] [--obs state|rgb] [--repeats 3]
"""

from __future__ import annotations

import argparse
import statistics
import time

import numpy as np
import torch

# mode -> (exact_reset, extra env kwargs)
MODES: dict[str, tuple[bool, dict]] = {
    "default": (False, {}),
    "determinism_flag": (False, dict(sim_config=dict(scene_config=dict(enable_enhanced_determinism=True)))),
    "scene_rebuild": (True, dict(sim_config=dict(scene_config=dict(enable_enhanced_determinism=False)))),
    "exact_reset": (True, {}),
}


def run(
    task: str, seeds: list[int], obs: str, exact: bool, env_kwargs: dict | None = None
) -> tuple[list[np.ndarray], list[float], float]:
    """(actions per episode, reset seconds per episode, env-steps/s) of the expert on `seeds`."""
    from hifvla_ms.envs import make_env
    from hifvla_ms.policies import ExpertPolicy

    env = make_env(
        task,
        num_envs=1,
        backend="cpu",
        obs=obs,
        image_size=128,
        seed=0,
        exact_reset=exact,
        **(env_kwargs or {}),
    )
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
    parser.add_argument("--repeats", type=int, default=3, help="runs per mode; medians are printed")
    parser.add_argument("--modes", default=",".join(MODES), help=f"comma-separated, of {list(MODES)}")
    args = parser.parse_args()
    torch.set_num_threads(1)
    seeds = [int(s) for s in args.seeds.split(",")]
    modes = args.modes.split(",")
    samples: dict[str, dict[str, list[float]]] = {m: dict(diff=[], reset_ms=[], rate=[]) for m in modes}
    for _ in range(args.repeats):  # the modes interleave, so machine noise hits them alike
        for mode in modes:
            exact, kwargs = MODES[mode]
            after, resets, rate = run(args.task, seeds, args.obs, exact, kwargs)
            fresh, _, _ = run(args.task, seeds[-1:], args.obs, exact, kwargs)
            samples[mode]["diff"].append(max_diff(fresh[0], after[-1]))
            samples[mode]["reset_ms"].append(1000 * statistics.median(resets))
            samples[mode]["rate"].append(rate)
    rows = {}
    for mode in modes:
        s = samples[mode]
        rows[mode] = r = dict(
            diff=max(s["diff"]), reset_ms=statistics.median(s["reset_ms"]), rate=statistics.median(s["rate"])
        )
        print(
            f"{mode:<17} seed {seeds[-1]} fresh vs after {seeds[:-1]}: max |action diff| {r['diff']:.3g} "
            f"(worst of {args.repeats}); reset median {r['reset_ms']:.1f} ms; "
            f"median {r['rate']:.1f} env-steps/s ({args.task}, obs={args.obs})"
        )
    if "default" in rows:
        d = rows["default"]
        for mode, r in rows.items():
            if mode != "default":
                print(
                    f"{mode} / default: reset time x{r['reset_ms'] / d['reset_ms']:.2f}, "
                    f"env-steps/s x{r['rate'] / d['rate']:.2f}"
                )


if __name__ == "__main__":
    main()
