"""`python -m hifvla_ms.serve`: serve a policy over websocket to our evaluator and to openpi clients.

python -m hifvla_ms.serve --policy RUN_DIR|expert|random [--task T] --host 127.0.0.1 --port 8000
python -m hifvla_ms.eval --policy ws://127.0.0.1:8000 --task T ...        (our batched protocol)
openpi_client.websocket_client_policy.WebsocketClientPolicy("127.0.0.1", 8000)  (openpi's protocol)

Protocol: hifvla_ms/policies/protocol.py; server and its flags (`ServeConfig`):
hifvla_ms/evaluation/server.py. Exit 0 when stopped (Ctrl-C), 2 for bad input.
"""

from __future__ import annotations

import contextlib
import sys

from hifvla_ms.evaluation.server import ServeConfig, server_for
from hifvla_ms.flags import flag_values, parser_for


def build_parser():
    return parser_for(ServeConfig, "python -m hifvla_ms.serve", __doc__)


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    cfg = ServeConfig(**flag_values(ServeConfig, parser.parse_args(argv)))
    try:
        cfg.check()
    except ValueError as exc:
        parser.error(str(exc))
    try:
        server = server_for(cfg)
    except (FileNotFoundError, ValueError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2

    def ready() -> None:
        print(
            f"serving {server.metadata['policy_id']} on ws://{cfg.host}:{server.port} (Ctrl-C to stop)",
            flush=True,
        )

    with contextlib.suppress(KeyboardInterrupt):
        server.serve_forever(on_ready=ready)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
