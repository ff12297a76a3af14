"""Attach hindsight motion grids to a recorded episode (one method for collection and evaluation)."""

from __future__ import annotations

import numpy as np

from hifvla_ms.data.episode import EpisodeRecord
from hifvla_ms.motion import BLOCK, DEFAULT_FPS, MOTION_SOURCES, MV_MEAN, MV_STD, make_motion_source

MOTION_METHODS = (*MOTION_SOURCES, "none")  # the registered motion sources, or no motion


def episode_motion(frames: np.ndarray, method: str) -> np.ndarray:
    """[T+1, 2, G, G] standardised motion for an episode's frames [T+1, H, W, 3] uint8, row 0 zeros.

    ``method`` names a registered motion source (`hifvla_ms.motion.sources`); codecs re-encode the
    whole episode with one I-frame, as HiF-VLA's training pipeline does.
    """
    if method not in MOTION_SOURCES:
        raise ValueError(f"unknown motion method {method!r}; choose one of {MOTION_METHODS}")
    return make_motion_source(method, 1, tuple(frames.shape[1:3])).episode(frames)


def attach_motion(ep: EpisodeRecord, cameras: tuple[str, ...], method: str) -> None:
    """Fill `ep.motion[cam]` for every camera (no-op for method "none" or state-only episodes)."""
    if method == "none" or not cameras:
        return
    for cam in cameras:
        ep.motion[cam] = episode_motion(ep.rgb(cam), method).astype(np.float32)
    ep.motion_attrs = dict(
        codec=method,
        fps=DEFAULT_FPS,
        block=BLOCK,
        normalization="hifvla-standardized",
        mean=np.asarray(MV_MEAN, np.float64),
        std=np.asarray(MV_STD, np.float64),
        layout="[T+1, 2(x right, y down), Gh, Gw]; row t = motion from frame t-1 to t; row 0 zeros",
    )
