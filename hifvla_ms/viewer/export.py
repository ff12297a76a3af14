"""`export_html`: one self-contained, offline HTML page that plays an episode without a server.

The scene is recorded with viser's scene serializer (`server.get_scene_serializer()`): the meshes
once, then per step the batched body poses, the camera images (as images standing in the 3D
scene, since GUI panels are not recorded) and a step label, each followed by `insert_sleep(dt)`.
`StateSerializer.as_html()` inlines the recording (base64) into viser's client bundle, which ships
in the wheel as one HTML file, so the page makes no network requests; it has viser's playback bar.
"""

from __future__ import annotations

import socket
from pathlib import Path

from hifvla_ms.viewer.app import CONTROL_FPS, ViewerApp


def free_port(host: str = "127.0.0.1") -> int:
    with socket.socket() as s:
        s.bind((host, 0))
        return int(s.getsockname()[1])


def export_html(
    path: Path | str,
    episode: int | None,
    out: Path | str,
    grid: int = 1,
    fps: float = CONTROL_FPS,
    stride: int = 1,
) -> Path:
    """Write episode `episode` of `path` (and `grid - 1` neighbours) as a standalone page to `out`.

    `stride` > 1 records every stride-th step (smaller pages); playback keeps real time at `fps`.
    """
    app = ViewerApp(path, port=free_port(), episode=episode, grid=grid, camera_billboards=True, gui=False)
    try:
        out = Path(out)
        out.parent.mkdir(parents=True, exist_ok=True)
        serializer = app.server.get_scene_serializer()
        label = app.view.labels[0]
        title = label.text
        events = {e.step: e.label for e in app.events}
        last = ""
        for step in range(0, app.num_steps + 1, max(1, stride)):
            for s in range(max(0, step - stride + 1), step + 1):
                last = events.get(s, last)
            app.set_step(step)
            label.text = f"{title} · step {step}/{app.focus.length}" + (f" · {last}" if last else "")
            serializer.insert_sleep(max(1, stride) / fps)
        out.write_text(serializer.as_html(), encoding="utf-8")
        return out
    finally:
        app.close()
