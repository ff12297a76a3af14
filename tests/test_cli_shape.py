"""The house reads top-down: CLIs -> pipelines -> library; each CLI is a page of flags and a call.

The import rules are read from the source (every `import`, lazy ones inside functions too), so a
new upward import fails here, not in review.
"""

from __future__ import annotations

import argparse
import ast
import importlib
import re
from pathlib import Path

import pytest

PACKAGE = Path(__file__).resolve().parents[1] / "hifvla_ms"
CLIS = {
    "hifvla_ms.collect",
    "hifvla_ms.eval",
    "hifvla_ms.train",
    "hifvla_ms.serve",
    "hifvla_ms.view",
    "hifvla_ms.demo",
    "hifvla_ms.data.__main__",
    "hifvla_ms.envs.__main__",
}
PIPELINES = ("hifvla_ms.collection", "hifvla_ms.evaluation", "hifvla_ms.training")
# Below the pipelines: what a pipeline is built from. None of it may import a pipeline or a CLI.
LIBRARY = ("envs", "experts", "motion", "data", "policies", "viewer", "specs", "distributed", "flags")
# CLIs with their own flags, built from a config dataclass (`hifvla_ms.flags`): all but the two
# subcommand tools, whose few arguments are positional paths.
FLAG_CLIS = tuple(sorted(CLIS - {"hifvla_ms.data.__main__", "hifvla_ms.envs.__main__"}))
TOOL_CLIS = ("hifvla_ms.data.__main__", "hifvla_ms.envs.__main__")  # subcommand tools: plain argparse


def module_name(path: Path) -> str:
    parts = path.relative_to(PACKAGE.parent).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def imports_of(source: str) -> set[str]:
    """Every `hifvla_ms...` module a source imports, at any depth (lazy imports in functions too);
    `from a import b` counts as importing `a` and `a.b` (b may be a submodule)."""
    found: set[str] = set()
    for node in ast.walk(ast.parse(source)):
        if isinstance(node, ast.Import):
            found |= {a.name for a in node.names if a.name.startswith("hifvla_ms")}
        elif (
            isinstance(node, ast.ImportFrom)
            and node.level == 0
            and (node.module or "").startswith("hifvla_ms")
        ):
            found.add(node.module)
            found |= {f"{node.module}.{a.name}" for a in node.names}
    return found


def import_graph() -> dict[str, set[str]]:
    return {module_name(p): imports_of(p.read_text()) for p in PACKAGE.rglob("*.py")}


def under(module: str, prefixes) -> bool:
    return any(module == p or module.startswith(p + ".") for p in prefixes)


def test_the_scanner_sees_lazy_and_from_imports():
    src = "import os\nfrom hifvla_ms.eval import main\ndef f():\n    import hifvla_ms.collect as c\n"
    assert imports_of(src) == {"hifvla_ms.eval", "hifvla_ms.eval.main", "hifvla_ms.collect"}
    assert set(import_graph()) >= CLIS, "a CLI listed here no longer exists: update CLIS"


def test_no_cli_imports_another_cli_and_nothing_imports_a_cli():
    bad = sorted(
        (mod, dep) for mod, deps in import_graph().items() for dep in deps if dep in CLIS and dep != mod
    )
    assert not bad, f"CLIs are the top layer: call the pipeline module instead: {bad}"


def test_the_library_never_imports_a_pipeline():
    library = tuple(f"hifvla_ms.{name}" for name in LIBRARY)
    bad = sorted(
        (mod, dep)
        for mod, deps in import_graph().items()
        if under(mod, library)
        for dep in deps
        if under(dep, PIPELINES)
    )
    assert not bad, f"upward imports (policies/ must not import evaluation/, ...): {bad}"


def flag_actions(parser: argparse.ArgumentParser):
    """Every optional flag of a parser and of its subcommands."""
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            for sub in action.choices.values():
                yield from flag_actions(sub)
        elif not isinstance(action, argparse._HelpAction) and action.option_strings:
            yield action


@pytest.mark.parametrize("cli", FLAG_CLIS + TOOL_CLIS)
def test_every_flag_has_help_that_shows_its_default(cli):
    parser = importlib.import_module(cli).build_parser()
    for action in flag_actions(parser):
        assert action.help and ("(default: " in action.help or "(required)" in action.help), (
            f"{cli} {action.option_strings[0]}: help must say what it does and its default, got {action.help!r}"
        )


def test_shared_flags_agree_across_clis():
    """A flag that several CLIs take has one spelling, one set of choices and one default."""
    seen: dict[str, tuple] = {}
    for cli in ("hifvla_ms.collect", "hifvla_ms.eval"):  # same meaning: episodes of each task
        names = {n for a in importlib.import_module(cli).build_parser()._actions for n in a.option_strings}
        assert "--episodes-per-task" in names and "--num-envs" in names, cli
    for cli in FLAG_CLIS:
        for action in importlib.import_module(cli).build_parser()._actions:
            name = (action.option_strings or [""])[0]
            if name in ("--backend", "--device", "--seed", "--num-envs"):
                shown = re.search(r"\(default: ([^;)]*)", action.help).group(1)  # a spec CLI parses to None
                first, choices, default = seen.setdefault(name, (cli, action.choices, shown))
                assert (action.choices, shown) == (choices, default), (
                    f"{name}: {cli} has {action.choices}/{shown}, {first} {choices}/{default}"
                )
            assert name not in ("--num-episodes", "--episodes"), f"{cli}: the flag is --episodes-per-task"
    assert seen["--device"][1:] == (("auto", "cpu", "cuda"), "auto")
    assert seen["--backend"][1:] == (("auto", "cpu", "gpu"), "auto")


def test_old_spellings_still_work_and_say_the_new_one(tmp_path, capsys):
    from hifvla_ms.collect import parse_args

    state = ["--task", "PressButtonsInOrder-v1", "--obs", "state", "--motion", "none"]
    assert parse_args([*state, "--num-episodes", "5"]).episodes_per_task == 5
    assert "--num-episodes is deprecated; use --episodes-per-task" in capsys.readouterr().err
    recipe = tmp_path / "old.toml"
    recipe.write_text("[collect]\nnum_episodes = 4\n")
    assert parse_args([*state, "--recipe", str(recipe)]).episodes_per_task == 4
    assert "key 'num_episodes' is deprecated; call it 'episodes_per_task'" in capsys.readouterr().err
    assert parse_args([*state, "--recipe", str(recipe), "--episodes-per-task", "6"]).episodes_per_task == 6
