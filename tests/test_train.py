"""The trainer: loss goes down, runs are deterministic, --resume continues exactly, DAgger labels."""

from __future__ import annotations

import json

import pytest
import torch
from safetensors.torch import load_file

from hifvla_ms.policies.checkpoint import resolve_checkpoint_dir
from hifvla_ms.train import parse_args
from hifvla_ms.training.pipeline import TrainConfig, make_dagger, train
from hifvla_ms.training.synthetic import TINY_MODEL, SyntheticWindows

torch.set_num_threads(1)
TINY = TINY_MODEL


@pytest.fixture(scope="module")
def data():
    return SyntheticWindows(num_windows=8, image_size=64, history=4, chunk=8)


def config(tmp_path, name, **kw):
    base = dict(
        out=tmp_path / name,
        model="hif",
        history=4,
        chunk=8,
        steps=4,
        batch_size=4,
        log_every=1,
        ckpt_every=1000,
        model_overrides=dict(TINY),
        seed=3,
    )
    base.update(kw)
    return TrainConfig(**base)


def weights(run):
    return load_file(str(resolve_checkpoint_dir(run) / "model.safetensors"))


def test_loss_decreases(data, tmp_path):
    cfg = config(tmp_path, "fit", steps=60, batch_size=8, lr=2e-3, log_every=5)
    train(cfg, dataset=data)
    rows = [json.loads(x) for x in (cfg.out / "log.jsonl").read_text().splitlines()]
    first, last = rows[0]["action_l1"], min(r["action_l1"] for r in rows[-3:])
    assert last < 0.6 * first, (first, last)
    assert (cfg.out / "loss.png").stat().st_size > 0


def test_same_seed_same_weights_and_resume(data, tmp_path):
    a, b = config(tmp_path, "a"), config(tmp_path, "b")
    train(a, dataset=data)
    train(b, dataset=data)
    wa, wb = weights(a.out), weights(b.out)
    assert all(torch.equal(wa[k], wb[k]) for k in wa)

    half = config(tmp_path, "c", steps=2)
    train(half, dataset=data)
    with pytest.raises(FileExistsError):
        train(half, dataset=data)
    train(config(tmp_path, "c", steps=4, resume=True), dataset=data)
    wc = weights(half.out)
    assert all(torch.equal(wa[k], wc[k]) for k in wa), "resume must continue exactly"
    steps = [json.loads(x)["step"] for x in (half.out / "log.jsonl").read_text().splitlines()]
    assert steps == [1, 2, 3, 4]
    assert json.loads((half.out / "ckpt" / "last" / "training.json").read_text())["step"] == 4
    assert sorted(p.name for p in (half.out / "ckpt").iterdir()) == ["00000002", "00000004", "last"]


def test_cli_parses():
    cfg = parse_args(
        [
            "--data",
            "d",
            "--model",
            "framestack",
            "--history",
            "2",
            "--steps",
            "5",
            "--out",
            "r",
            "--no-foresight",
            "--dagger",
            "--task",
            "PressButtonsInOrder-v1",
            "--dim",
            "96",
        ]
    )
    assert (cfg.model, cfg.history, cfg.steps, cfg.no_foresight, cfg.dagger) == (
        "framestack",
        2,
        5,
        True,
        True,
    )
    assert cfg.dim == 96 and cfg.architecture() == {"dim": 96}


def test_optimiser_and_dagger_mixing_flags_reach_the_config_with_the_dataclass_defaults():
    base = ["--data", "d", "--out", "r"]
    default = parse_args(base)
    assert (default.weight_decay, default.grad_clip, default.dagger_fraction, default.dagger_buffer_size) == (
        TrainConfig.weight_decay,
        TrainConfig.grad_clip,
        TrainConfig.dagger_fraction,
        TrainConfig.dagger_buffer_size,
    )
    flags = [
        "--weight-decay",
        "0",
        "--grad-clip",
        "0.5",
        "--dagger-fraction",
        "0.25",
        "--dagger-buffer-size",
        "64",
    ]
    cfg = parse_args(base + flags)
    assert (cfg.weight_decay, cfg.grad_clip, cfg.dagger_fraction, cfg.dagger_buffer_size) == (
        0.0,
        0.5,
        0.25,
        64,
    )


def test_dagger_round_adds_expert_labels_from_policy_states(data, tmp_path):
    from hifvla_ms.training.data import OfflineBatches
    from hifvla_ms.training.pipeline import build_model, train_step

    cfg = config(tmp_path, "dagger", dagger=True, task="PressButtonsInOrder-v1", num_envs=2)
    model = build_model(cfg, data)
    dagger, buffer = make_dagger(cfg, model)
    try:
        samples = dagger.collect(frames=2 * 16)  # one batch: 16 steps per env -> 16 - 8 + 1 = 9 chunks each
    finally:
        dagger.shutdown()
    assert samples is not None and len(samples) == 18
    buffer.extend(samples)
    assert len(buffer) == 18
    # Inputs are the policy's own observations, with the history the HistorySupplier fed it.
    assert samples.get(("rgb", "base")).shape == (18, 64, 64, 3)
    assert samples.get(("hindsight", "base")).shape == (18, 4, 2, 4, 4)
    assert samples["state"].shape == (18, 25)
    # Labels: the expert's actions at the visited steps t..t+7, not the executed policy actions.
    assert samples["actions"].shape == (18, 8, 7)
    assert torch.equal(samples["actions"][:, 0], samples["expert_action"])
    assert not torch.allclose(samples["actions"][:, 0], samples["policy_action"], atol=1e-3)
    assert samples["actions"].abs().max() <= 1.0
    assert (samples["motion_mask"] == 0).all()
    for env in range(2):  # consecutive chunk starts per env: steps 0..8 of its first episode
        rows = samples["episode_seed"] == samples["episode_seed"][env * 9]
        assert sorted(samples["elapsed_steps"][rows].tolist()) == list(range(9))
    # A mixed offline + replay batch trains.
    offline = OfflineBatches(data, model.input_keys() + model.target_keys(), model.stats.vocab, 24)
    batch = offline.sample(2)
    batch = torch.cat([batch, buffer.sample(2).select(*batch.keys(True, True))])
    metrics = train_step(model, torch.optim.AdamW(model.parameters()), batch, 1.0)
    assert torch.isfinite(torch.tensor(metrics["loss"]))


def test_dagger_resume_keeps_the_replay_buffer(data, tmp_path):
    # Round 1 fills the buffer and the checkpoint saves it; the resumed run's round 2 adds to it.
    # The task is a suite variant key, as collect and eval take it.
    kw = dict(dagger=True, task="PressButtonsInOrder-v1:no_cue", num_envs=2, steps=2, dagger_steps=2)
    kw.update(dagger_frames=2 * 16, log_every=1)
    train(config(tmp_path, "dag", dagger_rounds=1, **kw), dataset=data)
    run = tmp_path / "dag"
    saved = load_file(str(run / "ckpt" / "last" / "replay.safetensors"))
    assert saved["actions"].shape == (18, 8, 7) and saved["hindsight.base"].shape == (18, 4, 2, 4, 4)
    train(config(tmp_path, "dag", dagger_rounds=2, resume=True, **kw), dataset=data)
    rounds = [json.loads(x) for x in (run / "log.jsonl").read_text().splitlines() if "dagger_round" in x]
    assert [(r["step"], r["added"], r["buffer"]) for r in rounds] == [(2, 18, 18), (4, 18, 36)]
    resaved = load_file(str(run / "ckpt" / "last" / "replay.safetensors"))
    assert resaved["actions"].shape[0] == 36
    assert torch.equal(resaved["actions"][:18], saved["actions"])
