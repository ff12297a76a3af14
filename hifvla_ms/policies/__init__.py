"""Batched policies: TensorDict of N observations in, actions out (TorchRL modules)."""

from hifvla_ms.policies.base import BatchedPolicy, PolicyRequirements, episode_starts
from hifvla_ms.policies.expert import ExpertPolicy
from hifvla_ms.policies.random import RandomPolicy

__all__ = ["BatchedPolicy", "ExpertPolicy", "PolicyRequirements", "RandomPolicy", "episode_starts"]
from hifvla_ms.policies.registry import load_policy as load_policy  # re-export; checkpoints load lazily
