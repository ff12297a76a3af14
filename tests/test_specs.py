"""User-editable specs: found in ./<kind>/ first, else in the copies shipped inside the package."""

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


def test_working_copy_wins_and_errors_name_the_choices(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    (tmp_path / "collectors").mkdir()
    (tmp_path / "collectors" / "mine.toml").write_text("[collect]\nnum_episodes = 7\n")
    assert load_spec("collectors", "mine")["collect"]["num_episodes"] == 7
    with pytest.raises(FileNotFoundError, match="Available: .*default.*mine"):
        find_spec("collectors", "nope")
    (tmp_path / "collectors" / "bad.toml").write_text("[collect\n")
    with pytest.raises(ValueError, match="not valid TOML"):
        load_spec("collectors", "bad")


def test_suite_variants_resolve_to_env_kwargs():
    assert resolve_task_key("PressButtonsInOrder-v1") == ("PressButtonsInOrder-v1", {"cue": "latch"})
    assert resolve_task_key("PressButtonsInOrder-v1:no_cue") == ("PressButtonsInOrder-v1", {"cue": "none"})
    with pytest.raises(ValueError, match="no variant 'x'.*no_cue"):
        resolve_task_key("PressButtonsInOrder-v1:x")
