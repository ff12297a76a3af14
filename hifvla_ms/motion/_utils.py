"""Small helpers shared inside `hifvla_ms.motion`."""

from __future__ import annotations

from typing import Any

import numpy as np


def env_indices(env_idx: Any, num_envs: int) -> list[int]:
    """None -> all envs; int, index sequence or boolean mask -> the listed envs."""
    if env_idx is None:
        return list(range(num_envs))
    idx = np.asarray(env_idx.cpu() if hasattr(env_idx, "cpu") else env_idx)
    if idx.dtype == bool:
        if idx.shape != (num_envs,):
            raise ValueError(f"a boolean env mask must have shape ({num_envs},), got {idx.shape}")
        idx = np.flatnonzero(idx)
    idx = np.atleast_1d(idx).astype(np.int64)
    if idx.size and (idx.min() < 0 or idx.max() >= num_envs):
        raise ValueError(f"env indices must be in [0, {num_envs}), got {idx.tolist()}")
    return idx.tolist()
