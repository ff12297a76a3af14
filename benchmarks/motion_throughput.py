"""Motion-vector throughput: offline, streaming, block matching, and HiF-VLA's window re-encode.

    python benchmarks/motion_throughput.py --sizes 128,224,256 --steps 24

Frames come from a rendered PushCube-v1 rollout at each size (codec cost depends on content), and
each cost is also given as a fraction of one rendered env step measured in the same run. The
second table is the per-step hindsight cost: HiF-VLA's evaluation re-encodes the last h+1 frames
at every query (grows with h); `StreamingCodecMotion` encodes one frame per step (flat in h).
All figures are medians over `--repeats` runs.
"""

from __future__ import annotations

import argparse
import statistics
import time
from collections.abc import Callable

import numpy as np
import torch

from hifvla_ms.motion import BlockMatchMotion, StreamingCodecMotion, extract_video, reencode_window_motion
from hifvla_ms.motion.rollout import render_rollout


def _median_seconds(fn: Callable[[], object], repeats: int) -> float:
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        fn()
        times.append(time.perf_counter() - start)
    return statistics.median(times)


def _streaming_step_seconds(frames: np.ndarray, num_envs: int, codec: str) -> float:
    """Median time of one `step` over an episode, envs fed time-shifted copies of the rollout."""
    t = frames.shape[0]
    batch = np.stack([np.roll(frames, shift=7 * e, axis=0) for e in range(num_envs)], axis=1)  # [T, N, ...]
    stream = StreamingCodecMotion(num_envs, frames.shape[1], codec=codec)
    times = []
    for i in range(t):
        start = time.perf_counter()
        stream.step(batch[i])
        times.append(time.perf_counter() - start)
    return statistics.median(times[1:])  # frame 0 is the cheap I-frame


def _reencode_step_seconds(frames: np.ndarray, h: int, codec: str) -> float:
    """Median per-query cost of HiF-VLA's re-encode once the window is full (t >= h)."""
    times = []
    for t in range(h, frames.shape[0]):
        window = frames[t - h : t + 1]
        start = time.perf_counter()
        reencode_window_motion(window, h, codec=codec)
        times.append(time.perf_counter() - start)
    return statistics.median(times)


def _blockmatch_seconds(frames: np.ndarray, num_envs: int, device: str, radius: int, repeats: int) -> float:
    x = torch.from_numpy(frames).permute(0, 3, 1, 2).to(device)
    idx = torch.arange(num_envs) % (x.shape[0] - 1)
    prev, curr = x[idx], x[idx + 1]
    bm = BlockMatchMotion(radius=radius)
    bm(prev, curr)  # warm-up (CUDA context, allocator)

    def run() -> None:
        bm(prev, curr)
        if device == "cuda":
            torch.cuda.synchronize()

    return _median_seconds(run, repeats)


def run_benchmark(
    sizes: list[int], steps: int, repeats: int, codec: str, radius: int, hs: list[int], env_id: str
) -> None:
    devices = ["cpu"] + (["cuda"] if torch.cuda.is_available() else [])
    rows, window_rows = [], []
    for size in sizes:
        rollout = render_rollout(env_id, size, steps, seed=0)
        frames, env_step = rollout.frames, float(np.median(rollout.step_seconds))
        rows.append((size, "rendered env step (1 RGB camera)", 1, env_step))
        offline = _median_seconds(lambda f=frames: extract_video(f, codec=codec), repeats) / frames.shape[0]
        rows.append((size, f"offline extract_video ({codec})", 1, offline))
        for n in (1, 8):
            rows.append(
                (size, f"streaming ({codec}), N={n}", n, _streaming_step_seconds(frames, n, codec) / n)
            )
        for device in devices:
            for n in (1, 8):
                per = _blockmatch_seconds(frames, n, device, radius, repeats) / n
                rows.append((size, f"block matching r={radius} {device}, N={n}", n, per))
        stream_step = _streaming_step_seconds(frames, 1, codec)
        for h in hs:
            window_rows.append((size, h, _reencode_step_seconds(frames, h, codec), stream_step))
        print(f"[motion_throughput] {size} px done ({frames.shape[0]} frames)", flush=True)

    env_steps = {size: sec for size, what, _, sec in rows if what.startswith("rendered")}
    print(f"\nPer-frame cost ({env_id}, physx_cpu, torch threads={torch.get_num_threads()}, medians)")
    print(f"{'size':>5}  {'method':<38} {'ms/frame':>9} {'frames/s':>9} {'x env step':>10}")
    for size, what, _, sec in rows:
        print(f"{size:>5}  {what:<38} {sec * 1e3:>9.2f} {1 / sec:>9.1f} {sec / env_steps[size]:>10.3f}")
    print("\nPer-step hindsight cost, one env: HiF-VLA window re-encode vs streaming")
    print(f"{'size':>5} {'h':>3} {'re-encode ms':>13} {'streaming ms':>13} {'ratio':>7}")
    for size, h, reenc, stream in window_rows:
        print(f"{size:>5} {h:>3} {reenc * 1e3:>13.2f} {stream * 1e3:>13.2f} {reenc / stream:>7.1f}")


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--sizes", default="128,224,256", help="comma-separated frame sizes in px")
    p.add_argument("--steps", type=int, default=24, help="env steps rendered per size")
    p.add_argument("--repeats", type=int, default=5, help="repeats per timing (median)")
    p.add_argument("--codec", default="mpeg4", choices=["mpeg4", "h264"])
    p.add_argument("--radius", type=int, default=7, help="block-matching search radius in px")
    p.add_argument("--hs", default="1,2,4,8", help="history lengths for the re-encode comparison")
    p.add_argument("--env-id", default="PushCube-v1")
    p.add_argument("--threads", type=int, default=1, help="torch CPU threads (shared machines: keep 1)")
    args = p.parse_args(argv)
    torch.set_num_threads(args.threads)
    hs = [int(h) for h in args.hs.split(",")]
    if args.steps < max(hs) + 2:
        p.error(f"--steps must be at least max(--hs) + 2 = {max(hs) + 2}")
    sizes = [int(s) for s in args.sizes.split(",")]
    run_benchmark(sizes, args.steps, args.repeats, args.codec, args.radius, hs, args.env_id)


if __name__ == "__main__":
    main()
