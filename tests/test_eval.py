"""The vectorized evaluator on the CPU backend: success, schema, seeds, remote policies, failures."""

from __future__ import annotations

import dataclasses
import json
import socket
import subprocess
import sys

import pytest
import torch

from hifvla_ms.envs import our_task_ids
from hifvla_ms.eval import main, parse_args
from hifvla_ms.evaluation.pipeline import EvalConfig, evaluate, policy_factory
from hifvla_ms.evaluation.results import compare_results, merge_results
from hifvla_ms.evaluation.runner import run_task
from hifvla_ms.evaluation.server import PolicyServer
from hifvla_ms.policies import ExpertPolicy

BUTTONS = "PressButtonsInOrder-v1"


def _run(tmp_path, name: str, **kw) -> dict:
    cfg = EvalConfig(out=tmp_path / name, backend="cpu", **{"num_envs": 2, **kw})
    return evaluate(cfg)


@pytest.fixture(scope="module")
def expert_and_random(tmp_path_factory):
    root = tmp_path_factory.mktemp("eval")
    expert = _run(root, "expert", policy="expert", tasks=our_task_ids(), episodes_per_task=4)
    random = _run(root, "random", policy="random", tasks=our_task_ids(), episodes_per_task=2)
    return root, expert, random


def test_expert_solves_every_task_and_random_does_not(expert_and_random):
    _, expert, random = expert_and_random
    for task in our_task_ids():
        assert expert["tasks"][task]["episodes"] == 4
        assert expert["tasks"][task]["success_once"] >= 0.95, (task, expert["tasks"][task]["failures"])
        assert random["tasks"][task]["success_once"] == 0.0
    assert random["overall"]["mean_subgoals"] < 0.5


def test_results_schema(expert_and_random):
    root, expert, _ = expert_and_random
    on_disk = json.loads((root / "expert" / "results.json").read_text())
    assert on_disk == json.loads(json.dumps(expert))
    assert {"config", "tasks", "overall", "latency", "throughput", "schema_version"} <= set(on_disk)
    assert (
        on_disk["config"]["policy_id"] == "expert" and on_disk["config"]["versions"]["mani-skill"] == "3.0.1"
    )
    for t in [*on_disk["tasks"].values(), on_disk["overall"]]:
        lo, hi = t["ci95"]
        assert 0.0 <= lo <= t["success_once"] <= hi <= 1.0
        assert len(t["chain_rates"]) == t["num_subgoals"]
        assert all(
            a >= b for a, b in zip(t["chain_rates"], t["chain_rates"][1:], strict=False)
        )  # at least k, decreasing
    ep = on_disk["tasks"][BUTTONS]["per_episode"][0]
    assert {"seed", "success_once", "success_at_end", "subgoal_steps", "length", "reason"} <= set(ep)
    assert ep["reason"] == "success" and all(s > 0 for s in ep["subgoal_steps"])
    assert ep["subgoal_steps"] == sorted(ep["subgoal_steps"])  # buttons latch in order
    lat = on_disk["latency"]
    assert lat["calls"] > 0 and lat["p50_ms"] <= lat["p95_ms"] <= lat["p99_ms"]
    assert on_disk["throughput"]["env_steps_per_s"] > 0
    assert (root / "expert" / "report.md").read_text().startswith("# Evaluation: expert")
    assert (root / "expert" / "success.png").stat().st_size > 1000


def test_compare_two_runs(expert_and_random, capsys):
    root, _, _ = expert_and_random
    cmp = compare_results(root / "expert", root / "random")
    r = cmp["tasks"][BUTTONS]
    assert r["episodes"] == 2  # shared seeds only
    assert r["diff"] == -1.0 and r["diff_ci95"][1] <= 0 and r["only_a"] == 2
    assert cmp["overall"]["mcnemar_p"] < 0.01  # 8 discordant pairs, all one way: p = 2 / 2**8
    assert main(["compare", str(root / "expert"), str(root / "random")]) == 0
    assert "McNemar" in capsys.readouterr().out
    # Chain progress as the paired outcome: the expert always presses the first button, random never.
    first = compare_results(root / "expert", root / "random", metric="subgoals>=1")["tasks"][BUTTONS]
    assert (first["success_a"], first["success_b"], first["only_a"]) == (1.0, 0.0, 2)
    assert main(["compare", str(root / "expert"), str(root / "random"), "--metric", "subgoals>=0"]) == 2
    assert "'subgoals>=K' with K >= 1" in capsys.readouterr().err


def test_seed_invariance_across_num_envs(tmp_path):
    one = _run(tmp_path, "n1", policy="expert", tasks=[BUTTONS], episodes_per_task=2, num_envs=1)
    two = _run(tmp_path, "n2", policy="expert", tasks=[BUTTONS], episodes_per_task=2, num_envs=2)
    a, b = one["tasks"][BUTTONS]["per_episode"], two["tasks"][BUTTONS]["per_episode"]
    assert [e["seed"] for e in a] == [10000, 10001]
    assert a == b


def test_shards_merge_to_the_single_run(tmp_path):
    single = _run(tmp_path, "single", policy="expert", tasks=[BUTTONS], episodes_per_task=3, num_envs=1)
    for i in range(2):
        _run(
            tmp_path,
            f"shard{i}",
            policy="expert",
            tasks=[BUTTONS],
            episodes_per_task=3,
            num_envs=1,
            shard=(i, 2),
        )
    merged = merge_results([tmp_path / "shard0", tmp_path / "shard1"])
    assert merged["tasks"] == single["tasks"] and merged["overall"] == single["overall"]


class NaNForEnvOne(ExpertPolicy):
    def predict_chunk(self, td, env_idx):
        out = super().predict_chunk(td, env_idx)
        out[env_idx == 1] = float("nan")
        return out


def test_nan_actions_are_reported_per_env():
    run = run_task(
        BUTTONS, [(0, 10000), (1, 10001)], lambda n: NaNForEnvOne(BUTTONS, n), num_envs=2, backend="cpu"
    )
    reasons = {r.seed_index: r for r in run.results}
    assert reasons[0].reason == "success"
    assert reasons[1].reason == "policy_error" and "non-finite" in reasons[1].detail
    assert reasons[1].length == 0  # the NaN never reached the simulator


def test_served_policy_matches_local_and_dead_server_still_reports(tmp_path):
    server = PolicyServer(policy_factory("expert", BUTTONS, 0), port=0).start()
    try:
        remote = _run(
            tmp_path, "remote", policy=f"ws://127.0.0.1:{server.port}", tasks=[BUTTONS], episodes_per_task=2
        )
    finally:
        server.stop()
    local = _run(tmp_path, "local", policy="expert", tasks=[BUTTONS], episodes_per_task=2)
    strip = [{k: v for k, v in e.items()} for e in local["tasks"][BUTTONS]["per_episode"]]
    assert remote["tasks"][BUTTONS]["per_episode"] == strip
    assert remote["config"]["policy_id"].startswith("ws://")
    assert remote["config"]["policy_metadata"]["protocol"] == "hifvla-ms/1"  # the server's identity
    assert local["config"]["policy_metadata"] is None


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_server_killed_mid_evaluation_still_reports(tmp_path):
    port = _free_port()
    server = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "hifvla_ms.serve",
            "--policy",
            "expert",
            "--task",
            BUTTONS,
            "--port",
            str(port),
        ],
        stdout=subprocess.PIPE,
        stderr=subprocess.DEVNULL,
        text=True,
    )
    try:
        assert "serving" in server.stdout.readline()
        kill = lambda res: server.kill() if server.poll() is None else None  # noqa: E731
        cfg = EvalConfig(
            out=tmp_path / "dead",
            backend="cpu",
            num_envs=2,
            policy=f"ws://127.0.0.1:{port}",
            tasks=[BUTTONS],
            episodes_per_task=4,
        )
        dead = evaluate(cfg, on_episode_done=kill)  # SIGKILL the server as soon as one episode is done
    finally:
        server.kill()
        server.wait()
    eps = dead["tasks"][BUTTONS]["per_episode"]
    assert len(eps) == 4
    assert eps[0]["reason"] == "success"
    errors = [e for e in eps if e["reason"] == "policy_error"]
    assert errors and all("policy server" in e["detail"] or "reach" in e["detail"] for e in errors)
    assert dead["tasks"][BUTTONS]["failures"]["policy_error"] == len(errors)
    assert "policy_error" in (tmp_path / "dead" / "report.md").read_text()


def test_bad_arguments(capsys):
    with pytest.raises(SystemExit):
        parse_args(["--policy", "expert", "--task", "PressButtonInOrder-v1"])
    assert "Did you mean" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        parse_args(["--policy", "/no/such/ckpt", "--task", BUTTONS])
    assert "existing checkpoint" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        parse_args(["--policy", "expert", "--task", f"{BUTTONS}:no_such_variant"])
    assert "no_cue" in capsys.readouterr().err
    assert main(["compare", "/no/a", "/no/b"]) == 2


@pytest.fixture(scope="module")
def tiny_checkpoint(tmp_path_factory):
    """An untrained but deterministic hif checkpoint (64 px, 2-step motion history)."""
    from hifvla_ms.policies.checkpoint import save_checkpoint
    from hifvla_ms.policies.models import HifConfig, HifPolicyModel, NormStats
    from hifvla_ms.policies.models.vocab import build_vocab

    vocab = build_vocab(["press the red button, then the green button, then the blue button"])
    cfg = HifConfig(image_size=64, motion_grid=4, history=2, chunk=4, vocab_size=len(vocab))
    torch.manual_seed(0)
    model = HifPolicyModel(cfg, NormStats(vocab=vocab))
    return save_checkpoint(tmp_path_factory.mktemp("ckpt") / "ckpt", model)


def test_served_checkpoint_matches_local_checkpoint(tiny_checkpoint):
    units = [(0, 10000), (1, 10001), (2, 10002)]
    local = run_task(
        BUTTONS,
        units,
        policy_factory(str(tiny_checkpoint), BUTTONS, 0),
        num_envs=2,
        backend="cpu",
        max_episode_steps=24,
    )
    server = PolicyServer(policy_factory(str(tiny_checkpoint), BUTTONS, 0), port=0).start()
    try:
        remote = run_task(
            BUTTONS,
            units,
            policy_factory(f"ws://127.0.0.1:{server.port}", BUTTONS, 0),
            num_envs=2,
            backend="cpu",
            max_episode_steps=24,
        )
    finally:
        server.stop()

    # The local checkpoint predicts motion, so its episodes carry foresight scores; a served policy
    # exposes no foresight over the wire, so the outcomes are compared without them.
    def outcome(r):
        return {k: v for k, v in r.to_dict().items() if k != "foresight"}

    assert [outcome(r) for r in remote.results] == [outcome(r) for r in local.results]
    assert all(r.foresight["predictions"] > 0 for r in local.results)
    assert all(r.length == 24 and r.reason == "timeout" for r in local.results)
    assert local.timings.motion_calls > 0  # the checkpoint asked for motion history and got it


def test_record_writes_rollouts_with_predicted_foresight(tiny_checkpoint, tmp_path):
    import h5py

    from hifvla_ms.data import validate_dataset

    cfg = EvalConfig(
        out=tmp_path / "rec",
        backend="cpu",
        num_envs=2,
        policy=str(tiny_checkpoint),
        tasks=[BUTTONS],
        episodes_per_task=2,
        record=True,
        max_episode_steps=12,
        video=1,
    )
    results = evaluate(cfg)
    rollouts = tmp_path / "rec" / "rollouts"
    assert validate_dataset(rollouts) == ([], [])
    with h5py.File(rollouts / f"{BUTTONS}.h5") as f:
        g = f["traj_0"]
        t = g["actions"].shape[0]
        assert t == 12 and g["obs/sensor_data/base/rgb"].shape[0] == t + 1
        assert g["obs/predicted_foresight/base"].shape == (t + 1, 4, 2, 4, 4)  # chunk 4, 4x4 grid at 64 px
        assert g["obs/motion/base"].shape == (t + 1, 2, 4, 4)
    assert results["tasks"][BUTTONS]["per_episode"][0]["length"] == 12
    env_info = json.loads((rollouts / f"{BUTTONS}.json").read_text())["env_info"]
    assert env_info["max_episode_steps"] == 12  # what really ran, not None
    assert env_info["env_kwargs"]["sim_backend"] == "physx_cpu"
    assert env_info["env_kwargs"]["sensor_configs"] == {"width": 64, "height": 64}
    ran = results["config"]  # results.json says what ran, not what the flags asked for
    assert (ran["backend"], ran["obs"], ran["image_size"], ran["horizon"]) == ("cpu", "rgb", 64, 12)
    assert ran["cameras"] == ["base"]
    assert (tmp_path / "rec" / "videos" / f"{BUTTONS}.mp4").stat().st_size > 1000


class _SeesInfo(ExpertPolicy):
    """The expert, noting which `info/...` keys its observations carry."""

    seen: set[str] = set()

    def predict_chunk(self, td, env_idx):
        type(self).seen = set(td.get("info").keys())
        return super().predict_chunk(td, env_idx)


class _SeesAllInfo(_SeesInfo):
    requirements = dataclasses.replace(ExpertPolicy.requirements, info_keys=None)


def test_env_reads_out_the_info_the_policy_and_the_bookkeeping_use():
    # The expert reads elapsed_steps; the runner's flags and the episode records read the rest.
    # PressButtonsInOrder-v1 also reports buttons_pressed, which nobody reads here.
    run = run_task(
        BUTTONS, [(0, 10000)], lambda n: _SeesInfo(BUTTONS, n), num_envs=1, backend="cpu", record=True
    )
    assert _SeesInfo.seen == {
        "elapsed_steps",
        "success",
        "fail",
        "fail_reason",
        "num_subgoals_done",
        "subgoals",
    }
    result, record = run.results[0], run.records[0]
    assert result.reason == "success" and result.num_subgoals == 3 and -1 not in result.subgoal_steps
    assert record.subgoals is not None and record.subgoals[-1].all() and record.success[-1]
    # A policy that declares no info keys (a remote one is sent the whole observation) gets them all.
    run_task(BUTTONS, [(0, 10000)], lambda n: _SeesAllInfo(BUTTONS, n), num_envs=1, backend="cpu")
    assert "buttons_pressed" in _SeesAllInfo.seen
