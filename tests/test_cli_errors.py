"""Every CLI behaves the same: exit 0 ok, 1 run failed, 2 bad input, with a message naming the fix."""

from __future__ import annotations

import json

import pytest

from hifvla_ms.envs.registry import UnknownTaskError, check_task_id, edit_distance, our_task_ids


def test_train_missing_data_and_existing_out_exit_2(tmp_path, capsys):
    from hifvla_ms.train import main

    assert main(["--data", str(tmp_path / "nope"), "--out", str(tmp_path / "run")]) == 2
    err = capsys.readouterr().err
    assert "error:" in err and "does not exist" in err and "Traceback" not in err
    (tmp_path / "run" / "ckpt").mkdir(parents=True)
    (tmp_path / "run" / "ckpt" / "config.json").write_text("{}")
    assert main(["--data", str(tmp_path), "--out", str(tmp_path / "run")]) == 2
    assert "--resume" in capsys.readouterr().err


def test_train_backend_flag(capsys):
    from hifvla_ms.train import parse_args

    assert parse_args(["--data", "d", "--out", "r"]).backend == "auto"
    assert parse_args(["--data", "d", "--out", "r", "--backend", "gpu"]).backend == "gpu"
    with pytest.raises(SystemExit) as exc:
        parse_args(["--data", "d", "--out", "r", "--backend", "cuda"])
    assert exc.value.code == 2 and "invalid choice: 'cuda'" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        parse_args(["--data", "d", "--out", "r", "--dagger"])
    assert "--dagger needs --task" in capsys.readouterr().err


def test_collect_a_task_without_expert_fails_up_front(capsys):
    from hifvla_ms.collect import parse_args

    with pytest.raises(SystemExit) as exc:
        parse_args(["--task", "PushCube-v1", "--obs", "state", "--motion", "none"])
    err = capsys.readouterr().err
    assert exc.value.code == 2
    assert "no scripted expert for PushCube-v1; experts exist for" in err and "PressButtonsInOrder-v1" in err
    assert parse_args(["--task", "PushCube-v1", "--policy", "random"]).policy == "random"


def test_bad_task_id_suggests_among_our_tasks_by_edit_distance():
    assert edit_distance("kitten", "sitting") == 3
    with pytest.raises(UnknownTaskError) as exc:
        check_task_id("Bogus-v1")
    msg = str(exc.value)
    assert "Did you mean" not in msg  # nothing is close: never "PushT-v1"
    assert msg.index("hifvla-ms tasks") < msg.index("ManiSkill tasks")
    assert all(t in msg.splitlines()[1] for t in our_task_ids())
    with pytest.raises(UnknownTaskError, match="Did you mean 'PressButtonsInOrder-v1'"):
        check_task_id("pressbuttonsinorder-v1")
    with pytest.raises(UnknownTaskError, match="Did you mean 'PushCube-v1'"):
        check_task_id("PushCub-v1")


def test_collect_exits_1_when_short_after_writing_what_it_kept(tmp_path, capsys):
    from hifvla_ms.collect import main

    argv = ["--task", "PressButtonsInOrder-v1", "--policy", "random", "--obs", "state", "--motion", "none"]
    argv += ["--episodes-per-task", "1", "--num-envs", "1", "--backend", "cpu", "--out", str(tmp_path)]
    argv += ["--keep-failed"]
    assert main(argv) == 0  # a random episode is kept with --keep-failed: the count is met
    argv = [a for a in argv if a != "--keep-failed"]
    assert main([*argv, "--out", str(tmp_path / "short")]) == 1  # random never succeeds
    assert "kept fewer episodes than requested" in capsys.readouterr().err
    summary = json.loads((tmp_path / "short" / "summary.json").read_text())
    task = summary["tasks"]["PressButtonsInOrder-v1"]
    assert task["episodes"] == 0 and task["attempts"] == 4  # 1 * max_attempts_factor + num_envs


def test_data_cli_missing_path_is_bad_input(tmp_path, capsys):
    from hifvla_ms.data.__main__ import main

    with pytest.raises(SystemExit) as exc:
        main(["validate", str(tmp_path / "nope")])
    assert exc.value.code == 2 and "does not exist" in capsys.readouterr().err
