"""`python -m hifvla_ms.train`: behaviour cloning (and optional DAgger) of hif / markov / framestack.

    python -m hifvla_ms.train --data DIR [DIR ...] --model hif|markov|framestack --history 8 --chunk 8
        --steps N --batch-size B --out RUN_DIR [--resume] [--seed S] [--cameras base]
        [--no-foresight] [--history-at-input] [--dim 64 --layers 2 ...]
        [--dagger --task T --num-envs K --dagger-rounds R --dagger-steps S --dagger-frames F]

Writes RUN_DIR/log.jsonl (one JSON line per logged step), RUN_DIR/loss.png and RUN_DIR/ckpt/<step>/
(weights, config, stats, optimizer and RNG state) with RUN_DIR/ckpt/last pointing at the newest (see
`hifvla_ms.policies.checkpoint`). `--resume` continues from RUN_DIR/ckpt/last with the same step
counter, optimizer and sampler state. The loop in `train()` reads top to bottom: setup, offline
steps, then DAgger rounds (collect with the current policy, label with the expert, train on a
mix of offline windows and the replay buffer).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import torch
from tqdm import tqdm

from hifvla_ms.policies.checkpoint import (
    has_checkpoint,
    load_checkpoint,
    load_training_state,
    resolve_checkpoint_dir,
    resolve_device,
    save_run_checkpoint,
)
from hifvla_ms.policies.models import HifPolicyModel, PolicyConfig, num_parameters
from hifvla_ms.training.dagger import REPLAY_FILE, load_replay, save_replay
from hifvla_ms.training.data import (
    MotionSourceMismatch,
    OfflineBatches,
    check_motion_source,
    compute_stats,
    model_config_for,
)


@dataclass
class TrainConfig:
    """One training run; fields mirror the command-line flags."""

    data: list[Path] = field(default_factory=list)
    out: Path = Path("outputs/train")
    model: str = "hif"
    history: int = 8
    chunk: int = 8
    cameras: list[str] | None = None  # None: the dataset's cameras
    no_foresight: bool = False
    history_at_input: bool = False
    model_overrides: dict = field(default_factory=dict)  # other HifConfig fields (dim, expert_layers, ...)
    steps: int = 1000
    batch_size: int = 32
    lr: float = 3e-4
    weight_decay: float = 0.01
    grad_clip: float = 1.0
    seed: int = 0
    resume: bool = False
    log_every: int = 10
    ckpt_every: int = 500
    max_episodes: int | None = None
    allow_motion_mismatch: bool = False  # resume / mix data whose motion source differs
    num_threads: int | None = None
    device: str = "auto"  # where the model trains: auto (CUDA where present) | cpu | cuda
    # DAgger
    dagger: bool = False
    task: str | None = None
    num_envs: int = 2
    dagger_rounds: int = 1
    dagger_steps: int = 100  # gradient steps after each round
    dagger_frames: int = 256  # env steps collected per round (all envs together)
    dagger_fraction: float = 0.5  # share of each batch drawn from the replay buffer
    dagger_buffer_size: int = 100_000
    backend: str = "auto"  # the DAgger env: auto | cpu | gpu, as in collect and eval

    @property
    def total_steps(self) -> int:
        return self.steps + (self.dagger_rounds * self.dagger_steps if self.dagger else 0)


def make_dataset(cfg: TrainConfig):
    from hifvla_ms.data.loader import WindowDataset

    cams = tuple(cfg.cameras) if cfg.cameras else ("base",)
    return WindowDataset(
        [Path(p) for p in cfg.data],
        history=max(cfg.history, 1),  # the loader needs >= 1; markov / h=0 ignore it
        chunk=cfg.chunk,
        cameras=cams,
        with_frames=PolicyConfig.get_choice_class(cfg.model).HISTORY_KIND == "frames",
        max_episodes=cfg.max_episodes,
        allow_motion_mismatch=cfg.allow_motion_mismatch,
    )


def build_model(cfg: TrainConfig, dataset) -> HifPolicyModel:
    stats = compute_stats(dataset)
    config = model_config_for(
        dataset,
        stats,
        model=cfg.model,
        history=cfg.history,
        chunk=cfg.chunk,
        cameras=cfg.cameras,
        no_foresight=cfg.no_foresight,
        history_at_input=cfg.history_at_input,
        **cfg.model_overrides,
    )
    return config.model_class()(config, stats)  # the registered policy type's network


def train_step(model, optimizer, batch, grad_clip: float) -> dict[str, float]:
    """One gradient step on `batch`; returns the loss metrics."""
    model.train()
    loss, metrics = model.compute_loss(batch)
    optimizer.zero_grad(set_to_none=True)
    loss.backward()
    metrics["grad_norm"] = float(torch.nn.utils.clip_grad_norm_(model.parameters(), grad_clip))
    optimizer.step()
    return metrics


def plot_losses(log_path: Path, png_path: Path) -> None:
    """Loss curves of a run (matplotlib Agg) from its log.jsonl."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = [json.loads(line) for line in log_path.read_text().splitlines() if line.strip()]
    rows = [r for r in rows if "loss" in r]
    if not rows:
        return
    fig, ax = plt.subplots(figsize=(6, 3.5))
    for key in ("loss", "action_l1", "motion_l1"):
        pts = [(r["step"], r[key]) for r in rows if key in r]
        if pts:
            ax.plot(*zip(*pts, strict=True), label=key)
    for r in rows:
        if r.get("event") == "dagger_round":
            ax.axvline(r["step"], color="grey", lw=0.5)
    ax.set_xlabel("step")
    ax.set_yscale("log")
    ax.set_title(png_path.parent.name)
    ax.legend()
    fig.tight_layout()
    fig.savefig(png_path, dpi=100)
    plt.close(fig)


def _rng_state(sampler: OfflineBatches) -> dict[str, torch.Tensor]:
    return {"torch": torch.get_rng_state(), "sampler": sampler.generator.get_state()}


def train(cfg: TrainConfig, dataset=None) -> Path:
    """Run `cfg`; return the last checkpoint folder (RUN_DIR/ckpt/<step>). `dataset` overrides `cfg.data`."""
    if cfg.num_threads:
        torch.set_num_threads(cfg.num_threads)
    out = Path(cfg.out)
    ckpt_dir, log_path = out / "ckpt", out / "log.jsonl"
    if not cfg.resume and has_checkpoint(ckpt_dir):
        raise FileExistsError(
            f"{out} already holds a run; pass --resume to continue it, or choose another --out"
        )
    device = resolve_device(cfg.device)
    out.mkdir(parents=True, exist_ok=True)
    torch.manual_seed(cfg.seed)
    dataset = dataset if dataset is not None else make_dataset(cfg)

    # -- model, optimizer, data sampler (restored on --resume) ---------------------------------
    resuming = cfg.resume and has_checkpoint(ckpt_dir)
    model = load_checkpoint(ckpt_dir, device) if resuming else build_model(cfg, dataset).to(device)
    if resuming:  # the checkpoint's motion source must be the data's (a new model takes the data's)
        check_motion_source(model.config.motion_source, dataset.motion_source, cfg.allow_motion_mismatch)
    optimizer = torch.optim.AdamW(model.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
    keys = model.input_keys() + model.target_keys()
    offline = OfflineBatches(dataset, keys, model.stats.vocab, model.config.max_words, seed=cfg.seed)
    step = 0
    if resuming:
        training, rng = load_training_state(ckpt_dir, optimizer)
        step = training["step"]
        torch.set_rng_state(rng["torch"])
        offline.generator.set_state(rng["sampler"])
    else:
        log_path.write_text("")
    (out / "train_config.json").write_text(json.dumps(asdict(cfg), indent=2, default=str) + "\n")

    # -- DAgger pieces: env, expert, on-policy collector, replay buffer --------------------------
    dagger = buffer = None
    if cfg.dagger:
        # A resumed run's env starts from other seeds than the first run's, so it visits new states.
        dagger, buffer = make_dagger(cfg, model, seed_offset=step)
        replay = resolve_checkpoint_dir(ckpt_dir) / REPLAY_FILE if resuming else None
        if replay is not None and replay.exists():
            restored = load_replay(buffer, replay)
            print(f"resumed the DAgger replay buffer: {restored} samples", file=sys.stderr)

    saved_step = step if resuming else -1

    def save() -> None:
        nonlocal saved_step
        if saved_step == step:
            return
        training = {"step": step, "train_config": json.loads(json.dumps(asdict(cfg), default=str))}
        save_run_checkpoint(
            ckpt_dir,
            step,
            model,
            optimizer=optimizer,
            training=training,
            rng=_rng_state(offline),
            extra_files=None if buffer is None else lambda d: save_replay(buffer, d / REPLAY_FILE),
        )
        saved_step = step
        plot_losses(log_path, out / "loss.png")

    print(
        f"{cfg.model}: {num_parameters(model) / 1e6:.2f}M parameters, {len(dataset)} windows, "
        f"history={model.config.history_kind}:{model.config.history}, steps {step}->{cfg.total_steps}",
        file=sys.stderr,
    )
    bar = tqdm(
        total=cfg.total_steps, initial=step, desc=f"train {cfg.model}", dynamic_ncols=True, file=sys.stderr
    )
    t0 = time.perf_counter()
    with log_path.open("a") as log:
        while step < cfg.total_steps:
            # A DAgger round starts at the end of the offline phase and every dagger_steps after it.
            if dagger is not None and step >= cfg.steps and (step - cfg.steps) % cfg.dagger_steps == 0:
                samples = dagger.collect(cfg.dagger_frames)
                if samples is not None:
                    buffer.extend(samples)
                event = dict(
                    event="dagger_round",
                    step=step,
                    added=0 if samples is None else len(samples),
                    buffer=len(buffer),
                    episodes=dagger.episodes,
                    successes=dagger.successes,
                )
                log.write(json.dumps(event) + "\n")
                bar.write(json.dumps(event))

            # One gradient step on offline windows (mixed with replay samples during DAgger).
            n_replay = (
                int(round(cfg.batch_size * cfg.dagger_fraction)) if buffer is not None and len(buffer) else 0
            )
            batch = offline.sample(cfg.batch_size - n_replay)
            if n_replay:
                batch = torch.cat([batch, buffer.sample(n_replay).select(*batch.keys(True, True))])
            metrics = train_step(model, optimizer, batch.to(device), cfg.grad_clip)
            step += 1
            bar.update(1)

            if step % cfg.log_every == 0 or step == cfg.total_steps:
                row = dict(step=step, **{k: round(v, 6) for k, v in metrics.items()})
                row["elapsed_s"] = round(time.perf_counter() - t0, 2)
                log.write(json.dumps(row) + "\n")
                log.flush()
                bar.set_postfix(loss=f"{metrics['loss']:.4f}")
            if step % cfg.ckpt_every == 0:
                save()
    bar.close()
    save()
    if dagger is not None:
        dagger.shutdown()
    return resolve_checkpoint_dir(ckpt_dir)


def make_dagger(cfg: TrainConfig, model: HifPolicyModel, seed_offset: int = 0):
    """(DaggerCollector over a fresh batched env, TorchRL replay buffer) for `cfg.task`."""
    from torchrl.data import LazyTensorStorage, ReplayBuffer

    from hifvla_ms.envs import make_env
    from hifvla_ms.experts import make_expert
    from hifvla_ms.policies.checkpoint import CheckpointPolicy
    from hifvla_ms.specs import resolve_task_key
    from hifvla_ms.training.dagger import DaggerCollector

    if not cfg.task:
        raise ValueError("--dagger needs --task (the env whose expert labels the visited states)")
    task_id, task_kwargs = resolve_task_key(cfg.task)  # `Task-v1:variant` as in collect and eval
    mc = model.config
    env = make_env(
        task_id,
        num_envs=cfg.num_envs,
        backend=cfg.backend,
        obs="rgb",
        cameras=mc.cameras,
        image_size=mc.image_size,
        seed=cfg.seed + 1000 + seed_offset,  # not the demonstration seeds
        **task_kwargs,
    )
    policy = CheckpointPolicy(model, cfg.num_envs, policy_id=f"dagger:{mc.model}")
    expert = make_expert(task_id, num_envs=cfg.num_envs, device=env.device)
    buffer = ReplayBuffer(storage=LazyTensorStorage(cfg.dagger_buffer_size), batch_size=None)
    return DaggerCollector(env, policy, expert), buffer


def parse_args(argv: list[str] | None = None) -> TrainConfig:
    p = argparse.ArgumentParser(prog="python -m hifvla_ms.train", description=__doc__.split("\n\n")[0])
    p.add_argument("--data", nargs="+", required=True, help="collected dataset folders or .h5 files")
    p.add_argument("--out", required=True, type=Path, help="run folder")
    p.add_argument(
        "--model",
        choices=PolicyConfig.choices(),
        default="hif",
        help="registered policy type (default: %(default)s)",
    )
    p.add_argument("--history", type=int, default=8)
    p.add_argument("--chunk", type=int, default=8)
    p.add_argument("--cameras", default=None, help="comma-separated, default: base")
    p.add_argument("--no-foresight", action="store_true")
    p.add_argument("--history-at-input", action="store_true")
    p.add_argument("--dim", type=int, default=None)
    p.add_argument("--heads", type=int, default=None)
    p.add_argument("--layers", type=int, default=None, help="joint expert blocks")
    p.add_argument("--insight-layers", type=int, default=None)
    p.add_argument("--hindsight-layers", type=int, default=None)
    p.add_argument("--steps", type=int, default=1000)
    p.add_argument("--batch-size", type=int, default=32)
    p.add_argument("--lr", type=float, default=3e-4)
    d = TrainConfig  # defaults come from the config dataclass, spelled once there
    p.add_argument("--weight-decay", type=float, default=d.weight_decay, help="AdamW (default: %(default)s)")
    p.add_argument(
        "--grad-clip", type=float, default=d.grad_clip, help="gradient norm clip (default: %(default)s)"
    )
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--resume", action="store_true")
    p.add_argument("--log-every", type=int, default=10)
    p.add_argument("--ckpt-every", type=int, default=500)
    p.add_argument("--max-episodes", type=int, default=None)
    p.add_argument("--num-threads", type=int, default=None)
    p.add_argument(
        "--device",
        choices=("auto", "cpu", "cuda"),
        default="auto",
        help="where the model trains (auto: CUDA where present)",
    )
    p.add_argument(
        "--allow-motion-mismatch",
        action="store_true",
        help="resume a checkpoint on (or mix) data whose motion source (mpeg4/h264/blockmatch) differs",
    )
    p.add_argument("--dagger", action="store_true")
    p.add_argument("--task", default=None, help="DAgger env: Task-v1 or Task-v1:variant")
    p.add_argument("--num-envs", type=int, default=2)
    p.add_argument("--dagger-rounds", type=int, default=1)
    p.add_argument("--dagger-steps", type=int, default=100)
    p.add_argument("--dagger-frames", type=int, default=256)
    p.add_argument(
        "--dagger-fraction",
        type=float,
        default=d.dagger_fraction,
        help="share of each batch drawn from the DAgger replay buffer (default: %(default)s)",
    )
    p.add_argument(
        "--dagger-buffer-size",
        type=int,
        default=d.dagger_buffer_size,
        help="DAgger replay buffer capacity in samples (default: %(default)s)",
    )
    p.add_argument("--backend", choices=("auto", "cpu", "gpu"), default="auto", help="DAgger env backend")
    a = p.parse_args(argv)
    if a.dagger:
        if not a.task:
            p.error("--dagger needs --task (the env whose expert labels the visited states)")
        from hifvla_ms.specs import resolve_task_key

        try:
            resolve_task_key(a.task)
        except ValueError as exc:  # includes UnknownTaskError, which lists the known ids
            p.error(str(exc))
    try:
        resolve_device(a.device)
    except ValueError as exc:
        p.error(str(exc))
    overrides = {
        k: v
        for k, v in dict(
            dim=a.dim,
            heads=a.heads,
            expert_layers=a.layers,
            insight_layers=a.insight_layers,
            hindsight_layers=a.hindsight_layers,
        ).items()
        if v is not None
    }
    return TrainConfig(
        data=[Path(d) for d in a.data],
        out=a.out,
        model=a.model,
        history=a.history,
        chunk=a.chunk,
        cameras=a.cameras.split(",") if a.cameras else None,
        no_foresight=a.no_foresight,
        history_at_input=a.history_at_input,
        model_overrides=overrides,
        steps=a.steps,
        batch_size=a.batch_size,
        lr=a.lr,
        weight_decay=a.weight_decay,
        grad_clip=a.grad_clip,
        seed=a.seed,
        resume=a.resume,
        log_every=a.log_every,
        ckpt_every=a.ckpt_every,
        max_episodes=a.max_episodes,
        num_threads=a.num_threads,
        device=a.device,
        allow_motion_mismatch=a.allow_motion_mismatch,
        dagger=a.dagger,
        task=a.task,
        num_envs=a.num_envs,
        dagger_rounds=a.dagger_rounds,
        dagger_steps=a.dagger_steps,
        dagger_frames=a.dagger_frames,
        dagger_fraction=a.dagger_fraction,
        dagger_buffer_size=a.dagger_buffer_size,
        backend=a.backend,
    )


def main(argv: list[str] | None = None) -> int:
    """Exit 0 on success, 2 for bad input (unreadable data, an --out that holds a run)."""
    from hifvla_ms.data.validate import DatasetError
    from hifvla_ms.policies.checkpoint import CheckpointError

    cfg = parse_args(argv)
    try:
        ckpt = train(cfg)
    except (MotionSourceMismatch, DatasetError, CheckpointError, FileExistsError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    print(f"checkpoint: {ckpt}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
