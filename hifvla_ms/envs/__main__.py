"""`python -m hifvla_ms.envs list [--suite S]`: our tasks as the registry and the suite define them.

Prints a Markdown table (task id, horizon, subgoals, variants, expert, description) read from the
env classes, the expert registry and the suite, so no hand-kept table goes stale.
"""

from __future__ import annotations

import argparse
import sys

from hifvla_ms.envs.registry import our_task_ids, task_info
from hifvla_ms.experts import EXPERTS
from hifvla_ms.specs import suite_entry


def task_table(suite: str = "hifvla_suite") -> str:
    """Markdown table of every task of ours, one row each."""
    rows = [
        "| task | horizon | subgoals | variants | expert | seeds | description |",
        "|---|---|---|---|---|---|---|",
    ]
    for task_id in our_task_ids():
        info = task_info(task_id)
        entry = suite_entry(task_id, suite)
        variants = ", ".join(f"`{v}`" for v in entry.get("variants", {})) or "-"
        expert = EXPERTS[task_id].__name__ if task_id in EXPERTS else "-"
        subgoals = ", ".join(f"`{s}`" for s in info.subgoals) or "(set by env kwargs)"
        rows.append(
            f"| {task_id} | {info.max_episode_steps} | {subgoals} | {variants} | {expert} | "
            f"{len(entry.get('eval_seeds', []))} | {info.description} |"
        )
    return "\n".join(rows)


def build_parser() -> argparse.ArgumentParser:
    """The tool's subcommands and flags (each help says its default)."""
    parser = argparse.ArgumentParser(prog="python -m hifvla_ms.envs", description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="command", required=True)
    ls = sub.add_parser("list", help="print our tasks as a Markdown table")
    ls.add_argument(
        "--suite", default="hifvla_suite", help="task suite for variants and seeds (default: %(default)s)"
    )
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        print(task_table(args.suite))
    except (FileNotFoundError, ValueError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
