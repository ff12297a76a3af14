"""Datasets: ManiSkill-compatible HDF5 trajectories with RGB, actions, language and motion vectors."""

from hifvla_ms.data.episode import EpisodeBuilder, EpisodeRecord
from hifvla_ms.data.validate import DatasetError, inspect_dataset, validate_dataset
from hifvla_ms.data.writer import DatasetWriter

__all__ = [
    "DatasetError",
    "DatasetWriter",
    "EpisodeBuilder",
    "EpisodeRecord",
    "inspect_dataset",
    "validate_dataset",
]
