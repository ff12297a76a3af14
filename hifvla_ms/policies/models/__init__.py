"""Trainable policy networks: the HiF-VLA-style model and its markov / framestack baselines."""

from hifvla_ms.policies.models.configuration_hif import (
    MODELS,
    FramestackConfig,
    HifConfig,
    MarkovConfig,
    NormStats,
    PolicyConfig,
)
from hifvla_ms.policies.models.modeling_hif import HifPolicyModel, num_parameters
from hifvla_ms.policies.models.vocab import build_vocab, clean_instruction, tokenize

__all__ = [
    "MODELS",
    "FramestackConfig",
    "HifConfig",
    "MarkovConfig",
    "PolicyConfig",
    "HifPolicyModel",
    "NormStats",
    "build_vocab",
    "clean_instruction",
    "num_parameters",
    "tokenize",
]
