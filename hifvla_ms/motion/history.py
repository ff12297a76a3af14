"""HiF-VLA's hindsight window (`MotionHistory`) and foresight targets (`foresight_targets`).

Step t of an episode is the index of the newest frame: t = frames seen since reset - 1. Frame 0
is the I-frame, its grid is all zeros and it is never part of a window. HiF-VLA's rule
(``chunk_act_obs`` in training, ``get_mv_feat`` in evaluation):

- hindsight at step t: grids of frames max(1, t-h+1) .. t, with frame 1's grid repeated at the
  front while fewer than h exist; all zeros at t = 0;
- foresight at step t: grids of frames t+1 .. t+n. HiF-VLA drops the steps where t+n runs past the
  episode, so we raise instead of inventing padding.

History stride S (`hindsight_window_index`, the one rule the training loader and the evaluation
supplier share): the window at step t is taken on the stream of frames S apart that ends at t
(frames t mod S, t mod S + S, ..., t), with the codec run on that subsampled stream, as HiF-VLA
runs it on its sampled video. The rule above then applies at that stream's position k = t // S,
so h grids span h*S steps (h = 8, S = 12: 96 steps at 20 Hz). S = 1 is the rule above.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import torch

from ._utils import env_indices


def hindsight_window_index(t: Any, h: int, stride: int = 1) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Where each step's hindsight window comes from (module docstring), for steps ``t`` [L].

    Returns ``(stream [L], positions [L, h], zero [L])``: the window of step t is the grids at
    ``positions`` of the codec stream over frames ``stream, stream + S, ...`` (``stream = t % S``),
    and all zeros where ``zero`` (position 0, the stream's I-frame).
    """
    if h < 1 or stride < 1:
        raise ValueError(f"history h and stride must be >= 1, got h={h}, stride={stride}")
    t = np.asarray(t, dtype=np.int64).reshape(-1)
    k = t // stride
    positions = np.maximum(k[:, None] - h + 1 + np.arange(h)[None], 1)
    return t % stride, positions, k < 1


def frame_window_index(t: Any, h: int, stride: int = 1) -> np.ndarray:
    """Frame indices [L, h] of the frame-stack window: frames t - h*S .. t - S, S apart, clamped to
    frame 0 before the start (frames 0 repeated, the same as at S = 1)."""
    if h < 1 or stride < 1:
        raise ValueError(f"history h and stride must be >= 1, got h={h}, stride={stride}")
    t = np.asarray(t, dtype=np.int64).reshape(-1)
    return np.maximum(t[:, None] - (h - np.arange(h)[None]) * stride, 0)


class MotionHistory:
    """Batched hindsight windows ``[N, h, 2, Gh, Gw]``, streamed one frame per env and step.

    Call `push` once per observed frame and env, frame 0 included: row i of the grids is env i's
    newest frame's motion on its stream (frame t belongs to stream t mod S; at S = 1 the one stream
    is the video itself, and frame 0's grid is the I-frame's zeros). The window handed out is
    `hindsight_window_index(t, h, S)` applied to what was pushed: the same function the training
    loader (`hifvla_ms.data.loader.WindowDataset`) indexes recorded motion with, so training and
    inference cannot drift apart.

    Only the last h grids of each stream are kept (a ring per env and stream, slot = position mod
    h): a window needs stream positions k-h+1 .. k, clamped up to 1, all of which are still there.
    The window is built at `push` (one gather of h grids per env), so `get` is free: it runs at
    every policy query and its cost is counted in hif's latency. `reset` restarts the listed envs
    at "no frame seen".
    """

    def __init__(
        self,
        num_envs: int,
        h: int,
        grid: int | tuple[int, int],
        *,
        stride: int = 1,
        device: torch.device | str = "cpu",
        dtype: torch.dtype = torch.float32,
    ) -> None:
        if num_envs < 1 or h < 1 or stride < 1:
            raise ValueError(
                f"num_envs, h and stride must be >= 1, got num_envs={num_envs}, h={h}, stride={stride}"
            )
        gh, gw = (grid, grid) if isinstance(grid, int) else grid
        self.num_envs, self.h, self.stride, self.grid = num_envs, h, stride, (gh, gw)
        self._ring = torch.zeros(num_envs, stride, h, 2, gh, gw, device=device, dtype=dtype)
        self._window = torch.zeros(num_envs, h, 2, gh, gw, device=device, dtype=dtype)
        self._seen = np.zeros(num_envs, dtype=np.int64)  # frames since reset
        self._envs = torch.arange(num_envs, device=device)

    @property
    def t(self) -> torch.Tensor:
        """Current step per env (frames seen - 1); -1 before the first frame."""
        return torch.as_tensor(self._seen - 1)

    @property
    def next_stream(self) -> np.ndarray:
        """Per env, the stream (t mod S) that the next pushed frame belongs to."""
        return self._seen % self.stride

    def push(self, mv: Any) -> None:
        """Append this step's grid ``[N, 2, Gh, Gw]`` (torch or numpy) for every env."""
        mv = torch.as_tensor(mv, device=self._ring.device, dtype=self._ring.dtype)
        expected = (self.num_envs, 2, *self.grid)
        if tuple(mv.shape) != expected:
            raise ValueError(f"mv must have shape {expected} ([N, 2, Gh, Gw]), got {tuple(mv.shape)}")
        t, dev = self._seen, self._ring.device
        self._ring[self._envs, _on(t % self.stride, dev), _on(t // self.stride % self.h, dev)] = mv
        self._seen = t + 1
        stream, positions, zero = hindsight_window_index(t, self.h, self.stride)
        # Advanced indexing copies: a window handed out by `get` never changes afterwards.
        window = self._ring[self._envs[:, None], _on(stream, dev)[:, None], _on(positions % self.h, dev)]
        if zero.any():  # CPU indices: no boolean-mask sync on a GPU window at every query
            window[_on(np.flatnonzero(zero), dev)] = 0
        self._window = window

    def get(self) -> torch.Tensor:
        """The window ``[N, h, 2, Gh, Gw]`` at each env's current step (never modified later)."""
        return self._window

    def reset(self, env_idx: Any = None) -> None:
        """Forget the listed envs' history (all when None); int, index list or boolean mask."""
        idx = env_indices(env_idx, self.num_envs)
        self._seen[idx] = 0
        self._ring[idx] = 0
        window = self._window.clone()  # copy on write: earlier `get` results stay as they were
        window[idx] = 0
        self._window = window


def _on(index: np.ndarray, device: torch.device) -> torch.Tensor:
    return torch.as_tensor(index, device=device)


def _check_motion(motion: Any) -> torch.Tensor | np.ndarray:
    if motion.ndim != 4 or motion.shape[1] != 2:
        raise ValueError(f"motion must be a trajectory's grids [T+1, 2, Gh, Gw], got {tuple(motion.shape)}")
    return motion


def foresight_targets(motion: Any, t: int, n: int) -> Any:
    """Grids of frames t+1..t+n from one recorded trajectory ``[T+1, 2, Gh, Gw]`` -> ``[n, 2, Gh, Gw]``.

    Row k of `motion` is frame k's grid (row 0 the zero I-frame grid), as `extract_video` returns.
    Raises when t+n is past the last frame: HiF-VLA never trains on those steps.
    """
    motion = _check_motion(motion)
    last = motion.shape[0] - 1
    if t < 0 or t + n > last:
        raise ValueError(
            f"foresight t+1..t+n = {t + 1}..{t + n} needs frames up to {t + n}, trajectory ends at {last}"
        )
    return motion[t + 1 : t + n + 1]


def foresight_targets_all(motion: Any, n: int) -> Any:
    """Foresight for every usable step at once: ``[T+1-n, n, 2, Gh, Gw]``, row t = frames t+1..t+n.

    The steps t = 0 .. T-n, the ones HiF-VLA keeps (``effective_traj_len`` in its ``chunk_act_obs``).
    Works for numpy arrays and torch tensors (fancy indexing).
    """
    motion = _check_motion(motion)
    steps = motion.shape[0] - n
    if steps < 1:
        raise ValueError(f"need more than n = {n} frames for any foresight target, got {motion.shape[0]}")
    index = np.arange(steps)[:, None] + np.arange(1, n + 1)[None]
    if isinstance(motion, torch.Tensor):
        return motion[torch.as_tensor(index, device=motion.device)]
    return motion[index]
