"""Same seed, same episode, whatever ran before: `exact_reset=True` on the CPU backend."""

from __future__ import annotations

import importlib.util
from pathlib import Path

import numpy as np
import pytest

_spec = importlib.util.spec_from_file_location(
    "exact_reset_bench", Path(__file__).resolve().parents[1] / "benchmarks" / "exact_reset.py"
)
bench = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(bench)

TASK = "PressButtonsInOrder-v1"


@pytest.mark.slow
def test_a_seed_after_two_other_episodes_gives_identical_expert_actions():
    after, _, _ = bench.run(TASK, [3, 4, 7], "state", exact=True)
    fresh, _, _ = bench.run(TASK, [7], "state", exact=True)
    assert fresh[0].shape == after[-1].shape
    assert np.array_equal(fresh[0], after[-1])  # bit for bit, not close


def test_exact_reset_is_refused_on_the_gpu_backend_and_auto_picks_the_cpu(monkeypatch):
    from hifvla_ms.envs import make_env
    from hifvla_ms.envs.sim import SimConfig, build_maniskill_env

    with pytest.raises(ValueError, match="exact_reset needs the CPU backend"):
        build_maniskill_env(SimConfig(task_id=TASK, obs="state", sim_backend="physx_cuda", exact_reset=True))
    monkeypatch.setattr("torch.cuda.is_available", lambda: True)  # as on a GPU machine
    with pytest.raises(ValueError, match="pass backend 'cpu' or 'auto'"):
        make_env(TASK, num_envs=1, backend="gpu", obs="state", exact_reset=True)
    env = make_env(TASK, num_envs=1, backend="auto", obs="state", exact_reset=True)
    try:
        assert env.backend == "cpu"
    finally:
        env.close()
