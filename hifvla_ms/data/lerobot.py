"""Export collected HDF5 datasets as a LeRobot v3.0 dataset (the format LeRobot and openpi train on).

    python -m hifvla_ms.data export-lerobot DIR --out OUT [--repo-id NAME]

Layout written (LeRobot `lerobot.datasets.utils`, codebase v3.0):

  meta/info.json                                  codebase_version "v3.0", fps, features, totals, paths
  meta/stats.json                                 mean/std/min/max/count of every numeric feature
  meta/tasks.parquet                              one row per task string (index), column task_index
  meta/episodes/chunk-000/file-000.parquet        one row per episode: tasks, length, frame range,
                                                  data file, per camera the video file and time range
  data/chunk-000/file-000.parquet                 one row per frame
  videos/observation.images.<cam>/chunk-000/file-000.mp4   all episodes of one camera, one after another

One LeRobot frame is one control step t = 0 .. T-1 of an episode (its last observation, after the
final action, has no action and is dropped). Frame t holds:

  observation.images.<cam>   video [H, W, 3]   camera frame t, at the task's control rate (20 Hz)
  observation.state          float32 [25]      agent qpos, qvel, tcp pose (what our policies read)
  observation.motion.<cam>   float32 [2, G, G] hindsight motion of frame t (frame t-1 -> t; zeros at
                                               t = 0), standardised as stored, with its source
                                               (`motion_source` in info.json)
  action                     float32 [A]       action t (pd_ee_delta_pose)
  next.reward / next.done    float32 / bool    after action t
  next.success               bool              the task succeeded after action t
  next.subgoals              bool [K]          latched subgoal flags after action t (K = the most
                                               subgoals of any exported task; absent ones False)
  timestamp, frame_index, episode_index, index, task_index   LeRobot's bookkeeping columns

The task string of an episode is its instruction (ManiSkill's own `convert_to_lerobot.py` uses the
env id, at 30 fps, and drops motion and subgoals: that is why this exporter exists). Why not
LeRobot's `LeRobotDataset.create`: every LeRobot release that writes v3.0 (0.4.x) pins
torch < 2.11 and av < 16, which cannot live beside this project's torch 2.13 and PyAV; the files
are plain parquet (pyarrow and pandas, the `hifvla-ms[lerobot]` extra) and MP4 (PyAV) instead.
"""

from __future__ import annotations

import json
import shutil
from dataclasses import dataclass, field
from pathlib import Path

import av
import numpy as np
from tqdm import tqdm

from hifvla_ms.data.loader import STATE_KEYS
from hifvla_ms.data.validate import DatasetError, dataset_files, load_json, open_h5
from hifvla_ms.envs.registry import task_id_of

CODEBASE_VERSION = "v3.0"
CHUNK_FILE = "chunk-000/file-000"
DATA_PATH = "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
VIDEO_PATH = "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4"
STATE_NAMES = [f"qpos_{i}" for i in range(9)] + [f"qvel_{i}" for i in range(9)]
STATE_NAMES += ["tcp_x", "tcp_y", "tcp_z", "tcp_qw", "tcp_qx", "tcp_qy", "tcp_qz"]


def _parquet():
    try:
        import pandas as pd
        import pyarrow as pa
        import pyarrow.parquet as pq
    except ImportError as exc:  # pragma: no cover - the extra is installed in the dev venv
        raise DatasetError(
            "export-lerobot writes parquet with pyarrow and pandas: pip install 'hifvla-ms[lerobot]'"
        ) from exc
    return pa, pq, pd


@dataclass
class _Episode:
    task: str
    cams: dict[str, np.ndarray]  # cam -> uint8 [T, H, W, 3]
    motion: dict[str, np.ndarray]  # cam -> float32 [T, 2, G, G]
    state: np.ndarray  # [T, 25]
    actions: np.ndarray  # [T, A]
    rewards: np.ndarray
    done: np.ndarray
    success: np.ndarray
    subgoals: np.ndarray  # bool [T, K]
    meta: dict = field(default_factory=dict)

    @property
    def length(self) -> int:
        return int(self.actions.shape[0])


def _read_episodes(src: Path, cameras: tuple[str, ...] | None) -> tuple[list[_Episode], set[str], str]:
    episodes, sources, cams = [], set(), cameras
    for h5_path in dataset_files(src):
        doc = load_json(h5_path)
        env_id = task_id_of(doc["env_info"]["env_id"])
        with open_h5(h5_path) as f:
            for ep in doc["episodes"]:
                g = f[f"traj_{ep['episode_id']}"]
                have = tuple(sorted(g["obs/sensor_data"].keys())) if "obs/sensor_data" in g else ()
                cams = cams or have
                missing = [
                    k for c in cams for k in (f"obs/sensor_data/{c}/rgb", f"obs/motion/{c}") if k not in g
                ]
                missing += [k for k in STATE_KEYS if k not in g]
                if not cams or missing:
                    raise DatasetError(
                        f"{h5_path}:{g.name} lacks {missing or 'camera images'}: export-lerobot needs data "
                        "collected with --obs rgb and a --motion method"
                    )
                t = g["actions"].shape[0]
                for c in cams:
                    sources.add(str(g[f"obs/motion/{c}"].attrs.get("codec", "")))
                episodes.append(
                    _Episode(
                        task=ep.get("instruction") or str(g.attrs.get("instruction", "")) or env_id,
                        cams={c: np.asarray(g[f"obs/sensor_data/{c}/rgb"][:t]) for c in cams},
                        motion={c: np.asarray(g[f"obs/motion/{c}"][:t], np.float32) for c in cams},
                        state=np.concatenate(
                            [np.asarray(g[k], np.float32).reshape(t + 1, -1)[:t] for k in STATE_KEYS], axis=1
                        ),
                        actions=np.asarray(g["actions"], np.float32),
                        rewards=np.asarray(g["rewards"], np.float32),
                        done=np.asarray(g["terminated"], bool) | np.asarray(g["truncated"], bool),
                        success=np.asarray(g["success"], bool),
                        subgoals=np.asarray(g["subgoals"], bool)
                        if "subgoals" in g
                        else np.zeros((t, 0), bool),
                        meta=dict(env_id=env_id, seed=int(ep["episode_seed"]), source_file=h5_path.name),
                    )
                )
    if not episodes:
        raise DatasetError(f"{src} holds no episodes to export")
    return episodes, sources, ",".join(cams)


def _features(ep: _Episode, k: int, fps: int) -> dict:
    feats: dict[str, dict] = {}
    for cam, frames in ep.cams.items():
        h, w = frames.shape[1:3]
        feats[f"observation.images.{cam}"] = dict(
            dtype="video",
            shape=[h, w, 3],
            names=["height", "width", "channels"],
            info={
                "video.height": h,
                "video.width": w,
                "video.codec": _video_codec(),
                "video.pix_fmt": "yuv420p",
                "video.is_depth_map": False,
                "video.fps": fps,
                "video.channels": 3,
                "has_audio": False,
            },
        )
    feats["observation.state"] = dict(dtype="float32", shape=[len(STATE_NAMES)], names=STATE_NAMES)
    for cam, mv in ep.motion.items():
        g = mv.shape[-1]
        feats[f"observation.motion.{cam}"] = dict(dtype="float32", shape=[2, g, g], names=["xy", "gh", "gw"])
    feats["action"] = dict(
        dtype="float32", shape=[ep.actions.shape[1]], names=["dx", "dy", "dz", "drx", "dry", "drz", "gripper"]
    )
    feats["next.reward"] = dict(dtype="float32", shape=[1], names=None)
    feats["next.done"] = dict(dtype="bool", shape=[1], names=None)
    feats["next.success"] = dict(dtype="bool", shape=[1], names=None)
    if k:
        feats["next.subgoals"] = dict(dtype="bool", shape=[k], names=[f"subgoal_{i}" for i in range(k)])
    for name in ("timestamp", "frame_index", "episode_index", "index", "task_index"):
        feats[name] = dict(dtype="float32" if name == "timestamp" else "int64", shape=[1], names=None)
    return feats


def _video_codec() -> str:
    return "h264" if "libx264" in av.codecs_available else "mpeg4"


def _write_video(path: Path, clips: list[np.ndarray], fps: int) -> None:
    """All episodes' frames [T, H, W, 3] of one camera in one MP4, frame i at time i / fps."""
    path.parent.mkdir(parents=True, exist_ok=True)
    h, w = clips[0].shape[1:3]
    encoder = "libx264" if _video_codec() == "h264" else "mpeg4"
    with av.open(str(path), "w") as container:
        stream = container.add_stream(
            encoder, rate=fps, options={"crf": "15"} if encoder == "libx264" else {}
        )
        stream.width, stream.height, stream.pix_fmt = w, h, "yuv420p"
        for clip in clips:
            for frame in clip:
                for packet in stream.encode(
                    av.VideoFrame.from_ndarray(np.ascontiguousarray(frame), format="rgb24")
                ):
                    container.mux(packet)
        for packet in stream.encode():
            container.mux(packet)


def _column(pa, values: np.ndarray):
    """A pyarrow column of per-frame arrays of any rank (nested fixed-size lists), or scalars."""
    arr = pa.array(np.ascontiguousarray(values).reshape(-1))
    for size in reversed(values.shape[1:]):
        arr = pa.FixedSizeListArray.from_arrays(arr, size)
    return arr


def _stats(values: np.ndarray) -> dict:
    v = values.reshape(len(values), -1).astype(np.float64)
    shape = values.shape[1:] or (1,)
    return dict(
        mean=v.mean(0).reshape(shape).tolist(),
        std=v.std(0).reshape(shape).tolist(),
        min=v.min(0).reshape(shape).tolist(),
        max=v.max(0).reshape(shape).tolist(),
        count=[len(values)],
    )


def _write_dataset(
    tmp: Path,
    episodes: list[_Episode],
    tasks: list[str],
    k: int,
    cams: str,
    fps: int,
    repo_id: str,
    motion_source: str,
) -> dict:
    """Write the export's files into `tmp`; return its info.json."""
    pa, pq, pd = _parquet()
    # -- frames ---------------------------------------------------------------------------------
    cols: dict[str, list[np.ndarray]] = {}
    ep_rows, start = [], 0
    for i, ep in enumerate(tqdm(episodes, desc="export-lerobot", unit="ep", dynamic_ncols=True)):
        t = ep.length
        subgoals = np.zeros((t, k), bool)
        subgoals[:, : ep.subgoals.shape[1]] = ep.subgoals
        frame = {
            "observation.state": ep.state,
            **{f"observation.motion.{c}": m for c, m in ep.motion.items()},
            "action": ep.actions,
            "next.reward": ep.rewards,
            "next.done": ep.done,
            "next.success": ep.success,
            **({"next.subgoals": subgoals} if k else {}),
            "timestamp": (np.arange(t) / fps).astype(np.float32),
            "frame_index": np.arange(t, dtype=np.int64),
            "episode_index": np.full(t, i, np.int64),
            "index": np.arange(start, start + t, dtype=np.int64),
            "task_index": np.full(t, tasks.index(ep.task), np.int64),
        }
        for key, value in frame.items():
            cols.setdefault(key, []).append(value)
        row = {
            "episode_index": i,
            "tasks": [ep.task],
            "length": t,
            "data/chunk_index": 0,
            "data/file_index": 0,
            "dataset_from_index": start,
            "dataset_to_index": start + t,
            "meta/episodes/chunk_index": 0,
            "meta/episodes/file_index": 0,
            "hifvla/env_id": ep.meta["env_id"],
            "hifvla/episode_seed": ep.meta["seed"],
            "hifvla/source_file": ep.meta["source_file"],
        }
        for cam in ep.cams:
            key = f"observation.images.{cam}"
            row.update(
                {
                    f"videos/{key}/chunk_index": 0,
                    f"videos/{key}/file_index": 0,
                    f"videos/{key}/from_timestamp": start / fps,
                    f"videos/{key}/to_timestamp": (start + t) / fps,
                }
            )
        ep_rows.append(row)
        start += t
    data = {key: np.concatenate(parts) for key, parts in cols.items()}
    data_path = tmp / DATA_PATH.format(chunk_index=0, file_index=0)
    data_path.parent.mkdir(parents=True)
    pq.write_table(pa.table({key: _column(pa, v) for key, v in data.items()}), data_path)
    for cam in cams.split(","):
        key = f"observation.images.{cam}"
        _write_video(
            tmp / VIDEO_PATH.format(video_key=key, chunk_index=0, file_index=0),
            [e.cams[cam] for e in episodes],
            fps,
        )

    # -- metadata -------------------------------------------------------------------------------
    ep_path = tmp / f"meta/episodes/{CHUNK_FILE}.parquet"
    ep_path.parent.mkdir(parents=True)
    pq.write_table(pa.Table.from_pylist(ep_rows), ep_path)
    # as LeRobot writes it: the task strings are the index (`tasks.loc[task].task_index`)
    pd.DataFrame({"task_index": range(len(tasks))}, index=tasks).to_parquet(tmp / "meta/tasks.parquet")
    stats = {key: _stats(v) for key, v in data.items()}
    (tmp / "meta/stats.json").write_text(json.dumps(stats, indent=1))
    info = dict(
        codebase_version=CODEBASE_VERSION,
        robot_type="panda",
        total_episodes=len(episodes),
        total_frames=start,
        total_tasks=len(tasks),
        chunks_size=1000,
        data_files_size_in_mb=100,
        video_files_size_in_mb=500,
        fps=fps,
        splits={"train": f"0:{len(episodes)}"},
        data_path=DATA_PATH,
        video_path=VIDEO_PATH,
        features=_features(episodes[0], k, fps),
        repo_id=repo_id,
        motion_source=motion_source,
        source="hifvla-ms export-lerobot",
    )
    (tmp / "meta/info.json").write_text(json.dumps(info, indent=2))
    return info


def export_lerobot(src: Path, out: Path, repo_id: str | None = None, fps: int | None = None) -> dict:
    """Write the episodes of `src` (a collection folder or `<task>.h5`) as a LeRobot v3.0 dataset in
    `out` (which must not exist yet); return its `meta/info.json`."""
    _parquet()  # a missing extra is an error before anything is read
    src, out = Path(src), Path(out)
    if out.exists() and any(out.iterdir()):
        raise FileExistsError(f"{out} already exists and is not empty: choose another --out")
    if fps is None:  # our tasks keep SimConfig's control rate (SubgoalTask._default_sim_config)
        from mani_skill.utils.structs.types import SimConfig

        fps = int(SimConfig().control_freq)
    episodes, sources, cams = _read_episodes(src, None)
    shapes = {(tuple(e.cams), tuple(c.shape[1:] for c in e.cams.values())) for e in episodes}
    if len(shapes) > 1:
        raise DatasetError(
            f"{src}: episodes differ in cameras or image size ({sorted(shapes)}); export one kind"
        )
    if len(sources) > 1:
        raise DatasetError(f"{src} mixes motion sources {sorted(sources)}; export datasets of one source")
    k = max(e.subgoals.shape[1] for e in episodes)
    tasks = list(dict.fromkeys(e.task for e in episodes))
    tmp = out.with_name(out.name + ".tmp")
    shutil.rmtree(tmp, ignore_errors=True)
    (tmp / "meta").mkdir(parents=True)

    try:
        info = _write_dataset(tmp, episodes, tasks, k, cams, fps, repo_id or out.name, next(iter(sources)))
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)  # never leave a half-written export behind
        raise
    if out.exists():
        out.rmdir()
    tmp.rename(out)  # the export appears complete or not at all
    return info


__all__ = ["CODEBASE_VERSION", "export_lerobot"]
