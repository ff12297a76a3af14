"""Training windows from collected datasets, with HiF-VLA's hindsight/foresight semantics.

`WindowDataset` yields one TensorDict per usable step t of every episode (t = 0 .. T-n, the
steps HiF-VLA trains on, so that the action chunk and the foresight never run past the episode):

  rgb/<cam>             uint8 [H, W, 3]        frame t
  frames/<cam>          uint8 [h, H, W, 3]     frames t-h*S .. t-S (frame 0 repeated before the start)
  hindsight/<cam>       float32 [h, 2, G, G]   motion of frames max(1, t-h+1) .. t, first repeated
                                               at the front, all zeros at t = 0 (`MotionHistory` rule);
                                               with `stride` S, the same rule on the codec stream of
                                               frames S apart ending at t (`hindsight_window_index`)
  foresight/<cam>       float32 [n, 2, G, G]   motion of frames t+1 .. t+n
  actions               float32 [n, A]         actions t .. t+n-1
  state                 float32 [D]            proprioception at t (agent qpos, qvel, tcp pose)
  instruction_id        int64 []               index into `dataset.instructions`
  task_id               int64 []               index into `dataset.task_ids`

`dataset.motion_source` is the motion's provenance, the `codec` attribute of `obs/motion/<cam>`
(mpeg4 | h264 | blockmatch); datasets that mix sources are an error unless `allow_motion_mismatch`.

Episodes are read into memory once: datasets on this scale (tens to hundreds of episodes at
64-128 px) fit easily, and training then never touches HDF5 from worker processes.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch
from tensordict import TensorDict
from torch.utils.data import Dataset

from hifvla_ms.data.motion import episode_motion
from hifvla_ms.data.state import STATE_KEYS as ENV_STATE_KEYS
from hifvla_ms.data.state import dataset_path
from hifvla_ms.data.validate import DatasetError, dataset_files, load_json, open_h5
from hifvla_ms.envs.registry import task_id_of
from hifvla_ms.motion import foresight_targets_all, frame_window_index, hindsight_window_index

STATE_KEYS = tuple(dataset_path(k) for k in ENV_STATE_KEYS)  # the one contract: hifvla_ms.data.state


class WindowDataset(Dataset):
    """Fixed-length training windows over one or more collected datasets (files or folders)."""

    def __init__(
        self,
        paths: list[Path] | Path,
        history: int = 8,
        chunk: int = 8,
        cameras: tuple[str, ...] = ("base",),
        with_frames: bool = True,
        max_episodes: int | None = None,
        allow_motion_mismatch: bool = False,
        stride: int = 1,
    ):
        if history < 1 or chunk < 1 or stride < 1:
            raise ValueError(f"history, chunk and stride must be >= 1, got {history}, {chunk}, {stride}")
        self.stride = stride
        paths = [paths] if isinstance(paths, (str, Path)) else list(paths)
        self.history, self.chunk, self.cameras, self.with_frames = history, chunk, tuple(cameras), with_frames
        self.task_ids: list[str] = []
        self.instructions: list[str] = []
        self.episodes: list[dict] = []
        self._sources: dict[str, set[str]] = {}  # motion source -> files holding it
        for path in paths:
            for h5_path in dataset_files(Path(path)):
                self._load_file(h5_path, max_episodes)
        if len(self._sources) > 1 and not allow_motion_mismatch:
            found = "; ".join(f"{s}: {sorted(f)}" for s, f in sorted(self._sources.items()))
            raise DatasetError(
                f"the datasets mix motion sources ({found}); a model learns one source's vectors: "
                "train on datasets of one source, or pass --allow-motion-mismatch"
            )
        self.motion_source = next(iter(self._sources), "mpeg4")
        if not self.episodes:
            raise DatasetError(f"no episode in {paths} is longer than the action chunk ({chunk} steps)")
        starts = [np.full(e["steps"], i) for i, e in enumerate(self.episodes)]
        self._ep_of = np.concatenate(starts)
        self._t_of = np.concatenate([np.arange(e["steps"]) for e in self.episodes])

    def _load_file(self, h5_path: Path, max_episodes: int | None) -> None:
        doc = load_json(h5_path)
        task = task_id_of(doc["env_info"]["env_id"])
        if task not in self.task_ids:
            self.task_ids.append(task)
        with open_h5(h5_path) as f:
            for ep in doc["episodes"][:max_episodes]:
                g = f[f"traj_{ep['episode_id']}"]
                actions = np.asarray(g["actions"], np.float32)
                if len(actions) < self.chunk:
                    continue
                missing = [
                    k
                    for c in self.cameras
                    for k in (f"obs/sensor_data/{c}/rgb", f"obs/motion/{c}")
                    if k not in g
                ]
                if missing:
                    raise DatasetError(
                        f"{h5_path}:{g.name} lacks {missing}; collect with --obs rgb and a --motion method"
                    )
                missing_state = [k for k in STATE_KEYS if k not in g]
                if missing_state:  # dropping them would silently change what each state column means
                    raise DatasetError(
                        f"{h5_path}:{g.name} lacks the state key(s) {missing_state} (the state is "
                        f"{' + '.join(STATE_KEYS)}); collect with --obs rgb, which records them"
                    )
                for c in self.cameras:
                    source = str(g[f"obs/motion/{c}"].attrs.get("codec", "mpeg4"))
                    self._sources.setdefault(source, set()).add(str(h5_path))
                instruction = ep.get("instruction") or str(g.attrs.get("instruction", task))
                if instruction not in self.instructions:
                    self.instructions.append(instruction)
                rgb = {c: np.asarray(g[f"obs/sensor_data/{c}/rgb"]) for c in self.cameras}
                motion = {c: np.asarray(g[f"obs/motion/{c}"], np.float32) for c in self.cameras}
                codec = {c: str(g[f"obs/motion/{c}"].attrs.get("codec", "mpeg4")) for c in self.cameras}
                self.episodes.append(
                    dict(
                        rgb=rgb,
                        motion=motion,
                        streams={
                            c: self._hindsight_streams(rgb[c], motion[c], codec[c]) for c in self.cameras
                        },
                        state=np.concatenate(
                            [np.asarray(g[k], np.float32).reshape(len(actions) + 1, -1) for k in STATE_KEYS],
                            axis=1,
                        ),
                        actions=actions,
                        instruction_id=self.instructions.index(instruction),
                        task_id=self.task_ids.index(task),
                        seed=int(ep["episode_seed"]),
                        steps=len(actions) - self.chunk + 1,
                    )
                )

    def _hindsight_streams(self, rgb: np.ndarray, motion: np.ndarray, codec: str) -> list[np.ndarray]:
        """Motion of the S codec streams over frames S apart (stream r: frames r, r+S, ...).

        At S = 1 that is the recorded motion itself; otherwise the dataset's codec is run on each
        subsampled stream (HiF-VLA runs the codec on its sampled video, not a sum of per-step grids).
        """
        if self.stride == 1:
            return [motion]
        return [episode_motion(rgb[r :: self.stride], codec).astype(np.float32) for r in range(self.stride)]

    def __len__(self) -> int:
        return len(self._ep_of)

    def __getitem__(self, index: int) -> TensorDict:
        ep = self.episodes[int(self._ep_of[index])]
        t = int(self._t_of[index])
        h, n = self.history, self.chunk
        stream, positions, zero = hindsight_window_index([t], h, self.stride)
        out = TensorDict(
            {
                "actions": torch.from_numpy(ep["actions"][t : t + n]),
                "state": torch.from_numpy(ep["state"][t]),
                "instruction_id": torch.tensor(ep["instruction_id"]),
                "task_id": torch.tensor(ep["task_id"]),
            },
            batch_size=[],
        )
        for cam in self.cameras:
            motion = ep["motion"][cam]
            hind = ep["streams"][cam][stream[0]][positions[0]] * (0.0 if zero[0] else 1.0)
            out.set(("rgb", cam), torch.from_numpy(ep["rgb"][cam][t]))
            out.set(("hindsight", cam), torch.from_numpy(np.ascontiguousarray(hind)))
            out.set(
                ("foresight", cam),
                torch.from_numpy(np.ascontiguousarray(foresight_targets_all(motion[t:], n)[0])),
            )
            if self.with_frames:
                out.set(
                    ("frames", cam),
                    torch.from_numpy(ep["rgb"][cam][frame_window_index([t], h, self.stride)[0]]),
                )
        return out

    @property
    def action_dim(self) -> int:
        return int(self.episodes[0]["actions"].shape[-1])

    @property
    def state_dim(self) -> int:
        return int(self.episodes[0]["state"].shape[-1])


def collate_windows(batch: list[TensorDict]) -> TensorDict:
    """`DataLoader` collate function: stack the per-window TensorDicts."""
    return torch.stack(batch)


__all__ = ["WindowDataset", "collate_windows"]
