"""Supply the history a policy declares (`PolicyRequirements.history`) from live observations.

The evaluator (and DAgger's collector) call `HistorySupplier.update(td)` once per env step, before
the policy. It writes the same keys `hifvla_ms.data.loader.WindowDataset` yields for training:

  hindsight/<cam>   float32 [N, h, 2, G, G]  (history="motion"): the policy's motion source
                    (`hifvla_ms.motion.sources`: mpeg4 / h264 stream one codec per env, blockmatch
                    runs on the frames' device; `requirements.motion_source`, as trained), into a
                    `MotionHistory` window; cost flat in h
  frames/<cam>      uint8 [N, h, H, W, 3]    (history="frames"): the h frames before the current one

With `history_stride` S > 1 the windows follow `hifvla_ms.motion.hindsight_window_index` and
`frame_window_index`, the rule the loader uses: each env keeps S codec streams, one per residue of
its step count mod S, and every step feeds one frame to one of them, so the cost per step (and per
query) is the same as at S = 1; frame windows pick every S-th of the last h*S frames.

Episode starts are read from `info/elapsed_steps == 0`, so streams restart exactly when envs reset.
"""

from __future__ import annotations

import time

import numpy as np
import torch
from tensordict import TensorDictBase

from hifvla_ms.motion import MotionHistory, MotionSource, make_motion_source
from hifvla_ms.policies.base import PolicyRequirements, episode_starts


class StridedMotionStreams:
    """Per env, S motion sources over the frames S apart, each with its `MotionHistory` window.

    At step t (frames since the env's reset - 1) the frame goes to stream t mod S, whose window is
    that step's hindsight: `hindsight_window_index(t, h, S)` on live frames.
    """

    def __init__(
        self,
        num_envs: int,
        size: tuple[int, int],
        h: int,
        stride: int,
        motion: str = "mpeg4",
        device: str | torch.device = "cpu",
    ):
        self.stride = stride
        self.streams: list[list[MotionSource]] = [
            [make_motion_source(motion, 1, size, device=device) for _ in range(stride)]
            for _ in range(num_envs)
        ]
        self.grid = self.streams[0][0].grid
        self.windows = [
            [MotionHistory(1, h, self.grid, device=device) for _ in range(stride)] for _ in range(num_envs)
        ]
        self.t = np.zeros(num_envs, dtype=np.int64)

    def reset(self, env_idx) -> None:
        for i in np.asarray(env_idx).reshape(-1).tolist():
            for stream, window in zip(self.streams[i], self.windows[i], strict=True):
                stream.reset([0])
                window.reset()
            self.t[i] = 0

    def step(self, frames: torch.Tensor) -> torch.Tensor:
        """Feed one frame per env [N, H, W, 3]; the windows [N, h, 2, Gh, Gw] at this step."""
        out = []
        for i, frame in enumerate(frames):
            r = int(self.t[i] % self.stride)
            self.windows[i][r].push(self.streams[i][r].step(frame[None]))
            out.append(self.windows[i][r].get()[0])
            self.t[i] += 1
        return torch.stack(out)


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
        self._streams: dict[str, MotionSource] = {}
        self._strided: dict[str, StridedMotionStreams] = {}
        self._windows: dict[str, MotionHistory] = {}
        self._frames: dict[str, torch.Tensor] = {}
        self._prev: dict[str, torch.Tensor] = {}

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
        if self.stride > 1:
            if cam not in self._strided:
                self._strided[cam] = StridedMotionStreams(
                    self.num_envs, tuple(frame.shape[1:3]), self.h, self.stride, self.motion, frame.device
                )
            if starts.any():
                self._strided[cam].reset(starts.nonzero().squeeze(-1).numpy())
            window = self._strided[cam].step(frame)
            self.motion_s += time.perf_counter() - t0
            self.motion_calls += 1
            return window
        if cam not in self._streams:
            self._streams[cam] = make_motion_source(
                self.motion, self.num_envs, tuple(frame.shape[1:3]), device=frame.device
            )
            grid = self._streams[cam].grid
            self._windows[cam] = MotionHistory(self.num_envs, self.h, grid, device=frame.device)
        if starts.any():
            idx = starts.nonzero().squeeze(-1).numpy()
            self._streams[cam].reset(idx)
            self._windows[cam].reset(idx)
        self._windows[cam].push(self._streams[cam].step(frame))
        window = self._windows[cam].get()
        self.motion_s += time.perf_counter() - t0
        self.motion_calls += 1
        return window

    def _frame_window(self, cam: str, frame: torch.Tensor, starts: torch.Tensor) -> torch.Tensor:
        # Window of the h frames S apart *before* the current one; at an episode start the first
        # frame repeated (the loader's `frame_window_index`: frames t-h*S..t-S clamped to frame 0).
        # The buffer holds the last h*S frames; the window is every S-th of them.
        span = self.h * self.stride
        if cam not in self._frames:
            self._frames[cam] = frame.unsqueeze(1).repeat(1, span, 1, 1, 1)
        buf = self._frames[cam]
        prev = self._prev.get(cam)
        if prev is not None:
            buf = torch.cat([buf[:, 1:], prev.unsqueeze(1)], dim=1)
        start_idx = starts.nonzero().squeeze(-1).to(buf.device)
        if start_idx.numel():
            buf[start_idx] = frame[start_idx].unsqueeze(1).repeat(1, span, 1, 1, 1)
        self._frames[cam] = buf
        self._prev[cam] = frame.clone()
        return buf[:, :: self.stride].clone()
