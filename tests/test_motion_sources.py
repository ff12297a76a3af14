"""Motion sources: one interface (reset / step), a registry by name, and offline == online."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from tensordict import TensorDict

from hifvla_ms.data.motion import MOTION_METHODS, episode_motion
from hifvla_ms.motion import MOTION_SOURCES, MotionSource, make_motion_source, register_motion_source
from hifvla_ms.motion.synthetic import moving_square_clip
from hifvla_ms.policies.base import PolicyRequirements
from hifvla_ms.policies.history import HistorySupplier

SIZE = 64


def _clip(velocity: tuple[int, int], frames: int = 5) -> np.ndarray:
    return moving_square_clip(size=SIZE, square=24, start=(12, 16), velocity=velocity, frames=frames)


def test_registry_names_the_methods_collection_accepts():
    assert list(MOTION_SOURCES) == ["mpeg4", "h264", "blockmatch"]
    assert MOTION_METHODS == ("mpeg4", "h264", "blockmatch", "none")
    with pytest.raises(ValueError, match="unknown motion source 'flow'.*blockmatch"):
        make_motion_source("flow", 1, SIZE)


@pytest.mark.parametrize("name", list(MOTION_SOURCES))
def test_streaming_two_envs_equals_the_offline_episode_and_reset_restarts(name):
    """Two envs fed different clips step by step give each clip's `episode` grids (what collection
    stores); a reset makes the next grid zeros and restarts that env's stream."""
    a, b = _clip((3, 0)), _clip((0, 2))
    offline = [episode_motion(a, name), episode_motion(b, name)]
    assert offline[0].shape == (len(a), 2, SIZE // 16, SIZE // 16) and np.abs(offline[0][1:]).sum() > 0
    source = make_motion_source(name, 2, SIZE)
    online = [source.step(torch.from_numpy(np.stack([a[t], b[t]]))) for t in range(len(a))]
    assert all(g.dtype == torch.float32 and g.shape == (2, 2, SIZE // 16, SIZE // 16) for g in online)
    for env in (0, 1):
        np.testing.assert_array_equal(torch.stack([g[env] for g in online]).numpy(), offline[env])
    source.reset([1])
    again = source.step(torch.from_numpy(np.stack([a[0], b[0]])))
    assert again[1].abs().sum() == 0, "a reset env's first frame is a fresh stream (zeros)"
    np.testing.assert_array_equal(
        source.step(torch.from_numpy(np.stack([a[1], b[1]])))[1].numpy(), offline[1][1]
    )


def test_bad_frames_are_errors_naming_the_fix():
    source = make_motion_source("blockmatch", 2, SIZE)
    frames = torch.zeros((2, SIZE, SIZE, 3), dtype=torch.uint8)
    with pytest.raises(ValueError, match="channels-first"):
        source.step(frames.permute(0, 3, 1, 2))
    with pytest.raises(ValueError, match="uint8"):
        source.step(frames.float())
    with pytest.raises(ValueError, match="one frame per env"):
        source.step(frames[:1])


def test_history_supplier_looks_the_source_up_by_name():
    """blockmatch online (the GPU path) through the supplier gives the same window as mpeg4's shape,
    computed on the frames' device, and equals the offline grids of the same frames."""
    clip = _clip((3, 0), frames=4)
    req = PolicyRequirements(
        obs="rgb", cameras=("base",), image_size=SIZE, history="motion", history_length=2
    )
    supplier = HistorySupplier(req, num_envs=1, motion="blockmatch")
    for t, frame in enumerate(clip):
        td = TensorDict(
            {"rgb": {"base": torch.from_numpy(frame[None])}, "info": {"elapsed_steps": torch.tensor([t])}},
            batch_size=[1],
        )
        window = supplier.update(td).get(("hindsight", "base"))
    offline = episode_motion(clip, "blockmatch")
    np.testing.assert_array_equal(window[0].numpy(), offline[-2:])


def test_a_new_source_is_one_registered_class():
    @register_motion_source("test-still")
    class Still(MotionSource):
        """Always zero motion (the smallest possible source)."""

        def reset(self, env_idx=None) -> None:
            pass

        def step(self, frames) -> torch.Tensor:
            frames = self._check(frames)
            return torch.zeros((self.num_envs, 2, *self.grid), device=frames.device)

    try:
        assert episode_motion(_clip((3, 0)), "test-still").shape == (5, 2, 4, 4)
        with pytest.raises(ValueError, match="already"):
            register_motion_source("test-still")(type("Other", (MotionSource,), {}))
    finally:
        del MOTION_SOURCES["test-still"]
