"""User-editable specs: bare names are the shipped specs; the current directory only by path."""

from __future__ import annotations

from pathlib import Path

import pytest

from hifvla_ms.specs import PACKAGED, find_spec, load_spec, resolve_task_key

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
