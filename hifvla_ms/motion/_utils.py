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


def check_frames(frames: Any, *, name: str = "frames", size: tuple[int, int] | None = None) -> None:
    """Raise a ValueError saying what was expected and how to fix it unless ``frames`` (numpy or
    torch, any device; only shape and dtype are read, nothing is copied) is uint8 RGB ``[T, H, W, 3]``.

    A float or CHW frame would otherwise encode silently into garbage vectors."""
    shape = tuple(frames.shape)
    if len(shape) != 4 or shape[-1] != 3:
        hint = " (channels-first? use x.permute(0, 2, 3, 1))" if len(shape) == 4 and shape[1] == 3 else ""
        raise ValueError(f"{name} must have shape [T, H, W, 3] (RGB, channels last), got {shape}{hint}")
    if str(frames.dtype).rsplit(".", 1)[-1] != "uint8":
        raise ValueError(
            f"{name} must be uint8 RGB in 0..255, got dtype {frames.dtype}; "
            "convert with (x * 255).clip(0, 255).astype(np.uint8) if it is float in 0..1"
        )
    if shape[1] < 2 or shape[2] < 2:
        raise ValueError(f"{name} must be at least 2 x 2 pixels, got {shape[1]} x {shape[2]}")
    if size is not None and shape[1:3] != tuple(size):
        raise ValueError(f"{name} must be {size[0]} x {size[1]} pixels (H x W), got {shape[1]} x {shape[2]}")
