"""`python -m hifvla_ms.view`: browse recorded episodes in 3D, or watch a policy run live (viser).

    python -m hifvla_ms.view PATH [--episode I] [--grid N] [--host 127.0.0.1 --port 8080]
    python -m hifvla_ms.view PATH [--episode I] --export OUT.html       # one offline page, no server
    python -m hifvla_ms.view PATH [--episode I] [--step K] --screenshot OUT.png   # headless Chromium
    python -m hifvla_ms.view --task PressButtonsInOrder-v1 --seed S [--policy expert|random]   # live

PATH is a dataset `<task>.h5`, a collection folder, or an evaluation folder whose `rollouts/`
holds datasets in the same format. Episode indices run over all files of PATH (see
`hifvla_ms.viewer.data`). Bad input exits with status 2 and a message.
"""

from __future__ import annotations

import sys
from dataclasses import dataclass
from pathlib import Path

from hifvla_ms.flags import flag, flag_values, parser_for
from hifvla_ms.motion import MOTION_SOURCES


@dataclass
class ViewConfig:
    path: Path | None = flag(
        None,
        positional=True,
        help="dataset .h5, collection folder or eval DIR",
        show=lambda _: "none: live mode",
    )
    episode: int | None = flag(None, help="episode index in PATH", show=lambda _: "0")
    grid: int = flag(1, help="episodes of the same task shown side by side (<= 16)")
    host: str = flag("127.0.0.1", help="bind address (loopback: this machine only)")
    port: int = flag(8080, help="TCP port (0: any free port)")
    export: Path | None = flag(None, metavar="OUT.html", help="write a standalone page and exit")
    screenshot: Path | None = flag(None, metavar="OUT.png", help="save a headless screenshot and exit")
    step: int = flag(0, help="step shown by --screenshot")
    task: str | None = flag(None, help="live mode: task id to run")
    seed: int = flag(0, help="live mode: first episode seed")
    policy: str = flag("expert", choices=("expert", "random"), help="live mode policy")
    motion: str = flag("mpeg4", choices=lambda: sorted(MOTION_SOURCES), help="live mode motion source")


def build_parser():
    return parser_for(ViewConfig, "python -m hifvla_ms.view", __doc__)


def parse_args(argv: list[str] | None = None) -> ViewConfig:
    parser = build_parser()
    args = ViewConfig(**flag_values(ViewConfig, parser.parse_args(argv)))
    if (args.path is None) == (args.task is None):
        parser.error("give a dataset PATH, or --task T for live mode (not both)")
    if args.task and (args.export or args.screenshot or args.episode is not None):
        parser.error("--export, --screenshot and --episode need a dataset PATH, not --task")
    return args


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    from hifvla_ms.viewer import LiveViewer, ViewerApp, ViewerInputError, export_html

    try:
        if args.task:
            app = LiveViewer(
                args.task,
                seed=args.seed,
                policy=args.policy,
                host=args.host,
                port=args.port,
                motion=args.motion,
            )
        elif args.export:
            out = export_html(args.path, args.episode, args.export, grid=args.grid)
            print(f"wrote {out} ({out.stat().st_size / 1e6:.1f} MB): open it in a browser, no server needed")
            return 0
        else:
            app = ViewerApp(args.path, host=args.host, port=args.port, episode=args.episode, grid=args.grid)
    except ViewerInputError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    if args.screenshot:
        from hifvla_ms.viewer.browser import screenshot_app

        try:
            app.set_step(args.step)
            print(f"wrote {screenshot_app(app, args.screenshot)}")
        finally:
            app.close()
        return 0
    print(f"viewer at http://{args.host}:{app.server.get_port()}  (Ctrl-C to stop)")
    app.serve_forever()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
