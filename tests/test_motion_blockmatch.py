"""Block matcher: exact on integer translations, codec-compatible layout, clear input errors."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from hifvla_ms.motion import MV_STD, BlockMatchMotion, extract_video
from hifvla_ms.motion.synthetic import moving_square_clip, smooth_texture

RADIUS = 4
SIZE = 96


def _pair(dx: int, dy: int, seed: int = 0) -> tuple[torch.Tensor, torch.Tensor]:
    prev = smooth_texture(SIZE, SIZE, (0, 0), seed=seed)
    curr = smooth_texture(SIZE, SIZE, (dx, dy), seed=seed)
    as_t = lambda a: torch.from_numpy(a).permute(2, 0, 1)[None]  # noqa: E731
    return as_t(prev), as_t(curr)


SHIFTS = [(s, 0) for s in range(-RADIUS, RADIUS + 1) if s] + [(0, s) for s in range(-RADIUS, RADIUS + 1) if s]
SHIFTS += [(RADIUS, -RADIUS), (-1, 2), (3, 3)]


@pytest.mark.parametrize(("dx", "dy"), SHIFTS)
def test_exact_on_integer_translations(dx: int, dy: int) -> None:
    prev, curr = _pair(dx, dy)
    raw = BlockMatchMotion(radius=RADIUS, normalize=False)(prev, curr)
    assert raw.shape == (1, 2, SIZE // 16, SIZE // 16)
    interior = raw[0, :, 1:-1, 1:-1]  # border blocks see content entering the frame
    assert torch.all(interior[0] == dx) and torch.all(interior[1] == dy)
    std = BlockMatchMotion(radius=RADIUS)(prev, curr)
    torch.testing.assert_close(
        std[0, 0, 1:-1, 1:-1], torch.full_like(std[0, 0, 1:-1, 1:-1], dx / SIZE / MV_STD[0])
    )


def test_batched_float_input_and_static_pair() -> None:
    pairs = [_pair(2, -1, seed=1), _pair(-3, 0, seed=2), _pair(0, 0, seed=3)]
    prev = torch.cat([p for p, _ in pairs]).float() / 255
    curr = torch.cat([c for _, c in pairs]).float() / 255
    raw = BlockMatchMotion(radius=RADIUS, normalize=False)(prev, curr)[:, :, 1:-1, 1:-1]
    assert torch.all(raw[0, 0] == 2) and torch.all(raw[0, 1] == -1)
    assert torch.all(raw[1, 0] == -3) and torch.all(raw[1, 1] == 0)
    assert not raw[2].any()


def test_same_sign_and_magnitude_as_codec_on_moving_square() -> None:
    clip = moving_square_clip(128, 64, (24, 24), (3, -2), frames=3)
    codec = extract_video(clip, normalize=False)[2]
    frames = torch.from_numpy(clip).permute(0, 3, 1, 2)
    bm = BlockMatchMotion(radius=RADIUS, normalize=False)(frames[1:2], frames[2:3])[0].numpy()
    moving = np.hypot(codec[0], codec[1]) > 0.5
    assert moving.sum() >= 4
    np.testing.assert_array_equal(bm[:, moving], codec[:, moving])
    far = np.zeros_like(moving)
    far[:, 7] = True  # the rightmost column never touches the square
    assert not bm[:, far].any()


def test_follows_input_device_and_dtype_errors() -> None:
    prev, curr = _pair(1, 0)
    assert BlockMatchMotion(radius=1)(prev, curr).device == prev.device
    with pytest.raises(ValueError, match="channels-last"):
        BlockMatchMotion()(prev.permute(0, 2, 3, 1), curr.permute(0, 2, 3, 1))
    with pytest.raises(ValueError, match="uint8"):
        BlockMatchMotion()(prev.long(), curr.long())
    with pytest.raises(ValueError, match="same shape"):
        BlockMatchMotion()(prev, curr[:, :, :80])


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")
def test_cuda_matches_cpu() -> None:
    prev, curr = _pair(3, -2)
    bm = BlockMatchMotion(radius=RADIUS)
    torch.testing.assert_close(bm(prev.cuda(), curr.cuda()).cpu(), bm(prev, curr))


def test_agreement_metrics() -> None:
    from hifvla_ms.motion.metrics import motion_agreement

    ref = np.zeros((2, 2, 2))
    ref[:, 0, 0] = (3.0, 4.0)  # one moving block, 5 px
    est = np.zeros_like(ref)
    est[:, 0, 0] = (6.0, 8.0)  # same direction, twice as long
    est[:, 1, 1] = (1.0, 0.0)  # spurious motion on a static block
    m = motion_agreement(ref, est)
    assert m["moving_fraction"] == 0.25 and m["blocks"] == 4
    assert m["epe_moving_px"] == pytest.approx(5.0) and m["cos_moving"] == pytest.approx(1.0)
    assert m["epe_all_px"] == pytest.approx((5.0 + 1.0) / 4)
    est[:, 0, 0] = (-3.0, -4.0)
    assert motion_agreement(ref, est)["cos_moving"] == pytest.approx(-1.0)
