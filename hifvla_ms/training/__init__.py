"""Pieces of the trainer (`python -m hifvla_ms.train`): offline batches, statistics, DAgger rollouts."""

from hifvla_ms.training.dagger import DaggerActor, DaggerCollector, ExpertChunkLabeler
from hifvla_ms.training.data import OfflineBatches, compute_stats, model_config_for

__all__ = [
    "DaggerActor",
    "DaggerCollector",
    "ExpertChunkLabeler",
    "OfflineBatches",
    "compute_stats",
    "model_config_for",
]
