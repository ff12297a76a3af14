"""Uniform random actions: the floor every evaluation should beat."""

from __future__ import annotations

import torch
from tensordict import TensorDictBase

from hifvla_ms.policies.base import BatchedPolicy, PolicyRequirements


class RandomPolicy(BatchedPolicy):
    """Actions uniform in [-1, 1]^A from a seeded generator."""

    requirements = PolicyRequirements(obs="state", chunk=1, info_keys=("elapsed_steps",))
    policy_id = "random"

    def __init__(self, num_envs: int, action_dim: int = 7, seed: int = 0):
        super().__init__(num_envs=num_envs, action_dim=action_dim)
        self.generator = torch.Generator().manual_seed(seed)
        self.in_keys = [("info", "elapsed_steps")]

    def predict_chunk(self, td: TensorDictBase, env_idx: torch.Tensor) -> torch.Tensor:
        return torch.rand(len(env_idx), 1, self.action_dim, generator=self.generator) * 2 - 1
