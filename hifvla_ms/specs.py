"""Find the user-editable specs (`tasks/`, `collectors/`, `eval/`) in the checkout or the wheel.

A spec argument may be a path (used as is), or a bare name such as `default` that is looked up in
`./<kind>/` first (the user's working copy) and then in the copies shipped inside the package.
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
    if given.suffix == ".toml" and given.exists():
        return given
    stem = given.stem if given.suffix == ".toml" else given.name
    candidates = [Path.cwd() / kind / f"{stem}.toml", PACKAGED / kind / f"{stem}.toml"]
    for c in candidates:
        if c.exists():
            return c
    available = sorted(
        {p.stem for d in (Path.cwd() / kind, PACKAGED / kind) if d.exists() for p in d.glob("*.toml")}
    )
    raise FileNotFoundError(
        f"no {kind} spec {name!r}; looked in {[str(c) for c in candidates]}. Available: {available}"
    )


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
    parser, kind: str, name: str | None, table: str, fields: set[str], flags: dict
) -> dict:
    """Values for a CLI config: the spec's `[table]` (when `name` is given) overlaid by the flags that
    were set (not None). Unknown spec keys and unreadable specs are argparse errors naming the fix."""
    values: dict = {}
    if name:
        try:
            values.update(load_spec(kind, name).get(table, {}))
        except (FileNotFoundError, ValueError) as exc:
            parser.error(str(exc))
    unknown = set(values) - fields
    if unknown:
        parser.error(f"{kind} spec {name!r} has unknown keys {sorted(unknown)}; known: {sorted(fields)}")
    values.update({k: v for k, v in flags.items() if v is not None})
    return values


def resolve_task_key(key: str, suite: str = "hifvla_suite") -> tuple[str, dict]:
    """`Task-v1` or `Task-v1:variant` -> (task id, env kwargs from the suite, variant applied)."""
    from hifvla_ms.envs.registry import check_task_id

    task_id, _, variant = key.partition(":")
    check_task_id(task_id)
    doc = load_spec("tasks", suite)
    spec = doc.get("tasks", {}).get(task_id, {})
    kwargs = dict(spec.get("env_kwargs", {}))
    if variant:
        variants = spec.get("variants", {})
        if variant not in variants:
            raise ValueError(
                f"{task_id} has no variant {variant!r} in {doc['_path']}; known: {sorted(variants)}"
            )
        kwargs.update(variants[variant])
    return task_id, kwargs


def task_file_stem(key: str) -> str:
    """File-name form of a task key: `Task-v1:variant` -> `Task-v1_variant`."""
    return key.replace(":", "_")
