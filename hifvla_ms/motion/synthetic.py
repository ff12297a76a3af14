"""Synthetic frames with known motion, for tests and self-checks of the motion extractors.

Codec motion search needs texture, and noise is coded as intra (REFERENCE.md section 8), so the
texture is a smooth sum of sinusoids. It is evaluated at shifted coordinates, so an integer shift
is an exact translation with new content entering at the edge (no wrap-around).
"""

from __future__ import annotations

import numpy as np


def smooth_texture(height: int, width: int, shift: tuple[int, int] = (0, 0), seed: int = 0) -> np.ndarray:
    """uint8 RGB ``[H, W, 3]`` texture whose content is moved by ``shift = (dx, dy)`` pixels."""
    rng = np.random.default_rng(seed)
    yy, xx = np.mgrid[0:height, 0:width].astype(np.float64)
    x, y = xx - shift[0], yy - shift[1]
    img = np.zeros((height, width))
    for _ in range(6):
        fx, fy = rng.uniform(-0.35, 0.35, size=2)
        img += rng.uniform(15, 30) * np.sin(fx * x + fy * y + rng.uniform(0, 2 * np.pi))
    img = 128 + img * (100 / max(np.abs(img).max(), 1e-9))
    gains = np.array([1.0, 0.85, 0.7])
    return np.clip(img[..., None] * gains, 0, 255).round().astype(np.uint8)


def moving_square_clip(
    size: int = 128,
    square: int = 48,
    start: tuple[int, int] = (24, 32),
    velocity: tuple[int, int] = (3, 0),
    frames: int = 6,
    background: int = 90,
) -> np.ndarray:
    """A textured square moving by ``velocity = (vx, vy)`` px per frame over a flat background.

    Returns uint8 ``[frames, size, size, 3]``. The texture moves with the square, so every block
    fully inside the square has exactly the square's motion and the flat background has none.
    """
    tex = smooth_texture(square, square, seed=1)
    clip = np.full((frames, size, size, 3), background, dtype=np.uint8)
    for i in range(frames):
        x0, y0 = start[0] + i * velocity[0], start[1] + i * velocity[1]
        if min(x0, y0) < 0 or max(x0, y0) + square > size:
            raise ValueError(
                f"square leaves the {size} px frame at frame {i}; shorten the clip or slow it down"
            )
        clip[i, y0 : y0 + square, x0 : x0 + square] = tex
    return clip
