"""`LiveViewer`: step one task env with a policy and show it in viser as it runs.

The env is `hifvla_ms.envs.make_env` (one CPU worker, RGB cameras, env states recorded); each
step's recorded state is restored into the viewer's own `TaskScene` to read the body poses, so
the live view and the replay viewer draw exactly the same meshes. The camera panels show each
frame with its hindsight motion as arrows, from the named motion source (`hifvla_ms.motion.sources`,
default the mpeg4 streaming codec) fed the frames as they arrive (the same vectors the collector
stores and the evaluator feeds hif).
"""

from __future__ import annotations

import threading
import time

import numpy as np
import torch
import viser
from tensordict import TensorDict

from hifvla_ms.motion import make_motion_source
from hifvla_ms.viewer.app import CONTROL_FPS, ServedViewer, task_scene
from hifvla_ms.viewer.data import ViewerInputError
from hifvla_ms.viewer.panel import camera_image
from hifvla_ms.viewer.view3d import SceneView

POLICIES = ("expert", "random")


class LiveViewer(ServedViewer):
    """Runs `policy` ("expert" or "random") on `task` from episode seed `seed`, drawing every step."""

    def __init__(
        self,
        task: str,
        seed: int = 0,
        policy: str = "expert",
        host: str = "127.0.0.1",
        port: int = 8080,
        image_size: int = 128,
        cameras: tuple[str, ...] = ("base", "hand"),
        autostart: bool = True,
        motion: str = "mpeg4",
    ):
        from hifvla_ms.envs import UnknownTaskError, make_env
        from hifvla_ms.policies import ExpertPolicy, RandomPolicy

        if policy not in POLICIES:
            raise ViewerInputError(f"--policy must be one of {POLICIES}, got {policy!r}")
        try:
            self.env = make_env(
                task,
                num_envs=1,
                backend="cpu",
                obs="rgb",
                cameras=cameras,
                image_size=image_size,
                seed=seed,
                record_env_states=True,
            )
        except UnknownTaskError as exc:
            raise ViewerInputError(str(exc)) from exc
        self.task = task
        self.seed = seed
        self.policy = (
            ExpertPolicy(task, num_envs=1) if policy == "expert" else RandomPolicy(num_envs=1, seed=seed)
        )
        self.scene = task_scene(task, {})
        # Live hindsight arrows: one streaming codec per camera, fed every frame as it arrives.
        try:
            self.motion = {cam: make_motion_source(motion, 1, image_size) for cam in cameras}
        except ValueError as exc:
            raise ViewerInputError(str(exc)) from exc
        self._grids: dict[str, np.ndarray] = {}
        self.server = viser.ViserServer(host=host, port=port, verbose=False)
        self.server.scene.set_up_direction("+z")
        self._lock = threading.RLock()
        self.running = autostart
        self.steps = 0
        self.episodes = 0
        self._td = self._reset(seed)
        self.view = SceneView(self.server, self.scene, 1, self._poses())
        position, look_at = self.view.camera_pose()
        self.server.initial_camera.position = tuple(position)
        self.server.initial_camera.look_at = tuple(look_at)
        self.server.initial_camera.up = (0.0, 0.0, 1.0)
        gui = self.server.gui
        self.gui_info = gui.add_markdown("")
        self.gui_run = gui.add_button("Pause" if autostart else "Run")
        self.gui_next = gui.add_button("Next episode")
        self.gui_images = {cam: gui.add_image(self._frame(cam), label=cam, format="jpeg") for cam in cameras}

        @self.gui_run.on_click
        def _(_) -> None:
            self.running = not self.running
            self.gui_run.label = "Pause" if self.running else "Run"

        @self.gui_next.on_click
        def _(_) -> None:
            with self._lock:
                self.seed += 1
                self._td = self._reset(self.seed)
                self._draw()

        self._draw()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._loop, name="live-viewer", daemon=True)
        self._thread.start()

    def _reset(self, seed: int) -> TensorDict:
        td = self.env.reset(TensorDict({"reset_seed": torch.tensor([seed])}, batch_size=[1]))
        self.policy.reset()
        self.steps = 0
        for stream in self.motion.values():
            stream.reset()
        self._observe(td)
        return td

    def _observe(self, td: TensorDict) -> None:
        """This frame's motion grid per camera (all zeros at an episode's first frame)."""
        for cam, stream in self.motion.items():
            self._grids[cam] = stream.step(td.get(("rgb", cam))).cpu().numpy()[0]

    def motion_grid(self, cam: str) -> np.ndarray:
        """The hindsight grid [2, G, G] of the frame on screen for `cam` (the arrows drawn)."""
        return self._grids[cam]

    def _poses(self) -> np.ndarray:
        state = self._td.get("env_states").to_dict()
        self.scene.set_state(state, batched=True)
        return self.scene.current_poses()

    def _frame(self, cam: str) -> np.ndarray:
        frame = self._td.get(("rgb", cam))[0].cpu().numpy()
        return camera_image(frame[None], self._grids[cam][None], None, 0)

    def _draw(self) -> None:
        poses = self._poses()[None]
        with self.server.atomic():
            self.view.show(poses)
            for cam, h in self.gui_images.items():
                h.image = self._frame(cam)
        info = self._td.get("info")
        done = int(info.get("num_subgoals_done")[0]) if "num_subgoals_done" in info else 0
        outcome = (
            "success"
            if bool(info.get("success")[0])
            else ("failed" if bool(info.get("fail")[0]) else "running")
        )
        self.gui_info.content = (
            f"**{self.task}** seed {self.seed} · {type(self.policy).__name__}\n\n"
            f"_{self.env.instructions[0]}_\n\nstep {self.steps} · subgoals {done}/{len(self.scene.subgoal_names)} · {outcome}"
        )

    def step(self) -> bool:
        """One env step with the policy, drawn; returns True when the episode ended (then resets)."""
        with self._lock:
            td = self.policy(self._td)
            td = self.env.step(td)
            nxt = td.get("next")
            self._td = nxt
            self.steps += 1
            self._observe(nxt)
            self._draw()
            if bool(nxt.get("done").any()):
                self.episodes += 1
                self.seed += 1
                self._td = self._reset(self.seed)
                return True
            return False

    def _loop(self) -> None:
        while not self._stop.is_set():
            if not self.running:
                time.sleep(0.05)
                continue
            t0 = time.perf_counter()
            ended = self.step()
            time.sleep(1.0 if ended else max(0.0, 1.0 / CONTROL_FPS - (time.perf_counter() - t0)))

    def _release(self) -> None:
        self.env.close()
