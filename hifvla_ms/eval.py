"""`python -m hifvla_ms.eval`: vectorized evaluation with confidence intervals and chain progress.

    python -m hifvla_ms.eval --policy expert|expert-memoryless|random|RUN_DIR/ckpt|ws://HOST:PORT|openpi://HOST:PORT
        --task T[,T...] | --suite tasks/<suite>.toml  [--protocol eval/<protocol>.toml]
        --episodes-per-task E --num-envs N --backend auto|cpu|gpu --seed S --out DIR
        [--video K] [--record] [--shard i/k] [--resume | --overwrite] [--max-error-rate 0.2] [--exact-reset]
        [--latency-mode sync|sim [--latency-ms X]]
        [--obs-map libero|droid|PATH] [--replan-steps K]      # openpi:// servers
        [--ray [ADDRESS] --ray-shards K --ray-retries R]   # shards as Ray actors (hifvla-ms[ray])
    python -m hifvla_ms.eval report DIR    # rebuild results.json/report.md from DIR/episodes.jsonl
    python -m hifvla_ms.eval compare DIR_A DIR_B [--metric success|subgoals>=K]
    python -m hifvla_ms.eval merge DIR... --out DIR [--force]

The pipeline is `hifvla_ms.evaluation.pipeline` (`evaluate`, `comparison_table`, `rebuild`,
`merge_dirs`); the flags, their defaults and help are the fields of its `EvalConfig`, which are
also the keys of a protocol's `[protocol]` table (a flag given wins over the protocol, the protocol
over the default).

Exit codes: 0 ok; 1 when policy or infrastructure errors ended more than --max-error-rate of the
episodes (the errors, grouped, are printed and in report.md); 2 for bad input, including a
--policy that cannot be built (it is built once before the run, so this fails at once).
"""

from __future__ import annotations

import argparse
import json
import shlex
import sys
from dataclasses import fields
from pathlib import Path

from hifvla_ms.evaluation.durable import OutputExistsError, ResumeMismatchError
from hifvla_ms.evaluation.pipeline import (
    EvalConfig,
    PolicyLoadError,
    comparison_table,
    evaluate,
    merge_dirs,
    rebuild,
)
from hifvla_ms.evaluation.results import ERROR_REASONS, ResultsError
from hifvla_ms.flags import HelpFormatter, flag_values, parser_for
from hifvla_ms.specs import merge_spec_and_flags

PROG = "python -m hifvla_ms.eval"


def build_parser() -> argparse.ArgumentParser:
    parser = parser_for(EvalConfig, PROG, __doc__, given_only=True)
    parser.add_argument(
        "--protocol",
        help="eval/<protocol>.toml or a name; its [protocol] table gives defaults (default: none)",
    )
    return parser


def parse_args(argv: list[str]) -> EvalConfig:
    parser = build_parser()
    args = parser.parse_args(argv)
    given = flag_values(EvalConfig, args, given_only=True)
    names = {f.name for f in fields(EvalConfig)}
    values = merge_spec_and_flags(parser, "eval", args.protocol, "protocol", names, given)
    if not values.get("policy"):
        parser.error("give --policy expert|expert-memoryless|random|CKPT|ws://HOST:PORT|openpi://HOST:PORT")
    cfg = EvalConfig(**{**values, "command": f"{PROG} " + shlex.join(argv)})
    try:
        cfg.check()
    except (ValueError, FileNotFoundError, RuntimeError) as exc:  # RuntimeError: Ray is not installed
        parser.error(str(exc))
    return cfg


def subcommand(argv: list[str]) -> int:
    """`report`, `compare` and `merge` (see the module docstring)."""
    name, rest = argv[0], argv[1:]
    p = argparse.ArgumentParser(prog=f"{PROG} {name}", formatter_class=HelpFormatter)
    if name == "report":
        p.description = "rebuild results.json, report.md and the plots of DIR from its episode record"
        p.add_argument("dir", type=Path, help="an evaluation folder")
        print(rebuild(p.parse_args(rest).dir))
    elif name == "compare":
        p.add_argument("a", type=Path, help="evaluation folder A")
        p.add_argument("b", type=Path, help="evaluation folder B")
        p.add_argument("--out", type=Path, help="also write the comparison as JSON here (default: none)")
        p.add_argument(
            "--metric",
            default="success",
            help="success (once) | subgoals>=K (at least K subgoals done) (default: %(default)s)",
        )
        a = p.parse_args(rest)
        cmp, table = comparison_table(a.a, a.b, a.metric)
        print(table)
        if a.out:
            a.out.write_text(json.dumps(cmp, indent=2))
    else:
        p.add_argument("dirs", type=Path, nargs="+", help="the shards' evaluation folders")
        p.add_argument("--out", type=Path, required=True, help="the merged folder (required)")
        p.add_argument(
            "--force",
            action="store_true",
            help="merge shards of different runs (policy/suite/backend/commit/image size/latency mode/exact reset/horizon; default: off)",
        )
        a = p.parse_args(rest)
        print(merge_dirs(a.dirs, a.out, force=a.force))
    return 0


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if argv[:1] in (["report"], ["compare"], ["merge"]):
        try:
            return subcommand(argv)
        except ResultsError as exc:
            print(f"error: {exc}", file=sys.stderr)
            return 2
    cfg = parse_args(argv)
    try:
        results = evaluate(cfg)
    except (OutputExistsError, ResumeMismatchError, PolicyLoadError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    o = results["overall"]
    print(
        f"overall success {o['success_once']:.1%} [{o['ci95'][0]:.1%}, {o['ci95'][1]:.1%}] over {o['episodes']} episodes"
    )
    for e in o["errors"]:
        print(f"  {e['count']} episode(s) ended as {e['reason']}: {e['detail']}")
    print(f"report: {cfg.out / 'report.md'}")
    if o["error_rate"] > cfg.max_error_rate:
        print(
            f"error: {o['error_rate']:.0%} of the episodes ended in {' or '.join(ERROR_REASONS)} "
            f"(more than --max-error-rate {cfg.max_error_rate:g}); the results are not a measure of the policy",
            file=sys.stderr,
        )
        return 1
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
