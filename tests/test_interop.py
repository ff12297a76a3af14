"""Outside tools open our datasets as they are: ManiSkill's replay/conversion CLI in a fresh process.

Each CLI run is `python -m mani_skill.trajectory.replay_trajectory` in a subprocess that never
imports hifvla_ms itself: the task is found only through the `module:TaskId` env id the collector
writes (state obs, 2 episodes per task and suite variant, to keep it small).
"""

from __future__ import annotations

import json
import re
from pathlib import Path

import h5py
import numpy as np
import pytest
from interop_helpers import maniskill_replay

from hifvla_ms.collection import CollectConfig, collect
from hifvla_ms.envs import our_task_ids
from hifvla_ms.envs.registry import replayable_env_id, task_id_of
from hifvla_ms.specs import task_file_stem

VARIANTS = ["PressButtonsInOrder-v1:no_cue", "PlaceBlocksOnPlates-v1:two_blocks"]
KEYS = [*our_task_ids(), *VARIANTS]
STATE = dict(
    episodes_per_task=2, num_envs=2, backend="cpu", obs="state", motion="none", image_size=32, seed=0
)


@pytest.fixture(scope="module")
def state_dataset(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("interop")
    collect(CollectConfig(tasks=KEYS, out=out, **STATE))
    return out


def test_env_id_names_the_module_that_registers_the_task():
    assert replayable_env_id("PressButtonsInOrder-v1") == (
        "hifvla_ms.envs.tasks.press_buttons:PressButtonsInOrder-v1"
    )
    assert replayable_env_id("PushCube-v1") == "PushCube-v1"  # ManiSkill's own: the CLI registers them
    assert task_id_of(replayable_env_id("CoverAndStack-v1")) == "CoverAndStack-v1"
    assert task_id_of("PushCube-v1") == "PushCube-v1"


def state_leaf_shapes(group: h5py.Group) -> dict[str, tuple[int, ...]]:
    shapes: dict[str, tuple[int, ...]] = {}
    group.visititems(lambda k, d: shapes.update({k: d.shape}) if isinstance(d, h5py.Dataset) else None)
    return shapes


def test_every_state_leaf_is_two_dimensional(state_dataset):
    for key in KEYS:
        with h5py.File(state_dataset / f"{task_file_stem(key)}.h5") as f:
            g = f["traj_0"]
            t = g["actions"].shape[0]
            leaves = state_leaf_shapes(g["env_states"])
            assert leaves["task/fail_reason"] == (t + 1, 1)
            assert all(len(s) == 2 and s[0] == t + 1 for s in leaves.values()), (key, leaves)


@pytest.mark.slow
@pytest.mark.parametrize("key", KEYS)
def test_maniskill_env_state_replay_in_a_fresh_process(state_dataset, key):
    h5_path = state_dataset / f"{task_file_stem(key)}.h5"
    doc = json.loads(h5_path.with_suffix(".json").read_text())
    assert doc["env_info"]["env_id"].startswith("hifvla_ms.envs.tasks.")
    out = maniskill_replay(h5_path, "--use-env-states")
    assert "Replayed 2 episodes, 2/2=100.00% demos saved" in out, out[-500:]


@pytest.mark.slow
@pytest.mark.parametrize("key", KEYS)
def test_maniskill_conversion_in_a_fresh_process(state_dataset, key):
    """Obs/control conversion with `--use-first-env-state` (replays the actions from the first state)."""
    h5_path = state_dataset / f"{task_file_stem(key)}.h5"
    out = maniskill_replay(
        h5_path, "--use-first-env-state", "--save-traj", "-o", "state", "-c", "pd_ee_delta_pose"
    )
    # Action replay keeps only episodes that succeed again; CPU PhysX is not bit-exact across
    # scene histories (the collector's worker ran other episodes first), so a long episode can
    # drift (episode 1 of StowCubeInDrawer-v1 did). The conversion must still write a readable file.
    saved = re.search(r"Replayed 2 episodes, (\d)/2", out)
    assert saved and int(saved.group(1)) >= 1, out[-500:]
    converted = state_dataset / f"{task_file_stem(key)}.state.pd_ee_delta_pose.physx_cpu.h5"
    conv_eps = json.loads(converted.with_suffix(".json").read_text())["episodes"]
    assert len(conv_eps) == int(saved.group(1))
    src_ids = {
        e["episode_seed"]: e["episode_id"]
        for e in json.loads(h5_path.with_suffix(".json").read_text())["episodes"]
    }
    with h5py.File(converted) as f, h5py.File(h5_path) as src:
        g = f[f"traj_{conv_eps[0]['episode_id']}"]
        original = src[f"traj_{src_ids[conv_eps[0]['episode_seed']]}"]
        assert g["obs"].shape[0] == g["actions"].shape[0] + 1
        assert np.allclose(np.asarray(g["actions"]), np.asarray(original["actions"]))
        assert g["env_states/task/fail_reason"].shape[1:] == (1,)


def test_our_readers_accept_plain_and_module_env_ids(state_dataset, tmp_path):
    """Our readers strip the module; files with a plain id (older files, ManiSkill's output) still load."""
    from hifvla_ms.viewer.data import list_episodes

    stem = task_file_stem("PressButtonsInOrder-v1")
    assert {r.env_id for r in list_episodes(state_dataset / f"{stem}.h5")} == {"PressButtonsInOrder-v1"}
    for suffix in (".h5", ".json"):
        (tmp_path / f"{stem}{suffix}").write_bytes((state_dataset / f"{stem}{suffix}").read_bytes())
    doc = json.loads((tmp_path / f"{stem}.json").read_text())
    doc["env_info"]["env_id"] = "PressButtonsInOrder-v1"
    (tmp_path / f"{stem}.json").write_text(json.dumps(doc))
    assert [r.env_id for r in list_episodes(tmp_path)] == ["PressButtonsInOrder-v1"] * 2


def test_validate_reports_a_state_leaf_that_maniskill_cannot_convert(state_dataset, tmp_path):
    from hifvla_ms.data import validate_dataset

    stem = task_file_stem("PressButtonsInOrder-v1")
    for suffix in (".h5", ".json"):
        (tmp_path / f"{stem}{suffix}").write_bytes((state_dataset / f"{stem}{suffix}").read_bytes())
    with h5py.File(tmp_path / f"{stem}.h5", "r+") as f:  # the old layout: a per-env scalar as [T+1]
        leaf = np.asarray(f["traj_0/env_states/task/fail_reason"])[:, 0]
        del f["traj_0/env_states/task/fail_reason"]
        f["traj_0/env_states/task/fail_reason"] = leaf
    problems, _ = validate_dataset(tmp_path)
    assert any("env_states/task/fail_reason" in p and "[T+1, 1]" in p for p in problems), problems


@pytest.mark.slow
def test_data_replay_wraps_maniskill_replay(state_dataset, capsys, tmp_path):
    from hifvla_ms.data.__main__ import main as data_main

    h5_path = state_dataset / f"{task_file_stem('PressButtonsInOrder-v1')}.h5"
    assert data_main(["replay", str(h5_path), "--save-video"]) == 0
    assert "Replayed 2 episodes, 2/2=100.00% demos saved" in capsys.readouterr().out
    assert len(list(state_dataset.glob("*.mp4"))) == 2  # one video per replayed episode
    (tmp_path / "x.txt").write_text("")
    assert data_main(["replay", str(tmp_path / "x.txt")]) == 2
    assert "not a <task>.h5 file" in capsys.readouterr().err
