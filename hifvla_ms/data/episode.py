"""One finished episode in memory, and the per-env builder that assembles it from env steps.

Layout follows ManiSkill's `RecordEpisode`: observations and env states have T+1 rows (the reset
observation, then one per step); actions, rewards and flags have T rows.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from tensordict import TensorDictBase

# The `info/...` keys `EpisodeBuilder.add` reads, where the task reports them (an env made with
# `info_keys` must keep these as `optional_info_keys`).
EPISODE_INFO_KEYS = ("success", "fail", "subgoals", "fail_reason")

STEP_FLAGS = ("terminated", "truncated")


@dataclass
class EpisodeRecord:
    """A finished episode of one env, as numpy arrays keyed by their HDF5 path inside `traj_<n>`."""

    task_id: str
    seed: int
    instruction: str
    control_mode: str
    obs: dict[
        str, np.ndarray
    ]  # "agent/qpos", "sensor_data/base/rgb", ... (or "" for state obs) -> [T+1, ...]
    env_states: dict[str, np.ndarray]  # "actors/cube", "task/subgoals", ... -> [T+1, ...]
    actions: np.ndarray  # [T, A] float32
    rewards: np.ndarray  # [T] float32
    terminated: np.ndarray  # [T] bool
    truncated: np.ndarray  # [T] bool
    success: np.ndarray  # [T] bool
    fail: np.ndarray  # [T] bool
    subgoals: np.ndarray | None = None  # [T, K] bool, latched
    fail_reason: int = 0
    motion: dict[str, np.ndarray] = field(default_factory=dict)  # camera -> [T+1, 2, G, G]
    motion_attrs: dict[str, object] = field(default_factory=dict)

    @property
    def length(self) -> int:
        return int(self.actions.shape[0])

    @property
    def succeeded(self) -> bool:
        return bool(self.success.any())

    def subgoal_steps(self) -> list[int]:
        """Elapsed step (1-based) at which each subgoal was first reached; -1 if never."""
        if self.subgoals is None:
            return []
        hit = self.subgoals.any(axis=0)
        first = self.subgoals.argmax(axis=0) + 1
        return [int(s) if h else -1 for s, h in zip(first, hit, strict=True)]

    def rgb(self, camera: str) -> np.ndarray:
        return self.obs[f"sensor_data/{camera}/rgb"]


def _leaves(td: TensorDictBase, prefix: str) -> dict[str, np.ndarray]:
    out = {}
    if prefix not in td:
        return out
    for key, value in td.get(prefix).items(include_nested=True, leaves_only=True):
        name = "/".join(key) if isinstance(key, tuple) else key
        out[name] = value.cpu().numpy()
    return out


class EpisodeBuilder:
    """Accumulates one env's steps (from TorchRL rollouts/collector batches) into `EpisodeRecord`s."""

    def __init__(self, task_id: str, control_mode: str, cameras: tuple[str, ...], state_obs: bool):
        self.task_id = task_id
        self.control_mode = control_mode
        self.cameras = cameras
        self.state_obs = state_obs
        self._clear()

    def _clear(self) -> None:
        self._obs: list[dict[str, np.ndarray]] = []
        self._states: list[dict[str, np.ndarray]] = []
        self._steps: list[dict[str, np.ndarray]] = []
        self._seed = -1
        self._instruction = ""

    def discard(self) -> None:
        """Drop a half-built episode (it ended without a final transition, e.g. a policy error)."""
        self._clear()

    @property
    def started(self) -> bool:
        return bool(self._obs)

    def _observe(self, obs_td: TensorDictBase) -> None:
        if self.state_obs:
            obs = {"": obs_td.get("observation").cpu().numpy()}
        else:
            obs = {f"agent/{k}": v for k, v in _leaves(obs_td, "agent").items()}
            obs.update({f"extra/{k}": v for k, v in _leaves(obs_td, "extra").items()})
            for cam in self.cameras:
                obs[f"sensor_data/{cam}/rgb"] = obs_td.get(("rgb", cam)).cpu().numpy()
        self._obs.append(obs)
        self._states.append(_leaves(obs_td, "env_states"))

    def add(self, step_td: TensorDictBase, end: bool | None = None) -> EpisodeRecord | None:
        """Add one env's transition (root obs + action + `next`); return the episode when it ends.

        The episode ends when `next/done` is set, or exactly when `end` says so if it is given
        (the evaluator runs episodes to the horizon, past ManiSkill's termination on success).
        """
        if not self.started:
            self._seed = int(step_td.get("episode_seed"))
            instruction = step_td.get("instruction")
            self._instruction = str(getattr(instruction, "data", instruction))
            self._observe(step_td)
        nxt = step_td.get("next")
        self._observe(nxt)
        step = {
            "actions": step_td.get("action").cpu().numpy().astype(np.float32),
            "rewards": nxt.get("reward").reshape(()).cpu().numpy().astype(np.float32),
            "terminated": nxt.get("terminated").reshape(()).cpu().numpy(),
            "truncated": nxt.get("truncated").reshape(()).cpu().numpy(),
            "success": nxt.get(("info", "success")).cpu().numpy(),
            "fail": nxt.get(("info", "fail")).cpu().numpy()
            if ("info", "fail") in nxt.keys(include_nested=True)
            else np.zeros((), bool),
        }
        if ("info", "subgoals") in nxt.keys(include_nested=True):
            step["subgoals"] = nxt.get(("info", "subgoals")).cpu().numpy().astype(bool)
            step["fail_reason"] = nxt.get(("info", "fail_reason")).cpu().numpy()
        self._steps.append(step)
        if bool(nxt.get("done").any()) if end is None else end:
            record = self._finish()
            self._clear()
            return record
        return None

    def _finish(self) -> EpisodeRecord:
        def stack(rows: list[dict[str, np.ndarray]]) -> dict[str, np.ndarray]:
            return {k: np.stack([r[k] for r in rows]) for k in rows[0]}

        steps = stack(self._steps)
        obs = stack(self._obs)  # state obs: the single key "" is written as the `obs` dataset itself
        return EpisodeRecord(
            task_id=self.task_id,
            seed=self._seed,
            instruction=self._instruction,
            control_mode=self.control_mode,
            obs=obs,
            env_states=stack(self._states) if self._states and self._states[0] else {},
            actions=steps["actions"],
            rewards=steps["rewards"],
            terminated=steps["terminated"].astype(bool),
            truncated=steps["truncated"].astype(bool),
            success=steps["success"].astype(bool),
            fail=steps["fail"].astype(bool),
            subgoals=steps.get("subgoals"),
            fail_reason=int(steps["fail_reason"][-1]) if "fail_reason" in steps else 0,
        )
