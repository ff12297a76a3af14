"""Pixel displacement <-> HiF-VLA's standardised motion values.

One place for the formula so the codec path, the block matcher and the overlay cannot drift apart.
Works on numpy arrays and torch tensors alike (plain elementwise arithmetic).
"""

from __future__ import annotations

from typing import TypeVar

from .constants import MV_MEAN, MV_STD

ArrayT = TypeVar("ArrayT")


def standardize(dx_px: ArrayT, dy_px: ArrayT, width: int, height: int) -> tuple[ArrayT, ArrayT]:
    """Pixels -> HiF-VLA units: divide by the frame width/height, then (v - mean) / std."""
    return (dx_px / width - MV_MEAN[0]) / MV_STD[0], (dy_px / height - MV_MEAN[1]) / MV_STD[1]


def to_pixels(sx: ArrayT, sy: ArrayT, width: int, height: int) -> tuple[ArrayT, ArrayT]:
    """Inverse of `standardize`: HiF-VLA units -> pixel displacement."""
    return (sx * MV_STD[0] + MV_MEAN[0]) * width, (sy * MV_STD[1] + MV_MEAN[1]) * height
