"""The checks of `scripts/device_check.sh`, one subcommand each. Each ASSERTS (exit 1 with the reason)
and prints one result line; the shell script times them, logs them and writes the summary.

    python scripts/device_check.py expert TASK [--num-envs 64]
    python scripts/device_check.py partial-reset
    python scripts/device_check.py first-frame
    python scripts/device_check.py eval-results DIR --episodes 50
    python scripts/device_check.py throughput state 256
    python scripts/device_check.py blockmatch --save FRAMES.npz
    python scripts/device_check.py codec-compare FRAMES.npz      # where PyAV is (here, after the run)

`--backend` is `gpu` on the device. `--backend cpu` runs the same code here on the CPU backend with
small sizes (`DEVICE_CHECK_BACKEND=cpu DEVICE_CHECK_SMALL=1 bash scripts/device_check.sh`), so the
script's logic is tested before device time is spent on it; the GPU-only claims (render-buffer
aliasing, physx_cuda partial resets) are what the device adds.

A file, not stdin heredocs: the CPU backend spawns worker processes, which re-import `__main__`;
the guard at the bottom keeps them from re-running the check.

PyAV is not in the device bundle (its 26 MiB wheel does not fit the 60 MiB bundle beside SAPIEN's
37 MiB), so on the device the codec half of the block-matching check cannot run. `blockmatch` saves
the GPU-rendered frames and the GPU block-matching result; `codec-compare` then runs the CPU codec on
those same frames wherever PyAV is installed and asserts the agreement. With PyAV present (here),
`blockmatch` runs both halves itself.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np
import torch

TASK = "PressButtonsInOrder-v1"
# CPU figure on rendered rollouts (README, benchmarks/motion_agreement.py): block matching against
# the codec has cosine 0.74-0.81 on moving blocks. GPU and CPU block matching are the same torch code.
MIN_CODEC_COSINE = 0.6
MAX_GPU_CPU_BLOCKMATCH_EPE_PX = 0.05
# A first-frame bound chosen without GPU data: lavapipe and the GPU rasteriser differ in
# anti-aliasing and shading precision, not in what is where.
MAX_FIRST_FRAME_MEAN_ABS = 8.0
MIN_EXPERT_SUCCESS = 0.9


def _expert(args: argparse.Namespace) -> str:
    from hifvla_ms.envs import make_env
    from hifvla_ms.policies import ExpertPolicy

    n = args.num_envs
    env = make_env(args.task, num_envs=n, backend=args.backend, obs="state", seed=0)
    try:
        policy = ExpertPolicy(args.task, n, device=env.device)
        td = env.reset()
        success = torch.zeros(n, dtype=torch.bool, device=env.device)
        for _ in range(env.max_episode_steps):
            td = env.step(policy(td))["next"]
            success |= td["info", "success"].reshape(n)
    finally:
        env.close()
    rate = success.float().mean().item()
    assert rate >= MIN_EXPERT_SUCCESS, f"{args.task}: expert success {rate:.1%} < 90% at N={n}"
    return f"{args.task}: expert success {rate:.1%} at N={n} ({args.backend})"


def _partial_reset(args: argparse.Namespace) -> str:
    """A partial reset gives env 1 its seed's initial state and leaves env 0 (state and latched
    subgoals) alone; frames at step t are unchanged after step t+1 and differ while the arm moves."""
    from tensordict import TensorDict
    from torchrl.envs.utils import step_mdp

    from hifvla_ms.envs import make_env
    from hifvla_ms.policies import ExpertPolicy

    n = args.num_envs
    env = make_env(
        TASK, num_envs=n, backend=args.backend, obs="rgb", cameras=("base",), image_size=64, seed=0
    )
    try:
        policy = ExpertPolicy(TASK, n, device=env.device)
        seeds = torch.arange(100, 100 + n, device=env.device)
        td = env.reset(TensorDict({"reset_seed": seeds}, batch_size=[n], device=env.device))
        initial = td["privileged"].clone()
        frames = []
        for _ in range(args.steps):
            out = env.step(policy(td))
            frames.append((out["next", "rgb", "base"], out["next", "rgb", "base"].clone()))
            td = step_mdp(out)
        for live, copy in frames:
            assert torch.equal(live, copy), (
                "a returned frame changed after later steps (render-buffer aliasing)"
            )
        assert not torch.equal(frames[-2][1], frames[-1][1]), (
            "consecutive frames identical while the arm moves"
        )
        before, subgoals = td["privileged"].clone(), td["info", "subgoals"].clone()
        mask = torch.zeros(n, 1, dtype=torch.bool, device=env.device)
        mask[1] = True
        td = env.reset(td.set("_reset", mask).set("reset_seed", seeds))
        after = td["privileged"]
        for key in after.keys(include_nested=True, leaves_only=True):
            assert torch.allclose(after[key][1], initial[key][1], atol=1e-4), (
                f"env 1 {key} is not its seed's initial state"
            )
            assert torch.equal(after[key][0], before[key][0]), f"env 0 {key} changed on env 1's reset"
        assert torch.equal(td["info", "subgoals"][0], subgoals[0]), "env 0's latched subgoals changed"
    finally:
        env.close()
    return f"partial reset and frame copies ok ({args.backend}, N={n}, {args.steps} steps)"


def _first_frame(args: argparse.Namespace) -> str:
    from hifvla_ms.envs import make_env

    def first(backend: str) -> torch.Tensor:
        env = make_env(
            TASK, num_envs=1, backend=backend, obs="rgb", cameras=("base",), image_size=128, seed=7
        )
        try:
            return env.reset()["rgb", "base"][0].float().cpu()
        finally:
            env.close()

    diff = (first(args.backend) - first("cpu")).abs().mean().item()
    assert diff < MAX_FIRST_FRAME_MEAN_ABS, (
        f"mean abs difference {diff:.2f} of 255 between {args.backend} and CPU first frames"
    )
    return f"first frame {args.backend} vs cpu: mean abs difference {diff:.2f} / 255"


def _eval_results(args: argparse.Namespace) -> str:
    results = json.loads((Path(args.dir) / "results.json").read_text())
    tasks = results["tasks"]
    eps = [e for t in (tasks if isinstance(tasks, list) else tasks.values()) for e in t["per_episode"]]
    assert len(eps) == args.episodes, f"{len(eps)} episodes on record, expected {args.episodes}"
    videos = sorted(p.name for p in (Path(args.dir) / "videos").glob("*.mp4"))
    assert videos, f"no video under {args.dir}/videos"
    rate = sum(e["success_once"] for e in eps) / len(eps)
    return f"{len(eps)} episodes, success {rate:.0%}, videos {videos}"


def _throughput(args: argparse.Namespace) -> str:
    from hifvla_ms.envs import make_env

    n = args.n
    env = make_env(
        TASK, num_envs=n, backend=args.backend, obs=args.obs, cameras=("base",), image_size=128, seed=0
    )
    sync = torch.cuda.synchronize if env.device.type == "cuda" else (lambda: None)
    try:
        td = env.reset()
        for _ in range(5):
            td = env.rand_step(td)["next"]
        sync()
        t0 = time.perf_counter()
        for _ in range(args.steps):
            td = env.rand_step(td)["next"]
        sync()
        rate = args.steps * n / (time.perf_counter() - t0)
    finally:
        env.close()
    return f"{args.obs} N={n} ({args.backend}): {rate:.0f} env-steps/s"


def _rollout_frames(backend: str, n: int, steps: int) -> torch.Tensor:
    """[T+1, 3, H, W] uint8 frames of env 0 of an expert rollout, on the env's device."""
    from torchrl.envs.utils import step_mdp

    from hifvla_ms.envs import make_env
    from hifvla_ms.policies import ExpertPolicy

    env = make_env(TASK, num_envs=n, backend=backend, obs="rgb", cameras=("base",), image_size=256, seed=0)
    try:
        policy = ExpertPolicy(TASK, n, device=env.device)
        td = env.reset()
        frames = [td["rgb", "base"][0]]
        for _ in range(steps):
            out = env.step(policy(td))
            frames.append(out["next", "rgb", "base"][0])
            td = step_mdp(out)
    finally:
        env.close()
    return torch.stack(frames).permute(0, 3, 1, 2)


def _codec_agreement(frames: np.ndarray, blockmatch_px: np.ndarray) -> dict[str, float]:
    from hifvla_ms.motion import extract_video
    from hifvla_ms.motion.metrics import motion_agreement

    rgb = np.ascontiguousarray(frames.transpose(0, 2, 3, 1))  # [T+1, H, W, 3]
    codec = extract_video(rgb, codec="mpeg4", normalize=False)[1:]
    got = motion_agreement(codec, blockmatch_px)
    assert got["moving_fraction"] > 0, "no moving block in the codec's motion: the arm did not move"
    assert got["cos_moving"] > MIN_CODEC_COSINE, f"block matching vs codec: {got}"
    return got


def _blockmatch(args: argparse.Namespace) -> str:
    from hifvla_ms.motion import BlockMatchMotion

    frames = _rollout_frames(args.backend, args.num_envs, args.steps)
    bm = BlockMatchMotion(radius=16, normalize=False)
    on_device = bm(frames[:-1], frames[1:]).cpu().numpy()
    cpu_frames = frames.cpu()
    on_cpu = bm(cpu_frames[:-1], cpu_frames[1:]).numpy()
    epe = float(np.linalg.norm(on_cpu - on_device, axis=-3).mean())
    assert epe < MAX_GPU_CPU_BLOCKMATCH_EPE_PX, (
        f"{args.backend} and CPU block matching differ: EPE {epe:.3f} px"
    )
    line = f"blockmatch {args.backend} vs cpu on the same frames: EPE {epe:.4f} px"
    if args.save:
        np.savez_compressed(args.save, frames=cpu_frames.numpy(), blockmatch_px=on_device)
        line += f"; frames saved to {args.save}"
    try:
        import av  # noqa: F401
    except ImportError:
        return line + "; codec half: run `codec-compare` on the saved frames where PyAV is installed"
    got = _codec_agreement(cpu_frames.numpy(), on_device)
    return line + f"; vs CPU codec: EPE moving {got['epe_moving_px']:.2f} px, cosine {got['cos_moving']:.2f}"


def _codec_compare(args: argparse.Namespace) -> str:
    data = np.load(args.frames)
    got = _codec_agreement(data["frames"], data["blockmatch_px"])
    return (
        f"saved block matching vs CPU codec on the same {len(data['frames'])} frames: "
        f"EPE moving {got['epe_moving_px']:.2f} px, cosine {got['cos_moving']:.2f}"
    )


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument(
        "--backend", default="gpu", choices=("gpu", "cpu"), help="simulation backend (default: gpu)"
    )
    sub = parser.add_subparsers(dest="check", required=True)
    p = sub.add_parser("expert", help="the batched expert solves >= 90%% of TASK")
    p.add_argument("task")
    p.add_argument("--num-envs", type=int, default=64)
    p.set_defaults(run=_expert)
    p = sub.add_parser("partial-reset", help="partial reset and frame copies")
    p.add_argument("--num-envs", type=int, default=4)
    p.add_argument("--steps", type=int, default=20)
    p.set_defaults(run=_partial_reset)
    p = sub.add_parser("first-frame", help="the same seed's first frame on this backend and on the CPU")
    p.set_defaults(run=_first_frame)
    p = sub.add_parser("eval-results", help="an evaluation folder holds every episode and a video")
    p.add_argument("dir")
    p.add_argument("--episodes", type=int, required=True)
    p.set_defaults(run=_eval_results)
    p = sub.add_parser("throughput", help="env-steps/s of random actions")
    p.add_argument("obs", choices=("state", "rgb"))
    p.add_argument("n", type=int)
    p.add_argument("--steps", type=int, default=50)
    p.set_defaults(run=_throughput)
    p = sub.add_parser(
        "blockmatch", help="block matching on this backend vs the CPU (and the codec if PyAV is here)"
    )
    p.add_argument("--num-envs", type=int, default=4)
    p.add_argument("--steps", type=int, default=40)
    p.add_argument("--save", help="write frames and block-matching result here (.npz)")
    p.set_defaults(run=_blockmatch)
    p = sub.add_parser("codec-compare", help="the CPU codec on frames saved by `blockmatch --save`")
    p.add_argument("frames")
    p.set_defaults(run=_codec_compare)
    args = parser.parse_args(argv)
    try:
        print(args.run(args))
    except AssertionError as e:
        print(f"FAIL: {e}", file=sys.stderr)
        print(f"FAIL: {e}")
        return 1
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
