"""Episodes of a dataset or rollout folder, as the viewer reads them.

Accepted paths: one ``<task>.h5`` (with its ``<task>.json``), a collection folder holding
``<task>.h5`` files, or an evaluation folder whose ``rollouts/`` holds them (same format).
Episodes are numbered in one global list: file by file (sorted by name), then by ``episode_id``;
for a single file the index is the ``episode_id``.

Optional predicted foresight (written by policies that predict motion, e.g. a HiF-VLA rollout):

    traj_<n>/obs/predicted_foresight/<cam>   float32 [T+1, n, 2, Gh, Gw]

Row t holds the motion the policy predicted at step t for the frames t+1..t+n, standardised like
``obs/motion/<cam>`` (same attrs: ``normalization``, ``mean``, ``std``, ``block``). Entry
``[t, 0]`` is therefore comparable to ``obs/motion/<cam>[t+1]``, the motion that actually
happened. Rows for steps where the policy did not predict (for instance the last one) are zeros.
Episodes without the key are shown without a prediction.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from functools import cached_property
from pathlib import Path

import h5py
import numpy as np

from hifvla_ms.data.validate import DatasetError, dataset_files, load_json, open_h5
from hifvla_ms.envs.registry import UnknownTaskError, check_task_id, task_id_of

FORESIGHT_KEY = "obs/predicted_foresight"


class ViewerInputError(ValueError):
    """The path or episode given to the viewer cannot be shown (message says why)."""


@dataclass(frozen=True)
class Event:
    """A timeline marker: ``step`` indexes the observation rows (0..T)."""

    step: int
    kind: str  # "subgoal" or "failure"
    label: str


@dataclass
class EpisodeRef:
    """One episode in a dataset file, with the metadata the browser lists."""

    index: int
    h5_path: Path
    episode_id: int
    env_id: str
    env_kwargs: dict
    seed: int
    instruction: str
    success: bool
    fail_reason: str
    length: int  # T, number of actions

    @property
    def label(self) -> str:
        outcome = "success" if self.success else f"failure ({self.fail_reason or 'timeout'})"
        return f"#{self.index} {self.env_id} seed {self.seed}: {outcome}"

    @property
    def outcome(self) -> str:
        return "success" if self.success else "failure"


def _read_tree(group: h5py.Group) -> dict:
    return {k: _read_tree(v) if isinstance(v, h5py.Group) else v[()] for k, v in group.items()}


@dataclass
class EpisodeData:
    """The arrays of one episode the viewer draws (read once, kept in memory)."""

    ref: EpisodeRef
    env_states: dict
    rgb: dict[str, np.ndarray]  # cam -> uint8 [T+1, H, W, 3]
    motion: dict[str, np.ndarray]  # cam -> float32 [T+1, 2, Gh, Gw]
    foresight: dict[str, np.ndarray]  # cam -> float32 [T+1, n, 2, Gh, Gw] (may be empty)
    subgoal_steps: np.ndarray  # int [K], -1 where never reached
    fail: np.ndarray  # bool [T]
    events: list[Event] = field(default_factory=list)
    motion_source: str = ""  # the `codec` attribute of obs/motion (mpeg4 | h264 | blockmatch)

    @property
    def num_frames(self) -> int:
        return self.ref.length + 1

    @cached_property
    def cameras(self) -> list[str]:
        return sorted(self.rgb)

    @property
    def fail_step(self) -> int | None:
        idx = np.flatnonzero(self.fail)
        return int(idx[0]) + 1 if len(idx) else None


def resolve_files(path: Path | str) -> list[Path]:
    """The dataset files under `path` (file, collection folder, or evaluation DIR with rollouts/)."""
    path = Path(path)
    if path.is_dir() and not any(path.glob("*.h5")) and (path / "rollouts").is_dir():
        path = path / "rollouts"
    try:
        return dataset_files(path)
    except DatasetError as exc:
        raise ViewerInputError(str(exc)) from exc


def list_episodes(path: Path | str) -> list[EpisodeRef]:
    """Every episode under `path`, in the viewer's global order; raises `ViewerInputError`."""
    refs: list[EpisodeRef] = []
    for h5_path in resolve_files(path):
        try:
            open_h5(h5_path).close()  # a file that is not HDF5 at all says so before the JSON check
            doc = load_json(h5_path)
            with open_h5(h5_path) as f:
                groups = set(f.keys())
                lengths = {
                    k: f[k]["actions"].shape[0] for k in groups if k.startswith("traj_") and "actions" in f[k]
                }
                has_states = {k for k in groups if k.startswith("traj_") and "env_states" in f[k]}
        except DatasetError as exc:
            raise ViewerInputError(str(exc)) from exc
        env_info = doc["env_info"]
        if "env_id" not in env_info:
            raise ViewerInputError(f"{h5_path.with_suffix('.json')}: env_info has no env_id")
        try:  # before any scene is built: gym.make would fail later with a bare registry error
            check_task_id(task_id_of(env_info["env_id"]))
        except UnknownTaskError as exc:
            raise ViewerInputError(f"{h5_path}: {exc}") from exc
        for ep in doc["episodes"]:
            name = f"traj_{ep['episode_id']}"
            if name not in lengths:
                raise ViewerInputError(
                    f"{h5_path}: JSON episode {ep['episode_id']} has no {name} group with actions"
                )
            if name not in has_states:
                raise ViewerInputError(
                    f"{h5_path}/{name} has no env_states: the viewer replays recorded simulator states "
                    "(collect with hifvla_ms.collect, which records them)"
                )
            refs.append(
                EpisodeRef(
                    index=len(refs),
                    h5_path=h5_path,
                    episode_id=int(ep["episode_id"]),
                    env_id=task_id_of(env_info["env_id"]),
                    env_kwargs=dict(env_info.get("env_kwargs", {})),
                    seed=int(ep.get("episode_seed", -1)),
                    instruction=str(ep.get("instruction", "")),
                    success=bool(ep.get("success", False)),
                    fail_reason=str(ep.get("fail_reason", "") or ""),
                    length=int(lengths[name]),
                )
            )
    if not refs:
        raise ViewerInputError(f"{path} holds no episodes")
    return refs


def load_episode(ref: EpisodeRef, subgoal_names: tuple[str, ...] = ()) -> EpisodeData:
    """Read the arrays of one episode and derive its timeline events."""
    with open_h5(ref.h5_path) as f:
        g = f[f"traj_{ref.episode_id}"]
        rgb, motion, foresight = {}, {}, {}
        if "obs/sensor_data" in g:
            for cam, sub in g["obs/sensor_data"].items():
                if "rgb" in sub:
                    rgb[cam] = sub["rgb"][()]
        source = ""
        if "obs/motion" in g:
            motion = {cam: ds[()] for cam, ds in g["obs/motion"].items()}
            source = ",".join(sorted({str(ds.attrs.get("codec", "")) for ds in g["obs/motion"].values()}))
        if FORESIGHT_KEY in g:
            foresight = {cam: ds[()] for cam, ds in g[FORESIGHT_KEY].items()}
        data = EpisodeData(
            ref=ref,
            env_states=_read_tree(g["env_states"]),
            rgb=rgb,
            motion=motion,
            foresight=foresight,
            subgoal_steps=g["subgoal_steps"][()] if "subgoal_steps" in g else np.zeros(0, dtype=np.int64),
            fail=g["fail"][()] if "fail" in g else np.zeros(ref.length, dtype=bool),
            motion_source=source,
        )
    data.events = episode_events(data, subgoal_names)
    return data


def episode_events(data: EpisodeData, subgoal_names: tuple[str, ...] = ()) -> list[Event]:
    """Subgoal latch steps and the failure step, sorted by step."""
    events = []
    for k, step in enumerate(np.asarray(data.subgoal_steps).tolist()):
        if step >= 0:
            name = subgoal_names[k] if k < len(subgoal_names) else f"subgoal_{k}"
            events.append(Event(int(step), "subgoal", name))
    if data.fail_step is not None:
        events.append(Event(data.fail_step, "failure", f"failed: {data.ref.fail_reason or 'fail'}"))
    return sorted(events, key=lambda e: (e.step, e.kind))


def next_event_step(events: list[Event], step: int) -> int | None:
    """The first event step after `step`, or None."""
    later = [e.step for e in events if e.step > step]
    return min(later) if later else None
