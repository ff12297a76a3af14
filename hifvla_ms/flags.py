"""Command-line flags made from a config dataclass: one spelling, one default, one help text.

A CLI's config dataclass declares each of its flags once, as a field made with `flag(...)`:

    steps: int = flag(1000, help="gradient steps of the offline phase")

`add_flags(parser, Config)` adds `--steps` with the type read from the annotation (`X | None`,
`list[X]`, `Literal[...]`, `bool`), the choices of a `Literal` or of `choices=` (a callable is read
when the parser is built, so registries fill it), and the help text with "(default: 1000)"
appended; `flag_values(Config, namespace)` reads them back as constructor kwargs. A field made
with plain `field()` is not a flag (programmatic use only). Invariants:

- the flag is `--` + the field name with `_` -> `-`, unless `name=` says otherwise (`tasks` is
  `--task`); `aliases=` are equal spellings, `deprecated=` old ones that still work and warn;
- the default lives only in the dataclass. With `given_only=True` (CLIs whose spec file, a
  recipe or a protocol, sits between the dataclass and the flags) every flag parses to None when
  not given, so "not given" is visible to `specs.merge_spec_and_flags`, and the help still shows
  the dataclass default.

Hand-rolled rather than tyro (installed with ManiSkill): the CLIs keep argparse's error contract
(exit 2 with an `error:` line naming the fix, which their tests and users rely on), comma lists
(`--task A,B`), registry-filled choices and the spec-merged defaults above, in ~150 lines.
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
import types
import typing
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any, Literal

FLAG = "hifvla_ms.flag"  # the key of a flag's `FlagSpec` in its field's metadata

# Choices that several CLIs share, spelled once: `--backend` picks the simulator (`auto`: the GPU
# where one is present), `--device` where a checkpoint's network runs (`auto`: CUDA where present).
Backend = Literal["auto", "cpu", "gpu"]
Device = Literal["auto", "cpu", "cuda"]


@dataclasses.dataclass(frozen=True)
class FlagSpec:
    help: str
    name: str | None = None  # the flag's spelling when it is not --field-name
    choices: Sequence | Callable[[], Sequence] | None = None
    aliases: tuple[str, ...] = ()
    deprecated: tuple[str, ...] = ()
    parse: Callable[[str], Any] | None = None  # converts the text; default: from the annotation
    comma: bool = False  # a list given as A,B,C (else space-separated values)
    required: bool = False  # the CLI needs it although the dataclass has a default
    positional: bool = False  # an optional positional argument (nargs="?") instead of --name
    show: Callable[[Any], str] | None = None  # how the help prints the default
    argparse: dict = dataclasses.field(default_factory=dict)  # e.g. nargs="?", const=..., metavar=...


def flag(
    default: Any = dataclasses.MISSING,
    *,
    help: str,
    default_factory: Callable[[], Any] | Any = dataclasses.MISSING,
    **spec: Any,
) -> Any:
    """A dataclass field that is also a command-line flag (see the module docstring)."""
    argparse_kw = {k: spec.pop(k) for k in ("nargs", "const", "metavar") if k in spec}
    meta = {FLAG: FlagSpec(help=help, argparse=argparse_kw, **spec)}
    return dataclasses.field(default=default, default_factory=default_factory, metadata=meta)


class HelpFormatter(argparse.RawDescriptionHelpFormatter):
    """Keeps the module docstring's layout in `--help`."""


def _unwrap_optional(tp: Any) -> Any:
    if typing.get_origin(tp) in (typing.Union, types.UnionType):
        args = [a for a in typing.get_args(tp) if a is not type(None)]
        if len(args) == 1:
            return args[0]
    return tp


def _default_of(f: dataclasses.Field) -> Any:
    if f.default is not dataclasses.MISSING:
        return f.default
    if f.default_factory is not dataclasses.MISSING:
        return f.default_factory()
    return dataclasses.MISSING


def _show(value: Any) -> str:
    if value is None:
        return "none"
    if isinstance(value, bool):
        return "on" if value else "off"
    if isinstance(value, list | tuple):
        return ",".join(map(str, value)) if value else "none"
    return str(value)


def flag_names(spec: FlagSpec, field_name: str) -> list[str]:
    """Every spelling of a flag, its own first."""
    return [spec.name or "--" + field_name.replace("_", "-"), *spec.aliases, *spec.deprecated]


def flag_fields(cls: type) -> list[tuple[dataclasses.Field, FlagSpec]]:
    """The fields of config dataclass `cls` that are flags: its own in declaration order, then the
    ones it inherits (shared option groups such as `RayOptions` come last in `--help`)."""
    own = set(cls.__dict__.get("__annotations__", {}))
    flags = [(f, f.metadata[FLAG]) for f in dataclasses.fields(cls) if FLAG in f.metadata]
    return [x for x in flags if x[0].name in own] + [x for x in flags if x[0].name not in own]


def add_flags(parser: argparse.ArgumentParser, cls: type, *, given_only: bool = False) -> None:
    """Add one argparse option per `flag(...)` field of `cls` (see the module docstring)."""
    hints = typing.get_type_hints(cls)
    for f, spec in flag_fields(cls):
        tp = _unwrap_optional(hints[f.name])
        default = _default_of(f)
        kw: dict[str, Any] = dict(dest=f.name, **spec.argparse)
        if tp is bool:
            kw["action"] = argparse.BooleanOptionalAction if default is True else "store_true"
        else:
            elem, is_list = tp, typing.get_origin(tp) is list
            if is_list:
                elem = _unwrap_optional(typing.get_args(tp)[0])
            choices = spec.choices() if callable(spec.choices) else spec.choices
            if typing.get_origin(elem) is Literal:
                choices, elem = typing.get_args(elem), type(typing.get_args(elem)[0])
            convert = spec.parse or (Path if elem is Path else elem)
            if is_list and spec.comma and spec.parse is None:
                kw["type"] = lambda text, c=convert: [c(x) for x in text.split(",") if x]
            else:
                kw["type"] = convert
                if is_list and spec.parse is None:
                    kw["nargs"] = "+"
            if choices is not None:
                if is_list and spec.comma:  # argparse checks choices on the whole list; check items
                    kw["type"] = _checked_items(kw["type"], tuple(choices), flag_names(spec, f.name)[0])
                else:
                    kw["choices"] = tuple(choices)
        if spec.required:
            kw["required"] = True
            shown = "required"
        else:
            shown = "default: " + (spec.show or _show)(default)
        kw["default"] = None if given_only else default
        if "choices" not in kw and kw.get("action") is None:
            kw.setdefault("metavar", flag_names(spec, f.name)[0].lstrip("-").replace("-", "_").upper())
        old = "".join(f"; {name} is its old spelling" for name in spec.deprecated)
        kw["help"] = f"{spec.help} ({shown}{old})"
        if spec.positional:
            del kw["dest"]
            kw.pop("metavar", None)
            parser.add_argument(f.name, nargs="?", **kw)
            continue
        parser.add_argument(*flag_names(spec, f.name), **kw)
        for old in spec.deprecated:
            _DEPRECATED[old] = flag_names(spec, f.name)[0]


def _checked_items(convert: Callable, choices: tuple, name: str) -> Callable[[str], list]:
    def check(text: str) -> list:
        items = convert(text)
        bad = [x for x in items if x not in choices]
        if bad:
            raise argparse.ArgumentTypeError(f"{name}: {bad} not among {list(choices)}")
        return items

    return check


_DEPRECATED: dict[str, str] = {}  # old spelling -> its flag, for the warning


def warn_deprecated(argv: Sequence[str]) -> None:
    """Say on stderr which old spellings in `argv` to replace (they still work)."""
    for token in argv:
        old = token.split("=", 1)[0]
        if old in _DEPRECATED:
            print(f"warning: {old} is deprecated; use {_DEPRECATED[old]}", file=sys.stderr)


def flag_values(cls: type, namespace: argparse.Namespace, *, given_only: bool = False) -> dict:
    """Constructor kwargs of `cls` from parsed flags; with `given_only`, only the flags given."""
    values = {f.name: getattr(namespace, f.name) for f, _ in flag_fields(cls)}
    return {k: v for k, v in values.items() if v is not None} if given_only else values


def parser_for(cls: type, prog: str, description: str | None, *, given_only: bool = False):
    """An `ArgumentParser` whose options are the flags of `cls`."""
    parser = argparse.ArgumentParser(prog=prog, description=description, formatter_class=HelpFormatter)
    add_flags(parser, cls, given_only=given_only)
    return parser


__all__ = [
    "Backend",
    "Device",
    "FlagSpec",
    "HelpFormatter",
    "add_flags",
    "flag",
    "flag_fields",
    "flag_names",
    "flag_values",
    "parser_for",
    "warn_deprecated",
]
