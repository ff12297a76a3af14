"""Viewer responsiveness with 1 vs 16 episodes side by side (batched meshes).

Times, server-side, what a timeline move costs: `ViewerApp.set_step` (every body's batched poses
plus the camera panel) for each step of the shown episodes, and the one-off cost of showing the
grid (replaying every episode's recorded states into poses). A step update well under 50 ms keeps
playback at the 20 Hz control rate. Needs a dataset with at least 16 episodes of one task, e.g.

    python -m hifvla_ms.collect --task PressButtonsInOrder-v1 --episodes-per-task 20 --num-envs 2 --image-size 128 --cameras base --out /tmp/pb20
    .venv/bin/python benchmarks/viewer_grid.py /tmp/pb20
"""

from __future__ import annotations

import argparse
import socket
import statistics
import time
from pathlib import Path

from hifvla_ms.viewer.app import ViewerApp


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("path", type=Path)
    parser.add_argument("--grids", default="1,16")
    args = parser.parse_args()
    rows = []
    for grid in (int(g) for g in args.grids.split(",")):
        t0 = time.perf_counter()
        app = ViewerApp(args.path, port=free_port(), episode=0, grid=grid)
        show_s = time.perf_counter() - t0
        try:
            times = []
            for step in range(app.num_steps + 1):
                t = time.perf_counter()
                app.set_step(step)
                times.append(time.perf_counter() - t)
            times.sort()
            rows.append(
                (
                    grid,
                    len(app.shown),
                    show_s,
                    statistics.median(times) * 1e3,
                    times[int(0.95 * len(times))] * 1e3,
                )
            )
        finally:
            app.close()
    print(f"\n{args.path}: server-side cost of the viewer")
    print(f"{'grid':>4} {'episodes':>8} {'open s':>7} {'step p50 ms':>11} {'step p95 ms':>11} {'max fps':>8}")
    for grid, shown, show_s, p50, p95 in rows:
        print(f"{grid:>4} {shown:>8} {show_s:>7.1f} {p50:>11.2f} {p95:>11.2f} {1000 / p95:>8.0f}")
    if len(rows) > 1:
        print(f"16-episode step cost vs 1 episode (p50): {rows[-1][3] / rows[0][3]:.2f}x")


if __name__ == "__main__":
    main()
