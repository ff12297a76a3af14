"""How well the torch block matcher agrees with codec motion vectors on rendered task rollouts.

    python benchmarks/motion_agreement.py --tasks PushCube-v1,PickCube-v1 --size 256 --steps 40

The codec (mpeg4, HiF-VLA's settings) is the reference. Per task: end-point error in pixels over
all blocks and over moving blocks (codec |mv| >= --moving-px), and the mean cosine similarity on
moving blocks. Any registered ManiSkill task id works with --tasks (import the module that
registers custom tasks via --import). --overlay-dir writes side-by-side arrow overlays.
"""

from __future__ import annotations

import argparse
import importlib
import zlib
from pathlib import Path

import numpy as np
import torch

from hifvla_ms.motion import BlockMatchMotion, draw_motion_arrows, extract_video
from hifvla_ms.motion.metrics import motion_agreement
from hifvla_ms.motion.rollout import render_rollout


def task_agreement(
    env_id: str, size: int, steps: int, seed: int, codec: str, radius: int, moving_px: float
) -> tuple[dict[str, float], np.ndarray, np.ndarray, np.ndarray]:
    """Render one rollout; return metrics, frames and both raw pixel grids (frames 1..T)."""
    frames = render_rollout(env_id, size, steps, seed=seed).frames
    ref = extract_video(frames, codec=codec, normalize=False)[1:]
    x = torch.from_numpy(frames).permute(0, 3, 1, 2)
    est = BlockMatchMotion(radius=radius, normalize=False)(x[:-1], x[1:]).numpy()
    return motion_agreement(ref, est, moving_px), frames, ref, est


def _write_overlays(out_dir: Path, env_id: str, frames: np.ndarray, ref: np.ndarray, est: np.ndarray) -> None:
    import cv2

    out_dir.mkdir(parents=True, exist_ok=True)
    moving = np.hypot(ref[:, 0], ref[:, 1]).sum(axis=(1, 2))
    for k in np.argsort(moving)[-3:]:  # the three frames with the most codec motion
        left = draw_motion_arrows(frames[k + 1], ref[k], normalized=False, color=(255, 0, 0))
        right = draw_motion_arrows(frames[k + 1], est[k], normalized=False, color=(0, 255, 0))
        path = out_dir / f"{env_id}_frame{k + 1:03d}_codec_vs_blockmatch.png"
        cv2.imwrite(str(path), cv2.cvtColor(np.concatenate([left, right], axis=1), cv2.COLOR_RGB2BGR))


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--tasks", default="PushCube-v1,PickCube-v1", help="comma-separated ManiSkill env ids")
    p.add_argument("--import", dest="imports", default="", help="comma-separated modules registering tasks")
    p.add_argument("--size", type=int, default=256, help="camera size in px (HiF-VLA uses 256)")
    p.add_argument("--steps", type=int, default=40)
    p.add_argument(
        "--seeds", default="0,1", help="rollout seeds, pooled per task (offset by a hash of the task id)"
    )
    p.add_argument("--codec", default="mpeg4", choices=["mpeg4", "h264"])
    p.add_argument("--radius", type=int, default=7)
    p.add_argument("--moving-px", type=float, default=0.5)
    p.add_argument("--overlay-dir", type=Path, default=None)
    p.add_argument("--threads", type=int, default=1, help="torch CPU threads")
    args = p.parse_args(argv)
    torch.set_num_threads(args.threads)
    for module in filter(None, args.imports.split(",")):
        importlib.import_module(module)

    print(
        f"codec={args.codec} (reference) vs block matching r={args.radius}, {args.size} px, moving: >= {args.moving_px} px"
    )
    print(
        f"{'task':<22} {'blocks':>7} {'moving':>7} {'EPE all px':>11} {'EPE moving px':>14} {'cos moving':>11}"
    )
    for env_id in args.tasks.split(","):
        refs, ests = [], []
        # Offset seeds by a stable hash of the task: the action noise is seeded, so tasks sharing a
        # robot and action space would otherwise replay the same arm motion.
        offset = zlib.crc32(env_id.encode()) % 10_000
        for seed in (int(s) + offset for s in args.seeds.split(",")):
            _, frames, ref, est = task_agreement(
                env_id, args.size, args.steps, seed, args.codec, args.radius, args.moving_px
            )
            refs.append(ref)
            ests.append(est)
            if args.overlay_dir is not None:
                _write_overlays(args.overlay_dir, f"{env_id}_seed{seed}", frames, ref, est)
        m = motion_agreement(np.concatenate(refs), np.concatenate(ests), args.moving_px)
        print(
            f"{env_id:<22} {int(m['blocks']):>7} {m['moving_fraction']:>7.1%} {m['epe_all_px']:>11.3f}"
            f" {m['epe_moving_px']:>14.3f} {m['cos_moving']:>11.3f}",
            flush=True,
        )


if __name__ == "__main__":
    main()
