"""Data is never destroyed by an error: shard quarantine, the consolidate commit, checkpoints (no sim)."""

from __future__ import annotations

import json

import h5py
import numpy as np
import pytest

from hifvla_ms.data import DatasetError, validate_dataset
from hifvla_ms.data import writer as writer_mod
from hifvla_ms.data.__main__ import main as data_main
from hifvla_ms.data.episode import EpisodeRecord
from hifvla_ms.data.writer import DatasetWriter

TASK = "PressButtonsInOrder-v1"


def record(seed: int, steps: int = 5) -> EpisodeRecord:
    rng = np.random.default_rng(seed)
    flags = np.zeros(steps, bool)
    success = flags.copy()
    success[-1] = True
    return EpisodeRecord(
        task_id=TASK,
        seed=seed,
        instruction="press the buttons",
        control_mode="pd_ee_delta_pose",
        obs={"agent/qpos": rng.standard_normal((steps + 1, 9)).astype(np.float32)},
        env_states={},
        actions=rng.standard_normal((steps, 7)).astype(np.float32),
        rewards=np.zeros(steps, np.float32),
        terminated=success.copy(),
        truncated=flags,
        success=success,
        fail=flags,
    )


def writer(tmp_path) -> DatasetWriter:
    return DatasetWriter(tmp_path, TASK, {"env_id": TASK, "env_kwargs": {}, "max_episode_steps": 50})


def seeds_of(tmp_path) -> list[int]:
    return [e["episode_seed"] for e in json.loads((tmp_path / f"{TASK}.json").read_text())["episodes"]]


def test_unreadable_shard_is_quarantined_with_its_reason_never_deleted(tmp_path, capsys):
    w = writer(tmp_path)
    w.write_episode(record(0), attempt=0)
    bad = w.shard_dir / "seed_0000000001.h5"
    bad.write_bytes(b"half a shard")  # what a lock conflict / NFS error makes unreadable
    assert w.consolidate() == 1
    kept = w.shard_dir / "quarantine" / bad.name
    assert kept.read_bytes() == b"half a shard" and not bad.exists()
    (row,) = w.quarantined()
    assert row["file"] == bad.name and "OSError" in row["reason"]
    assert "moved it to" in capsys.readouterr().err
    problems, warnings = validate_dataset(tmp_path)
    assert problems == [] and any("quarantine" in x for x in warnings)


@pytest.mark.parametrize("point", ["before_commit", "between_renames"])
@pytest.mark.parametrize("first", [True, False])
def test_consolidate_killed_at_any_point_loses_nothing(tmp_path, monkeypatch, capsys, point, first):
    w = writer(tmp_path)
    if not first:
        w.write_episode(record(0), attempt=0)
        w.consolidate()
    for s in (1, 2):
        w.write_episode(record(s), attempt=s)

    def crash(name):
        if name == point:
            raise KeyboardInterrupt(f"killed at {name}")  # nothing in consolidate() catches this

    monkeypatch.setattr(writer_mod, "FAULT_HOOK", crash)
    with pytest.raises(KeyboardInterrupt):
        w.consolidate()
    monkeypatch.setattr(writer_mod, "FAULT_HOOK", None)
    expected = [1, 2] if first else [0, 1, 2]
    if point == "between_renames" and first:  # the new .h5 is in place, its .json is not
        with pytest.raises(DatasetError, match="repair"):
            validate_dataset(tmp_path)
    elif point == "between_renames":  # the new .h5 beside the old .json: reported, never trusted
        assert any("interrupted" in p for p in validate_dataset(tmp_path)[0])
    assert writer(tmp_path).kept_seeds() == expected  # what a --resume in a new process sees
    assert data_main(["repair", str(tmp_path)]) == 0
    out = capsys.readouterr().out
    assert f"{len(expected)} episodes" in out and "lost" not in out and "aside" not in out
    assert writer(tmp_path).consolidate() == len(expected)  # what --resume runs first
    assert sorted(seeds_of(tmp_path)) == expected
    assert validate_dataset(tmp_path) == ([], [])
    with h5py.File(tmp_path / f"{TASK}.h5") as f:
        assert sorted(int(f[f"traj_{i}"].attrs["episode_seed"]) for i in range(len(expected))) == expected


# -- checkpoints: RUN/ckpt/<step>/ and an atomically switched `last` ------------------------------
@pytest.fixture(scope="module")
def tiny_model():
    from hifvla_ms.training.pipeline import TrainConfig, build_model
    from hifvla_ms.training.synthetic import TINY_MODEL, SyntheticWindows

    data = SyntheticWindows(num_windows=4, image_size=32, history=2, chunk=4)
    return build_model(TrainConfig(history=2, chunk=4, model_overrides=dict(TINY_MODEL)), data)


def test_a_crash_mid_save_leaves_last_on_a_whole_checkpoint(tmp_path, tiny_model, monkeypatch):
    import torch

    from hifvla_ms.policies import checkpoint as ck

    root = tmp_path / "run" / "ckpt"
    first = ck.save_run_checkpoint(root, 2, tiny_model, training={"step": 2})
    before = {k: v.clone() for k, v in tiny_model.state_dict().items()}
    real_save = ck.save_checkpoint

    def dies_after_the_weights(path, model, **kw):
        ck.save_tensors(path / "model.safetensors", model.state_dict())
        raise KeyboardInterrupt("killed mid-save")

    with torch.no_grad():
        next(tiny_model.parameters()).add_(1.0)
    monkeypatch.setattr(ck, "save_checkpoint", dies_after_the_weights)
    with pytest.raises(KeyboardInterrupt):
        ck.save_run_checkpoint(root, 4, tiny_model, training={"step": 4})
    monkeypatch.setattr(ck, "save_checkpoint", real_save)
    assert ck.resolve_checkpoint_dir(tmp_path / "run") == first.resolve()
    loaded = ck.load_checkpoint(tmp_path / "run")
    assert all(torch.equal(loaded.state_dict()[k], before[k]) for k in before)
    assert ck.load_training_state(root)[0]["step"] == 2
    # the next save at that step replaces the torn folder and switches `last`
    second = ck.save_run_checkpoint(root, 4, tiny_model, training={"step": 4})
    assert ck.resolve_checkpoint_dir(root) == second.resolve() and (root / "last").is_symlink()
    assert ck.load_training_state(tmp_path / "run")[0]["step"] == 4
    assert sorted(p.name for p in root.iterdir()) == ["00000002", "00000004", "last"]


def test_the_old_flat_checkpoint_layout_still_loads(tmp_path, tiny_model):
    from hifvla_ms.policies.checkpoint import load_checkpoint, resolve_checkpoint_dir, save_checkpoint

    save_checkpoint(tmp_path / "run" / "ckpt", tiny_model, training={"step": 7})
    assert resolve_checkpoint_dir(tmp_path / "run") == tmp_path / "run" / "ckpt"
    assert load_checkpoint(tmp_path / "run").config == tiny_model.config


def test_loader_names_missing_state_keys(tmp_path):
    from hifvla_ms.data.loader import WindowDataset

    w = writer(tmp_path)
    ep = record(0, steps=6)
    ep.obs.update(
        {
            "sensor_data/base/rgb": np.zeros((7, 16, 16, 3), np.uint8),
            "agent/qvel": np.zeros((7, 9), np.float32),  # no extra/tcp_pose
        }
    )
    ep.motion = {"base": np.zeros((7, 2, 1, 1), np.float32)}
    ep.motion_attrs = {"codec": "mpeg4", "normalization": "none"}
    w.write_episode(ep, attempt=0)
    w.consolidate()
    with pytest.raises(DatasetError, match=r"lacks the state key\(s\) \['obs/extra/tcp_pose'\]"):
        WindowDataset(tmp_path, history=2, chunk=2)


def test_demo_refuses_a_folder_it_did_not_write(tmp_path, capsys):
    from hifvla_ms.demo import claim_output, main

    (tmp_path / "data").mkdir()
    (tmp_path / "data" / "mine.h5").write_bytes(b"precious")
    assert main(["--out", str(tmp_path)]) == 2
    assert "did not write" in capsys.readouterr().err
    assert (tmp_path / "data" / "mine.h5").read_bytes() == b"precious"
    # its own folder: only its parts are cleared, anything else beside them stays
    own = tmp_path / "own"
    claim_output(own)
    (own / "data").mkdir()
    (own / "notes.txt").write_text("keep")
    claim_output(own)
    assert not (own / "data").exists() and (own / "notes.txt").read_text() == "keep"
