"""`ViewerApp`: a viser server that replays recorded episodes (3D scene, timeline, browser, cameras).

Poses come from the recorded env states, replayed once per episode through the task's env
(`TaskScene.replay`) and cached, so moving the step slider only sends new batched poses.
"""

from __future__ import annotations

import threading
import time
from pathlib import Path

import numpy as np
import viser

from hifvla_ms.viewer.data import (
    EpisodeData,
    EpisodeRef,
    Event,
    ViewerInputError,
    list_episodes,
    load_episode,
    next_event_step,
)
from hifvla_ms.viewer.panel import camera_image
from hifvla_ms.viewer.scene import TaskScene
from hifvla_ms.viewer.view3d import SceneView

CONTROL_FPS = 20  # ManiSkill's default control frequency: 1x speed plays steps at this rate
SPEEDS = ("0.25x", "0.5x", "1x", "2x", "4x")
OUTCOMES = ("all", "success", "failure")
MAX_GRID = 16
NO_EVENT = "(jump to an event)"

_SCENES: dict[tuple[str, str], TaskScene] = {}  # built once per process: building costs seconds


def task_scene(env_id: str, env_kwargs: dict) -> TaskScene:
    """The cached `TaskScene` of a task (env kwargs that change the scene are part of the key)."""
    key = (env_id, repr(sorted((k, repr(v)) for k, v in env_kwargs.items() if k not in _RENDER_ONLY)))
    if key not in _SCENES:
        _SCENES[key] = TaskScene(env_id, env_kwargs)
    return _SCENES[key]


_RENDER_ONLY = ("obs_mode", "render_mode", "sensor_configs", "sim_backend", "num_envs", "render_backend")


def check_episode_index(refs: list[EpisodeRef], episode: int | None, path: Path | str) -> int:
    if episode is None:
        return 0
    if not 0 <= episode < len(refs):
        raise ViewerInputError(
            f"--episode {episode} is out of range: {path} holds {len(refs)} episode(s), indices 0..{len(refs) - 1}"
        )
    return episode


class ServedViewer:
    """What the replay and live viewers share: a viser server, a scene view and a background thread."""

    server: viser.ViserServer
    view: SceneView
    _stop: threading.Event
    _thread: threading.Thread

    def node_poses(self) -> dict[str, np.ndarray]:
        """Server-side poses of every body node: name -> float32 [episodes shown, 7] (p, wxyz)."""
        return self.view.node_poses()

    def serve_forever(self) -> None:
        """Block until Ctrl-C, then shut down."""
        try:
            while True:
                time.sleep(1.0)
        except KeyboardInterrupt:
            pass
        finally:
            self.close()

    def close(self) -> None:
        self._stop.set()
        self._thread.join(timeout=5)
        self.server.stop()
        self._release()

    def _release(self) -> None:
        """Free what a subclass holds beyond the server (e.g. a live env)."""


class ViewerApp(ServedViewer):
    """Replay viewer for a dataset file, collection folder or evaluation folder.

    `episode` picks the episode in focus (global index, see `hifvla_ms.viewer.data`); `grid`
    episodes of the same task and outcome filter are shown side by side (at most 16).
    `camera_billboards=True` also places the camera panel images in the 3D scene (used by the
    HTML export, where GUI panels are not recorded).
    """

    def __init__(
        self,
        path: Path | str,
        host: str = "127.0.0.1",
        port: int = 8080,
        episode: int | None = None,
        grid: int = 1,
        camera_billboards: bool = False,
        gui: bool = True,
    ):
        self.path = Path(path)
        self.refs = list_episodes(self.path)
        first = check_episode_index(self.refs, episode, self.path)
        self.grid = int(np.clip(grid, 1, MAX_GRID))
        self.camera_billboards = camera_billboards
        self._lock = threading.RLock()
        self._data: dict[int, EpisodeData] = {}
        self._poses: dict[int, np.ndarray] = {}
        self.view: SceneView | None = None
        self.focus: EpisodeRef = self.refs[first]
        self.shown: list[EpisodeRef] = []
        self.step = 0
        self.playing = False
        self.speed = 1.0
        self._syncing = False
        self._images: dict[str, viser.GuiImageHandle] = {}
        self._billboards: dict[str, viser.ImageHandle] = {}
        self._stop = threading.Event()
        self.server = viser.ViserServer(host=host, port=port, verbose=False)
        self.server.scene.set_up_direction("+z")
        self.server.gui.configure_theme(control_layout="fixed", control_width="medium")
        self.has_gui = gui
        if gui:
            self._build_gui()
        self.show_episode(first)
        self._thread = threading.Thread(target=self._play_loop, name="viewer-playback", daemon=True)
        self._thread.start()

    # ------------------------------------------------------------------ data
    def episode_data(self, ref: EpisodeRef) -> EpisodeData:
        if ref.index not in self._data:
            scene = task_scene(ref.env_id, ref.env_kwargs)
            self._data[ref.index] = load_episode(ref, scene.subgoal_names)
        return self._data[ref.index]

    def episode_poses(self, ref: EpisodeRef) -> np.ndarray:
        """float32 [T+1, B, 7]: cached body poses of an episode."""
        if ref.index not in self._poses:
            scene = task_scene(ref.env_id, ref.env_kwargs)
            self._poses[ref.index] = scene.replay(self.episode_data(ref).env_states)
        return self._poses[ref.index]

    def filtered(self, env_id: str, outcome: str) -> list[EpisodeRef]:
        return [r for r in self.refs if r.env_id == env_id and outcome in ("all", r.outcome)]

    @property
    def num_steps(self) -> int:
        """Largest step index of the episodes shown (the slider's range is 0..num_steps)."""
        return max(r.length for r in self.shown)

    @property
    def events(self) -> list[Event]:
        return self.episode_data(self.focus).events

    # ------------------------------------------------------------------ GUI
    def _build_gui(self) -> None:
        gui = self.server.gui
        tasks = sorted({r.env_id for r in self.refs})
        with gui.add_folder("Episodes"):
            self.gui_task = gui.add_dropdown("Task", tasks, initial_value=self.focus.env_id)
            self.gui_outcome = gui.add_dropdown("Outcome", OUTCOMES, initial_value="all")
            self.gui_episode = gui.add_dropdown("Episode", [self.focus.label], initial_value=self.focus.label)
            self.gui_grid = gui.add_slider("Shown side by side", 1, MAX_GRID, 1, self.grid)
            self.gui_info = gui.add_markdown("")
        with gui.add_folder("Timeline"):
            self.gui_step = gui.add_slider("Step", 0, max(1, self.focus.length), 1, 0)
            self.gui_play = gui.add_button("Play", icon=viser.Icon.PLAYER_PLAY)
            self.gui_speed = gui.add_dropdown("Speed", SPEEDS, initial_value="1x")
            self.gui_prev = gui.add_button("Previous event", icon=viser.Icon.PLAYER_SKIP_BACK)
            self.gui_next = gui.add_button("Jump to next event", icon=viser.Icon.PLAYER_SKIP_FORWARD)
            self.gui_events = gui.add_dropdown("Events", [NO_EVENT], initial_value=NO_EVENT)
            self.gui_status = gui.add_markdown("")
        self.gui_cameras = gui.add_folder("Cameras")

        @self.gui_task.on_update
        def _(_) -> None:
            if not self._syncing:
                self._refilter()

        @self.gui_outcome.on_update
        def _(_) -> None:
            if not self._syncing:
                self._refilter()

        @self.gui_episode.on_update
        def _(_) -> None:
            if self._syncing:
                return
            for r in self.refs:
                if r.label == self.gui_episode.value:
                    self.show_episode(r.index)

        @self.gui_grid.on_update
        def _(_) -> None:
            if not self._syncing:
                self.grid = int(self.gui_grid.value)
                self.show_episode(self.focus.index)

        @self.gui_step.on_update
        def _(_) -> None:
            if not self._syncing:
                self.set_step(int(self.gui_step.value))

        @self.gui_play.on_click
        def _(_) -> None:
            self.set_playing(not self.playing)

        @self.gui_speed.on_update
        def _(_) -> None:
            self.speed = float(self.gui_speed.value.rstrip("x"))

        @self.gui_next.on_click
        def _(_) -> None:
            self.jump_to_next_event()

        @self.gui_prev.on_click
        def _(_) -> None:
            earlier = [e.step for e in self.events if e.step < self.step]
            self.set_step(max(earlier) if earlier else 0)

        @self.gui_events.on_update
        def _(_) -> None:
            if self._syncing or self.gui_events.value == NO_EVENT:
                return
            self.set_step(int(self.gui_events.value.split(":")[0].removeprefix("step ")))

    def _refilter(self) -> None:
        choices = self.filtered(self.gui_task.value, self.gui_outcome.value)
        if not choices:
            with self._synced():
                self.gui_episode.options = ["(no episode matches)"]
                self.gui_episode.value = "(no episode matches)"
            return
        self.show_episode(choices[0].index)

    class _Synced:
        def __init__(self, app: ViewerApp):
            self.app = app

        def __enter__(self) -> None:
            self.app._syncing = True

        def __exit__(self, *exc: object) -> None:
            self.app._syncing = False

    def _synced(self) -> ViewerApp._Synced:
        return ViewerApp._Synced(self)

    def _info_markdown(self) -> str:
        ref, data = self.focus, self.episode_data(self.focus)
        outcome = "**success**" if ref.success else f"**failure**: {ref.fail_reason or 'timeout'}"
        lines = [
            f"**{ref.env_id}** episode {ref.episode_id} (seed {ref.seed}), {ref.length} steps",
            f"_{ref.instruction}_",
            f"Outcome: {outcome}",
            "Events: " + (", ".join(f"{e.label} @ {e.step}" for e in data.events) or "none"),
        ]
        if data.motion_source:  # evaluation rollouts carry the checkpoint's source
            lines.append(f"Motion: {data.motion_source}")
        if len(self.shown) > 1:
            lines.append(
                f"Showing {len(self.shown)} episodes; the one labelled first (#{self.focus.index}) is in focus."
            )
        return "\n\n".join(lines)

    # ------------------------------------------------------------------ display
    def show_episode(self, index: int) -> None:
        """Focus episode `index` (global), showing up to `grid` episodes of its task and outcome filter."""
        with self._lock:
            ref = self.refs[index]
            outcome = self.gui_outcome.value if self.has_gui else "all"
            if outcome != "all" and ref.outcome != outcome:
                outcome = "all"
            pool = self.filtered(ref.env_id, outcome)
            others = [r for r in pool if r.index != ref.index]
            self.focus = ref
            self.shown = [ref, *others[: self.grid - 1]]
            scene = task_scene(ref.env_id, ref.env_kwargs)
            poses = [self.episode_poses(r) for r in self.shown]
            if self.view is None or self.view.scene is not scene or self.view.count != len(self.shown):
                if self.view is not None:
                    self.view.remove()
                self.view = SceneView(self.server, scene, len(self.shown), poses[0][0])
                position, look_at = self.view.camera_pose()
                self.server.initial_camera.position = tuple(position)
                self.server.initial_camera.look_at = tuple(look_at)
                self.server.initial_camera.up = (0.0, 0.0, 1.0)
                for client in self.server.get_clients().values():
                    client.camera.position = tuple(position)
                    client.camera.look_at = tuple(look_at)
            self.view.set_labels(
                [f"#{r.index} seed {r.seed} {'ok' if r.success else 'FAIL'}" for r in self.shown]
            )
            self._setup_cameras()
            if self.has_gui:
                with self._synced():
                    self.gui_task.value = ref.env_id
                    self.gui_outcome.value = outcome
                    labels = [r.label for r in pool]
                    self.gui_episode.options = labels
                    self.gui_episode.value = ref.label
                    self.gui_grid.max = max(1, min(MAX_GRID, len(pool)))
                    self.gui_grid.value = min(self.grid, self.gui_grid.max)
                    self.gui_step.max = max(1, self.num_steps)
                    events = self.episode_data(ref).events
                    self.gui_events.options = [NO_EVENT] + [f"step {e.step}: {e.label}" for e in events]
                    self.gui_events.value = NO_EVENT
                self.gui_info.content = self._info_markdown()
            self.set_step(0)

    def _setup_cameras(self) -> None:
        data = self.episode_data(self.focus)
        for h in [*self._images.values(), *self._billboards.values()]:
            h.remove()
        self._images, self._billboards = {}, {}
        for i, cam in enumerate(data.cameras):
            img = self._camera_image(data, cam, 0)
            if self.has_gui:
                with self.gui_cameras:
                    label = f"{cam}: hindsight motion" + (
                        " | predicted (cyan) vs actual (red)" if cam in data.foresight else ""
                    )
                    self._images[cam] = self.server.gui.add_image(img, label=label, format="jpeg")
            if self.camera_billboards:
                lo, hi = self.view.bounds
                height = 0.35
                width = height * img.shape[1] / img.shape[0]
                # standing upright behind the far table edge, facing +x (towards the default camera)
                self._billboards[cam] = self.server.scene.add_image(
                    f"/cameras/{cam}",
                    img,
                    render_width=width,
                    render_height=height,
                    format="jpeg",
                    position=(float(lo[0]) + 0.5, float(lo[1]) + 0.35 + i * (width + 0.05), 0.45),
                    wxyz=(0.5, 0.5, 0.5, 0.5),
                )

    @staticmethod
    def _camera_image(data: EpisodeData, cam: str, step: int) -> np.ndarray:
        return camera_image(data.rgb[cam], data.motion.get(cam), data.foresight.get(cam), step)

    def set_step(self, step: int) -> None:
        """Show step `step` (clamped to 0..num_steps) of every episode shown."""
        with self._lock:
            step = int(np.clip(step, 0, self.num_steps))
            self.step = step
            poses = np.stack([p[min(step, len(p) - 1)] for p in (self.episode_poses(r) for r in self.shown)])
            data = self.episode_data(self.focus)
            with self.server.atomic():
                self.view.show(poses)
                for cam, h in {**self._images, **self._billboards}.items():
                    h.image = self._camera_image(data, cam, step)
            if self.has_gui:
                with self._synced():
                    if int(self.gui_step.value) != step:
                        self.gui_step.value = step
                done = [e for e in data.events if e.step <= step]
                nxt = next_event_step(data.events, step)
                self.gui_status.content = (
                    f"step **{step}** / {self.focus.length}"
                    + (f" · last event: {done[-1].label} @ {done[-1].step}" if done else "")
                    + (f" · next event @ {nxt}" if nxt is not None else "")
                )

    def jump_to_next_event(self) -> int | None:
        """Go to the next timeline marker of the focus episode; return its step (None if none left)."""
        nxt = next_event_step(self.events, self.step)
        if nxt is not None:
            self.set_step(nxt)
        return nxt

    def set_playing(self, playing: bool) -> None:
        self.playing = playing
        if self.has_gui:
            self.gui_play.label = "Pause" if playing else "Play"
            self.gui_play.icon = viser.Icon.PLAYER_PAUSE if playing else viser.Icon.PLAYER_PLAY

    def _play_loop(self) -> None:
        while not self._stop.is_set():
            if not self.playing:
                time.sleep(0.05)
                continue
            t0 = time.perf_counter()
            self.set_step(self.step + 1 if self.step < self.num_steps else 0)
            dt = 1.0 / (CONTROL_FPS * self.speed) - (time.perf_counter() - t0)
            if dt > 0:
                time.sleep(dt)
