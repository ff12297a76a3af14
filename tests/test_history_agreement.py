"""Training and inference see the same history: `WindowDataset` (the loader) and `HistorySupplier`
(evaluation, DAgger) give identical hindsight and frame windows at every step of a real episode."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from tensordict import TensorDict

from hifvla_ms.collection import CollectConfig, collect
from hifvla_ms.data.loader import WindowDataset
from hifvla_ms.policies.base import PolicyRequirements
from hifvla_ms.policies.history import HistorySupplier

H, CHUNK, SIZE = 3, 2, 64


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    out = tmp_path_factory.mktemp("agree")
    cfg = CollectConfig(
        tasks=["PressButtonsInOrder-v1"],
        episodes_per_task=1,
        num_envs=1,
        backend="cpu",
        image_size=SIZE,
        cameras=["base"],
        motion="mpeg4",
        seed=3,
        out=out,
    )
    collect(cfg)
    return WindowDataset(out, history=H, chunk=CHUNK, cameras=("base",), with_frames=True)


@pytest.mark.parametrize("kind", ["motion", "frames"])
def test_loader_and_supplier_windows_agree_on_a_collected_episode(dataset, kind):
    ep = dataset.episodes[0]
    frames = ep["rgb"]["base"]  # [T+1, H, W, 3]: what the env showed, step by step
    req = PolicyRequirements(obs="rgb", cameras=("base",), image_size=SIZE, history=kind, history_length=H)
    supplier = HistorySupplier(req, num_envs=1, motion="mpeg4")
    key = ("hindsight", "base") if kind == "motion" else ("frames", "base")
    checked = 0
    for t in range(ep["steps"]):  # the steps the loader trains on
        td = TensorDict(
            {
                "rgb": {"base": torch.from_numpy(frames[t][None])},
                "info": {"elapsed_steps": torch.tensor([t])},
            },
            batch_size=[1],
        )
        online = supplier.update(td).get(key)[0]
        offline = dataset[t].get(key)  # episode 0 comes first: window index t is step t
        np.testing.assert_array_equal(online.numpy(), offline.numpy(), err_msg=f"{kind} window at step {t}")
        checked += 1
    assert checked > 20 and (kind == "frames" or np.abs(ep["motion"]["base"]).sum() > 0)
