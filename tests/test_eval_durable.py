"""Durable evaluations: a SIGKILLed run resumes to the uninterrupted result; --out is never mixed into."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from hifvla_ms.eval import main
from hifvla_ms.evaluation.durable import (
    EPISODES_FILE,
    OutputExistsError,
    ResumeMismatchError,
    build_results,
    read_jsonl,
)
from hifvla_ms.evaluation.pipeline import EvalConfig, evaluate

BUTTONS = "PressButtonsInOrder-v1"
ROOT = Path(__file__).resolve().parents[1]
# Expert, state obs, short horizon: deterministic and about a second per episode on one CPU env.
FLAGS = ["--policy", "expert", "--task", BUTTONS, "--episodes-per-task", "5", "--num-envs", "1"]
FLAGS += ["--backend", "cpu"]


def _cfg(out: Path, **kw) -> EvalConfig:
    return EvalConfig(
        **{
            "policy": "expert",
            "tasks": [BUTTONS],
            "episodes_per_task": 5,
            "num_envs": 1,
            "backend": "cpu",
            "out": out,
            **kw,
        }
    )


def _eval_cli(*args: str, **popen) -> subprocess.Popen:
    env = {**os.environ, "PYTHONPATH": str(ROOT), "OMP_NUM_THREADS": "1"}
    return subprocess.Popen(
        [sys.executable, "-m", "hifvla_ms.eval", *FLAGS, *args],
        env=env,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        **popen,
    )


@pytest.mark.slow
def test_sigkill_mid_run_then_resume_equals_uninterrupted(tmp_path):
    full = evaluate(_cfg(tmp_path / "full"))
    out = tmp_path / "killed"
    proc = _eval_cli("--out", str(out), start_new_session=True)  # its own group: env workers die too
    try:
        deadline = time.monotonic() + 240
        while len(read_jsonl(out / EPISODES_FILE)) < 2:
            assert proc.poll() is None, proc.stderr.read()
            assert time.monotonic() < deadline, "no episode recorded in time"
            time.sleep(0.05)
        os.killpg(proc.pid, signal.SIGKILL)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
        proc.wait()
    on_record = read_jsonl(out / EPISODES_FILE)
    assert 2 <= len(on_record) < 5 and not (out / "results.json").exists()
    # The partial record already makes a report, marked incomplete.
    assert main(["report", str(out)]) == 0
    partial = json.loads((out / "results.json").read_text())
    assert partial["incomplete"] == {"units": 5, "on_record": len(on_record)}
    assert "Incomplete" in (out / "report.md").read_text()
    # Without --resume the folder is not reused; with it only the missing units run.
    rerun = _eval_cli("--out", str(out))
    assert rerun.wait() == 2 and "--resume" in rerun.stderr.read()
    resumed_proc = _eval_cli("--out", str(out), "--resume")
    assert resumed_proc.wait() == 0, resumed_proc.stderr.read()
    lines = read_jsonl(out / EPISODES_FILE)
    assert sorted(e["seed_index"] for e in lines) == [0, 1, 2, 3, 4]  # none ran twice
    resumed = json.loads((out / "results.json").read_text())
    assert resumed["tasks"] == full["tasks"] and resumed["overall"] == full["overall"]
    assert (
        "incomplete" not in resumed and resumed["throughput"]["sessions"] == 1
    )  # the killed one never ended
    assert build_results(out)["tasks"] == resumed["tasks"]  # `eval report` rebuilds the same document


def test_existing_out_needs_resume_or_overwrite(tmp_path):
    out = tmp_path / "run"
    first = evaluate(_cfg(out, episodes_per_task=1, max_episode_steps=8, video=1))
    assert (out / "videos").exists() and first["overall"]["episodes"] == 1
    with pytest.raises(OutputExistsError, match="--resume .*--overwrite"):
        evaluate(_cfg(out, episodes_per_task=1, max_episode_steps=8))
    with pytest.raises(ResumeMismatchError, match="max_episode_steps: on record 8, now 9"):
        evaluate(_cfg(out, episodes_per_task=1, max_episode_steps=9, resume=True))
    assert read_jsonl(out / EPISODES_FILE) and (out / "results.json").exists()  # nothing was lost
    # --overwrite replaces the earlier run, its stale video included.
    again = evaluate(_cfg(out, episodes_per_task=2, max_episode_steps=8, overwrite=True))
    assert not (out / "videos").exists() and again["overall"]["episodes"] == 2
    assert len(read_jsonl(out / EPISODES_FILE)) == 2
    # Resuming a finished run runs nothing and rebuilds the same figures.
    same = evaluate(_cfg(out, episodes_per_task=2, max_episode_steps=8, resume=True))
    assert same["tasks"] == again["tasks"] and len(read_jsonl(out / EPISODES_FILE)) == 2


def test_torn_last_line_is_cut_before_resuming(tmp_path):
    out = tmp_path / "torn"
    evaluate(_cfg(out, episodes_per_task=2, max_episode_steps=8))
    path = out / EPISODES_FILE
    lines = path.read_text().splitlines()
    path.write_text(lines[0] + "\n" + lines[1][:17])  # a writer killed mid-line
    assert [e["seed_index"] for e in read_jsonl(path)] == [0]
    resumed = evaluate(_cfg(out, episodes_per_task=2, max_episode_steps=8, resume=True))
    assert [e["seed_index"] for e in read_jsonl(path)] == [0, 1]
    assert resumed["overall"]["episodes"] == 2


def test_cli_rejects_resume_with_overwrite_and_report_without_record(tmp_path, capsys):
    with pytest.raises(SystemExit) as exc:
        main([*FLAGS, "--out", str(tmp_path / "x"), "--resume", "--overwrite"])
    assert exc.value.code == 2 and "contradict" in capsys.readouterr().err
    assert main(["report", str(tmp_path / "nothing")]) == 2  # bad input: not an evaluation folder
    assert "output folder" in capsys.readouterr().err


def test_ray_flag_without_ray_says_how_to_install(monkeypatch, capsys):
    from hifvla_ms.collect import parse_args as collect_args
    from hifvla_ms.eval import parse_args

    monkeypatch.setitem(sys.modules, "ray", None)  # `import ray` now raises ImportError
    with pytest.raises(SystemExit) as exc:
        parse_args([*FLAGS, "--ray"])
    assert exc.value.code == 2 and "pip install 'hifvla-ms[ray]'" in capsys.readouterr().err
    with pytest.raises(SystemExit) as exc:
        collect_args(["--task", BUTTONS, "--ray", "auto"])
    assert exc.value.code == 2 and "pip install 'hifvla-ms[ray]'" in capsys.readouterr().err
