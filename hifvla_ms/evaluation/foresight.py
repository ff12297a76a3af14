"""Foresight quality: how well a policy's predicted future motion matches the motion that followed.

A policy that predicts motion (`predicts_foresight = True`, e.g. `hif`) exposes
`last_foresight_by_camera[cam]` [N, n, 2, G, G] (standardised codec grids for frames t+1..t+n of
its query at step t) and `last_queried` (bool [N]). `ForesightScorer` keeps each query's
prediction until the env has shown the n frames after it, then scores it against the grids of
those frames from the same codec: the policy's own hindsight stream when it has one (the last row
of `hindsight/<cam>` is the current frame's grid), else (and when the hindsight is strided,
S > 1, whose grids span S frames) a motion source of its own on `rgb/<cam>`, the policy's
`requirements.motion_source`.

Scores are `hifvla_ms.motion.metrics.motion_agreement` in pixels (`to_pixels`): end-point error on
moving blocks (actual motion >= 0.5 px) and over all blocks, and cosine similarity on moving
blocks, pooled over an episode's scored predictions (weighted by moving blocks). Predictions
whose n future frames run past the episode's end are not scored (the training loader never
builds those targets either).
"""

from __future__ import annotations

import numpy as np
import torch
from tensordict import TensorDictBase

from hifvla_ms.motion import MotionSource, make_motion_source
from hifvla_ms.motion.metrics import motion_agreement
from hifvla_ms.motion.normalize import to_pixels
from hifvla_ms.policies.base import episode_starts

SCORE_KEYS = ("epe_moving_px", "epe_all_px", "cos_moving")


def grid_to_pixels(grid: np.ndarray, width: int, height: int) -> np.ndarray:
    """Standardised grids [..., 2, G, G] -> pixel displacements, same shape."""
    dx, dy = to_pixels(grid[..., 0, :, :], grid[..., 1, :, :], width, height)
    return np.stack([dx, dy], axis=-3)


class _Tally:
    """Block-weighted sums of one episode's foresight scores."""

    def __init__(self) -> None:
        self.sums = dict.fromkeys(SCORE_KEYS, 0.0)
        self.moving = 0.0
        self.blocks = 0.0
        self.predictions = 0

    def add(self, score: dict[str, float]) -> None:
        moving = score["moving_fraction"] * score["blocks"]
        self.blocks += score["blocks"]
        self.sums["epe_all_px"] += score["epe_all_px"] * score["blocks"]
        if moving:
            self.moving += moving
            self.sums["epe_moving_px"] += score["epe_moving_px"] * moving
            self.sums["cos_moving"] += score["cos_moving"] * moving
        self.predictions += 1

    def summary(self) -> dict:
        if not self.predictions:
            return {}
        out = dict(
            predictions=self.predictions,
            moving_blocks=int(round(self.moving)),
            blocks=int(round(self.blocks)),
            epe_all_px=round(self.sums["epe_all_px"] / self.blocks, 6),
        )
        for key in ("epe_moving_px", "cos_moving"):
            out[key] = round(self.sums[key] / self.moving, 6) if self.moving else None
        return out


def pool_foresight(summaries: list[dict]) -> dict:
    """Pool per-episode foresight summaries (block-weighted), for a task or the whole run."""
    summaries = [s for s in summaries if s]
    if not summaries:
        return {}
    moving = sum(s["moving_blocks"] for s in summaries)
    blocks = sum(s["blocks"] for s in summaries)
    out = dict(
        episodes=len(summaries),
        predictions=sum(s["predictions"] for s in summaries),
        moving_blocks=moving,
        epe_all_px=round(sum(s["epe_all_px"] * s["blocks"] for s in summaries) / blocks, 6),
    )
    for key in ("epe_moving_px", "cos_moving"):
        weighted = [(s[key], s["moving_blocks"]) for s in summaries if s[key] is not None]
        out[key] = round(sum(v * w for v, w in weighted) / moving, 6) if moving else None
    return out


class ForesightScorer:
    """Scores a foresight policy's predictions in an evaluation loop of N envs (module docstring)."""

    def __init__(
        self,
        num_envs: int,
        cameras: tuple[str, ...],
        chunk: int,
        image_size: int,
        motion: str = "mpeg4",
        history_stride: int = 1,
    ):
        self.num_envs, self.cameras, self.chunk = num_envs, tuple(cameras), chunk
        self.size = image_size
        self.motion = motion  # a registered motion source, as the policy's HistorySupplier uses
        # A strided hindsight stream's last grid spans S frames, not the one-step grid foresight predicts.
        self.use_hindsight = history_stride == 1
        self._streams: dict[str, MotionSource] = {}
        # Per env: open predictions [(pred {cam: [n, 2, G, G]}, actual {cam: list of grids})].
        self._open: list[list[tuple[dict, dict]]] = [[] for _ in range(num_envs)]
        self._tally = [_Tally() for _ in range(num_envs)]

    @classmethod
    def for_policy(cls, policy, num_envs: int) -> ForesightScorer | None:
        """A scorer when `policy` predicts motion, else None."""
        if not getattr(policy, "predicts_foresight", False):
            return None
        req = policy.requirements
        return cls(
            num_envs,
            tuple(policy.last_foresight_by_camera),
            req.chunk,
            req.image_size,
            motion=req.motion_source,
            history_stride=req.history_stride,
        )

    def observe(self, td: TensorDictBase) -> None:
        """This step's frame for every env: its codec grid extends every open prediction."""
        starts = episode_starts(td).cpu()
        for i in starts.nonzero().squeeze(-1).tolist():
            self._open[i] = []  # predictions of the previous episode run past its end: not scored
        grids = {cam: self._grid(td, cam, starts) for cam in self.cameras}
        for i in range(self.num_envs):
            still_open = []
            for pred, actual in self._open[i]:
                for cam in self.cameras:
                    actual[cam].append(grids[cam][i])
                if len(actual[self.cameras[0]]) < self.chunk:
                    still_open.append((pred, actual))
                    continue
                for cam in self.cameras:
                    w = h = self.size
                    self._tally[i].add(
                        motion_agreement(
                            grid_to_pixels(np.stack(actual[cam]), w, h), grid_to_pixels(pred[cam], w, h)
                        )
                    )
            self._open[i] = still_open

    def _grid(self, td: TensorDictBase, cam: str, starts: torch.Tensor) -> np.ndarray:
        hindsight = td.get(("hindsight", cam), None) if self.use_hindsight else None
        if hindsight is not None:  # the policy's own stream: its last row is this frame's grid
            return hindsight[:, -1].float().cpu().numpy()
        frame = td.get(("rgb", cam))
        if cam not in self._streams:
            self._streams[cam] = make_motion_source(
                self.motion, self.num_envs, tuple(frame.shape[1:3]), device=frame.device
            )
        if starts.any():
            self._streams[cam].reset(starts.nonzero().squeeze(-1).numpy())
        return self._streams[cam].step(frame).float().cpu().numpy()

    def predicted(self, policy) -> None:
        """Open a prediction for every env that `policy` queried on this step."""
        queried = getattr(policy, "last_queried", None)
        if queried is None:
            return
        for i in torch.as_tensor(queried).nonzero().squeeze(-1).tolist():
            pred = {
                cam: policy.last_foresight_by_camera[cam][i].float().cpu().numpy() for cam in self.cameras
            }
            self._open[i].append((pred, {cam: [] for cam in self.cameras}))

    def episode_summary(self, i: int) -> dict:
        """Env `i`'s scores for the episode that just ended (then forgotten)."""
        summary = self._tally[i].summary()
        self._tally[i] = _Tally()
        self._open[i] = []
        return summary
