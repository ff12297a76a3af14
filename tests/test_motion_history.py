"""MotionHistory against a slow reference written straight from HiF-VLA's window rule."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from hifvla_ms.motion import MotionHistory, foresight_targets, foresight_targets_all

H, G = 4, 3


def _reference_window(grids: list[torch.Tensor], h: int) -> torch.Tensor:
    """Rule: at step t the grids of frames max(1, t-h+1)..t, frame 1's repeated at the front
    while fewer exist, all zeros at t=0. grids[k] is frame k's grid; t = len(grids) - 1."""
    t = len(grids) - 1
    if t == 0:
        return torch.zeros(h, *grids[0].shape)
    frames = list(range(max(1, t - h + 1), t + 1))
    frames = [frames[0]] * (h - len(frames)) + frames
    return torch.stack([grids[k] for k in frames])


def _grid(env: int, frame: int) -> torch.Tensor:
    # Unique, non-zero content per (env, frame) so any mix-up shows.
    return torch.full((2, G, G), 100.0 * env + frame) + torch.arange(2.0)[:, None, None]


@pytest.mark.parametrize("steps", [0, 1, H - 1, H, H + 3])
def test_window_rule_at_t(steps: int) -> None:
    n = 3
    hist = MotionHistory(n, H, G)
    seen: list[list[torch.Tensor]] = [[] for _ in range(n)]
    for frame in range(steps + 1):
        grids = torch.stack([_grid(e, frame) for e in range(n)])
        hist.push(grids)
        for e in range(n):
            seen[e].append(grids[e])
    out = hist.get()
    assert out.shape == (n, H, 2, G, G)
    assert torch.equal(hist.t, torch.full((n,), steps))
    for e in range(n):
        assert torch.equal(out[e], _reference_window(seen[e], H)), f"env {e} at t={steps}"
    if steps == 0:
        assert not out.any()


def test_partial_reset_restarts_only_that_env() -> None:
    n = 3
    hist = MotionHistory(n, H, G)
    seen: list[list[torch.Tensor]] = [[] for _ in range(n)]
    for frame in range(H + 5):
        if frame == H + 1:
            hist.reset([1])
            seen[1] = []
        grids = torch.stack([_grid(e, frame) for e in range(n)])
        hist.push(grids)
        for e in range(n):
            seen[e].append(grids[e])
        out = hist.get()
        for e in range(n):
            assert torch.equal(out[e], _reference_window(seen[e], H)), f"env {e} at frame {frame}"
    assert hist.t.tolist() == [H + 4, 3, H + 4]
    hist.reset(torch.tensor([True, False, False]))
    assert hist.t.tolist() == [-1, 3, H + 4] and not hist.get()[0].any()


def test_push_validates_shape_and_accepts_numpy() -> None:
    hist = MotionHistory(2, H, (3, 5))
    hist.push(np.zeros((2, 2, 3, 5), np.float32))
    with pytest.raises(ValueError, match=r"\[N, 2, Gh, Gw\]"):
        hist.push(torch.zeros(2, 2, 5, 3))


def test_foresight_targets() -> None:
    motion = torch.arange(10.0)[:, None, None, None].expand(10, 2, G, G)  # frame k holds k
    assert foresight_targets(motion, 2, 3)[:, 0, 0, 0].tolist() == [3, 4, 5]
    assert foresight_targets(motion, 6, 3)[:, 0, 0, 0].tolist() == [7, 8, 9]
    with pytest.raises(ValueError, match="ends at 9"):
        foresight_targets(motion, 7, 3)
    every = foresight_targets_all(motion, 3)
    assert every.shape == (7, 3, 2, G, G)
    for t in range(7):
        assert torch.equal(every[t], foresight_targets(motion, t, 3))
    np.testing.assert_array_equal(foresight_targets_all(motion.numpy(), 3), every.numpy())


@pytest.mark.parametrize(("h", "stride"), [(1, 1), (3, 2), (4, 5), (2, 12)])
def test_strided_streaming_window_equals_the_loaders_index_rule(h: int, stride: int) -> None:
    """Streamed with partial resets, every env's window is what `hindsight_window_index` picks from
    its whole recorded streams (what the training loader does with a recorded episode)."""
    from hifvla_ms.motion import hindsight_window_index

    n = 3
    hist = MotionHistory(n, h, G, stride=stride)
    pushed: list[list[torch.Tensor]] = [[] for _ in range(n)]  # per env: grid of frame t at [t]
    for step in range(4 * h * stride + 7):
        if step in (h * stride + 1, 3 * h * stride):  # env 1 resets twice, env 2 once
            hist.reset([1] if step == h * stride + 1 else [1, 2])
            pushed[1] = []
            if step == 3 * h * stride:
                pushed[2] = []
        assert hist.next_stream.tolist() == [len(p) % stride for p in pushed]
        grids = torch.stack([_grid(e, 1000 * e + step) for e in range(n)])
        hist.push(grids)
        for e in range(n):
            pushed[e].append(grids[e])
        out = hist.get()
        for e in range(n):
            t = len(pushed[e]) - 1
            stream, positions, zero = hindsight_window_index([t], h, stride)
            frames = stream[0] + stride * positions[0]  # the stream's positions as frame indices
            want = torch.zeros(h, 2, G, G) if zero[0] else torch.stack([pushed[e][f] for f in frames])
            assert torch.equal(out[e], want), f"env {e} at t={t} (h={h}, S={stride})"
