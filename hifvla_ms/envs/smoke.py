"""Smoke path: step N envs with random actions, save one RGB frame per env, print throughput.

python -m hifvla_ms.envs.smoke --task PushCube-v1 --num-envs 2 --steps 20 --out DIR
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np
import torch

from hifvla_ms.envs.batched import BACKENDS, make_env


def run_smoke(
    task: str,
    num_envs: int,
    steps: int,
    out: Path,
    backend: str = "auto",
    image_size: int = 128,
    seed: int = 0,
) -> dict:
    """Run the smoke path; return the figures it prints (also written to `out/smoke.json`)."""
    import imageio.v3 as iio

    out.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    env = make_env(
        task,
        num_envs=num_envs,
        backend=backend,
        obs="rgb",
        cameras=("base",),
        image_size=image_size,
        seed=seed,
    )
    try:
        startup_s = time.perf_counter() - t0
        torch.manual_seed(seed)
        td = env.reset()
        t1 = time.perf_counter()
        for _ in range(steps):
            td = env.rand_step(td)
            td = td["next"]
        elapsed = time.perf_counter() - t1
        frames = td["rgb", "base"].cpu().numpy()
        paths = []
        for i in range(num_envs):
            path = out / f"{task}_env{i}.png"
            iio.imwrite(path, frames[i])
            paths.append(str(path))
        result = dict(
            task=task,
            backend=env.backend,
            num_envs=num_envs,
            steps=steps,
            image_size=image_size,
            startup_s=round(startup_s, 2),
            env_steps_per_s=round(steps * num_envs / elapsed, 2),
            batched_steps_per_s=round(steps / elapsed, 2),
            frames_per_s=round(steps * num_envs * len(env.cameras) / elapsed, 2),
            frame_std=[float(np.std(f)) for f in frames],
            frames=paths,
        )
    finally:
        env.close()
    (out / "smoke.json").write_text(json.dumps(result, indent=2))
    return result


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--task", default="PushCube-v1")
    parser.add_argument("--num-envs", type=int, default=2)
    parser.add_argument("--steps", type=int, default=20)
    parser.add_argument("--backend", choices=BACKENDS, default="auto")
    parser.add_argument("--image-size", type=int, default=128)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", type=Path, default=Path("outputs/smoke"))
    args = parser.parse_args(argv)
    r = run_smoke(args.task, args.num_envs, args.steps, args.out, args.backend, args.image_size, args.seed)
    print(
        f"backend: {r['backend']} ({r['num_envs']} envs, {r['image_size']} px, start-up {r['startup_s']} s)"
    )
    print(f"steps/s: {r['env_steps_per_s']} env-steps/s ({r['batched_steps_per_s']} batched steps/s)")
    print(f"frames/s: {r['frames_per_s']}")
    for p in r["frames"]:
        print(f"frame: {p}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
