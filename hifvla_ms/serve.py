"""`python -m hifvla_ms.serve`: serve a policy over websocket (protocol in hifvla_ms.evaluation.remote).

python -m hifvla_ms.serve --policy RUN_DIR|expert|random [--task T] --host 127.0.0.1 --port 8000
python -m hifvla_ms.eval --policy ws://127.0.0.1:8000 --task T ...
"""

from __future__ import annotations

import argparse
import contextlib
import sys

from hifvla_ms.evaluation.remote import DEFAULT_MAX_MESSAGE_BYTES, PolicyServer


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="python -m hifvla_ms.serve",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument("--policy", required=True, help="a checkpoint path, or expert | random")
    parser.add_argument("--task", help="task id (needed for the scripted expert)")
    parser.add_argument("--host", default="127.0.0.1", help="bind address (default loopback only)")
    parser.add_argument("--port", type=int, default=8000)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument(
        "--device",
        choices=("auto", "cpu", "cuda"),
        default="auto",
        help="where a checkpoint runs (auto: CUDA where present)",
    )
    parser.add_argument("--max-message-mb", type=float, default=DEFAULT_MAX_MESSAGE_BYTES / 2**20)
    args = parser.parse_args(argv)
    if args.policy == "expert" and not args.task:
        parser.error("--policy expert needs --task")
    from hifvla_ms.eval import policy_factory

    try:
        factory = policy_factory(args.policy, args.task, args.seed, args.device)
        server = PolicyServer(
            factory, host=args.host, port=args.port, max_message_bytes=int(args.max_message_mb * 2**20)
        )
    except (FileNotFoundError, ValueError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2

    def ready() -> None:
        print(
            f"serving {server.metadata['policy_id']} on ws://{args.host}:{server.port} (Ctrl-C to stop)",
            flush=True,
        )

    with contextlib.suppress(KeyboardInterrupt):
        server.serve_forever(on_ready=ready)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
