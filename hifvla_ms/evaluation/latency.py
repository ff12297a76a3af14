"""Simulated inference latency (`--latency-mode sim`): the world does not wait for the policy.

In the default ("sync") mode the simulator pauses while the policy computes, so latency is only
timed. `SimulatedLatency` drives a `BatchedPolicy` as a real-time robot would:

- a query takes `delay = ceil(latency_s * control_hz)` control steps, where `latency_s` is the
  measured time of that call, or a fixed `latency_ms` (reproducible runs);
- the query for an env is issued when its current chunk has `delay` actions left (at once if it
  has fewer), from that step's observation; the env goes on executing the old chunk's remaining
  actions while the policy computes, and holds still (`hold_action`) when they run out;
- `delay` steps after the query the new chunk starts, from its first action (what is left of the
  old chunk then is dropped).

With measured latency the delay of a call is known only once it returns, so the query is issued
as many actions early as the previous query's delay (a real-time loop's estimate); a slower call
makes the env hold still for the difference.

So with a fixed delay of 2 steps and chunks of n >= 2 actions, exactly 2 actions of the old chunk
run between each query and the first action of the new chunk, and every chunk acts on an
observation 2 steps old. With delay 0 this is the synchronous schedule. A chunk of 1 (the scripted
experts) with delay d gives one action and d - 1 held steps per query.
"""

from __future__ import annotations

import math
import time

import torch
from tensordict import TensorDictBase

from hifvla_ms.policies.base import BatchedPolicy, episode_starts

LATENCY_MODES: tuple[str, ...] = ("sync", "sim")


def delay_steps(latency_s: float, control_hz: float) -> int:
    """Control steps that pass while a query of `latency_s` seconds runs: ceil(latency_s * hz)."""
    if latency_s < 0 or control_hz <= 0:
        raise ValueError(f"need latency >= 0 and control_hz > 0, got {latency_s} s at {control_hz} Hz")
    return max(0, math.ceil(latency_s * control_hz - 1e-9))  # 0.1 s * 20 Hz is 2 steps, not 3


def hold_action(last: torch.Tensor) -> torch.Tensor:
    """Actions [N, A] that hold still under `pd_ee_delta_pose`: zero arm deltas, the gripper
    command of `last` (the previous action; the gripper target is absolute, so repeating it holds)."""
    hold = torch.zeros_like(last)
    hold[:, -1] = last[:, -1]
    return hold


class SimulatedLatency:
    """Runs `policy` under simulated latency (module docstring); call it like the policy."""

    def __init__(self, policy: BatchedPolicy, control_hz: float, latency_ms: float | None = None):
        if latency_ms is not None and latency_ms < 0:
            raise ValueError(f"--latency-ms must be >= 0, got {latency_ms}")
        self.policy = policy
        self.control_hz = control_hz
        self.latency_ms = latency_ms
        n, chunk, dim = policy.num_envs, policy.requirements.chunk, policy.action_dim
        self.chunk = torch.zeros(n, chunk, dim)
        self.cursor = torch.full((n,), chunk, dtype=torch.long)
        self.pending = torch.zeros(n, chunk, dim)
        self.ready_in = torch.full((n,), -1, dtype=torch.long)  # -1: nothing being computed
        self.last = torch.zeros(n, dim)
        self.last[:, -1] = 1.0  # an episode starts with the gripper open (the rest pose)
        self.delays: list[int] = []  # the delay of every query, in control steps
        self.last_query_count = 0
        self.last_queried = torch.zeros(n, dtype=torch.bool)

    @property
    def requirements(self):
        return self.policy.requirements

    @property
    def predicts_foresight(self) -> bool:
        return getattr(self.policy, "predicts_foresight", False)

    @property
    def last_foresight_by_camera(self) -> dict:
        return getattr(self.policy, "last_foresight_by_camera", {})

    def close(self) -> None:
        close = getattr(self.policy, "close", None)
        if callable(close):
            close()

    def _swap_ready(self) -> None:
        ready = self.ready_in == 0
        self.chunk[ready] = self.pending[ready]
        self.cursor[ready] = 0
        self.ready_in[ready] = -1

    def __call__(self, td: TensorDictBase) -> TensorDictBase:
        starts = episode_starts(td).cpu()
        if starts.any():
            idx = starts.nonzero().squeeze(-1)
            self.policy.reset(idx)
            self.cursor[idx] = self.chunk.shape[1]
            self.ready_in[idx] = -1
            self.last[idx] = 0.0
            self.last[idx, -1] = 1.0
        self._swap_ready()
        remaining = self.chunk.shape[1] - self.cursor
        fixed = None if self.latency_ms is None else delay_steps(self.latency_ms / 1000, self.control_hz)
        # When to query: `lead` actions before the chunk runs out. A measured delay is known only
        # after the call, so the previous query's delay is the estimate (as a real-time loop does).
        lead = fixed if fixed is not None else (self.delays[-1] if self.delays else 0)
        need = ((self.ready_in < 0) & (remaining <= lead)).nonzero().squeeze(-1)
        self.last_query_count = int(need.numel())
        self.last_queried = torch.zeros(self.chunk.shape[0], dtype=torch.bool)
        self.last_queried[need] = True
        if need.numel():
            t0 = time.perf_counter()
            chunk = self.policy.predict_chunk(td, need).detach().cpu().float()
            delay = fixed if fixed is not None else delay_steps(time.perf_counter() - t0, self.control_hz)
            self.pending[need] = chunk
            self.ready_in[need] = delay
            self.delays.append(delay)
            self._swap_ready()  # a zero delay starts the chunk at once (the synchronous schedule)
        acting = self.cursor < self.chunk.shape[1]
        rows = torch.arange(self.chunk.shape[0])
        action = torch.where(
            acting[:, None],
            self.chunk[rows, self.cursor.clamp(max=self.chunk.shape[1] - 1)],
            hold_action(self.last),
        )
        self.cursor += acting.long()
        self.ready_in = torch.where(self.ready_in > 0, self.ready_in - 1, self.ready_in)
        self.last = action
        td.set("action", action.to(td.device) if td.device is not None else action)
        return td
