"""Find the user-editable specs (`tasks/`, `collectors/`, `eval/`) in the package (or the checkout).

A spec argument is either a path (it contains a `/` or ends in `.toml`: used as given, relative to
the current directory), or a bare name such as `default`, which is looked up only among the
specs shipped with the package (in a checkout these are the repo's own top-level folders, through
symlinks). A bare name never reads `./<kind>/` of whatever directory the command runs in, so a
different project's `eval/default.toml` is not picked up by accident; the CLIs print the file used.
"""

from __future__ import annotations

import sys
from pathlib import Path

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover
    import tomli as tomllib

KINDS = ("tasks", "collectors", "eval")
# Symlinks to the top-level folders in a checkout; setuptools copies their files into the wheel.
PACKAGED = Path(__file__).parent / "shipped_specs"


def find_spec(kind: str, name: str) -> Path:
    """Resolve a spec name or path of `kind` to an existing TOML file, or raise FileNotFoundError."""
    if kind not in KINDS:
        raise ValueError(f"spec kind must be one of {KINDS}, got {kind!r}")
    given = Path(name)
    if given.suffix == ".toml" or len(given.parts) > 1:  # a path: exactly that file
        if given.exists():
            return given
        raise FileNotFoundError(f"no {kind} spec file {str(given)!r} (relative to {Path.cwd()})")
    shipped = PACKAGED / kind / f"{given.name}.toml"
    if shipped.exists():
        return shipped
    available = sorted(p.stem for p in (PACKAGED / kind).glob("*.toml"))
    local = Path(kind) / f"{given.name}.toml"
    hint = (
        f" A {local} exists in the current directory: name it as a path ({local}) to use it."
        if local.exists()
        else ""
    )
    raise FileNotFoundError(f"no shipped {kind} spec {name!r}; available: {available}.{hint}")


def load_spec(kind: str, name: str) -> dict:
    """Load a TOML spec (see `find_spec`); the result has `_path` set to the file it came from."""
    path = find_spec(kind, name)
    with open(path, "rb") as fh:
        try:
            doc = tomllib.load(fh)
        except tomllib.TOMLDecodeError as exc:
            raise ValueError(f"{path} is not valid TOML: {exc}") from exc
    doc["_path"] = str(path)
    return doc


def merge_spec_and_flags(
    parser,
    kind: str,
    name: str | None,
    table: str,
    fields: set[str],
    flags: dict,
    renamed: dict[str, str] | None = None,
) -> dict:
    """Values for a CLI config: the spec's `[table]` (when `name` is given) overlaid by the flags that
    were set (not None). Unknown spec keys and unreadable specs are argparse errors naming the fix;
    an old key in `renamed` (old -> new) is read as the new one, with a warning."""
    values: dict = {}
    if name:
        try:
            spec = load_spec(kind, name)
        except (FileNotFoundError, ValueError) as exc:
            parser.error(str(exc))
        print(f"[{parser.prog}] {kind} spec: {spec['_path']}", file=sys.stderr)
        values.update(spec.get(table, {}))
        for old, new in (renamed or {}).items():
            if old in values:
                print(
                    f"warning: {spec['_path']}: key {old!r} is deprecated; call it {new!r}", file=sys.stderr
                )
                values.setdefault(new, values.pop(old))
    unknown = set(values) - fields
    if unknown:
        parser.error(f"{kind} spec {name!r} has unknown keys {sorted(unknown)}; known: {sorted(fields)}")
    values.update({k: v for k, v in flags.items() if v is not None})
    return values


SUITE_ENTRY_KEYS = frozenset({"env_kwargs", "variants", "eval_seeds"})
"""What a suite entry may hold: what code cannot know. Templates, horizon and subgoal names come
from the env class (``python -m hifvla_ms.envs list`` prints them)."""


def suite_entry(task_id: str, suite: str = "hifvla_suite") -> dict:
    """The suite's `[tasks."<task_id>"]` table ({} when the suite has none); unknown keys raise."""
    doc = load_spec("tasks", suite)
    entry = doc.get("tasks", {}).get(task_id, {})
    unknown = set(entry) - SUITE_ENTRY_KEYS
    if unknown:
        raise ValueError(
            f'{doc["_path"]}: [tasks."{task_id}"] has keys {sorted(unknown)}; a suite entry holds only '
            f"{sorted(SUITE_ENTRY_KEYS)} (templates, horizon and subgoals come from the env class)"
        )
    return entry


def resolve_task_key(key: str, suite: str = "hifvla_suite") -> tuple[str, dict]:
    """`Task-v1` or `Task-v1:variant` -> (task id, env kwargs from the suite, variant applied)."""
    from hifvla_ms.envs.registry import check_task_id

    task_id, _, variant = key.partition(":")
    check_task_id(task_id)
    spec = suite_entry(task_id, suite)
    kwargs = dict(spec.get("env_kwargs", {}))
    if variant:
        variants = spec.get("variants", {})
        if variant not in variants:
            raise ValueError(
                f"{task_id} has no variant {variant!r} in {find_spec('tasks', suite)}; known: {sorted(variants)}"
            )
        kwargs.update(variants[variant])
    return task_id, kwargs


def expand_task_keys(keys: str | list[str]) -> list[str]:
    """Task keys from a recipe or flag: `"all"` (alone) means every task of ours, in registry order."""
    keys = [keys] if isinstance(keys, str) else list(keys)
    if keys == ["all"]:
        from hifvla_ms.envs.registry import our_task_ids

        return our_task_ids()
    return keys


def task_file_stem(key: str) -> str:
    """File-name form of a task key: `Task-v1:variant` -> `Task-v1_variant`."""
    return key.replace(":", "_")
