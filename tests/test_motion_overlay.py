"""Arrow overlay: arrows where and in the direction the grid says, frame left untouched."""

from __future__ import annotations

import numpy as np
import pytest

from hifvla_ms.motion import draw_motion_arrows, standardize


def test_arrow_drawn_from_cell_centre_along_pixel_displacement() -> None:
    frame = np.zeros((64, 64, 3), np.uint8)
    grid = np.zeros((2, 4, 4), np.float32)
    sx, sy = standardize(np.float64(12.0), np.float64(0.0), 64, 64)  # +12 px in x, in HiF-VLA units
    grid[:, 1, 1] = (sx, sy)
    out = draw_motion_arrows(frame, grid, color=(0, 255, 0))
    assert not frame.any(), "input frame must not be modified"
    ys, xs = np.nonzero(out[..., 1])
    assert not out[..., 0].any() and not out[..., 2].any()
    # Cell (1, 1) has its centre at (24, 24); the arrow runs right to x = 36.
    assert xs.min() >= 22 and 35 <= xs.max() <= 38
    assert abs(np.median(ys) - 24) <= 1


def test_static_cells_get_no_arrows_and_raw_mode() -> None:
    frame = np.full((32, 48, 3), 7, np.uint8)
    assert np.array_equal(draw_motion_arrows(frame, np.zeros((2, 2, 3))), frame)
    raw = np.zeros((2, 2, 3))
    raw[1, 0, 2] = -6.0  # 6 px up, raw pixels
    out = draw_motion_arrows(frame, raw, normalized=False)
    changed = np.nonzero((out != frame).any(-1))
    assert changed[1].min() >= 38 and changed[0].min() <= 3  # cell centre (40, 8), tip at y = 2


def test_shape_errors() -> None:
    with pytest.raises(ValueError, match=r"\[2, 2, 2\]"):
        draw_motion_arrows(np.zeros((32, 32, 3), np.uint8), np.zeros((2, 4, 4)))
    with pytest.raises(ValueError, match="uint8"):
        draw_motion_arrows(np.zeros((32, 32, 3), np.float32), np.zeros((2, 2, 2)))
