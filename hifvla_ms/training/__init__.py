"""The training pipeline (`train(TrainConfig)`, run by `python -m hifvla_ms.train` and the demo) and
its pieces: offline batches, statistics, DAgger rollouts."""

from hifvla_ms.training.dagger import DaggerActor, DaggerCollector, ExpertChunkLabeler
from hifvla_ms.training.data import OfflineBatches, compute_stats, model_config_for
from hifvla_ms.training.pipeline import TrainConfig, train

__all__ = [
    "DaggerActor",
    "DaggerCollector",
    "ExpertChunkLabeler",
    "OfflineBatches",
    "TrainConfig",
    "compute_stats",
    "model_config_for",
    "train",
]
