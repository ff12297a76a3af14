"""Attach hindsight motion grids to a recorded episode (one method for collection and evaluation)."""

from __future__ import annotations

import numpy as np
import torch

from hifvla_ms.data.episode import EpisodeRecord
from hifvla_ms.motion import BLOCK, DEFAULT_FPS, MV_MEAN, MV_STD, BlockMatchMotion, extract_video

MOTION_METHODS = ("mpeg4", "h264", "blockmatch", "none")


def episode_motion(frames: np.ndarray, method: str) -> np.ndarray:
    """[T+1, 2, G, G] standardised motion for an episode's frames [T+1, H, W, 3] uint8.

    Codecs re-encode the whole episode with one I-frame, as HiF-VLA's training pipeline does, so
    row 0 is zeros. The block matcher compares consecutive frames and also gives zeros at row 0.
    """
    if method in ("mpeg4", "h264"):
        return extract_video(frames, codec=method)
    if method == "blockmatch":
        x = torch.from_numpy(np.ascontiguousarray(frames)).permute(0, 3, 1, 2)
        moves = BlockMatchMotion(block=BLOCK)(x[:-1], x[1:]).numpy()
        return (
            np.concatenate([np.zeros_like(moves[:1]), moves])
            if len(moves)
            else np.zeros((1, *moves.shape[1:]), np.float32)
        )
    raise ValueError(f"unknown motion method {method!r}; choose one of {MOTION_METHODS}")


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
