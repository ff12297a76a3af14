"""The training pipeline: behaviour cloning (and optional DAgger) of a registered policy type.

`train(TrainConfig(...))` is what `python -m hifvla_ms.train`, the demo and the tests run. It writes
RUN_DIR/log.jsonl (one JSON line per logged step), RUN_DIR/loss.png and RUN_DIR/ckpt/<step>/
(weights, config, stats, optimizer and RNG state) with RUN_DIR/ckpt/last pointing at the newest
(see `hifvla_ms.policies.checkpoint`). `resume` continues from RUN_DIR/ckpt/last with the same step
counter, optimizer and sampler state. The loop in `train()` reads top to bottom: setup, offline
steps, then DAgger rounds (collect with the current policy, label with the expert, train on a mix
of offline windows and the replay buffer). `TrainConfig`'s `flag(...)` fields are the CLI's flags
(`hifvla_ms.flags`): their help and defaults are spelled only here.
"""

from __future__ import annotations

import json
import sys
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import torch
from tqdm import tqdm

from hifvla_ms.flags import Backend, Device, flag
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
    OfflineBatches,
    check_motion_source,
    compute_stats,
    model_config_for,
)

# CLI flag -> policy-config field of the architecture flags (None: the policy type's default)
ARCHITECTURE_FLAGS = dict(
    dim="dim",
    heads="heads",
    layers="expert_layers",
    insight_layers="insight_layers",
    hindsight_layers="hindsight_layers",
)


def _type_default(_) -> str:  # how --help shows an architecture flag left unset
    return "the policy type's"


@dataclass
class TrainConfig:
    """One training run. The `flag(...)` fields are `python -m hifvla_ms.train`'s flags."""

    data: list[Path] = flag(
        default_factory=list, help="collected dataset folders or .h5 files", required=True
    )
    out: Path = flag(Path("outputs/train"), help="run folder", required=True)
    model: str = flag("hif", help="registered policy type", choices=PolicyConfig.choices)
    history: int = flag(8, help="history length h (motion grids or stacked frames)")
    history_stride: int = flag(1, help="S: history grids/frames S steps apart (a window spans h*S steps)")
    chunk: int = flag(8, help="actions predicted per step (action chunk)")
    cameras: list[str] | None = flag(
        None, help="cameras the policy sees, comma-separated", comma=True, show=lambda _: "base"
    )
    no_foresight: bool = flag(False, help="drop the foresight (future motion) target")
    history_at_input: bool = flag(False, help="feed the history at the input instead of the hindsight expert")
    dim: int | None = flag(None, help="model width", show=_type_default)
    heads: int | None = flag(None, help="attention heads", show=_type_default)
    layers: int | None = flag(None, help="joint expert blocks", show=_type_default)
    insight_layers: int | None = flag(None, help="insight blocks", show=_type_default)
    hindsight_layers: int | None = flag(None, help="hindsight blocks", show=_type_default)
    model_overrides: dict = field(default_factory=dict)  # any other policy-config field (programmatic)
    steps: int = flag(1000, help="gradient steps of the offline phase")
    batch_size: int = flag(32, help="windows per gradient step")
    lr: float = flag(3e-4, help="AdamW learning rate")
    weight_decay: float = flag(0.01, help="AdamW weight decay")
    grad_clip: float = flag(1.0, help="gradient norm clip")
    seed: int = flag(0, help="seed of the weights, the sampler and the DAgger env")
    resume: bool = flag(False, help="continue the run in --out from RUN_DIR/ckpt/last")
    log_every: int = flag(10, help="steps between log.jsonl rows")
    ckpt_every: int = flag(500, help="steps between checkpoints")
    max_episodes: int | None = flag(None, help="use only the first N episodes of the data")
    allow_motion_mismatch: bool = flag(
        False, help="resume a checkpoint on (or mix) data whose motion source (mpeg4/h264/blockmatch) differs"
    )
    num_threads: int | None = flag(None, help="torch CPU threads", show=lambda _: "torch's")
    device: Device = flag("auto", help="where the model trains (auto: CUDA where present)")
    # DAgger
    dagger: bool = flag(False, help="after the offline steps, run DAgger rounds on --task")
    task: str | None = flag(None, help="DAgger env: Task-v1 or Task-v1:variant")
    num_envs: int = flag(2, help="DAgger envs stepped together")
    dagger_rounds: int = flag(1, help="DAgger rounds")
    dagger_steps: int = flag(100, help="gradient steps after each DAgger round")
    dagger_frames: int = flag(256, help="env steps collected per DAgger round (all envs together)")
    dagger_fraction: float = flag(0.5, help="share of each batch drawn from the DAgger replay buffer")
    dagger_buffer_size: int = flag(100_000, help="DAgger replay buffer capacity in samples")
    backend: Backend = flag("auto", help="DAgger env backend, as in collect and eval")

    @property
    def total_steps(self) -> int:
        return self.steps + (self.dagger_rounds * self.dagger_steps if self.dagger else 0)

    def architecture(self) -> dict:
        """Policy-config fields set by the architecture flags and `model_overrides`."""
        flags = {ARCHITECTURE_FLAGS[k]: getattr(self, k) for k in ARCHITECTURE_FLAGS}
        return {**{k: v for k, v in flags.items() if v is not None}, **self.model_overrides}

    def check(self) -> None:
        """Raise ValueError naming the fix for flag combinations that cannot run."""
        if self.dagger:
            if not self.task:
                raise ValueError("--dagger needs --task (the env whose expert labels the visited states)")
            from hifvla_ms.specs import resolve_task_key

            resolve_task_key(self.task)  # UnknownTaskError (a ValueError) lists the known ids
        if self.history_stride < 1:
            raise ValueError(
                f"--history-stride must be >= 1 (1: consecutive frames), got {self.history_stride}"
            )
        resolve_device(self.device)


def make_dataset(cfg: TrainConfig):
    from hifvla_ms.data.loader import WindowDataset

    cams = tuple(cfg.cameras) if cfg.cameras else ("base",)
    return WindowDataset(
        [Path(p) for p in cfg.data],
        history=max(cfg.history, 1),  # the loader needs >= 1; markov / h=0 ignore it
        stride=cfg.history_stride,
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
        history_stride=cfg.history_stride,
        chunk=cfg.chunk,
        cameras=cfg.cameras,
        no_foresight=cfg.no_foresight,
        history_at_input=cfg.history_at_input,
        **cfg.architecture(),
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
