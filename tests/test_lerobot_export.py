"""`python -m hifvla_ms.data export-lerobot`: a LeRobot v3.0 dataset, checked against the format spec.

LeRobot itself cannot be installed beside this project's torch (every v3.0-capable lerobot, 0.4.x,
pins torch < 2.11 and av < 16), so the test reads the export the way LeRobot's loader does: info.json,
tasks.parquet through pandas (task strings as the index), episode and frame parquet through
pyarrow, and each camera's MP4 through PyAV at the episode's time range.
"""

from __future__ import annotations

import json
from pathlib import Path

import av
import numpy as np
import pytest

pd = pytest.importorskip("pandas")
pq = pytest.importorskip("pyarrow.parquet")

from data_helpers import STEPS, synthetic_episode  # noqa: E402

from hifvla_ms.data.__main__ import main as data_main  # noqa: E402
from hifvla_ms.data.writer import DatasetWriter  # noqa: E402


@pytest.fixture(scope="module")
def source(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("lr_src")
    writer = DatasetWriter(root, "PressButtonsInOrder-v1", {"env_id": "PressButtonsInOrder-v1"})
    for i, instruction in enumerate(["press the red button first", "press the blue button first", None]):
        ep = synthetic_episode(i, "h264")
        ep.instruction = instruction or "press the red button first"
        ep.subgoals = np.zeros((STEPS, 3), bool)
        ep.subgoals[5:, 0] = ep.subgoals[9:, 1] = True
        writer.write_episode(ep, i)
    writer.consolidate()
    return root


@pytest.fixture(scope="module")
def export(source, tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("lr") / "export"
    assert data_main(["export-lerobot", str(source), "--out", str(out), "--repo-id", "me/buttons"]) == 0
    return out


def test_info_declares_v3_fps_and_features(export):
    info = json.loads((export / "meta/info.json").read_text())
    assert info["codebase_version"] == "v3.0" and info["fps"] == 20
    assert info["total_episodes"] == 3 and info["total_frames"] == 3 * STEPS and info["total_tasks"] == 2
    assert info["repo_id"] == "me/buttons" and info["motion_source"] == "h264"
    f = info["features"]
    assert f["observation.images.base"]["dtype"] == "video" and f["observation.images.base"]["shape"] == [
        64,
        64,
        3,
    ]
    assert f["observation.state"]["shape"] == [25] and f["action"]["shape"] == [7]
    assert f["observation.motion.base"]["shape"] == [2, 4, 4]
    assert f["next.subgoals"]["shape"] == [3] and f["next.success"]["dtype"] == "bool"
    for key in ("timestamp", "frame_index", "episode_index", "index", "task_index"):
        assert key in f


def test_tasks_are_the_instructions_and_frames_match_the_hdf5(export, source):
    tasks = pd.read_parquet(export / "meta/tasks.parquet")  # as LeRobotDatasetMetadata loads it
    assert list(tasks.index) == ["press the red button first", "press the blue button first"]
    assert int(tasks.loc["press the blue button first"].task_index) == 1
    eps = pq.read_table(export / "meta/episodes/chunk-000/file-000.parquet").to_pylist()
    assert [e["tasks"] for e in eps] == [[tasks.index[0]], [tasks.index[1]], [tasks.index[0]]]
    assert [(e["dataset_from_index"], e["dataset_to_index"]) for e in eps] == [(0, 12), (12, 24), (24, 36)]
    frames = pq.read_table(export / "data/chunk-000/file-000.parquet").to_pandas()
    assert len(frames) == 3 * STEPS
    assert frames["task_index"].tolist() == [0] * 12 + [1] * 12 + [0] * 12
    assert np.allclose(frames["timestamp"][:3], [0.0, 0.05, 0.1])
    import h5py

    with h5py.File(source / "PressButtonsInOrder-v1.h5") as h5:
        g = h5["traj_1"]
        row = frames[frames.episode_index == 1].iloc[4]
        assert np.allclose(np.stack(row["action"]), g["actions"][4])
        assert np.allclose(np.stack(row["observation.state"])[:9], g["obs/agent/qpos"][4])
        motion = np.array([np.stack(r) for r in row["observation.motion.base"]])
        assert motion.shape == (2, 4, 4) and np.allclose(motion, g["obs/motion/base"][4])
        assert list(row["next.subgoals"]) == [False, False, False]
        assert list(frames[frames.episode_index == 1].iloc[9]["next.subgoals"]) == [True, True, False]
        assert frames[frames.episode_index == 1]["next.success"].tolist() == list(g["success"][()])


def test_video_per_camera_holds_every_frame_at_the_episode_time_range(export, source):
    import h5py

    eps = pq.read_table(export / "meta/episodes/chunk-000/file-000.parquet").to_pylist()
    with av.open(str(export / "videos/observation.images.base/chunk-000/file-000.mp4")) as c:
        stream = c.streams.video[0]
        assert round(float(stream.average_rate)) == 20
        decoded = [
            (float(fr.pts * stream.time_base), fr.to_ndarray(format="rgb24")) for fr in c.decode(stream)
        ]
    assert len(decoded) == 3 * STEPS
    start = eps[2]["videos/observation.images.base/from_timestamp"]
    with h5py.File(source / "PressButtonsInOrder-v1.h5") as h5:
        original = h5["traj_2/obs/sensor_data/base/rgb"][3]
    # the decoded frame nearest the original picture is the one at episode 2's start + 3 steps
    errors = [np.abs(frame.astype(int) - original).mean() for _, frame in decoded]
    assert abs(decoded[int(np.argmin(errors))][0] - (start + 3 / 20)) < 1e-6
    assert min(errors) < 15  # lossy yuv420p (this texture is per-pixel colour noise), same picture


def test_bad_input_exits_2_and_never_overwrites(export, source, tmp_path, capsys):
    assert data_main(["export-lerobot", str(source), "--out", str(export)]) == 2
    assert "not empty" in capsys.readouterr().err
    with pytest.raises(SystemExit) as exit_info:  # argparse: a missing PATH
        data_main(["export-lerobot", str(tmp_path / "missing"), "--out", str(tmp_path / "o")])
    assert exit_info.value.code == 2
    (tmp_path / "state_only").mkdir()  # a folder without episodes: the exporter's own error
    assert data_main(["export-lerobot", str(tmp_path / "state_only"), "--out", str(tmp_path / "o")]) == 2
    assert not (tmp_path / "o").exists() and not (tmp_path / "o.tmp").exists()
