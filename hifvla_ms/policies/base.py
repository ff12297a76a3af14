"""The policy interface every collector, evaluator and server drives.

A `BatchedPolicy` is a TorchRL `TensorDictModuleBase`: it reads the observation TensorDict of N envs
and writes `"action"` [N, A] for the current step. Policies that predict action *chunks* implement
`predict_chunk` ([N, n, A]); the base executes chunks open-loop, one action per step, and
re-queries an env when its chunk runs out or its episode restarts. Episode starts are detected
from the observation itself (`info/elapsed_steps == 0`), so a policy also works under TorchRL's
`Collector`, which resets finished envs on its own.

A policy declares what it needs in `requirements` (cameras, image size, history kind and length),
so the caller can build the env and the history the policy expects.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from typing import Literal

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase

HistoryKind = Literal["none", "motion", "frames"]


@dataclass(frozen=True)
class PolicyRequirements:
    """What a policy needs from the env and the history buffers."""

    obs: Literal["rgb", "state"] = "rgb"
    cameras: tuple[str, ...] = ("base",)
    image_size: int = 256
    history: HistoryKind = "none"
    history_length: int = 0
    history_stride: int = 1  # S: the window's grids/frames are S steps apart (motion/history.py)
    chunk: int = 1
    privileged: bool = False  # scripted experts read privileged task state
    # The `info/...` keys the policy reads (None: every key, e.g. a remote policy that is sent the
    # whole observation); the runner adds its own bookkeeping keys and the env reads out no others.
    info_keys: tuple[str, ...] | None = None
    motion_source: str = "mpeg4"  # how history="motion" is computed: mpeg4 | h264 | blockmatch

    def to_dict(self) -> dict:
        return asdict(self)

    def env_info_keys(self) -> tuple[str, ...] | None:
        """`make_env`'s `info_keys` for this policy: its own and `elapsed_steps`, which `episode_starts`
        reads (None: every key)."""
        if self.info_keys is None:
            return None
        return tuple(dict.fromkeys(("elapsed_steps", *self.info_keys)))


def episode_starts(td: TensorDictBase) -> torch.Tensor:
    """bool [N]: envs whose observation is the first of an episode."""
    steps = td.get(("info", "elapsed_steps"), None)
    if steps is None:
        raise KeyError("the observation has no info/elapsed_steps; build envs with hifvla_ms.envs.make_env")
    return steps.reshape(td.batch_size[0], -1)[:, 0] == 0


class BatchedPolicy(TensorDictModuleBase):
    """Base class: subclasses implement `predict_chunk`, and `reset_envs` if they keep state."""

    requirements: PolicyRequirements = PolicyRequirements()
    policy_id: str = "policy"
    out_keys = ["action"]

    def __init__(self, num_envs: int, action_dim: int = 7):
        super().__init__()
        self.num_envs = num_envs
        self.action_dim = action_dim
        n = self.requirements.chunk
        self.register_buffer("_chunk", torch.zeros(num_envs, n, action_dim), persistent=False)
        self.register_buffer("_cursor", torch.full((num_envs,), n, dtype=torch.long), persistent=False)
        self.last_query_count = 0
        self.last_queried = torch.zeros(num_envs, dtype=torch.bool)  # envs that got a new chunk this step

    # -- to implement ------------------------------------------------------------------------------
    def predict_chunk(self, td: TensorDictBase, env_idx: torch.Tensor) -> torch.Tensor:
        """Actions [len(env_idx), chunk, A] for the envs `env_idx` of `td` (a batch of N)."""
        raise NotImplementedError

    def reset_envs(self, env_idx: torch.Tensor) -> None:
        """Forget the per-env state of `env_idx` (new episodes start there)."""

    # -- shared machinery --------------------------------------------------------------------------
    def reset(self, env_idx: torch.Tensor | None = None) -> None:
        """Start new episodes in `env_idx` (all envs when None)."""
        if env_idx is None:
            env_idx = torch.arange(self.num_envs)
        env_idx = torch.as_tensor(env_idx, device=self._cursor.device).long().reshape(-1)
        self._cursor[env_idx] = self.requirements.chunk
        self.reset_envs(env_idx)

    def forward(self, td: TensorDictBase) -> TensorDictBase:
        starts = episode_starts(td).to(self._cursor.device)
        if starts.any():
            self.reset(starts.nonzero().squeeze(-1))
        need = (self._cursor >= self.requirements.chunk).nonzero().squeeze(-1)
        self.last_query_count = int(need.numel())  # the evaluator times only calls that queried
        self.last_queried = torch.zeros(self.num_envs, dtype=torch.bool)
        self.last_queried[need.cpu()] = True
        if need.numel():
            self._chunk[need] = self.predict_chunk(td, need).to(self._chunk)
            self._cursor[need] = 0
        rows = torch.arange(self.num_envs, device=self._cursor.device)
        action = self._chunk[rows, self._cursor]
        self._cursor += 1
        td.set("action", action.to(td.device) if td.device is not None else action)
        return td
