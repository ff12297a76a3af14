"""DAgger rollouts: the current policy acts in the batched env, the scripted expert labels each state.

`DaggerActor` is the module the TorchRL `Collector` runs at every env step:

  1. `HistorySupplier.update(td)`: the policy's history (motion or frames), exactly as in evaluation
  2. the expert's phase machine is fed the *visited* privileged state (reset at episode starts),
     so its action is the label for that state: `expert_action` [N, A]
  3. the `CheckpointPolicy` (sharing the trainer's model) writes the executed `action`

`ExpertChunkLabeler` turns the collected steps into training samples: the model inputs at step t
and, as the action chunk target, the expert labels at the visited steps t .. t+n-1 of the same
episode. Foresight targets do not exist for these samples (`motion_mask` = 0).
"""

from __future__ import annotations

from collections import deque
from pathlib import Path

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModuleBase

from hifvla_ms.policies.base import episode_starts
from hifvla_ms.policies.checkpoint import CheckpointPolicy, model_inputs, save_tensors
from hifvla_ms.policies.history import HistorySupplier


class DaggerActor(TensorDictModuleBase):
    """History -> expert label -> policy action, for one env step of N envs."""

    out_keys = ["action", "expert_action"]

    def __init__(self, policy: CheckpointPolicy, expert, supplier: HistorySupplier | None = None):
        super().__init__()
        self.policy = policy
        self.expert = expert
        self.supplier = supplier or HistorySupplier(policy.requirements, policy.num_envs)
        self.in_keys = list(policy.in_keys) + ["privileged"]

    def forward(self, td: TensorDictBase) -> TensorDictBase:
        starts = episode_starts(td)
        if starts.any():
            self.expert.reset(starts.nonzero().squeeze(-1).to(self.expert.device))
        self.supplier.update(td)
        priv = {k: v for k, v in td.get("privileged").items()}
        td.set("expert_action", self.expert.act(priv).to(td.device))
        return self.policy(td)


class ExpertChunkLabeler:
    """Collected steps [N, T] -> samples of (model inputs at t, expert labels t..t+n-1)."""

    def __init__(self, policy: CheckpointPolicy):
        self.model = policy.model
        self.chunk = policy.model.config.chunk
        self.recent = [deque(maxlen=self.chunk) for _ in range(policy.num_envs)]

    def add(self, batch: TensorDictBase) -> TensorDict | None:
        """Samples completed by the steps of `batch` ([N, T], a Collector batch), or None."""
        samples = []
        for t in range(batch.batch_size[1]):
            step = batch[:, t]
            inputs = model_inputs(self.model, step).cpu()
            inputs.set("expert_action", step.get("expert_action").cpu())
            inputs.set("policy_action", step.get("action").cpu())
            inputs.set("episode_seed", step.get("episode_seed").reshape(-1).cpu())
            inputs.set("elapsed_steps", step.get(("info", "elapsed_steps")).reshape(-1).cpu())
            starts = episode_starts(step).cpu()
            for i, window in enumerate(self.recent):
                if starts[i]:
                    window.clear()
                window.append(inputs[i])
                if len(window) == self.chunk:
                    first = window[0].clone()
                    first.set("actions", torch.stack([w["expert_action"] for w in window]))
                    samples.append(first)
        if not samples:
            return None
        out = torch.stack(samples)
        out.set("motion_mask", torch.zeros(len(samples)))
        cfg = self.model.config
        if not cfg.no_foresight:
            g = cfg.motion_grid
            for cam in cfg.cameras:
                out.set(("foresight", cam), torch.zeros(len(samples), cfg.chunk, 2, g, g))
        return out


class DaggerCollector:
    """Rounds of on-policy data: a TorchRL `Collector` over `env` with a `DaggerActor`.

    `collect(frames)` runs at least `frames` env steps (all envs together) with the current weights
    of `policy.model` and returns the labelled samples (or None).
    """

    def __init__(self, env, policy: CheckpointPolicy, expert, frames_per_env_per_batch: int = 16):
        from torchrl.collectors import Collector

        self.actor = DaggerActor(policy, expert)
        self.labeler = ExpertChunkLabeler(policy)
        self.frames_per_batch = env.num_envs * frames_per_env_per_batch
        self.collector = Collector(
            env,
            self.actor,
            frames_per_batch=self.frames_per_batch,
            total_frames=-1,
            auto_register_policy_transforms=False,
        )
        self._iter = iter(self.collector)
        self.env_steps = 0
        self.episodes = 0
        self.successes = 0

    def collect(self, frames: int) -> TensorDict | None:
        chunks = []
        was_training = self.actor.policy.model.training
        self.actor.policy.model.eval()
        try:
            while frames > 0:
                batch = next(self._iter)
                frames -= batch.numel()
                self.env_steps += batch.numel()
                done = batch.get(("next", "done")).reshape(-1)
                self.episodes += int(done.sum())
                success = batch.get(("next", "info", "success"), None)
                if success is not None:
                    self.successes += int((success.reshape(-1) & done).sum())
                samples = self.labeler.add(batch)
                if samples is not None:
                    chunks.append(samples)
        finally:
            self.actor.policy.model.train(was_training)
        return torch.cat(chunks) if chunks else None

    def shutdown(self) -> None:
        self.collector.shutdown()


__all__ = ["DaggerActor", "DaggerCollector", "ExpertChunkLabeler"]


# -- replay persistence (for --resume) -----------------------------------------------------------
REPLAY_FILE = "replay.safetensors"


def save_replay(buffer, path: Path) -> None:
    """Write the replay buffer's samples to `path` (safetensors, atomically).

    TorchRL's `ReplayBuffer.dumps` would do this but also writes a pickle (`prefetch.pkl`), and
    our checkpoints load no pickle. Only the contents are kept: on load they are re-added in
    order, which restores the round-robin writer's position; the sampler's RNG is not kept.
    """
    samples = buffer[: len(buffer)] if len(buffer) else TensorDict({}, batch_size=[0])
    save_tensors(path, dict(samples.flatten_keys(".").items()))


def load_replay(buffer, path: Path) -> int:
    """Re-add the samples `save_replay` wrote to `path` into `buffer`; returns how many."""
    from safetensors.torch import load_file

    tensors = load_file(str(path))
    if not tensors:
        return 0
    n = next(iter(tensors.values())).shape[0]
    buffer.extend(TensorDict(tensors, batch_size=[n]).unflatten_keys("."))
    return n
