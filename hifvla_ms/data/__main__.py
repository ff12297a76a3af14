"""`python -m hifvla_ms.data inspect|validate|repair|replay|export-lerobot PATH`.

inspect         print a dataset's contents (episodes, success, shapes, dtypes, attributes)
validate        check integrity: shapes, dtypes, seeds, JSON/H5 agreement; exit 1 with the problems
repair          rebuild <task>.h5 from the consolidated file and the episode shards of a crashed run
replay          replay FILE with ManiSkill's replay tool (recorded env states; --save-video for MP4s;
                any other ManiSkill flag after `--`, e.g. `-- -o pointcloud -c pd_joint_delta_pos`)
export-lerobot  write DIR as a LeRobot v3.0 dataset: --out OUT [--repo-id NAME]

Exit codes: 0 ok, 1 the run failed (invalid dataset), 2 bad input.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from hifvla_ms.data.validate import DatasetError, inspect_dataset, repair_dataset, validate_dataset


def build_parser() -> argparse.ArgumentParser:
    """The tool's flags (each help says its default)."""
    parser = argparse.ArgumentParser(
        prog="python -m hifvla_ms.data",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument("command", choices=("inspect", "validate", "repair", "replay", "export-lerobot"))
    parser.add_argument("path", type=Path, help="a <task>.h5 file or a collection folder")
    parser.add_argument(
        "--out",
        type=Path,
        help="export-lerobot: the new dataset folder (default: none; export-lerobot requires it)",
    )
    parser.add_argument(
        "--repo-id", help="export-lerobot: the dataset's name (default: the --out folder name)"
    )
    parser.add_argument(
        "--save-video", action="store_true", help="replay: also write MP4s of the replay (default: off)"
    )
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    argv = list(sys.argv[1:] if argv is None else argv)
    extra = argv[argv.index("--") + 1 :] if "--" in argv else []
    args = parser.parse_args(argv[: argv.index("--")] if "--" in argv else argv)
    if extra and args.command != "replay":
        parser.error("flags after `--` go to ManiSkill's replay tool: only with `replay`")
    if args.command == "export-lerobot" and args.out is None:
        parser.error("export-lerobot needs --out OUT")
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
        if args.command == "replay":
            from hifvla_ms.data.replay import replay

            replay(args.path, save_video=args.save_video, extra=tuple(extra))
            return 0
        if args.command == "export-lerobot":
            from hifvla_ms.data.lerobot import export_lerobot

            info = export_lerobot(args.path, args.out, repo_id=args.repo_id)
            print(
                f"wrote {args.out}: LeRobot {info['codebase_version']}, {info['total_episodes']} episodes, "
                f"{info['total_frames']} frames at {info['fps']} fps, {info['total_tasks']} task strings"
            )
            return 0
        problems, warnings = validate_dataset(args.path)
    except FileExistsError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    except DatasetError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2 if args.command in ("replay", "export-lerobot") else 1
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
