"""Policy networks (hif / markov / framestack), checkpoints, CheckpointPolicy and load_policy."""

from __future__ import annotations

import pytest
import torch
from tensordict import NonTensorStack, TensorDict

from hifvla_ms.policies import load_policy
from hifvla_ms.policies.checkpoint import CheckpointPolicy, load_checkpoint, save_checkpoint
from hifvla_ms.policies.history import HistorySupplier
from hifvla_ms.policies.models import HifPolicyModel
from hifvla_ms.training.data import OfflineBatches, compute_stats, model_config_for
from hifvla_ms.training.synthetic import TINY_MODEL, SyntheticWindows

torch.set_num_threads(1)
H, N_CHUNK, IMG, G = 4, 8, 64, 4
TINY = TINY_MODEL


@pytest.fixture(scope="module")
def data():
    return SyntheticWindows(num_windows=8, image_size=IMG, history=H, chunk=N_CHUNK)


def make_model(data, model="hif", seed=0, **kw):
    torch.manual_seed(seed)
    stats = compute_stats(data)
    cfg = model_config_for(data, stats, model=model, history=H, chunk=N_CHUNK, **TINY, **kw)
    return HifPolicyModel(cfg, stats)


def batch_for(data, model, n=4):
    return OfflineBatches(data, model.input_keys() + model.target_keys(), model.stats.vocab, 24).sample(n)


VARIANTS = [
    ("hif", {}),
    ("markov", {}),
    ("framestack", {}),
    ("hif", {"no_foresight": True}),
    ("hif", {"history_at_input": True}),
]


@pytest.mark.parametrize("kind,kw", VARIANTS, ids=[f"{k}{''.join(kw)}" for k, kw in VARIANTS])
def test_forward_shapes(data, kind, kw):
    model = make_model(data, kind, **kw)
    out = model(batch_for(data, model))
    assert out["actions"].shape == (4, N_CHUNK, 7)
    if kw.get("no_foresight"):
        assert "foresight" not in out
    else:
        assert out["foresight"].shape == (4, N_CHUNK, 1, 2, G, G)
    assert model.config.history_kind == {"hif": "motion", "markov": "none", "framestack": "frames"}[kind]


def test_adaln_conditions_on_hindsight(data):
    """Changing the motion history changes hif's actions and leaves markov's untouched."""
    for kind in ("hif", "markov"):
        model = make_model(data, kind).eval()
        batch = batch_for(data, make_model(data, "hif"))
        other = batch.clone()
        other.set(("hindsight", "base"), torch.randn_like(batch.get(("hindsight", "base"))) * 3)
        with torch.no_grad():
            diff = (model(batch)["actions"] - model(other)["actions"]).abs().max().item()
        if kind == "hif":
            assert diff > 1e-4
        else:
            assert diff == 0.0


def test_frames_change_framestack_only(data):
    model = make_model(data, "framestack").eval()
    batch = batch_for(data, model)
    other = batch.clone()
    other.set(("frames", "base"), 255 - batch.get(("frames", "base")))
    with torch.no_grad():
        assert (model(batch)["actions"] - model(other)["actions"]).abs().max() > 1e-4


def test_unknown_words_map_to_unk(data):
    from hifvla_ms.policies.models import tokenize

    vocab = compute_stats(data).vocab
    ids = tokenize(["press the purple button"], vocab, 6)[0]
    assert ids[2].item() == 1 and ids[4].item() == 0  # <unk>, then <pad>


def env_td(n, steps, seed=0):
    g = torch.Generator().manual_seed(seed)
    td = TensorDict(
        {
            "rgb": {"base": torch.randint(0, 256, (n, IMG, IMG, 3), generator=g, dtype=torch.uint8)},
            "agent": {"qpos": torch.randn(n, 9, generator=g), "qvel": torch.randn(n, 9, generator=g)},
            "extra": {"tcp_pose": torch.randn(n, 7, generator=g)},
            "info": {"elapsed_steps": torch.full((n,), steps, dtype=torch.int32)},
        },
        batch_size=[n],
    )
    td.set(
        "instruction",
        NonTensorStack(
            *["press the red button, then the green button, then the blue button"] * n, batch_size=[n]
        ),
    )
    return td


@pytest.mark.parametrize("kind", ["hif", "markov", "framestack"])
def test_save_load_identical_and_policy(data, kind, tmp_path):
    model = make_model(data, kind).eval()
    save_checkpoint(tmp_path / "ckpt", model)
    loaded = load_checkpoint(tmp_path / "ckpt")
    assert loaded.config == model.config and loaded.stats == model.stats
    batch = batch_for(data, model)
    with torch.no_grad():
        assert torch.equal(model(batch)["actions"], loaded(batch)["actions"])
    assert not any(p.suffix == ".pt" or p.suffix == ".pkl" for p in (tmp_path / "ckpt").iterdir())

    # As a BatchedPolicy for 3 envs, fed by the HistorySupplier the requirements ask for.
    policy = load_policy(str(tmp_path / "ckpt"), num_envs=3)
    assert isinstance(policy, CheckpointPolicy)
    req = policy.requirements
    assert (req.obs, req.cameras, req.image_size, req.chunk) == ("rgb", ("base",), IMG, N_CHUNK)
    assert req.history == model.config.history_kind
    assert req.history_length == (0 if kind == "markov" else H)
    supplier = HistorySupplier(req, num_envs=3)
    for t in range(3):
        td = supplier.update(env_td(3, t, seed=t))
        policy(td)
        assert td["action"].shape == (3, 7) and td["action"].abs().max() <= 1.0
    assert policy.last_foresight.shape == (3, N_CHUNK, 2, G, G)
    assert policy.last_foresight.abs().sum() > 0


def test_policy_needs_history_keys(data, tmp_path):
    policy = CheckpointPolicy(make_model(data, "hif"), num_envs=2)
    with pytest.raises(KeyError, match="HistorySupplier"):
        policy(env_td(2, 0))


def _closed_port() -> int:
    import socket

    with socket.socket() as sock:  # bound then closed: nothing listens there
        sock.bind(("127.0.0.1", 0))
        return sock.getsockname()[1]


def test_load_policy_specs(tmp_path):
    assert load_policy("random", num_envs=2).requirements.chunk == 1
    assert load_policy("expert", num_envs=2, task_id="PressButtonsInOrder-v1").requirements.privileged
    with pytest.raises(ValueError, match="task_id"):
        load_policy("expert", num_envs=2)
    with pytest.raises(ValueError, match="no policy handler for grpc://"):
        load_policy("grpc://localhost:8765", num_envs=2)
    from hifvla_ms.policies.protocol import RemotePolicyError

    with pytest.raises(RemotePolicyError, match="cannot reach the policy server"):
        load_policy(f"ws://127.0.0.1:{_closed_port()}", num_envs=2, timeout_s=5)
    with pytest.raises(ValueError, match="unknown policy"):
        load_policy(str(tmp_path / "nope"), num_envs=2)
