"""Arrow overlay of a motion grid on its frame, for the viewer and the reports."""

from __future__ import annotations

from typing import Any

import cv2
import numpy as np

from .constants import BLOCK
from .normalize import to_pixels


def draw_motion_arrows(
    frame: Any,
    grid: Any,
    *,
    block: int = BLOCK,
    normalized: bool = True,
    scale: float = 1.0,
    min_px: float = 0.5,
    color: tuple[int, int, int] = (255, 0, 0),
    thickness: int = 1,
    tip_length: float = 0.3,
) -> np.ndarray:
    """Draw one arrow per moving cell of `grid` ``[2, Gh, Gw]`` onto a copy of `frame` (uint8 HxWx3).

    Each arrow starts at its cell centre and points along the forward displacement (where the
    content went), `scale` times its length in pixels. `normalized=True` means the grid holds
    HiF-VLA's standardised values (as `extract_video` returns); they are turned back into pixels
    with the frame's size first, so arrow lengths are true pixel displacements. Cells moving less
    than `min_px` get no arrow, which keeps static scenes readable. `color` is in the frame's
    channel order (RGB for our frames).
    """
    if hasattr(frame, "detach"):
        frame = frame.detach().cpu().numpy()
    if hasattr(grid, "detach"):
        grid = grid.detach().cpu().numpy()
    frame, grid = np.asarray(frame), np.asarray(grid, dtype=np.float64)
    if frame.ndim != 3 or frame.shape[2] != 3 or frame.dtype != np.uint8:
        raise ValueError(f"frame must be uint8 [H, W, 3], got {frame.dtype} {tuple(frame.shape)}")
    height, width = frame.shape[:2]
    gh, gw = -(-height // block), -(-width // block)
    if grid.shape != (2, gh, gw):
        raise ValueError(
            f"grid must be [2, {gh}, {gw}] for a {height} x {width} frame and block {block}, got {grid.shape}"
        )
    dx, dy = to_pixels(grid[0], grid[1], width, height) if normalized else (grid[0], grid[1])
    out = np.ascontiguousarray(frame.copy())
    rows, cols = np.nonzero(np.hypot(dx, dy) >= min_px)
    for gy, gx in zip(rows.tolist(), cols.tolist(), strict=True):
        cx, cy = (gx + 0.5) * block, (gy + 0.5) * block
        tip = (round(cx + scale * dx[gy, gx]), round(cy + scale * dy[gy, gx]))
        cv2.arrowedLine(out, (round(cx), round(cy)), tip, color, thickness, cv2.LINE_AA, tipLength=tip_length)
    return out
