"""Policy inference latency of markov, hif and framestack vs history length, as a ratio to markov.

    python benchmarks/policy_latency.py [--dataset DIR] [--calls 50] [--threads 1] [--sizes compact]
    python benchmarks/policy_latency.py --histories 8 --batches 1 --sizes compact,medium,large

One "call" is what an env step that re-queries the policy costs: the `HistorySupplier` update for
that step (hif: one streaming codec encode+decode per env, `StreamingCodecMotion`, on real task
frames from `--dataset` or on a moving smooth texture; framestack: the frame window) plus
`CheckpointPolicy.predict_chunk` for all envs. So hif's row counts the motion extraction of the
query step. Between queries (chunk n = 8 steps, executed open-loop) only the supplier runs; the
"per step" columns amortise that: (call + (n-1) * supplier) / n. "net" is predict_chunk alone.
Calls are interleaved across all configs of one batch size (round robin), so caches are as cold as
in an evaluation loop and a load change hits every config alike. 128 px, CPU, median and p95 over
`--calls` calls after warm-up.

`--sizes` picks network sizes (`SIZES`: widths and depths of `HifConfig`); `compact` is the
default config we train on the CPU. The motion cost is fixed per env and frame, so its share, and
hif's ratio, falls as the network grows: the scaling rows show at which size the 1.10x bar holds.
"""

from __future__ import annotations

import argparse
import statistics
import time

import numpy as np
import torch
from tensordict import NonTensorStack, TensorDict

from hifvla_ms.policies.checkpoint import CheckpointPolicy
from hifvla_ms.policies.history import HistorySupplier
from hifvla_ms.policies.models import HifConfig, HifPolicyModel, NormStats, build_vocab
from hifvla_ms.training.synthetic import INSTRUCTIONS

IMAGE = 128


def load_frames(dataset: str | None, steps: int) -> np.ndarray:
    """uint8 [steps, H, W, 3]: a real episode's base-camera frames, or a moving smooth texture."""
    if dataset:
        from hifvla_ms.data.loader import WindowDataset

        ds = WindowDataset(dataset, history=1, chunk=1, with_frames=False, max_episodes=1)
        frames = ds.episodes[0]["rgb"]["base"]
        if frames.shape[1] == IMAGE:
            reps = -(-steps // len(frames))
            return np.concatenate([frames, frames[::-1]] * reps)[:steps]
    from hifvla_ms.motion.synthetic import smooth_texture

    return np.stack([smooth_texture(IMAGE, IMAGE, shift=(t % 24, (t // 2) % 12)) for t in range(steps)])


# Network sizes: HifConfig overrides. compact = the default we train on the CPU; large has HiF-VLA's
# 6 joint-expert blocks, 6 insight layers and 2 hindsight layers, at a width a CPU still runs.
SIZES: dict[str, dict] = {
    "compact": {},
    "medium": dict(dim=128, vision_channels=(32, 64, 128, 128), insight_layers=4, expert_layers=4),
    "large": dict(
        dim=256,
        heads=8,
        vision_channels=(64, 128, 256, 256),
        insight_layers=6,
        expert_layers=6,
        hindsight_layers=2,
    ),
}


def make_policy(model: str, h: int, num_envs: int, size: str = "compact") -> CheckpointPolicy:
    torch.manual_seed(0)
    vocab = build_vocab(list(INSTRUCTIONS))
    cfg = HifConfig(
        model=model,
        history=h,
        image_size=IMAGE,
        motion_grid=IMAGE // 16,
        vocab_size=len(vocab),
        **SIZES[size],
    )
    stats = NormStats(vocab=vocab)
    return CheckpointPolicy(HifPolicyModel(cfg, stats).eval(), num_envs)


def env_td(frames: np.ndarray, t: int, n: int) -> TensorDict:
    rgb = np.stack([frames[(t + 5 * e) % len(frames)] for e in range(n)])
    td = TensorDict(
        {
            "rgb": {"base": torch.from_numpy(rgb)},
            "agent": {"qpos": torch.zeros(n, 9), "qvel": torch.zeros(n, 9)},
            "extra": {"tcp_pose": torch.zeros(n, 7)},
            "info": {"elapsed_steps": torch.full((n,), t, dtype=torch.int32)},
        },
        batch_size=[n],
    )
    td.set("instruction", NonTensorStack(*[INSTRUCTIONS[0]] * n, batch_size=[n]))
    return td


def measure_all(
    configs: list[tuple[str, int, str]], n: int, frames: np.ndarray, calls: int, warmup: int
) -> list[dict]:
    """Latency of each (model, h, size) at batch n; calls are interleaved across configs (round
    robin), so a load change on this shared machine hits every config alike and ratios stay fair."""
    policies = [make_policy(model, h, n, size) for model, h, size in configs]
    suppliers = [HistorySupplier(p.requirements, n) for p in policies]
    idx = torch.arange(n)
    total = [[] for _ in configs]
    hist = [[] for _ in configs]
    for t in range(warmup + calls):
        td0 = env_td(frames, t, n)
        for k, (policy, supplier) in enumerate(zip(policies, suppliers, strict=True)):
            td = td0.clone()
            t0 = time.perf_counter()
            supplier.update(td)
            t1 = time.perf_counter()
            with torch.no_grad():
                policy.predict_chunk(td, idx)
            t2 = time.perf_counter()
            if t >= warmup:
                total[k].append(t2 - t0)
                hist[k].append(t1 - t0)
    out = []
    for k, policy in enumerate(policies):
        chunk = policy.requirements.chunk
        med, med_hist = statistics.median(total[k]), statistics.median(hist[k])
        model_only = statistics.median([a - b for a, b in zip(total[k], hist[k], strict=True)])
        out.append(
            dict(
                median=med,
                p95=float(np.percentile(total[k], 95)),
                hist=med_hist,
                model=model_only,
                per_step=(med + (chunk - 1) * med_hist) / chunk,
            )
        )
    return out


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--dataset", default=None, help="collected dataset at 128 px for real frames")
    p.add_argument("--calls", type=int, default=50)
    p.add_argument("--warmup", type=int, default=10)
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--histories", default="0,1,2,4,8")
    p.add_argument("--batches", default="1,8")
    p.add_argument("--sizes", default="compact", help=f"comma-separated network sizes of {sorted(SIZES)}")
    a = p.parse_args()
    torch.set_num_threads(a.threads)
    hs = [int(x) for x in a.histories.split(",")]
    sizes = a.sizes.split(",")
    unknown = sorted(set(sizes) - set(SIZES))
    if unknown:
        p.error(f"unknown --sizes {unknown}; choose from {sorted(SIZES)}")
    frames = load_frames(a.dataset, a.warmup + a.calls + 16)
    src = f"frames of {a.dataset}" if a.dataset else "moving smooth texture"
    print(f"# policy latency, CPU, {a.threads} thread(s), {IMAGE} px, {src}")
    print("# call = HistorySupplier.update (hif: StreamingCodecMotion mpeg4, 1 frame/env) + predict_chunk")
    print("# per step = (call + 7 * supplier) / 8 (chunk of 8 executed open-loop)")
    header = (
        f"{'model':<11}{'size':>8}{'h':>3}{'B':>3}{'median ms':>11}{'p95 ms':>9}{'x markov':>10}"
        f"{'history ms':>12}{'net ms':>8}{'net x':>7}{'per step ms':>13}{'x markov':>10}"
    )
    print(header)
    print("-" * len(header))
    configs = []
    for size in sizes:
        configs += [("markov", 0, size)] + [(m, h, size) for m in ("hif", "framestack") for h in hs]
    bars = []
    for n in [int(x) for x in a.batches.split(",")]:
        rows = measure_all(configs, n, frames, a.calls, a.warmup)
        base = {}
        for (model, h, size), r in zip(configs, rows, strict=True):
            base.setdefault(size, r)  # markov of the same size comes first
            b = base[size]
            ratio = r["median"] / b["median"]
            print(
                f"{model:<11}{size:>8}{h:>3}{n:>3}{r['median'] * 1e3:>11.2f}{r['p95'] * 1e3:>9.2f}"
                f"{ratio:>10.2f}{r['hist'] * 1e3:>12.2f}{r['model'] * 1e3:>8.2f}"
                f"{r['model'] / b['model']:>7.2f}{r['per_step'] * 1e3:>13.2f}"
                f"{r['per_step'] / b['per_step']:>10.2f}"
            )
            if h == max(hs) and model != "markov":
                bars.append((model, size, h, n, ratio, r["model"] / b["model"], b["median"]))
        print()
    print("# bars on the call median (motion of the query step counted): hif h=8 <= 1.10x, framestack > 2x")
    for model, size, h, n, ratio, net, markov_s in bars:
        ok = ratio <= 1.10 if model == "hif" else ratio > 2.0
        print(
            f"{model} {size} (markov {markov_s * 1e3:.1f} ms) h={h} B={n}: {ratio:.2f}x markov"
            f" (network alone {net:.2f}x)  {'met' if ok else 'MISSED'}"
        )


if __name__ == "__main__":
    main()
