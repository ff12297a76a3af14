"""Episode viewer (viser): 3D replay of recorded env states, timeline, episode browser, cameras.

- `ViewerApp(path, host, port, episode, grid)`: replay server; `.set_step(k)`, `.node_poses()`,
  `.jump_to_next_event()`, `.show_episode(i)`.
- `LiveViewer(task, seed, policy, host, port)`: runs a policy and shows it as it steps.
- `export_html(path, episode, out)`: one self-contained offline page that plays the episode.
- `list_episodes(path)`, `load_episode(ref)`: the data side; `ViewerInputError` for bad input.

The CLI is `python -m hifvla_ms.view` (a thin layer over these).
"""

from hifvla_ms.viewer.app import ViewerApp
from hifvla_ms.viewer.data import (
    FORESIGHT_KEY,
    EpisodeRef,
    Event,
    ViewerInputError,
    list_episodes,
    load_episode,
)
from hifvla_ms.viewer.export import export_html
from hifvla_ms.viewer.live import LiveViewer

__all__ = [
    "FORESIGHT_KEY",
    "EpisodeRef",
    "Event",
    "LiveViewer",
    "ViewerApp",
    "ViewerInputError",
    "export_html",
    "list_episodes",
    "load_episode",
]
