"""`python -m hifvla_ms.collect`: scripted-expert demonstrations into a ManiSkill-compatible dataset.

    python -m hifvla_ms.collect --task PressButtonsInOrder-v1[,CoverAndStack-v1,...] | --recipe default
        --episodes-per-task N --num-envs K --backend auto|cpu|gpu --obs rgb|state --cameras base,hand
        --image-size 256 --motion mpeg4|h264|blockmatch|none --seed S --out DIR
        [--resume] [--keep-failed] [--policy expert|random] [--exact-reset] [--ray [ADDRESS] --ray-shards K]

The pipeline is `hifvla_ms.collection.collect`; the flags, their defaults and help are the fields
of its `CollectConfig`, which are also the keys of a recipe's `[collect]` table (a flag given wins
over the recipe, the recipe over the default). Exit 0 when every task kept its count, 1 when one
fell short (what was kept is written), 2 for bad input.
"""

from __future__ import annotations

import sys
from dataclasses import fields

from hifvla_ms.collection.pipeline import RENAMED_KEYS, CollectConfig, collect, format_summary, short_tasks
from hifvla_ms.flags import flag_values, parser_for, warn_deprecated
from hifvla_ms.specs import merge_spec_and_flags


def build_parser():
    parser = parser_for(CollectConfig, "python -m hifvla_ms.collect", __doc__, given_only=True)
    parser.add_argument(
        "--recipe",
        help="collectors/<name>.toml or a path; its [collect] table gives the defaults (default: none)",
    )
    return parser


def parse_args(argv: list[str] | None = None) -> CollectConfig:
    parser = build_parser()
    args = parser.parse_args(argv)
    warn_deprecated(sys.argv[1:] if argv is None else argv)
    if not args.recipe and not args.tasks:
        parser.error("give --task T[,T...] or --recipe NAME (e.g. --recipe default)")
    given = flag_values(CollectConfig, args, given_only=True)
    names = {f.name for f in fields(CollectConfig)}
    cfg = CollectConfig(
        **merge_spec_and_flags(parser, "collectors", args.recipe, "collect", names, given, RENAMED_KEYS)
    )
    try:
        cfg.validate()
    except (ValueError, RuntimeError) as exc:  # UnknownTaskError lists the known ids; Ray missing
        parser.error(str(exc))
    return cfg


def main(argv: list[str] | None = None) -> int:
    cfg = parse_args(argv)
    try:
        summary = collect(cfg)
    except FileExistsError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    print(format_summary(summary))
    print(
        f"dataset: {cfg.out}/  (summary: {cfg.out / 'summary.json'}; check it with "
        f"`python -m hifvla_ms.data validate {cfg.out}`)"
    )
    short = [t for t in short_tasks(summary) if t in cfg.tasks]
    if short:
        print(
            f"error: kept fewer episodes than requested for {', '.join(short)} (the episodes kept are in "
            f"{cfg.out}); raise max_attempts_factor, check the policy, or continue with --resume",
            file=sys.stderr,
        )
        return 1
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
