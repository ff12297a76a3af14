"""`python -m hifvla_ms.serve`: serve a policy over websocket to our evaluator and to openpi clients.

python -m hifvla_ms.serve --policy RUN_DIR|expert|random [--task T] --host 127.0.0.1 --port 8000
python -m hifvla_ms.eval --policy ws://127.0.0.1:8000 --task T ...        (our batched protocol)
openpi_client.websocket_client_policy.WebsocketClientPolicy("127.0.0.1", 8000)  (openpi's protocol)

Protocols: hifvla_ms/evaluation/protocol.py; server: hifvla_ms/evaluation/server.py.
"""

from __future__ import annotations

import argparse
import contextlib
import os
import sys

from hifvla_ms.evaluation.protocol import DEFAULT_MAX_MESSAGE_BYTES
from hifvla_ms.evaluation.server import PolicyServer, ServerLimits
from hifvla_ms.policies.checkpoint import resolve_device
from hifvla_ms.policies.registry import policy_builder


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
    limits = ServerLimits()
    parser.add_argument("--max-message-mb", type=float, default=DEFAULT_MAX_MESSAGE_BYTES / 2**20)
    parser.add_argument("--max-num-envs", type=int, default=limits.max_num_envs)
    parser.add_argument("--max-sessions-per-connection", type=int, default=limits.max_sessions_per_connection)
    parser.add_argument("--max-connections", type=int, default=limits.max_connections)
    parser.add_argument(
        "--api-key",
        default=os.environ.get("HIFVLA_API_KEY"),
        help="require 'Authorization: Api-Key KEY' (openpi's client header); default $HIFVLA_API_KEY",
    )
    args = parser.parse_args(argv)
    if args.policy == "expert" and not args.task:
        parser.error("--policy expert needs --task")
    if min(args.max_num_envs, args.max_sessions_per_connection, args.max_connections) < 1:
        parser.error("--max-num-envs, --max-sessions-per-connection and --max-connections must be >= 1")
    try:
        kwargs = {"seed": args.seed} if args.policy in ("expert", "random") else {}
        if "://" not in args.policy and args.policy not in ("expert", "random"):
            kwargs["device"] = resolve_device(args.device)
        server = PolicyServer(
            policy_builder(args.policy, args.task, **kwargs),
            host=args.host,
            port=args.port,
            limits=ServerLimits(
                max_num_envs=args.max_num_envs,
                max_sessions_per_connection=args.max_sessions_per_connection,
                max_connections=args.max_connections,
                max_message_bytes=int(args.max_message_mb * 2**20),
                api_key=args.api_key or None,
            ),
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
