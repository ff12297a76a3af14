"""`python -m hifvla_ms.train`: behaviour cloning (and optional DAgger) of a registered policy type.

    python -m hifvla_ms.train --data DIR [DIR ...] --out RUN_DIR --model hif|markov|framestack
        --history 8 --chunk 8 --steps N --batch-size B [--resume] [--seed S] [--cameras base]
        [--no-foresight] [--history-at-input] [--dim 64 --layers 2 ...]
        [--dagger --task T --num-envs K --dagger-rounds R --dagger-steps S --dagger-frames F]

The pipeline is `hifvla_ms.training.pipeline.train`; the flags, their defaults and help are the
fields of its `TrainConfig`. Exit 0 on success, 2 for bad input (unreadable data, an --out that
holds a run, a motion source that differs from the checkpoint's).
"""

from __future__ import annotations

import sys

from hifvla_ms.flags import flag_values, parser_for, warn_deprecated
from hifvla_ms.training.pipeline import TrainConfig, train


def build_parser():
    return parser_for(TrainConfig, "python -m hifvla_ms.train", __doc__)


def parse_args(argv: list[str] | None = None) -> TrainConfig:
    parser = build_parser()
    cfg = TrainConfig(**flag_values(TrainConfig, parser.parse_args(argv)))
    warn_deprecated(sys.argv[1:] if argv is None else argv)
    try:
        cfg.check()
    except ValueError as exc:
        parser.error(str(exc))
    return cfg


def main(argv: list[str] | None = None) -> int:
    from hifvla_ms.data.validate import DatasetError
    from hifvla_ms.policies.checkpoint import CheckpointError
    from hifvla_ms.training.data import MotionSourceMismatch

    cfg = parse_args(argv)
    try:
        ckpt = train(cfg)
    except (MotionSourceMismatch, DatasetError, CheckpointError, FileExistsError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    print(f"checkpoint: {ckpt}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
