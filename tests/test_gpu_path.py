"""The GPU backend's code path (one env with N sub-envs, tensors on the device), run on the CPU
through the batched stand-in in `gpu_standin.py`.

`device="cpu"` reproduces the renderer's in-place picture buffer (the aliasing defect);
`second_device()` (TorchScript `lazy` tensors without CUDA) reproduces device mixing: like CUDA,
it refuses `.numpy()` and ops that mix it with CPU tensors.
"""

from __future__ import annotations

import h5py
import numpy as np
import pytest
import torch
from gpu_standin import TASK_ID, TargetPolicy, make_standin_env, render, second_device
from tensordict import TensorDict
from torch.overrides import TorchFunctionMode
from torchrl.envs.utils import step_mdp

import hifvla_ms.collection.pipeline as collect_mod
import hifvla_ms.envs as envs_mod
from hifvla_ms.evaluation.runner import run_task

SECOND = second_device()


def _use_standin(monkeypatch, device, built: list | None = None):
    """Make `hifvla_ms.envs.make_env` (as the runner and the collector call it) build the stand-in."""

    def fake_make_env(task_id, num_envs=1, obs="rgb", cameras=("base",), **kwargs):
        env = make_standin_env(
            num_envs, device=device, obs=obs, cameras=tuple(cameras), seed=kwargs.get("seed")
        )
        if built is not None:
            built.append(env)
        return env

    monkeypatch.setattr(envs_mod, "make_env", fake_make_env)


def _step_towards_target(env, td):
    return env.step(TargetPolicy(env.num_envs)(td))


def test_frames_are_copies_not_views_of_the_render_buffer():
    env = make_standin_env(3, device="cpu")
    td = env.reset()
    first = td["rgb", "base"]
    first_copy = first.clone()
    out = _step_towards_target(env, td)
    second = out["next", "rgb", "base"]
    second_copy = second.clone()
    _step_towards_target(env, step_mdp(out))
    # step t's frame is unchanged after step t+1, and differs from t+1 while the point moves
    assert torch.equal(first, first_copy)
    assert torch.equal(second, second_copy)
    assert not torch.equal(first, second)


def test_partial_reset_keeps_other_envs_and_gives_the_seed_its_state():
    env = make_standin_env(3, device=SECOND, obs="state")
    fresh = make_standin_env(3, device=SECOND, obs="state", seed=555)
    td = _step_towards_target(env, env.reset())["next"]
    before = td["privileged", "pos"].cpu().clone()
    targets = td["privileged", "target"].cpu().clone()
    mask = torch.tensor([[False], [True], [False]])
    td = env.reset(td.set("_reset", mask).set("reset_seed", torch.tensor([0, 555, 0])))
    assert td["info", "elapsed_steps"].cpu().tolist() == [1, 0, 1]
    assert td["episode_seed"].cpu().tolist() == [0, 555, 2]
    pos, tgt = td["privileged", "pos"].cpu(), td["privileged", "target"].cpu()
    assert torch.equal(pos[[0, 2]], before[[0, 2]]) and torch.equal(tgt[[0, 2]], targets[[0, 2]])
    seeded = fresh.reset()  # env 0 of `fresh` got seed 555 as its first episode
    assert torch.equal(pos[1], seeded["privileged", "pos"].cpu()[0])


def test_all_false_reset_mask_is_a_no_op():
    env = make_standin_env(2, device=SECOND, obs="rgb")
    td = _step_towards_target(env, env.reset())["next"]
    calls = len(env.sim.env.reset_calls)
    out = env.reset(td.clone().set("_reset", torch.zeros(2, 1, dtype=torch.bool)))
    assert len(env.sim.env.reset_calls) == calls  # ManiSkill never saw an empty env_idx
    assert torch.equal(out["observation"].cpu(), td["observation"].cpu())
    assert torch.equal(out["rgb", "base"].cpu(), td["rgb", "base"].cpu())
    assert out["info", "elapsed_steps"].cpu().tolist() == [1, 1]


@pytest.mark.parametrize("device", ["cpu", SECOND], ids=["cpu-buffer", "second-device"])
def test_runner_refills_records_and_films_on_the_gpu_path(monkeypatch, device):
    _use_standin(monkeypatch, device)
    units = [(i, 100 + i) for i in range(7)]  # 7 episodes on 3 envs: refills and a partial last round
    run = run_task(TASK_ID, units, TargetPolicy, num_envs=3, video_indices={0, 5}, record=True)
    assert [r.seed for r in run.results] == [100 + i for i in range(7)]
    assert all(r.success_once and r.reason == "success" for r in run.results), run.results
    assert {k: len(v) for k, v in run.video_frames.items()} == {0: 13, 5: 13}  # reset frame + 12 steps
    assert not np.array_equal(run.video_frames[0][0], run.video_frames[0][1])
    assert len(run.records) == 7
    for rec in run.records:  # every recorded frame is the picture of the state recorded with it
        qpos = torch.from_numpy(rec.obs["agent/qpos"])
        assert np.array_equal(rec.rgb("base"), render(qpos, 0, 8).numpy())


def test_bad_actions_from_a_device_policy_end_only_that_episode(monkeypatch):
    _use_standin(monkeypatch, SECOND)

    class NanForSeed101(TargetPolicy):
        def predict_chunk(self, td, env_idx):
            out = super().predict_chunk(td, env_idx)
            bad = (td["episode_seed"][env_idx.to(out.device)] == 101).to(out.device)
            return torch.where(bad[:, None, None], torch.full_like(out, float("nan")), out)

    run = run_task(TASK_ID, [(i, 100 + i) for i in range(4)], NanForSeed101, num_envs=2)
    reasons = {r.seed: r.reason for r in run.results}
    assert reasons == {100: "success", 101: "policy_error", 102: "success", 103: "success"}
    assert "non-finite action" in run.results[1].detail


def test_policy_exception_ends_running_episodes_and_the_rest_still_run(monkeypatch):
    _use_standin(monkeypatch, SECOND)

    class FailsOnce(TargetPolicy):
        calls = 0

        def predict_chunk(self, td, env_idx):
            FailsOnce.calls += 1
            if FailsOnce.calls == 1:
                raise ConnectionError("server went away")
            return super().predict_chunk(td, env_idx)

    run = run_task(TASK_ID, [(i, 100 + i) for i in range(5)], FailsOnce, num_envs=2)
    assert [r.reason for r in run.results] == ["policy_error"] * 2 + ["success"] * 3


@pytest.mark.parametrize("device", ["cpu", SECOND], ids=["cpu-buffer", "second-device"])
def test_collector_dataset_holds_each_steps_own_frame(monkeypatch, tmp_path, device):
    _use_standin(monkeypatch, device)
    monkeypatch.setattr(collect_mod, "resolve_task_key", lambda key: (TASK_ID, {}))
    monkeypatch.setattr(collect_mod, "_make_policy", lambda cfg, task_id, n, dev: TargetPolicy(n))
    cfg = collect_mod.CollectConfig(
        tasks=[TASK_ID],
        episodes_per_task=3,
        num_envs=2,
        backend="gpu",
        cameras=["base"],
        motion="none",
        out=tmp_path,
        frames_per_env_per_batch=5,
    )
    summary = collect_mod.collect_task(cfg, TASK_ID)
    assert summary["episodes"] == 3
    with h5py.File(summary["path"]) as f:
        for name in f:
            qpos = torch.from_numpy(f[name]["obs/agent/qpos"][()])
            rgb = f[name]["obs/sensor_data/base/rgb"][()]
            assert rgb.shape[0] == qpos.shape[0] > 2
            assert np.array_equal(rgb, render(qpos, 0, 8).numpy())  # frame t shows state t
            assert not np.array_equal(rgb[0], rgb[1])


def test_reset_seed_and_mask_may_live_on_the_cpu():
    env = make_standin_env(2, device=SECOND, obs="state")
    td = TensorDict(
        {"_reset": torch.tensor([[True], [True]]), "reset_seed": torch.tensor([4, 9])}, batch_size=[2]
    )
    out = env.reset(td)
    assert out["episode_seed"].cpu().tolist() == [4, 9]


class CountDeviceReads(TorchFunctionMode):
    """Counts reads of second-device tensors by the host (each one a sync + copy on CUDA)."""

    READS = (
        torch.Tensor.cpu,
        torch.Tensor.numpy,
        torch.Tensor.item,
        torch.Tensor.tolist,
        torch.Tensor.__bool__,
    )
    READS += (torch.Tensor.__int__, torch.Tensor.__float__, torch.Tensor.__index__)

    def __init__(self):
        super().__init__()
        self.count = 0

    def __torch_function__(self, func, types, args=(), kwargs=None):
        kwargs = kwargs or {}
        if args and isinstance(args[0], torch.Tensor) and args[0].device.type == SECOND.type:
            to_cpu = func is torch.Tensor.to and any(
                str(a).startswith("cpu") for a in (*args[1:], *kwargs.values())
            )
            self.count += func in self.READS or to_cpu
        return func(*args, **kwargs)


def test_runner_reads_the_device_a_fixed_number_of_times_per_step(monkeypatch):
    _use_standin(monkeypatch, SECOND)
    reads = {}
    for n in (2, 6):  # n episodes on n envs: one round of 12 steps each
        with CountDeviceReads() as counter:
            run = run_task(TASK_ID, [(i, 100 + i) for i in range(n)], TargetPolicy, num_envs=n)
        assert sum(r.length for r in run.results) == 12 * n
        reads[n] = counter.count
    assert reads[6] == reads[2], reads  # a per-env loop over device tensors would triple it


def test_collector_reads_the_device_once_per_step_not_per_env(monkeypatch, tmp_path):
    _use_standin(monkeypatch, SECOND)
    monkeypatch.setattr(collect_mod, "resolve_task_key", lambda key: (TASK_ID, {}))
    monkeypatch.setattr(collect_mod, "_make_policy", lambda cfg, task_id, n, dev: TargetPolicy(n))
    reads = {}
    for n in (2, 6):
        cfg = collect_mod.CollectConfig(
            tasks=[TASK_ID],
            episodes_per_task=n,
            num_envs=n,
            cameras=["base"],
            motion="none",
            out=tmp_path / str(n),
            frames_per_env_per_batch=12,
        )
        with CountDeviceReads() as counter:
            assert collect_mod.collect_task(cfg, TASK_ID)["env_steps"] == 12 * n
        reads[n] = counter.count
    # The same 12 steps; the N=6 run resets more often (more episodes end), each reset is a few reads.
    assert reads[6] < 1.4 * reads[2], reads  # per-env reads of the batch made it 2.6x


@pytest.mark.skipif(torch.cuda.is_available(), reason="this machine has CUDA")
def test_device_flag_auto_is_the_cpu_here_and_cuda_is_a_clear_error(tmp_path, capsys):
    from hifvla_ms import eval as eval_cli
    from hifvla_ms import serve, train
    from hifvla_ms.policies.checkpoint import resolve_device

    assert resolve_device("auto") == torch.device("cpu")
    with pytest.raises(ValueError, match="--device cpu or auto"):
        resolve_device("cuda")
    ckpt = tmp_path / "ckpt"
    ckpt.mkdir()
    for run in (
        lambda: eval_cli.main(["--policy", str(ckpt), "--task", "PushCube-v1", "--device", "cuda"]),
        lambda: serve.main(["--policy", str(ckpt), "--device", "cuda", "--port", "0"]),
        lambda: train.main(["--data", str(tmp_path), "--out", str(tmp_path / "run"), "--device", "cuda"]),
    ):
        try:
            code = run()
        except SystemExit as exc:  # argparse's parser.error
            code = exc.code
        assert code == 2
        assert "sees no CUDA device" in capsys.readouterr().err


def test_history_sweep_builds_its_variants_where_device_says(tmp_path):
    """`eval --history-sweep` times the checkpoint where `--device` puts it (it used to load on the CPU)."""
    from hifvla_ms.evaluation.sweep import history_variants
    from hifvla_ms.policies.checkpoint import save_checkpoint
    from hifvla_ms.policies.models import HifConfig, HifPolicyModel, NormStats
    from hifvla_ms.policies.models.vocab import build_vocab

    vocab = build_vocab(["press the red button"])
    cfg = HifConfig(image_size=64, motion_grid=4, history=2, chunk=4, vocab_size=len(vocab))
    torch.manual_seed(0)
    path = save_checkpoint(tmp_path / "ckpt", HifPolicyModel(cfg, NormStats(vocab=vocab)))
    rows = history_variants(str(path), ["motion", "frames"], [0, 2], device="cpu")
    assert [(k, h, trained) for k, h, _, trained in rows] == [
        ("motion", 0, False),
        ("motion", 2, True),
        ("frames", 0, False),
        ("frames", 2, False),
    ]
    assert {p.device.type for _, _, m, _ in rows for p in m.parameters()} == {"cpu"}
    if not torch.cuda.is_available():
        with pytest.raises(ValueError, match="--device cuda"):
            history_variants(str(path), ["motion"], [0], device="cuda")
