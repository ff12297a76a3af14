"""A policy type is one registered config class: `type` in config.json, old checkpoints, the contract."""

from __future__ import annotations

import json
from dataclasses import dataclass

import pytest
import torch

from hifvla_ms.data.loader import STATE_KEYS as DATASET_STATE_KEYS
from hifvla_ms.data.state import STATE_DIM, STATE_KEYS, STATE_WIDTHS, dataset_path
from hifvla_ms.policies.checkpoint import ENV_STATE_KEYS, CheckpointError, load_checkpoint, save_checkpoint
from hifvla_ms.policies.models import FramestackConfig, HifConfig, MarkovConfig, PolicyConfig
from hifvla_ms.training.data import compute_stats, model_config_for
from hifvla_ms.training.synthetic import TINY_MODEL, SyntheticWindows

torch.set_num_threads(1)


@pytest.fixture(scope="module")
def data():
    return SyntheticWindows(num_windows=4, image_size=64, history=2, chunk=4)


def test_registry_holds_the_three_types_and_names_them_on_a_typo():
    assert PolicyConfig.choices()[:3] == ["hif", "markov", "framestack"]
    assert PolicyConfig.get_choice_class("markov") is MarkovConfig
    assert {c.HISTORY_KIND for c in (HifConfig, MarkovConfig, FramestackConfig)} == {
        "motion",
        "none",
        "frames",
    }
    with pytest.raises(ValueError, match="unknown policy type 'hiff'.*framestack"):
        PolicyConfig.get_choice_class("hiff")


@pytest.mark.parametrize("kind", ["hif", "markov", "framestack"])
def test_type_is_saved_and_old_checkpoints_without_it_load_the_same(data, kind, tmp_path):
    torch.manual_seed(0)
    stats = compute_stats(data)
    cfg = model_config_for(data, stats, model=kind, history=2, chunk=4, **TINY_MODEL)
    assert type(cfg) is PolicyConfig.get_choice_class(kind) and cfg.model == kind
    model = cfg.model_class()(cfg, stats).eval()
    save_checkpoint(tmp_path / "new", model)
    doc = json.loads((tmp_path / "new" / "config.json").read_text())
    assert doc["config"]["type"] == kind and "model" not in doc["config"]
    # A checkpoint written before `type` existed: the kind sits in `model`.
    save_checkpoint(tmp_path / "old", model)
    old = json.loads((tmp_path / "old" / "config.json").read_text())
    old["config"]["model"] = old["config"].pop("type")
    (tmp_path / "old" / "config.json").write_text(json.dumps(old))
    a, b = load_checkpoint(tmp_path / "new"), load_checkpoint(tmp_path / "old")
    assert a.config == b.config == cfg
    assert all(
        torch.equal(x, y) for x, y in zip(a.state_dict().values(), b.state_dict().values(), strict=True)
    )
    assert a.input_keys() == cfg.input_keys()
    assert (("hindsight", "base") in cfg.input_keys()) == (kind == "hif")
    assert (("frames", "base") in cfg.input_keys()) == (kind == "framestack")


def test_bad_type_in_a_checkpoint_is_a_checkpoint_error(data, tmp_path):
    stats = compute_stats(data)
    cfg = model_config_for(data, stats, model="hif", history=2, chunk=4, **TINY_MODEL)
    save_checkpoint(tmp_path / "c", cfg.model_class()(cfg, stats))
    doc = json.loads((tmp_path / "c" / "config.json").read_text())
    doc["config"]["type"] = "transformer9000"
    (tmp_path / "c" / "config.json").write_text(json.dumps(doc))
    with pytest.raises(CheckpointError, match="unknown policy type 'transformer9000'.*registered"):
        load_checkpoint(tmp_path / "c")


def test_a_new_policy_type_is_one_registered_class(data, tmp_path):
    @PolicyConfig.register_subclass("test-hif-wide")
    @dataclass
    class WideConfig(HifConfig):
        """hif with a wider default token width."""

        dim: int = 48

    try:
        stats = compute_stats(data)
        cfg = model_config_for(data, stats, model="test-hif-wide", history=2, chunk=4)
        assert cfg.dim == 48 and cfg.history_kind == "motion"
        save_checkpoint(tmp_path / "w", cfg.model_class()(cfg, stats))
        assert type(load_checkpoint(tmp_path / "w").config) is WideConfig
        assert "test-hif-wide" in PolicyConfig.choices()
    finally:
        del PolicyConfig._registry["test-hif-wide"]


def test_state_contract_has_one_spelling():
    assert ENV_STATE_KEYS == STATE_KEYS and PolicyConfig.STATE_KEYS == STATE_KEYS
    assert (
        DATASET_STATE_KEYS
        == tuple(dataset_path(k) for k in STATE_KEYS)
        == (
            "obs/agent/qpos",
            "obs/agent/qvel",
            "obs/extra/tcp_pose",
        )
    )
    assert HifConfig().state_dim == STATE_DIM == sum(STATE_WIDTHS) == 25
