"""Evaluation tells the truth: a bad --policy fails at once, error-heavy runs exit 1 with the
errors grouped, results.json records what really ran, and merge refuses shards of different runs."""

from __future__ import annotations

import json
import socket
import subprocess
from pathlib import Path

import pytest

from hifvla_ms.eval import main
from hifvla_ms.evaluation.results import SCHEMA_VERSION, aggregate, git_commit, latency_section
from hifvla_ms.policies import ExpertPolicy
from hifvla_ms.policies.registry import register_policy_scheme

BUTTONS = "PressButtonsInOrder-v1"
ROOT = Path(__file__).resolve().parents[1]


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_a_bad_policy_fails_at_once_with_the_loaders_message(tmp_path, capsys):
    not_a_ckpt = tmp_path / "notes"
    not_a_ckpt.mkdir()
    argv = ["--task", BUTTONS, "--episodes-per-task", "1", "--backend", "cpu"]
    assert main(["--policy", str(not_a_ckpt), *argv, "--out", str(tmp_path / "a")]) == 2
    assert "is not a policy checkpoint (needs config.json" in capsys.readouterr().err
    assert main(["--policy", f"ws://127.0.0.1:{_free_port()}", *argv, "--out", str(tmp_path / "b")]) == 2
    assert "cannot be used" in capsys.readouterr().err
    assert not (tmp_path / "a").exists() and not (tmp_path / "b").exists()  # nothing ran


class NaNAfterFirst(ExpertPolicy):
    """The expert for env 0; NaN actions for every other env (a broken policy, most of the time)."""

    def predict_chunk(self, td, env_idx):
        out = super().predict_chunk(td, env_idx)
        out[env_idx != 0] = float("nan")
        return out


@pytest.fixture(scope="module")
def broken_run(tmp_path_factory):
    register_policy_scheme(
        "nan-test", lambda spec, num_envs, task_id=None, **kw: NaNAfterFirst(task_id, num_envs)
    )
    out = tmp_path_factory.mktemp("eval") / "broken"
    argv = ["--policy", "nan-test://x", "--task", BUTTONS, "--episodes-per-task", "2", "--num-envs", "2"]
    argv += ["--backend", "auto", "--image-size", "32", "--out", str(out)]
    return out, argv


def test_errors_over_the_rate_exit_1_and_are_grouped(broken_run, capsys):
    out, argv = broken_run
    assert main(argv) == 1  # 1 of 2 episodes is a policy_error: 50% > the default 0.2
    captured = capsys.readouterr()
    assert "1 episode(s) ended as policy_error: non-finite action" in captured.out
    assert "more than --max-error-rate 0.2" in captured.err
    results = json.loads((out / "results.json").read_text())
    assert results["overall"]["error_rate"] == 0.5
    (err,) = results["tasks"][BUTTONS]["errors"]
    assert err["reason"] == "policy_error" and err["count"] == 1 and "non-finite" in err["detail"]
    report = (out / "report.md").read_text()
    assert f"| {BUTTONS} | policy_error | 1 | non-finite action" in report
    assert main([*argv, "--resume", "--max-error-rate", "0.5"]) == 0  # rebuilt from the record


def test_results_record_what_really_ran(broken_run):
    out, _ = broken_run
    results = json.loads((out / "results.json").read_text())
    cfg = results["config"]
    assert (cfg["backend_requested"], cfg["backend"]) == ("auto", "cpu")  # no GPU here
    # the expert reads state: no cameras, no image size, whatever --image-size said
    assert (cfg["obs"], cfg["image_size"], cfg["cameras"], cfg["horizon"]) == ("state", None, [], 160)
    assert results["tasks"][BUTTONS]["horizon"] == 160
    eps = results["tasks"][BUTTONS]["per_episode"]
    assert [e["success"] for e in eps] == [e["success_once"] for e in eps] == [True, False]


def _results_dir(path: Path, seed_index: int, horizon: int | None = None, **config) -> Path:
    ep = dict(
        task=BUTTONS,
        seed_index=seed_index,
        seed=10000 + seed_index,
        success_once=True,
        success_at_end=True,
        success=True,
        subgoal_steps=[5],
        num_subgoals=1,
        length=9,
        reason="success",
        detail="",
        instruction="",
    )
    tasks, overall = aggregate({BUTTONS: [ep]})
    if horizon is not None:
        tasks[BUTTONS]["horizon"] = horizon
    base = dict(policy_id="expert", suite="hifvla_suite", backend="cpu", git_commit="abc", image_size=128)
    path.mkdir()
    doc = dict(
        schema_version=SCHEMA_VERSION,
        config={**base, **config},
        tasks=tasks,
        overall=overall,
        latency=latency_section([0.01], 0.0, 0, 0),
        throughput=dict(env_steps=9, wall_s=1.0),
    )
    (path / "results.json").write_text(json.dumps(doc))
    return path


def test_merge_refuses_shards_of_different_runs_unless_forced(tmp_path, capsys):
    a = _results_dir(tmp_path / "a", 0)
    b = _results_dir(tmp_path / "b", 1, backend="gpu", image_size=64)
    assert main(["merge", str(a), str(b), "--out", str(tmp_path / "m")]) == 2
    err = capsys.readouterr().err
    assert "refusing to merge" in err and "backend differs" in err and "image_size differs" in err
    assert "--force" in err and not (tmp_path / "m").exists()
    assert main(["merge", str(a), str(b), "--out", str(tmp_path / "m"), "--force"]) == 0
    merged = json.loads((tmp_path / "m" / "results.json").read_text())
    assert merged["config"]["mismatched"] == {"backend": ["cpu", "gpu"], "image_size": [128, 64]}
    c = _results_dir(tmp_path / "c", 1)
    assert main(["merge", str(a), str(c), "--out", str(tmp_path / "ok")]) == 0


def test_merge_refuses_a_sim_latency_shard_but_old_shards_count_as_the_defaults(tmp_path, capsys):
    new = dict(latency_mode="sync", latency_ms=None, exact_reset=False, max_episode_steps=None)
    sync = _results_dir(tmp_path / "sync", 0, horizon=160, **new)
    sim = _results_dir(
        tmp_path / "sim", 1, horizon=160, **{**new, "latency_mode": "sim", "latency_ms": 100.0}
    )
    assert main(["merge", str(sync), str(sim), "--out", str(tmp_path / "m")]) == 2
    err = capsys.readouterr().err
    assert "latency_mode differs" in err and "latency_ms differs" in err and not (tmp_path / "m").exists()
    exact = _results_dir(tmp_path / "exact", 1, horizon=160, **{**new, "exact_reset": True})
    short = _results_dir(tmp_path / "short", 1, horizon=12, **{**new, "max_episode_steps": 12})
    for other, key in ((exact, "exact_reset"), (short, "horizon")):
        assert main(["merge", str(sync), str(other), "--out", str(tmp_path / "m")]) == 2
        assert f"{key} differs" in capsys.readouterr().err
    # a shard from before these keys were recorded (no latency_mode, exact_reset, max_episode_steps,
    # horizon) ran sync, without exact reset, at the tasks' own horizons: it merges with a new one
    old = _results_dir(tmp_path / "old", 1)
    assert main(["merge", str(sync), str(old), "--out", str(tmp_path / "ok")]) == 0
    merged = json.loads((tmp_path / "ok" / "results.json").read_text())
    assert merged["overall"]["episodes"] == 2 and "mismatched" not in merged["config"]
    # ...but not with a sim-latency or a shortened one
    assert main(["merge", str(old), str(sim), "--out", str(tmp_path / "m")]) == 2
    assert "latency_mode differs" in capsys.readouterr().err
    assert main(["merge", str(old), str(short), "--out", str(tmp_path / "m")]) == 2
    assert "max_episode_steps differs" in capsys.readouterr().err
    # shards of one run that hold different tasks: horizons compared per task, not as one value
    other_task = _results_dir(tmp_path / "t2", 1, horizon=160, **new)
    doc = json.loads((other_task / "results.json").read_text())
    doc["tasks"]["Other-v1"] = {**doc["tasks"][BUTTONS], "horizon": 300}
    (other_task / "results.json").write_text(json.dumps(doc))
    assert main(["merge", str(sync), str(other_task), "--out", str(tmp_path / "ok2")]) == 0


def test_commit_only_from_a_checkout(tmp_path):
    head = subprocess.run(
        ["git", "rev-parse", "HEAD"], cwd=ROOT, capture_output=True, text=True
    ).stdout.strip()
    assert git_commit() == head and git_commit(ROOT) == head
    # an installed package inside some other repository (a venv in a user's project): no commit
    subprocess.run(["git", "init", "-q", str(tmp_path)], check=True)
    (tmp_path / "lib" / "site-packages").mkdir(parents=True)
    assert git_commit(tmp_path / "lib" / "site-packages") is None
