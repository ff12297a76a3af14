"""Codec motion: HiF-VLA's semantics on known motion, streaming == offline, input validation."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from hifvla_ms.motion import (
    MV_STD,
    StreamingCodecMotion,
    extract_video,
    grid_shape,
    motion_vectors_to_grid,
    reencode_window_motion,
)
from hifvla_ms.motion.synthetic import moving_square_clip, smooth_texture

BLOCK = 16
SIZE, SQUARE, START = 128, 64, (24, 24)


def _square_cells(velocity: tuple[int, int], frame: int) -> tuple[np.ndarray, np.ndarray]:
    """Masks of cells fully inside the square in frames frame-1 and frame, and cells far from it."""
    g = SIZE // BLOCK
    inside = np.zeros((g, g), dtype=bool)
    near = np.zeros((g, g), dtype=bool)
    for f in (frame - 1, frame):
        x0, y0 = START[0] + f * velocity[0], START[1] + f * velocity[1]
        c0, c1 = -(-x0 // BLOCK), (x0 + SQUARE) // BLOCK  # fully covered columns
        r0, r1 = -(-y0 // BLOCK), (y0 + SQUARE) // BLOCK
        cover = np.zeros_like(inside)
        cover[r0:r1, c0:c1] = True
        inside = cover if f == frame - 1 else inside & cover
        # Any cell the square touches, grown by one cell: the codec may code edges oddly there.
        n0, n1 = max(x0 // BLOCK - 1, 0), (x0 + SQUARE - 1) // BLOCK + 2
        m0, m1 = max(y0 // BLOCK - 1, 0), (y0 + SQUARE - 1) // BLOCK + 2
        near[m0:m1, n0:n1] = True
    return inside, ~near


@pytest.mark.parametrize("codec", ["mpeg4", "h264"])
@pytest.mark.parametrize("velocity", [(3, 0), (-2, 0), (0, 2), (2, -2)])
def test_moving_square_direction_magnitude_and_zeros(codec: str, velocity: tuple[int, int]) -> None:
    clip = moving_square_clip(SIZE, SQUARE, START, velocity, frames=5)
    raw = extract_video(clip, codec=codec, normalize=False)
    std = extract_video(clip, codec=codec)
    assert raw.shape == std.shape == (5, 2, SIZE // BLOCK, SIZE // BLOCK)
    assert raw.dtype == np.float32
    assert not raw[0].any(), "frame 0 is the I-frame: all zeros"
    for f in range(1, 5):
        inside, far = _square_cells(velocity, f)
        assert inside.sum() >= 4
        # mpeg4 is exact here. x264's quarter-pel search lands up to half a pixel off in some
        # partitions, and the max-pool keeps the largest, so h264 gets 0.5 px and an exact median.
        tol = 0.0 if codec == "mpeg4" else 0.5
        assert np.median(raw[f, 0][inside]) == velocity[0] and np.median(raw[f, 1][inside]) == velocity[1]
        np.testing.assert_allclose(raw[f, 0][inside], velocity[0], atol=tol, rtol=0)
        np.testing.assert_allclose(raw[f, 1][inside], velocity[1], atol=tol, rtol=0)
        if codec == "mpeg4":
            assert not raw[f][:, far].any(), "static flat background must be exactly zero"
        # h264 is not checked there: its P-skip blocks inherit the neighbours' predicted vector,
        # so a flat background next to a moving object reports motion (a property of the codec).
    # Standardised = pixels / size / std, in HiF-VLA's order of operations.
    expected = np.stack([raw[:, 0] / SIZE / MV_STD[0], raw[:, 1] / SIZE / MV_STD[1]], axis=1)
    np.testing.assert_allclose(std, expected, rtol=1e-6)


def _mv_records(rows: list[tuple[int, int, int, int, int, int]]) -> np.ndarray:
    """AVMotionVector-like records from (source, dst_x, dst_y, motion_x, motion_y, motion_scale)."""
    dtype = [
        ("source", "i4"),
        ("dst_x", "i2"),
        ("dst_y", "i2"),
        ("motion_x", "i4"),
        ("motion_y", "i4"),
        ("motion_scale", "u2"),
    ]
    return np.array(rows, dtype=dtype)


def test_grid_conversion_is_signed_max_pool_with_empty_cells_zero() -> None:
    # Two vectors in cell (0, 0): x max of -1 and -3 px is -1 (a signed max, not max |v|);
    # y comes from the other vector. Cell (0, 1) gets one vector; the rest stay 0.
    mvs = _mv_records([(-1, 4, 4, 2, -6, 2), (-1, 12, 12, 6, 2, 2), (-1, 24, 8, 8, 0, 4)])
    grid = motion_vectors_to_grid(mvs, 32, 32, normalize=False)
    np.testing.assert_array_equal(grid[:, 0, 0], [-1.0, 3.0])
    np.testing.assert_array_equal(grid[:, 0, 1], [-2.0, 0.0])
    assert not grid[:, 1].any()
    assert not motion_vectors_to_grid(None, 32, 32).any()


def test_grid_conversion_clips_positions_and_last_write_wins_per_pixel() -> None:
    # Width 20 -> 2 columns. Both vectors are clipped onto pixel (19, 0): HiF-VLA's dense map
    # keeps the later one (+1 px), even though the earlier one (+5 px) is larger.
    mvs = _mv_records([(-1, 30, 0, -10, 0, 2), (-1, 25, 0, -2, 0, 2)])
    grid = motion_vectors_to_grid(mvs, 20, 20, normalize=False)
    assert grid.shape == (2, 2, 2) == (2, *grid_shape(20, 20))
    assert grid[0, 0, 1] == 1.0


def _textured_clip(t: int, size: int, step: tuple[int, int], seed: int) -> np.ndarray:
    return np.stack([smooth_texture(size, size, (i * step[0], i * step[1]), seed=seed) for i in range(t)])


@pytest.mark.parametrize("codec", ["mpeg4", "h264"])
def test_unclipped_frames_never_put_two_vectors_on_one_pixel(codec: str) -> None:
    # The grid conversion skips its last-write-wins sort when no position was clipped; that is
    # exact only if real decoders export at most one vector per block centre. Check the decoder.
    from hifvla_ms.motion.codec import _open_pair, _to_yuv

    clip = _textured_clip(8, 64, (3, -2), seed=4)
    enc, dec = _open_pair(codec, 64, 64, 6)
    packets = [p for i, f in enumerate(clip) for p in enc.encode(_to_yuv(f, i))] + list(enc.encode(None))
    seen = 0
    for frame in [f for p in packets for f in dec.decode(p)]:
        side = frame.side_data.get("MOTION_VECTORS")
        if side is None:
            continue
        mvs = side.to_ndarray()
        pixels = mvs["dst_y"].astype(np.int64) * 64 + mvs["dst_x"]
        assert len(np.unique(pixels)) == len(pixels)
        seen += len(pixels)
    assert seen > 0


@pytest.mark.parametrize("codec", ["mpeg4", "h264"])
def test_streaming_equals_offline_bit_for_bit_with_resets(codec: str) -> None:
    n, t, size = 3, 7, 64
    clips = [_textured_clip(t, size, (e + 1, -e), seed=e) for e in range(n)]
    stream = StreamingCodecMotion(n, size, codec=codec)
    out = np.stack([stream.step(np.stack([c[i] for c in clips])) for i in range(t)], axis=1)
    for e in range(n):
        assert np.array_equal(out[e], extract_video(clips[e], codec=codec)), f"env {e}"
    assert out[:, 1:].any(), "the clips move: some vectors must be non-zero"

    # Reset env 1 mid-episode: its stream restarts on the new clip, the others continue untouched.
    stream.reset(1)
    fresh = _textured_clip(4, size, (2, 2), seed=9)
    more = [_textured_clip(t + 4, size, (e + 1, -e), seed=e)[t:] for e in range(n)]
    more[1] = fresh
    out2 = np.stack([stream.step(np.stack([c[i] for c in more])) for i in range(4)], axis=1)
    assert np.array_equal(out2[1], extract_video(fresh, codec=codec))
    for e in (0, 2):
        full = _textured_clip(t + 4, size, (e + 1, -e), seed=e)
        assert np.array_equal(out2[e], extract_video(full, codec=codec)[t:]), f"env {e}"


def test_torch_input_and_odd_size_padding() -> None:
    clip = _textured_clip(3, 40, (2, 0), seed=3)[:, :37, :]  # 37 x 40: not a multiple of 16
    out = extract_video(torch.from_numpy(np.ascontiguousarray(clip)))
    assert out.shape == (3, 2, 3, 3)
    assert np.array_equal(out, extract_video(clip))


@pytest.mark.parametrize(
    ("frames", "match"),
    [
        (np.zeros((4, 3, 32, 32), np.uint8), "channels-first"),
        (np.zeros((4, 32, 32, 3), np.float32), "uint8"),
        (np.zeros((32, 32, 3), np.uint8), r"\[T, H, W, 3\]"),
        ([[1, 2, 3]], "numpy array or torch tensor"),
    ],
)
def test_bad_frames_raise_clear_errors(frames: object, match: str) -> None:
    with pytest.raises(ValueError, match=match):
        extract_video(frames)


def test_streaming_rejects_wrong_size_and_env_count() -> None:
    stream = StreamingCodecMotion(2, 32)
    with pytest.raises(ValueError, match="32 x 32"):
        stream.step(np.zeros((2, 48, 32, 3), np.uint8))
    with pytest.raises(ValueError, match="one frame per env"):
        stream.step(np.zeros((3, 32, 32, 3), np.uint8))
    with pytest.raises(ValueError, match="codec must be one of"):
        extract_video(np.zeros((2, 32, 32, 3), np.uint8), codec="vp9")


def test_reencode_window_follows_hifvla_eval_rule() -> None:
    h, size = 4, 64
    clip = _textured_clip(h + 1, size, (2, 1), seed=5)
    assert not reencode_window_motion(clip[:1], h).any()
    short = reencode_window_motion(clip[:3], h)  # 3 frames -> 2 vectors, first repeated twice
    assert short.shape == (h, 2, 4, 4)
    mv = extract_video(clip[:3])[1:]
    assert np.array_equal(short, np.concatenate([mv[:1], mv[:1], mv]))
    assert np.array_equal(reencode_window_motion(clip, h), extract_video(clip)[1:])
    with pytest.raises(ValueError, match="at most h\\+1"):
        reencode_window_motion(_textured_clip(h + 2, size, (1, 0), seed=0), h)
