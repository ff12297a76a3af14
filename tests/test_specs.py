"""User-editable specs: bare names are the shipped specs; the current directory only by path."""

from __future__ import annotations

from pathlib import Path

import pytest

from hifvla_ms.specs import PACKAGED, expand_task_keys, find_spec, load_spec, resolve_task_key, suite_entry

ROOT = Path(__file__).resolve().parents[1]


def test_packaged_specs_match_the_checkout(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)  # an installed package used from anywhere
    for kind, name in (("tasks", "hifvla_suite"), ("collectors", "default"), ("eval", "default")):
        path = find_spec(kind, name)
        assert path.parent.parent == PACKAGED
        assert path.read_bytes() == (ROOT / kind / f"{name}.toml").read_bytes()


def test_cwd_specs_are_read_only_when_named_as_a_path(tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)  # another project with its own eval/ and collectors/ folders
    (tmp_path / "eval").mkdir()
    (tmp_path / "eval" / "default.toml").write_text("[protocol]\nepisodes_per_task = 99\n")
    assert find_spec("eval", "default").parent.parent == PACKAGED  # the bare name: never ./eval/
    assert find_spec("eval", "eval/default.toml") == Path("eval/default.toml")  # a path: that file
    (tmp_path / "collectors").mkdir()
    (tmp_path / "collectors" / "mine.toml").write_text("[collect]\nnum_episodes = 7\n")
    assert load_spec("collectors", "collectors/mine.toml")["collect"]["num_episodes"] == 7
    with pytest.raises(
        FileNotFoundError, match=r"available: .*default.*name it as a path \(collectors/mine.toml"
    ):
        find_spec("collectors", "mine")
    with pytest.raises(FileNotFoundError, match="no collectors spec file"):
        find_spec("collectors", "collectors/nope.toml")
    (tmp_path / "collectors" / "bad.toml").write_text("[collect\n")
    with pytest.raises(ValueError, match="not valid TOML"):
        load_spec("collectors", "collectors/bad.toml")
    from hifvla_ms.eval import parse_args

    cfg = parse_args(["--policy", "expert", "--protocol", "eval/default.toml", "--task", "PushCube-v1"])
    assert cfg.episodes_per_task == 99
    assert "eval spec: eval/default.toml" in capsys.readouterr().err
    parse_args(["--policy", "expert", "--protocol", "default", "--task", "PushCube-v1"])
    assert f"eval spec: {PACKAGED / 'eval' / 'default.toml'}" in capsys.readouterr().err


def test_suite_variants_resolve_to_env_kwargs():
    assert resolve_task_key("PressButtonsInOrder-v1") == ("PressButtonsInOrder-v1", {"cue": "latch"})
    assert resolve_task_key("PressButtonsInOrder-v1:no_cue") == ("PressButtonsInOrder-v1", {"cue": "none"})
    with pytest.raises(ValueError, match="no variant 'x'.*no_cue"):
        resolve_task_key("PressButtonsInOrder-v1:x")


def test_suite_entry_with_class_owned_keys_is_an_error_naming_the_fix(tmp_path):
    old = tmp_path / "old.toml"
    old.write_text('[tasks."PressButtonsInOrder-v1"]\nmax_episode_steps = 160\neval_seeds = [1]\n')
    with pytest.raises(ValueError, match=r"\['max_episode_steps'\].*holds only.*come from the env class"):
        suite_entry("PressButtonsInOrder-v1", str(old))
    with pytest.raises(ValueError, match="holds only"):
        resolve_task_key("PressButtonsInOrder-v1", str(old))


def test_all_means_every_registered_task():
    from hifvla_ms.collection import CollectConfig
    from hifvla_ms.envs import our_task_ids

    assert expand_task_keys("all") == our_task_ids() == CollectConfig(tasks="all").tasks
    assert expand_task_keys(["A-v1", "B-v1:x"]) == ["A-v1", "B-v1:x"]
    assert load_spec("collectors", "default")["collect"]["tasks"] == "all"


def test_task_table_reads_the_registry(capsys):
    from hifvla_ms.envs import our_task_ids
    from hifvla_ms.envs.__main__ import main

    assert main(["list"]) == 0
    out = capsys.readouterr().out.splitlines()
    assert len(out) == 2 + len(our_task_ids())
    row = next(line for line in out if line.startswith("| PressButtonsInOrder-v1 |"))
    assert "| 160 |" in row and "`pressed_1st`" in row and "`no_cue`" in row and "PressButtonsExpert" in row


def test_expert_registry_refuses_a_second_expert_for_a_task():
    from hifvla_ms.experts import EXPERTS, ScriptedExpert, register_expert

    class Nameless(ScriptedExpert):
        pass

    with pytest.raises(ValueError, match="no TASK_ID"):
        register_expert(Nameless)

    class Rival(ScriptedExpert):
        TASK_ID = "PressButtonsInOrder-v1"

    with pytest.raises(ValueError, match="already has the expert PressButtonsExpert"):
        register_expert(Rival)
    assert EXPERTS["PressButtonsInOrder-v1"].__name__ == "PressButtonsExpert"
