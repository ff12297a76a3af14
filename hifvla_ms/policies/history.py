"""Supply the history a policy declares (`PolicyRequirements.history`) from live observations.

The evaluator (and DAgger's collector) call `HistorySupplier.update(td)` once per env step, before
the policy. It writes the same keys `hifvla_ms.data.loader.WindowDataset` yields for training:

  hindsight/<cam>   float32 [N, h, 2, G, G]  (history="motion"): the policy's motion source
                    (`hifvla_ms.motion.sources`: mpeg4 / h264 stream one codec per env, blockmatch
                    runs on the frames' device; `requirements.motion_source`, as trained), into a
                    `MotionHistory` window; cost flat in h
  frames/<cam>      uint8 [N, h, H, W, 3]    (history="frames"): the h frames before the current one

Both windows come from the one rule the training loader indexes recorded episodes with
(`hifvla_ms.motion.hindsight_window_index` and `frame_window_index`; `tests/test_history_agreement.py`
checks on a collected episode that the two give identical windows). With `history_stride` S > 1
each env keeps S motion sources, one per residue of its step count mod S, and every step feeds one
frame to one of them, so the cost per step (and per query) is the same as at S = 1; the frame
window picks frames S apart from a ring of the last h*S + 1 frames.

Episode starts are read from `info/elapsed_steps == 0`, so streams restart exactly when envs reset.
"""

from __future__ import annotations

import time

import numpy as np
import torch
from tensordict import TensorDictBase

from hifvla_ms.motion import MotionHistory, MotionSource, frame_window_index, make_motion_source
from hifvla_ms.policies.base import PolicyRequirements, episode_starts


class StridedMotionSources:
    """Per env, S motion sources of one env each: source r of env i sees env i's frames r, r+S, ...

    (At S = 1 one batched source serves all envs; this is the S > 1 case, where envs that reset at
    different times are on different streams at the same step.)
    """

    def __init__(self, num_envs: int, size: tuple[int, int], stride: int, motion: str, device):
        self.sources: list[list[MotionSource]] = [
            [make_motion_source(motion, 1, size, device=device) for _ in range(stride)]
            for _ in range(num_envs)
        ]
        self.grid = self.sources[0][0].grid

    def reset(self, env_idx: np.ndarray) -> None:
        for i in np.asarray(env_idx).reshape(-1).tolist():
            for source in self.sources[i]:
                source.reset([0])

    def step(self, frames: torch.Tensor, streams: np.ndarray) -> torch.Tensor:
        """Env i's frame into its source `streams[i]`; the grids [N, 2, Gh, Gw]."""
        return torch.cat(
            [
                self.sources[i][int(r)].step(frame[None])
                for i, (frame, r) in enumerate(zip(frames, streams, strict=True))
            ]
        )


class HistorySupplier:
    """Per-env motion or frame history for N envs, updated one step at a time."""

    def __init__(self, requirements: PolicyRequirements, num_envs: int, motion: str | None = None):
        """`motion` overrides `requirements.motion_source` (the source the policy was trained on)."""
        self.req = requirements
        self.num_envs = num_envs
        self.h = requirements.history_length
        self.stride = requirements.history_stride
        self.motion = motion or requirements.motion_source  # a registered motion source name
        self.motion_s = 0.0  # time spent in motion extraction since construction
        self.motion_calls = 0
        self._sources: dict[str, MotionSource | StridedMotionSources] = {}
        self._windows: dict[str, MotionHistory] = {}
        self._frames: dict[str, torch.Tensor] = {}  # per camera, the ring of recent frames
        self._frame_t: dict[str, np.ndarray] = {}  # per camera, each env's step t (-1: none yet)
        self._envs: torch.Tensor | None = None  # arange(N) on the frames' device, for the ring's gathers

    @property
    def active(self) -> bool:
        return self.req.history != "none" and self.h > 0

    def update(self, td: TensorDictBase) -> TensorDictBase:
        """Add this step's history keys to `td` (in place) and return it."""
        if not self.active:
            return td
        starts = episode_starts(td).cpu()
        for cam in self.req.cameras:
            frame = td.get(("rgb", cam))
            if self.req.history == "motion":
                window = self._motion(cam, frame, starts)
                td.set(("hindsight", cam), window if td.device is None else window.to(td.device))
            else:
                td.set(("frames", cam), self._frame_window(cam, frame, starts))
        return td

    def _motion(self, cam: str, frame: torch.Tensor, starts: torch.Tensor) -> torch.Tensor:
        t0 = time.perf_counter()
        if cam not in self._sources:
            size = tuple(frame.shape[1:3])
            self._sources[cam] = (
                make_motion_source(self.motion, self.num_envs, size, device=frame.device)
                if self.stride == 1
                else StridedMotionSources(self.num_envs, size, self.stride, self.motion, frame.device)
            )
            self._windows[cam] = MotionHistory(
                self.num_envs, self.h, self._sources[cam].grid, stride=self.stride, device=frame.device
            )
        source, window = self._sources[cam], self._windows[cam]
        if starts.any():
            idx = starts.nonzero().squeeze(-1).numpy()
            source.reset(idx)
            window.reset(idx)
        if self.stride == 1:
            window.push(source.step(frame))
        else:
            window.push(source.step(frame, window.next_stream))
        self.motion_s += time.perf_counter() - t0
        self.motion_calls += 1
        return window.get()

    def _frame_window(self, cam: str, frame: torch.Tensor, starts: torch.Tensor) -> torch.Tensor:
        # The frames `frame_window_index(t, h, S)` names (t-h*S .. t-S, clamped to frame 0), from a
        # ring of the last h*S + 1 frames (slot = frame index mod depth): frame 0 is still there for
        # as long as a window clamps to it (t < h*S).
        depth = self.h * self.stride + 1
        if cam not in self._frames:
            self._frames[cam] = torch.zeros(
                (self.num_envs, depth, *frame.shape[1:]), dtype=frame.dtype, device=frame.device
            )
            self._frame_t[cam] = np.full(self.num_envs, -1, dtype=np.int64)
            self._envs = torch.arange(self.num_envs, device=frame.device)
        ring, t, envs = self._frames[cam], self._frame_t[cam], self._envs
        t += 1
        t[starts.numpy()] = 0
        ring[envs, torch.as_tensor(t % depth, device=ring.device)] = frame
        index = frame_window_index(t, self.h, self.stride) % depth
        return ring[envs[:, None], torch.as_tensor(index, device=ring.device)]  # a copy
