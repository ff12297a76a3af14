"""Collection into a ManiSkill-compatible, crash-safe dataset (CPU, 2 episodes, 64 px)."""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import h5py
import numpy as np
import pytest
from interop_helpers import maniskill_replay

from hifvla_ms.collect import parse_args
from hifvla_ms.collection import CollectConfig, collect
from hifvla_ms.data import DatasetError, validate_dataset
from hifvla_ms.data.__main__ import main as data_main
from hifvla_ms.data.loader import WindowDataset, collate_windows
from hifvla_ms.envs import our_task_ids

SMALL = dict(episodes_per_task=2, num_envs=2, backend="cpu", image_size=64, cameras=["base", "hand"], seed=0)


@pytest.fixture(scope="module")
def dataset(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("collect")
    collect(CollectConfig(tasks=our_task_ids(), out=out, **SMALL))
    return out


def test_collect_writes_a_valid_dataset(dataset):
    problems, warnings = validate_dataset(dataset)
    assert problems == [] and warnings == []
    assert data_main(["validate", str(dataset)]) == 0
    summary = json.loads((dataset / "summary.json").read_text())
    for task in our_task_ids():
        assert summary["tasks"][task]["episodes"] == 2
        doc = json.loads((dataset / f"{task}.json").read_text())
        assert [e["episode_id"] for e in doc["episodes"]] == [0, 1]
        with h5py.File(dataset / f"{task}.h5") as f:
            g = f["traj_0"]
            t = g["actions"].shape[0]
            assert g["obs/sensor_data/base/rgb"].shape == (t + 1, 64, 64, 3)
            assert g["obs/motion/hand"].shape == (t + 1, 2, 4, 4)
            assert g["obs/motion/base"].attrs["codec"] == "mpeg4"
            assert not np.asarray(g["obs/motion/base"][0]).any()  # the I-frame has no motion
            assert g["success"][-1] and g["subgoals"][-1].all()
            assert (np.asarray(g["subgoal_steps"]) > 0).all()
            assert g.attrs["instruction"] == doc["episodes"][0]["instruction"]
            assert "NonTensor" not in g.attrs["instruction"] and len(g.attrs["instruction"]) > 10


def test_maniskill_replay_tool_reproduces_success(dataset):
    """ManiSkill's CLI, in a fresh process that never imports our tasks, replays RGB datasets too."""
    for task in our_task_ids():
        out = maniskill_replay(dataset / f"{task}.h5", "--use-env-states", "-o", "state")
        assert "Replayed 2 episodes, 2/2=100.00% demos saved" in out, f"{task}: {out[-300:]}"


def test_same_seed_gives_identical_dataset(dataset, tmp_path):
    task = "PressButtonsInOrder-v1"
    collect(CollectConfig(tasks=[task], out=tmp_path, **SMALL))
    with h5py.File(dataset / f"{task}.h5") as a, h5py.File(tmp_path / f"{task}.h5") as b:

        def compare(name, obj):
            if isinstance(obj, h5py.Dataset):
                assert np.array_equal(np.asarray(obj), np.asarray(b[name])), name

        a.visititems(compare)
        assert sorted(a.keys()) == sorted(b.keys())


def test_window_loader_semantics(dataset):
    ds = WindowDataset(dataset / "PressButtonsInOrder-v1.h5", history=4, chunk=3, cameras=("base",))
    assert ds.task_ids == ["PressButtonsInOrder-v1"]  # the env id's module: prefix is stripped
    first = ds[0]
    assert not first["hindsight", "base"].any()  # t = 0: no history yet
    with h5py.File(dataset / "PressButtonsInOrder-v1.h5") as f:
        motion = np.asarray(f["traj_0/obs/motion/base"])
        actions = np.asarray(f["traj_0/actions"])
    t = 2
    item = ds[t]
    # frames max(1, t-h+1)..t = 1, 1, 1, 2 -> the first vector repeated at the front
    assert np.array_equal(item["hindsight", "base"].numpy(), motion[[1, 1, 1, 2]])
    assert np.array_equal(item["foresight", "base"].numpy(), motion[3:6])
    assert np.array_equal(item["actions"].numpy(), actions[2:5])
    assert len(ds) == sum(len(e["actions"]) - 2 for e in ds.episodes)
    batch = collate_windows([ds[0], ds[1]])
    assert batch["frames", "base"].shape == (2, 4, 64, 64, 3)


def test_truncated_h5_gives_a_clear_error(dataset, tmp_path):
    task = "PressButtonsInOrder-v1"
    shutil.copy(dataset / f"{task}.json", tmp_path / f"{task}.json")
    data = (dataset / f"{task}.h5").read_bytes()
    (tmp_path / f"{task}.h5").write_bytes(data[: len(data) // 3])
    with pytest.raises(DatasetError, match="truncated or corrupt.*repair"):
        validate_dataset(tmp_path)
    assert data_main(["validate", str(tmp_path)]) == 1


def test_foreign_file_is_rejected(tmp_path):
    with h5py.File(tmp_path / "x.h5", "w") as f:
        f["data"] = np.zeros(3)
    (tmp_path / "x.json").write_text(json.dumps({"env_info": {}, "episodes": [{"episode_id": 0}]}))
    with pytest.raises(DatasetError, match="not a ManiSkill trajectory file"):
        validate_dataset(tmp_path / "x.h5")
    (tmp_path / "y.h5").write_bytes(b"not hdf5 at all")
    assert data_main(["validate", str(tmp_path / "y.h5")]) == 1


def test_kill_then_resume_loses_and_repeats_nothing(tmp_path):
    task = "PressButtonsInOrder-v1"
    cmd = [
        sys.executable,
        "-m",
        "hifvla_ms.collect",
        "--task",
        task,
        "--episodes-per-task",
        "4",
        "--num-envs",
        "2",
        "--backend",
        "cpu",
        "--image-size",
        "64",
        "--cameras",
        "base",
        "--out",
        str(tmp_path),
    ]
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True)
    shards = tmp_path / ".shards" / task
    deadline = time.time() + 600
    try:
        while time.time() < deadline and len(list(shards.glob("seed_*.h5"))) < 1:
            assert proc.poll() is None, "collector exited before the kill"
            time.sleep(0.2)
    finally:
        os.killpg(proc.pid, signal.SIGKILL)  # the collector and its env workers, mid-run
        proc.wait()
    survived = len(list(shards.glob("seed_*.h5")))
    assert 1 <= survived < 4
    # the half-finished run is reported as such, never silently taken for a dataset
    with pytest.raises(DatasetError, match=f"{survived} finished episode.*--resume"):
        validate_dataset(tmp_path)
    result = subprocess.run([*cmd, "--resume"], capture_output=True, text=True, timeout=900)
    assert result.returncode == 0, result.stderr[-2000:]
    doc = json.loads((tmp_path / f"{task}.json").read_text())
    seeds = [e["episode_seed"] for e in doc["episodes"]]
    assert len(seeds) == 4 and len(set(seeds)) == 4
    assert validate_dataset(tmp_path) == ([], [])


def test_existing_dataset_needs_resume(dataset, tmp_path):
    task = "PressButtonsInOrder-v1"
    shutil.copy(dataset / f"{task}.h5", tmp_path / f"{task}.h5")
    with pytest.raises(FileExistsError, match="--resume"):
        collect(CollectConfig(tasks=[task], out=tmp_path, **SMALL))


def test_bad_task_and_flags_are_clear(capsys):
    with pytest.raises(SystemExit):
        parse_args(["--task", "PressButtonInOrder-v1"])
    assert "Did you mean 'PressButtonsInOrder-v1'" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        parse_args(["--task", "PressButtonsInOrder-v1", "--motion", "optical-flow"])
    assert "invalid choice: 'optical-flow'" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        parse_args(["--task", "PressButtonsInOrder-v1", "--obs", "state"])
    assert "--motion none" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        parse_args([])
    assert "--recipe" in capsys.readouterr().err


def test_episodes_dropped_at_the_quota_stay_collectable(tmp_path):
    """Two envs finish in the same batch; the second episode is over the quota of 1. The attempts
    log says so, and a --resume to 2 episodes collects exactly that seed instead of burning it."""
    task = "PressButtonsInOrder-v1"
    cfg = dict(tasks=[task], backend="cpu", obs="state", motion="none", seed=0, out=tmp_path)
    collect(
        CollectConfig(episodes_per_task=1, num_envs=2, frames_per_env_per_batch=160, **cfg)
    )  # 160 = max steps
    log = [json.loads(x) for x in (tmp_path / ".shards" / task / "attempts.jsonl").read_text().splitlines()]
    rows = sorted((a["seed"], a["kept"], a.get("dropped")) for a in log)
    assert rows[0] == (0, True, None) and len(rows) >= 2
    assert all(kept is False and dropped == "quota" for _, kept, dropped in rows[1:]), rows
    collect(CollectConfig(episodes_per_task=2, num_envs=1, resume=True, **cfg))  # one env: the next seed wins
    doc = json.loads((tmp_path / f"{task}.json").read_text())
    seeds = sorted(e["episode_seed"] for e in doc["episodes"])
    assert seeds == [0, rows[1][0]], (seeds, rows)


def test_collection_env_reads_out_only_the_info_its_records_use():
    # The expert reads elapsed_steps and the episode records the task's flags; PressButtonsInOrder-v1
    # also reports buttons_pressed and num_subgoals_done, which the collector does not read.
    from hifvla_ms.collection.pipeline import open_task_env

    cfg = CollectConfig(tasks=["PressButtonsInOrder-v1"], obs="state", motion="none", **SMALL)
    env = open_task_env(cfg, "PressButtonsInOrder-v1")
    try:
        info = env.rand_step(env.reset())["next", "info"]
        assert set(info.keys()) == {"elapsed_steps", "success", "fail", "subgoals", "fail_reason"}
    finally:
        env.close()
