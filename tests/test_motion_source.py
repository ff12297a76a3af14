"""The motion source travels data -> checkpoint -> evaluation/serving, and a mismatch stops.

Datasets here are synthetic (`data_helpers`: real motion of sliding frames), so no simulator runs.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch
from data_helpers import sliding_frames, write_dataset

from hifvla_ms.data.loader import WindowDataset
from hifvla_ms.data.validate import DatasetError
from hifvla_ms.policies.checkpoint import CheckpointPolicy, load_checkpoint, requirements_of
from hifvla_ms.policies.history import HistorySupplier
from hifvla_ms.train import main
from hifvla_ms.training.pipeline import TrainConfig, train
from hifvla_ms.training.synthetic import TINY_MODEL

torch.set_num_threads(1)


@pytest.fixture(scope="module")
def datasets(tmp_path_factory) -> dict[str, Path]:
    root = tmp_path_factory.mktemp("sources")
    return {s: write_dataset(root / s, s) for s in ("mpeg4", "blockmatch")}


def run_config(out: Path, data: Path, **kw) -> TrainConfig:
    base = dict(history=2, chunk=2, steps=2, batch_size=2, model_overrides=dict(TINY_MODEL))
    return TrainConfig(data=[data], out=out, **{**base, **kw})


def test_loader_reports_the_source_and_refuses_a_mix(datasets):
    assert WindowDataset(datasets["blockmatch"], history=2, chunk=2).motion_source == "blockmatch"
    assert WindowDataset(datasets["mpeg4"], history=2, chunk=2).motion_source == "mpeg4"
    with pytest.raises(DatasetError, match="mix motion sources.*--allow-motion-mismatch"):
        WindowDataset([datasets["mpeg4"], datasets["blockmatch"]], history=2, chunk=2)
    mixed = WindowDataset(
        [datasets["mpeg4"], datasets["blockmatch"]], history=2, chunk=2, allow_motion_mismatch=True
    )
    assert len(mixed.episodes) == 4


def test_checkpoint_stores_the_source_and_evaluation_uses_it(datasets, tmp_path):
    ckpt = train(run_config(tmp_path / "bm", datasets["blockmatch"]))
    assert json.loads((ckpt / "config.json").read_text())["config"]["motion_source"] == "blockmatch"
    model = load_checkpoint(ckpt)
    req = requirements_of(model.config)
    assert req.motion_source == "blockmatch"
    # serving sends the requirements in its metadata; the client's history is built from them
    assert CheckpointPolicy(model, 1).requirements.to_dict()["motion_source"] == "blockmatch"
    supplier = HistorySupplier(req, num_envs=1)
    td = _obs(sliding_frames(0)[0], elapsed=0)
    supplier.update(td)
    assert supplier._sources["base"].name == "blockmatch"

    # Over the websocket: the served checkpoint's source reaches a remote client's history.
    from hifvla_ms.evaluation.server import PolicyServer
    from hifvla_ms.policies.client import RemotePolicy
    from hifvla_ms.policies.registry import policy_builder

    server = PolicyServer(policy_builder(str(ckpt)), port=0).start()
    try:
        remote = RemotePolicy(f"ws://127.0.0.1:{server.port}", 1)
        try:
            assert remote.requirements.motion_source == "blockmatch"
            assert remote.metadata["requirements"]["motion_source"] == "blockmatch"
        finally:
            remote.close()
    finally:
        server.stop()


def test_resuming_on_data_of_another_source_stops_unless_allowed(datasets, tmp_path, capsys):
    run = tmp_path / "run"
    train(run_config(run, datasets["mpeg4"]))
    argv = ["--data", str(datasets["blockmatch"]), "--out", str(run), "--resume", "--steps", "3"]
    argv += ["--history", "2", "--chunk", "2", "--batch-size", "2"]
    before = sorted(p.name for p in (run / "ckpt").iterdir())
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert "trained on mpeg4 motion" in err and "blockmatch" in err and "--allow-motion-mismatch" in err
    assert sorted(p.name for p in (run / "ckpt").iterdir()) == before  # no checkpoint written or lost
    ckpt = train(run_config(run, datasets["blockmatch"], steps=3, resume=True, allow_motion_mismatch=True))
    assert json.loads((ckpt / "training.json").read_text())["step"] == 3


def _obs(frame: np.ndarray, elapsed: int):
    from tensordict import TensorDict

    return TensorDict(
        {"rgb": {"base": torch.from_numpy(frame)[None]}, "info": {"elapsed_steps": torch.tensor([elapsed])}},
        batch_size=[1],
    )
