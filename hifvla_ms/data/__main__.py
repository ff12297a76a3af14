"""`python -m hifvla_ms.data inspect|validate|repair PATH`.

inspect   print a dataset's contents (episodes, success, shapes, dtypes, attributes)
validate  check integrity: shapes, dtypes, seeds, JSON/H5 agreement; exit 1 with the problems
repair    rebuild <task>.h5 from the consolidated file and the episode shards of a crashed run
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from hifvla_ms.data.validate import DatasetError, inspect_dataset, repair_dataset, validate_dataset


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="python -m hifvla_ms.data",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument("command", choices=("inspect", "validate", "repair"))
    parser.add_argument("path", type=Path, help="a <task>.h5 file or a collection folder")
    args = parser.parse_args(argv)
    if not args.path.exists():
        parser.error(f"{args.path} does not exist (give a <task>.h5 file or a collection folder)")
    try:
        if args.command == "inspect":
            print(inspect_dataset(args.path))
            return 0
        if args.command == "repair":
            for line in repair_dataset(args.path):
                print(line)
            return 0
        problems, warnings = validate_dataset(args.path)
    except DatasetError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 1
    for w in warnings:
        print(f"warning: {w}")
    for p in problems:
        print(f"problem: {p}", file=sys.stderr)
    if problems:
        print(f"INVALID: {len(problems)} problem(s) in {args.path}", file=sys.stderr)
        return 1
    print(f"OK: {args.path}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
