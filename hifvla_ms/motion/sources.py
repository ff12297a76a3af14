"""Motion sources: one interface for every way of turning frames into hindsight motion grids.

A motion source serves N envs, one frame per env per step:

- ``reset(env_idx=None)``: the next frame of those envs starts a new stream (its grid is zeros,
  like a codec's I-frame);
- ``step(frames)``: frames uint8 ``[N, H, W, 3]`` (torch or numpy) -> ``Tensor [N, 2, Gh, Gw]``
  float32, standardised as HiF-VLA's grids (``hifvla_ms.motion.codec`` has the semantics), on the
  frames' device;
- ``episode(frames)`` (shared machinery): a whole recorded episode ``[T, H, W, 3]`` ->
  ``[T, 2, Gh, Gw]`` numpy, row 0 zeros; equal to stepping a fresh 1-env source through the frames
  (tested), sources override it only to batch it.

Sources are registered by name (``@register_motion_source("name")``) and built with
``make_motion_source(name, num_envs, size, device)``; the data collector, the online
``HistorySupplier``, the evaluator's ``--record`` and the viewer all look them up by that name,
which is also the name recorded in datasets and checkpoints. Adding one: a class here or in a
module imported by ``hifvla_ms.motion`` (one file), see README "Extending".
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import Any, ClassVar

import numpy as np
import torch

from ._utils import check_frames, env_indices
from .blockmatch import BlockMatchMotion
from .constants import BLOCK


class MotionSource:
    """Base of the registered motion sources (see the module docstring)."""

    name: ClassVar[str] = ""

    # ---------------------------------------------------------------- to implement
    def __init__(
        self, num_envs: int, size: int | tuple[int, int], device: str | torch.device = "cpu"
    ) -> None:
        if num_envs < 1:
            raise ValueError(f"num_envs must be >= 1, got {num_envs}")
        self.num_envs = num_envs
        self.size = (size, size) if isinstance(size, int) else (int(size[0]), int(size[1]))
        self.device = torch.device(device)
        self.grid = (-(-self.size[0] // BLOCK), -(-self.size[1] // BLOCK))

    def reset(self, env_idx: int | Sequence[int] | np.ndarray | torch.Tensor | None = None) -> None:
        raise NotImplementedError

    def step(self, frames: Any) -> torch.Tensor:
        raise NotImplementedError

    # ---------------------------------------------------------------- shared machinery
    def episode(self, frames: Any) -> np.ndarray:
        """``[T, 2, Gh, Gw]`` float32 for one episode's frames ``[T, H, W, 3]`` (row 0 zeros)."""
        self.reset()
        return np.concatenate([self.step(frame[None]).cpu().numpy() for frame in frames])

    def _check(self, frames: Any) -> torch.Tensor:
        """Frames as a uint8 torch tensor [N, H, W, 3] of this source's size (errors name the fix).

        Stays on the frames' device (``codec.as_frames`` would copy a GPU batch to the host)."""
        if not torch.is_tensor(frames):
            frames = torch.from_numpy(np.ascontiguousarray(frames))
        check_frames(frames, size=self.size)
        if frames.shape[0] != self.num_envs:
            raise ValueError(
                f"frames must have one frame per env: leading dim {self.num_envs}, got {frames.shape[0]}"
            )
        return frames


MOTION_SOURCES: dict[str, type[MotionSource]] = {}
"""Name -> motion source class, filled by ``@register_motion_source``."""


def register_motion_source(name: str) -> Callable[[type[MotionSource]], type[MotionSource]]:
    """Class decorator registering a `MotionSource` under ``name`` (one class per name)."""

    def wrap(cls: type[MotionSource]) -> type[MotionSource]:
        if name in MOTION_SOURCES and MOTION_SOURCES[name] is not cls:
            raise ValueError(f"motion source {name!r} is already {MOTION_SOURCES[name].__qualname__}")
        cls.name = name
        MOTION_SOURCES[name] = cls
        return cls

    return wrap


def make_motion_source(
    name: str, num_envs: int, size: int | tuple[int, int], device: str | torch.device = "cpu"
) -> MotionSource:
    """Build the motion source registered as ``name`` (ValueError naming the known ones otherwise)."""
    if name not in MOTION_SOURCES:
        raise ValueError(f"unknown motion source {name!r}; choose one of {sorted(MOTION_SOURCES)}")
    return MOTION_SOURCES[name](num_envs, size, device)


class _CodecSource(MotionSource):
    """Streaming codec motion (`StreamingCodecMotion`): one live encoder/decoder per env, on the CPU."""

    codec: ClassVar[str] = ""

    def __init__(
        self, num_envs: int, size: int | tuple[int, int], device: str | torch.device = "cpu"
    ) -> None:
        super().__init__(num_envs, size, device)
        from .codec import StreamingCodecMotion  # PyAV only where a codec source is used

        self._stream = StreamingCodecMotion(num_envs, self.size, codec=self.codec)

    def reset(self, env_idx: int | Sequence[int] | np.ndarray | torch.Tensor | None = None) -> None:
        self._stream.reset(_as_index(env_idx))

    def step(self, frames: Any) -> torch.Tensor:
        device = frames.device if torch.is_tensor(frames) else self.device
        array = frames.cpu().numpy() if torch.is_tensor(frames) else frames
        return torch.from_numpy(self._stream.step(array)).to(device)

    def episode(self, frames: Any) -> np.ndarray:
        # One-pass encode of the clip, HiF-VLA's training pipeline; equal to streaming bit for bit.
        from .codec import extract_video

        return extract_video(frames, codec=self.codec)


@register_motion_source("mpeg4")
class Mpeg4Source(_CodecSource):
    """MPEG-4 Part 2 codec vectors, HiF-VLA's choice (half-pel, 16 x 16 macroblocks)."""

    codec = "mpeg4"


@register_motion_source("h264")
class H264Source(_CodecSource):
    """H.264 (libx264, one reference frame) codec vectors: quarter-pel, variable block sizes."""

    codec = "h264"


@register_motion_source("blockmatch")
class BlockMatchSource(MotionSource):
    """Torch SAD block matching (`BlockMatchMotion`) against each env's previous frame, on any device,
    so N GPU envs get motion without leaving the GPU."""

    def __init__(
        self, num_envs: int, size: int | tuple[int, int], device: str | torch.device = "cpu"
    ) -> None:
        super().__init__(num_envs, size, device)
        self._match = BlockMatchMotion(block=BLOCK)
        self._prev: torch.Tensor | None = None  # [N, 3, H, W] uint8
        self._fresh = torch.ones(num_envs, dtype=torch.bool)  # next frame starts a stream

    def reset(self, env_idx: int | Sequence[int] | np.ndarray | torch.Tensor | None = None) -> None:
        self._fresh[list(env_indices(_as_index(env_idx), self.num_envs))] = True

    def step(self, frames: Any) -> torch.Tensor:
        curr = self._check(frames).permute(0, 3, 1, 2)
        prev = curr if self._prev is None else self._prev.to(curr.device)
        fresh = self._fresh.to(curr.device)
        prev = torch.where(fresh[:, None, None, None], curr, prev)  # a new stream compares to itself
        grids = self._match(prev, curr)
        grids = torch.where(fresh[:, None, None, None], torch.zeros_like(grids), grids)
        self._prev, self._fresh = curr.clone(), torch.zeros_like(self._fresh)
        return grids

    def episode(self, frames: Any) -> np.ndarray:
        # All consecutive pairs in one batched call (same grids as stepping, much faster).
        x = torch.as_tensor(np.ascontiguousarray(frames)).permute(0, 3, 1, 2)
        moves = self._match(x[:-1], x[1:]).numpy()
        zeros = np.zeros((1, 2, *self.grid), np.float32)
        return np.concatenate([zeros, moves]) if len(moves) else zeros


def _as_index(env_idx: Any) -> Any:
    return env_idx.cpu().numpy() if torch.is_tensor(env_idx) else env_idx
