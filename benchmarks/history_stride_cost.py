"""Cost per env step of the motion history at stride S against S = 1 (`HistorySupplier`).

    OMP_NUM_THREADS=1 python benchmarks/history_stride_cost.py [--strides 1,4,12] [--envs 2] [--steps 200]

At stride S each env keeps S streaming codecs (frames S apart) and feeds one frame per step to one
of them, so the work per step, and per policy query, should stay what it is at S = 1. Steps are
interleaved across the strides (round robin) on the same frames (a moving smooth texture, 128 px,
h = 8), so a load change on this shared machine hits every row alike. Prints the median and p95 ms
per step (all envs) and the ratio to S = 1.
"""

from __future__ import annotations

import argparse
import statistics
import time

import numpy as np
import torch
from tensordict import TensorDict

from hifvla_ms.motion.synthetic import smooth_texture
from hifvla_ms.policies.base import PolicyRequirements
from hifvla_ms.policies.history import HistorySupplier

IMAGE = 128


def main(argv: list[str] | None = None) -> dict[int, float]:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--strides", default="1,4,12")
    parser.add_argument("--envs", type=int, default=2)
    parser.add_argument("--steps", type=int, default=200)
    parser.add_argument("--history", type=int, default=8)
    args = parser.parse_args(argv)
    strides = [int(s) for s in args.strides.split(",")]
    frames = np.stack([smooth_texture(IMAGE, IMAGE, shift=(t % 24, (t // 2) % 12)) for t in range(48)])
    suppliers = {
        s: HistorySupplier(
            PolicyRequirements(
                cameras=("base",),
                image_size=IMAGE,
                history="motion",
                history_length=args.history,
                history_stride=s,
            ),
            args.envs,
        )
        for s in strides
    }
    times: dict[int, list[float]] = {s: [] for s in strides}
    for t in range(args.steps):
        rgb = torch.from_numpy(np.stack([frames[(t + 5 * i) % len(frames)] for i in range(args.envs)]))
        td = TensorDict(
            {("rgb", "base"): rgb, ("info", "elapsed_steps"): torch.full((args.envs, 1), t)},
            batch_size=[args.envs],
        )
        for s, supplier in suppliers.items():
            t0 = time.perf_counter()
            supplier.update(td.clone())
            if t >= 10:  # warm-up
                times[s].append(time.perf_counter() - t0)
    base = statistics.median(times[strides[0]])
    print(f"{args.envs} envs, {IMAGE} px, h = {args.history}, {len(times[strides[0]])} steps per row")
    print(f"| stride S | window spans (steps) | p50 ms per step | p95 ms | ratio to S = {strides[0]} |")
    print("|---|---|---|---|---|")
    out = {}
    for s in strides:
        p50 = statistics.median(times[s]) * 1000
        p95 = float(np.percentile(times[s], 95)) * 1000
        out[s] = p50 / (base * 1000)
        print(f"| {s} | {args.history * s} | {p50:.3f} | {p95:.3f} | {out[s]:.2f}x |")
    return out


if __name__ == "__main__":
    main()
