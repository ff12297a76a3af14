"""The batched-env layer on the CPU backend with N=2 worker processes."""

from __future__ import annotations

import time

import numpy as np
import pytest
import torch
from tensordict import TensorDict
from torchrl.envs.utils import check_env_specs

from hifvla_ms.envs import BackendUnavailableError, NonFiniteActionError, UnknownTaskError, make_env

TASK = "PushCube-v1"


@pytest.fixture(scope="module")
def rgb_env():
    env = make_env(TASK, num_envs=2, backend="cpu", obs="rgb", image_size=64, seed=11)
    yield env
    env.close()


def test_check_env_specs_and_keys(rgb_env):
    check_env_specs(rgb_env)
    td = rgb_env.reset()
    assert td.batch_size == torch.Size([2])
    assert td["rgb", "base"].shape == (2, 64, 64, 3) and td["rgb", "base"].dtype == torch.uint8
    assert td["observation"].dtype == torch.float32 and td["observation"].shape[0] == 2
    assert td["info", "success"].shape == (2,)
    assert len(td["instruction"]) == 2 and isinstance(td["instruction"][0], str)
    assert rgb_env.backend == "cpu"


def test_partial_reset_leaves_other_env_untouched():
    # Two identical pairs driven by the same actions; only pair `a` resets env 1 mid-episode.
    a, b = (make_env(TASK, num_envs=2, backend="cpu", obs="state", seed=100) for _ in range(2))
    try:
        gen = torch.Generator().manual_seed(0)
        actions = [torch.rand(2, a.action_spec.shape[-1], generator=gen) * 2 - 1 for _ in range(4)]
        ta, tb = a.reset(), b.reset()
        for act in actions[:3]:
            ta = a.step(ta.set("action", act))["next"]
            tb = b.step(tb.set("action", act))["next"]
        ta = ta.set("_reset", torch.tensor([[False], [True]])).set("reset_seed", torch.tensor([0, 555]))
        ta = a.reset(ta)
        assert ta["info", "elapsed_steps"].tolist() == [3, 0]
        assert ta["episode_seed"].tolist() == [100, 555]
        ta = a.step(ta.set("action", actions[3]))["next"]
        tb = b.step(tb.set("action", actions[3]))["next"]
        # env 0 of `a` went on exactly like env 0 of `b`; env 1 restarted
        assert torch.equal(ta["observation"][0], tb["observation"][0])
        assert not torch.equal(ta["observation"][1], tb["observation"][1])
        assert ta["info", "elapsed_steps"].tolist() == [4, 1]
        assert tb["info", "elapsed_steps"].tolist() == [4, 4]
    finally:
        a.close()
        b.close()


def test_env_in_the_driver_and_env_in_a_worker_run_the_same_episode():
    # Env 0 steps in this process, env 1 in a worker process: the same seed and actions must give
    # the same episode wherever an env runs.
    env = make_env(TASK, num_envs=2, backend="cpu", obs="state", seed=0)
    try:
        td = env.reset(TensorDict({"reset_seed": torch.tensor([42, 42])}, batch_size=[2]))
        assert torch.equal(td["observation"][0], td["observation"][1])
        gen = torch.Generator().manual_seed(1)
        for _ in range(5):
            act = (torch.rand(1, env.action_spec.shape[-1], generator=gen) * 2 - 1).expand(2, -1)
            td = env.step(td.set("action", act.clone()))["next"]
        assert torch.equal(td["observation"][0], td["observation"][1])
        assert torch.equal(td["reward"][0], td["reward"][1])
        assert td["episode_seed"].tolist() == [42, 42]
    finally:
        env.close()


def test_same_seed_gives_identical_first_observations(rgb_env):
    first = rgb_env.reset(TensorDict({"reset_seed": torch.tensor([7, 8])}, batch_size=[2]))
    other = make_env(TASK, num_envs=1, backend="cpu", obs="rgb", image_size=64, seed=7)
    try:
        solo = other.reset()
        assert solo["episode_seed"].tolist() == [7]
        # env 0 of the pair and the solo env got seed 7: same initial state, same pixels
        assert torch.equal(solo["observation"][0], first["observation"][0])
        assert torch.equal(solo["rgb", "base"][0], first["rgb", "base"][0])
        assert not torch.equal(first["observation"][0], first["observation"][1])
    finally:
        other.close()


def test_seeded_env_reproduces_its_seed_stream():
    envs = [make_env(TASK, num_envs=2, backend="cpu", obs="state", seed=3) for _ in range(2)]
    try:
        a, b = (e.reset() for e in envs)
        assert a["episode_seed"].tolist() == [3, 4]
        assert torch.equal(a["observation"], b["observation"])
        a2, b2 = (e.reset() for e in envs)  # later seeds come from the seeded generator
        assert torch.equal(a2["episode_seed"], b2["episode_seed"])
        assert torch.equal(a2["observation"], b2["observation"])
    finally:
        for e in envs:
            e.close()


def test_rendered_frame_is_not_blank(rgb_env):
    frame = rgb_env.reset()["rgb", "base"][0].numpy().astype(np.float32)
    assert frame.std() > 20.0, "frame looks blank"
    # ManiSkill's table scene has a light wooden table top: warm pixels with red > blue
    warm = (frame[..., 0] > 120) & (frame[..., 0] > frame[..., 2] + 15)
    assert warm.mean() > 0.05, f"table colour missing (warm share {warm.mean():.3f})"


def test_nan_action_never_reaches_the_simulator(rgb_env):
    td = rgb_env.reset()
    steps_before = td["info", "elapsed_steps"].clone()
    action = torch.zeros(2, rgb_env.action_spec.shape[-1])
    action[1, 0] = float("nan")
    with pytest.raises(NonFiniteActionError, match=r"env\(s\) \[1\]"):
        rgb_env.step(td.set("action", action))
    nxt = rgb_env.rand_step(td)["next"]
    assert (nxt["info", "elapsed_steps"] == steps_before + 1).all()


def test_unknown_task_lists_known_ones():
    with pytest.raises(UnknownTaskError) as err:
        make_env("PushCub-v1", num_envs=1, backend="cpu")
    msg = str(err.value)
    assert "PushCub-v1" in msg and "Did you mean 'PushCube-v1'" in msg and "PickCube-v1" in msg


@pytest.mark.skipif(torch.cuda.is_available(), reason="this machine has CUDA")
def test_gpu_backend_without_cuda_is_a_clear_error():
    with pytest.raises(BackendUnavailableError, match="backend='cpu'"):
        make_env(TASK, num_envs=4, backend="gpu")


def test_bad_arguments():
    with pytest.raises(ValueError, match="backend must be one of"):
        make_env(TASK, backend="tpu")
    with pytest.raises(ValueError, match="num_envs must be >= 1"):
        make_env(TASK, num_envs=0, backend="cpu")


def test_only_the_requested_cameras_are_built_and_rendered():
    from hifvla_ms.envs.sim import ManiSkillSim, SimConfig

    sim = ManiSkillSim(SimConfig("PressButtonsInOrder-v1", obs="rgb", cameras=("hand",), image_size=32))
    try:
        assert list(sim.base._sensors) == ["hand"]  # the base camera was never built
        out = sim.reset(np.array([0]))
        assert [k for k in out if k[0] == "rgb"] == [("rgb", "hand")]
        assert out["rgb", "hand"].shape == (1, 32, 32, 3)
    finally:
        sim.close()
    with pytest.raises(ValueError, match=r"its cameras are \['base', 'hand'\]"):
        ManiSkillSim(SimConfig("PressButtonsInOrder-v1", obs="rgb", cameras=("wrist",), image_size=32))


def test_a_steps_tensors_do_not_change_when_the_next_step_runs(rgb_env):
    # The CPU workers write into shared memory; every returned step must be its own copy.
    td = rgb_env.reset()
    first = rgb_env.rand_step(td)["next"]
    kept = first.exclude("instruction").clone()
    second = rgb_env.rand_step(first.clone())["next"]
    assert (first.exclude("instruction") == kept).all()
    assert not torch.equal(first["rgb", "base"], second["rgb", "base"]), "the robot moved: frames must differ"
    assert (second["info", "elapsed_steps"] == first["info", "elapsed_steps"] + 1).all()


def test_a_steps_leaves_are_independent_copies(rgb_env):
    # A step's leaves share one fresh buffer (workers._Snapshot): writing into one leaf must change
    # neither its neighbours, nor the shared rows the next step is copied from.
    td = rgb_env.reset()
    first = rgb_env.rand_step(td)["next"]
    kept = first.exclude("instruction").clone()
    first["observation"].fill_(float("nan"))
    first["rgb", "base"].zero_()
    first["reward"].fill_(-1e9)
    assert (
        first.exclude("instruction", "observation", "reward", ("rgb", "base"))
        == kept.exclude("observation", "reward", ("rgb", "base"))
    ).all()
    none = np.zeros(0, dtype=np.int64)
    again = rgb_env.sim.reset(none, none)  # nothing reset: every env reports its last read-out again
    assert torch.equal(again["observation"], kept["observation"])
    assert torch.equal(again["rgb", "base"], kept["rgb", "base"])
    assert (
        again["observation"].untyped_storage().data_ptr() != first["observation"].untyped_storage().data_ptr()
    )
    second = rgb_env.rand_step(first.clone())["next"]
    assert torch.isfinite(second["observation"]).all() and (second["reward"] > -1e8).all()


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64, torch.bfloat16, torch.float16])
def test_the_finite_check_sees_nan_and_inf_in_every_float_dtype(dtype):
    from hifvla_ms.envs.batched import _all_finite

    good = torch.linspace(-1, 1, 16, dtype=dtype).reshape(2, 8)
    assert _all_finite(good) and _all_finite(good.t()) and _all_finite(good.requires_grad_())
    huge = torch.full((2, 8), torch.finfo(dtype).max, dtype=dtype)
    assert _all_finite(huge)  # its sum overflows, yet every element is finite
    for bad in (float("nan"), float("inf"), -float("inf")):
        x = good.detach().clone()
        x[1, 3] = bad
        assert not _all_finite(x) and not _all_finite(x[:, 2:].t())


def test_instruction_stacks_are_what_the_public_constructor_builds(monkeypatch):
    import sys

    from tensordict import NonTensorData

    from hifvla_ms.envs import batched

    dev = torch.device("cpu")
    ours = batched._instruction_stack(["press red", "press blue"], dev)
    public = [NonTensorData(data=s, batch_size=[], device=dev) for s in ["press red", "press blue"]]
    assert ours.tolist() == ["press red", "press blue"] and ours.device == dev and ours.batch_size == (2,)
    for member, want in zip(ours.tensordicts, public, strict=True):
        assert type(member) is type(want) and member.device == dev and member.batch_size == want.batch_size
    # A tensordict whose private builder is gone, or builds something else, gets the public constructor.
    tc = sys.modules["tensordict.tensorclass"]  # the module (`tensordict.tensorclass` is also the decorator)
    if hasattr(tc, "_flat_ntd"):  # this tensordict has the builder: it must pass the probe
        assert batched._pick_member_builder() is tc._flat_ntd
    monkeypatch.delattr(tc, "_flat_ntd", raising=False)
    assert batched._pick_member_builder() is batched._public_member
    monkeypatch.setattr(
        tc, "_flat_ntd", lambda value, device: NonTensorData(data=value.upper(), device=device), raising=False
    )
    assert batched._pick_member_builder() is batched._public_member


def test_read_out_follows_what_the_policy_needs():
    task = "PressButtonsInOrder-v1"  # one of ours: it has privileged state
    lean = make_env(task, num_envs=2, backend="cpu", obs="state", privileged=False, info_keys=["success"])
    try:
        td = lean.rand_step(lean.reset())["next"]
        roots = set(td.keys())
        assert "privileged" not in roots and set(td["info"].keys()) == {"success"}
        assert "privileged" not in lean.observation_spec
        assert td["observation"].dtype == torch.float32 and td["episode_seed"].tolist() == [0, 1]
    finally:
        lean.close()
    # Optional keys are kept where the task reports them: PushCube-v1 has no subgoals.
    for name, expected in (
        ("PushCube-v1", {"elapsed_steps", "success"}),
        ("PressButtonsInOrder-v1", {"elapsed_steps", "success", "subgoals"}),
    ):
        env = make_env(
            name,
            num_envs=1,
            backend="cpu",
            obs="state",
            info_keys=["elapsed_steps"],
            optional_info_keys=["success", "subgoals"],
        )
        try:
            assert set(env.rand_step(env.reset())["next", "info"].keys()) == expected
            assert set(env.observation_spec["info"].keys()) == expected
        finally:
            env.close()
    with pytest.raises(RuntimeError, match=r"info_keys \['sucess'\] are not in"):
        make_env(task, num_envs=1, backend="cpu", obs="state", info_keys=["sucess"])


def test_step_and_maybe_reset_moves_next_to_the_root_as_torchrl_does():
    # Our specialised step_mdp must give what TorchRL's generic one gives, through partial resets
    # (max_episode_steps=3, envs one step apart), and a reset must never write into the step it
    # follows: not the done-triggered ones, nor one a collector asks for (a "_reset" mask on an env
    # that is not done). The instruction stack is shared between a step and the root after it, so
    # the task must change its instruction between episodes for this to show anything.
    from torchrl.envs.utils import _StepMDP

    env = make_env(
        "PressButtonsInOrder-v1", num_envs=2, backend="cpu", obs="state", seed=3, max_episode_steps=3
    )
    try:
        generic = _StepMDP(env, exclude_action=False)
        gen = torch.Generator().manual_seed(0)
        td = env.step(env.reset().set("action", torch.zeros(2, env.action_spec.shape[-1])))["next"]
        td = env.reset(td.set("_reset", torch.tensor([[False], [True]])))  # env 1 restarts: one step apart
        partial = changed = 0
        for k in range(9):
            td.set("action", torch.rand(2, env.action_spec.shape[-1], generator=gen) * 2 - 1)
            full = env.step(td)
            stored = full["next"].clone()
            ours, theirs = env._step_mdp(full), generic(full)
            assert set(ours.keys(True, True)) == set(theirs.keys(True, True))
            assert (ours.exclude("instruction") == theirs.exclude("instruction")).all()
            assert ours["instruction"] == theirs["instruction"]
            assert ours.get("instruction") is full["next"].get("instruction")  # shared, as tensors are
            partial += int(full["next", "done"].sum()) == 1
            before = list(ours["instruction"])
            td = env.maybe_reset(ours)
            if k == 4:  # a reset nobody's done flag asked for, as a collector's max_frames_per_traj does
                td = env.reset(td.set("_reset", torch.tensor([[True], [False]])))
            changed += sum(a != b for a, b in zip(before, td["instruction"], strict=True))
            assert (full["next"].exclude("instruction") == stored.exclude("instruction")).all()
            assert full["next", "instruction"] == stored["instruction"]
        assert partial >= 4  # the resets above were partial ones
        assert changed >= 3  # and new episodes brought new instructions
        _, td = env.step_and_maybe_reset(td.set("action", torch.zeros(2, env.action_spec.shape[-1])))
        assert "reward" not in td and td["observation"].shape[0] == 2
    finally:
        env.close()


def _signalled_episode(env, steps: int = 12, pause_s: float = 0.0) -> torch.Tensor:
    """Observations of a fixed episode (seeds 5 and 6, seeded random actions)."""
    td = env.reset(TensorDict({"reset_seed": torch.tensor([5, 6])}, batch_size=[2]))
    gen = torch.Generator().manual_seed(3)
    seen = []
    for k in range(steps):
        if pause_s and k % 3 == 2:
            time.sleep(pause_s)  # a slow policy: the worker stops spinning and sleeps on its pipe
        act = torch.rand(2, env.action_spec.shape[-1], generator=gen) * 2 - 1
        td = env.step(td.set("action", act))["next"]
        assert td["info", "elapsed_steps"].tolist() == [k + 1, k + 1]
        seen.append(td["observation"].clone())
    return torch.stack(seen)


@pytest.mark.timeout(300)
def test_every_way_a_step_is_signalled_gives_the_same_steps(monkeypatch):
    # Shared-memory counters while both processes spin, pipe messages once one sleeps (a slow
    # policy, or no spinning at all), pipe messages only (no x86 store order): the same episode.
    from hifvla_ms.envs import workers

    def episode(pause_s: float = 0.0) -> torch.Tensor:
        env = make_env(TASK, num_envs=2, backend="cpu", obs="state", seed=0, privileged=False)
        try:
            return _signalled_episode(env, pause_s=pause_s)
        finally:
            env.close()

    reference = episode()
    assert torch.equal(episode(pause_s=4 * workers.SPIN_S), reference)
    monkeypatch.setattr(workers, "SPIN_S", 0.0)  # both processes sleep between messages
    assert torch.equal(episode(), reference)
    monkeypatch.setattr(workers, "_SHM_SIGNALS", False)
    assert torch.equal(episode(), reference)


@pytest.mark.timeout(120)
def test_a_worker_killed_between_steps_is_a_clear_error():
    from hifvla_ms.envs.workers import WorkerDiedError

    env = make_env(TASK, num_envs=2, backend="cpu", obs="state", seed=0, privileged=False)
    try:
        td = env.rand_step(env.reset())["next"]
        worker = env.sim._procs[1]
        worker.kill()
        worker.join(timeout=10)
        with pytest.raises(WorkerDiedError, match=r"env worker 1 .* died with exit code -9.*make_env"):
            env.rand_step(td)
    finally:
        env.close()
