"""Camera panel images: an RGB frame with its motion vectors drawn as arrows."""

from __future__ import annotations

import cv2
import numpy as np

from hifvla_ms.motion.constants import BLOCK
from hifvla_ms.motion.overlay import draw_motion_arrows

PANEL_PX = 256  # frames are upscaled to about this width so arrows stay readable
ACTUAL_RGB = (255, 40, 40)  # motion that happened
PREDICTED_RGB = (0, 230, 255)  # motion the policy predicted


def _upscale(frame: np.ndarray) -> tuple[np.ndarray, int]:
    factor = max(1, PANEL_PX // frame.shape[1])
    if factor == 1:
        return frame, 1
    return cv2.resize(frame, None, fx=factor, fy=factor, interpolation=cv2.INTER_NEAREST), factor


def _arrows(
    frame: np.ndarray, grid: np.ndarray | None, factor: int, color: tuple[int, int, int]
) -> np.ndarray:
    if grid is None:
        return frame
    try:
        return draw_motion_arrows(frame, grid, block=BLOCK * factor, color=color, thickness=2, min_px=1.0)
    except ValueError:  # a grid that does not match the frame: show the frame alone
        return frame


def camera_image(
    rgb: np.ndarray,
    motion: np.ndarray | None,
    foresight: np.ndarray | None,
    step: int,
) -> np.ndarray:
    """The panel image of one camera at `step` (uint8 [H, W, 3]).

    Left: frame `step` with the hindsight motion `motion[step]` (red, from step-1 to step). When a
    predicted foresight ``[T+1, n, 2, Gh, Gw]`` is given, a second tile on the right shows frame
    `step` with the predicted motion to step+1, ``foresight[step, 0]`` (cyan), over the motion that
    actually happened next, ``motion[step + 1]`` (red).
    """
    step = int(np.clip(step, 0, len(rgb) - 1))
    frame, factor = _upscale(np.ascontiguousarray(rgb[step]))
    hind = _arrows(frame, None if motion is None else motion[step], factor, ACTUAL_RGB)
    if foresight is None:
        return hind
    actual_next = None if motion is None or step + 1 >= len(motion) else motion[step + 1]
    pred = foresight[step, 0] if step < len(foresight) else None
    tile = _arrows(frame, actual_next, factor, ACTUAL_RGB)
    tile = _arrows(tile, pred, factor, PREDICTED_RGB)
    gap = np.full((frame.shape[0], 4, 3), 255, dtype=np.uint8)
    return np.concatenate([hind, gap, tile], axis=1)
