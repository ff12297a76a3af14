"""Shared base for the hifvla-ms subgoal-chain tasks (`SubgoalTask`).

Every custom task is a chain of K latched subgoals in instructed order (press the 1st button, the
2nd, ...; open the drawer, put the cube in, close it). The base owns everything that is the same
for all of them: the Panda on the ManiSkill table, the two observation cameras (`base`, `hand`),
per-env latched subgoal state, failure codes, the state-dict round trip of that state, the staged
dense reward, and the privileged-state dict the scripted experts read.

How to subclass (override the hooks in the order they run, like ManiSkill tasks do):

1. Class attributes: ``SUBGOAL_NAMES`` (instructed order), ``INSTRUCTION_TEMPLATE`` (a
   ``str.format`` template), ``TASK_STATE_KEYS`` (names of extra per-env tensor attributes, first
   dim N, that define the episode or hold non-physical state: they are saved in
   ``get_state_dict()["task"]`` and restored by ``set_state_dict``), optionally
   ``BASE_CAMERA_EYE`` / ``BASE_CAMERA_TARGET`` and ``CHAINED_SUBGOALS``.
2. ``_load_scene(options)``: call ``super()._load_scene(options)`` first (table + base task state),
   then build actors/articulations (every builder with an initial pose) and allocate the tensors
   named in ``TASK_STATE_KEYS`` on ``self.device`` with first dim ``self.num_envs``.
3. ``_initialize_episode(env_idx, options)``: call super first (places table and robot and clears
   the latched state of ``env_idx``), then randomise with ``self._batched_episode_rng[env_idx]``
   only (never ``torch.rand`` / ``self._episode_rng``), so seed s gives the same episode whatever
   ``num_envs`` is and on CPU and GPU.
4. ``_update_task_state()`` (optional): per-step latching of task-specific events, e.g. button
   presses. Runs at the start of every ``evaluate()``.
5. ``_subgoal_conditions() -> bool[N, K]``: whether each subgoal's condition holds *now*. The base
   latches condition k only once subgoals 0..k-1 are latched (chain semantics; set
   ``CHAINED_SUBGOALS = False`` to latch independently) and only while the episode has not failed.
   Success is every subgoal latched *at an earlier evaluation* than the current one (and no
   failure): the base keeps ``all_latched`` (every subgoal latched as of the last ``evaluate()``,
   one per step) in the recorded task state. Why: ManiSkill's env-state replay
   (``replay_trajectory --use-env-states``) judges success from one step off each restored state,
   which has no PhysX contact warm start, so a threshold crossed on the success step itself (a
   drawer pushed just shut, a block just under the static speed) can be missed on the replayed
   step. With the latches taken from the recorded state before, the replayed step reproduces
   success. Measured on 8-episode state sets (seed 0): env-state replay kept 7/8 of
   StowCubeInDrawer-v1 and 5/8 of PlaceBlocksOnPlates-v1:two_blocks with success on the latching
   step, and 8/8 of both with it one step later. It costs one step per episode.
6. ``_failure_reasons() -> int32[N]`` (optional): a ``FailReason`` code per env, 0 for none. The
   first non-zero code is latched and ends the episode (``fail=True``).
7. ``_evaluate_extras() -> dict`` (optional): extra batched entries for ``info``.
8. ``_instruction_fields() -> list[dict[str, str]]``: one dict of template fields per env.
9. ``_task_privileged_state() -> dict[str, Tensor]``: the object state the expert needs, every
   tensor [N, d] float32.
10. ``_subgoal_progress() -> float[N]`` (optional): shaping in [0, 1] towards the next subgoal.
11. ``_after_task_state_restored(env_idx)`` (optional): re-apply simulator settings that depend on
    task state but are not part of the physical state (e.g. joint drive targets of latched buttons).

Helpers for subclasses (batched samplers, builders, the palette) live in ``common.py``. A task is
one module in this package (discovered by ``hifvla_ms.envs.tasks``), one expert module in
``hifvla_ms.experts``, one suite entry, one test file and one picture: see README "Extending".

All task code must be batched over envs (``physx_cuda`` runs N envs in one process); poses read in
``_after_control_step`` are one step stale on GPU, which is why latching lives in ``evaluate()``.
"""

from __future__ import annotations

from collections.abc import Sequence
from enum import IntEnum
from typing import Any, ClassVar

import numpy as np
import sapien
import torch
from mani_skill.agents.robots import Panda
from mani_skill.envs.sapien_env import BaseEnv
from mani_skill.sensors.camera import CameraConfig
from mani_skill.utils import sapien_utils
from mani_skill.utils.scene_builder.table import TableSceneBuilder
from mani_skill.utils.structs.types import Array, GPUMemoryConfig, SimConfig
from transforms3d.euler import euler2quat


class FailReason(IntEnum):
    """Why an episode failed. Codes are stable (recorded in datasets and reports): only append."""

    NONE = 0
    WRONG_ORDER = 1
    OBJECT_DROPPED = 2
    OBJECT_OFF_TABLE = 3
    WRONG_OBJECT = 4  # acted on an object the instruction did not name (e.g. the wrong cup)


FAIL_REASON_NAMES: dict[int, str] = {int(r): r.name.lower() for r in FailReason}
"""Code -> report name, e.g. ``{1: "wrong_order"}``. "timeout" is the evaluator's, not a task's."""

# The plain Panda URDF has no camera link, so the wrist camera is mounted on `panda_hand` at the
# pose `camera_link` has in panda_v3.urdf (panda_wristcam): realsense_joint then camera_link_joint.
HAND_CAMERA_POSE_IN_HAND = sapien.Pose(
    p=[0.035, 0.0, 0.036], q=euler2quat(0.0, -1.5707, 3.1415)
) * sapien.Pose(p=[0.0, 0.02, 0.0115])

ROBOT_BASE_POSE = sapien.Pose(p=[-0.615, 0.0, 0.0])
TABLE_POSE = sapien.Pose(p=[-0.12, 0.0, -0.9196429], q=euler2quat(0, 0, np.pi / 2))
PANDA_REST_QPOS = np.array([0.0, np.pi / 8, 0.0, -np.pi * 5 / 8, 0.0, np.pi * 3 / 4, np.pi / 4, 0.04, 0.04])


class SubgoalTask(BaseEnv):
    """Base for tasks made of a chain of latched subgoals (see the module docstring for hooks).

    Info keys from ``evaluate()``: ``success``, ``fail`` (bool[N]), ``subgoals`` (bool[N, K]),
    ``num_subgoals_done`` (int32[N]), ``fail_reason`` (int32[N], a ``FailReason``), plus extras.
    """

    SUPPORTED_ROBOTS = ["panda"]
    agent: Panda

    SUBGOAL_NAMES: ClassVar[tuple[str, ...]] = ()
    INSTRUCTION_TEMPLATE: ClassVar[str] = ""
    TASK_STATE_KEYS: ClassVar[tuple[str, ...]] = ()
    CHAINED_SUBGOALS: ClassVar[bool] = True
    # `all_latched`: every subgoal latched as of the previous `evaluate()` (success waits for it,
    # module docstring, hook 5); derived from `subgoals` when a state recorded without it is restored.
    BASE_STATE_KEYS: ClassVar[tuple[str, ...]] = ("subgoals", "subgoal_steps", "fail_reason", "all_latched")

    DEFAULT_CONTROL_MODE: ClassVar[str] = "pd_ee_delta_pose"
    CAMERA_SIZE_PX: ClassVar[int] = 256
    BASE_CAMERA_EYE: ClassVar[tuple[float, float, float]] = (0.35, 0.45, 0.5)  # m, world frame
    BASE_CAMERA_TARGET: ClassVar[tuple[float, float, float]] = (-0.1, 0.0, 0.05)  # m
    BASE_CAMERA_FOV_RAD: ClassVar[float] = 1.0
    HAND_CAMERA_FOV_RAD: ClassVar[float] = np.pi / 2
    CAMERA_NAMES: ClassVar[tuple[str, ...]] = ("base", "hand")  # the observation cameras, see `obs_cameras`

    def __init__(
        self,
        *args,
        robot_uids: str = "panda",
        robot_init_qpos_noise: float = 0.02,
        obs_cameras: Sequence[str] | None = None,
        **kwargs,
    ):
        """`obs_cameras`: build (and so render) only these observation cameras; None builds all of
        `CAMERA_NAMES`. A camera that is not built costs nothing per step."""
        self.robot_init_qpos_noise = robot_init_qpos_noise
        if obs_cameras is not None:
            unknown = sorted(set(obs_cameras) - set(self.CAMERA_NAMES))
            if unknown:
                raise ValueError(
                    f"unknown camera(s) {unknown} for {type(self).__name__}: its cameras are {list(self.CAMERA_NAMES)}"
                )
        self.camera_names = tuple(self.CAMERA_NAMES if obs_cameras is None else obs_cameras)
        if kwargs.get("control_mode") is None:
            kwargs["control_mode"] = self.DEFAULT_CONTROL_MODE
        super().__init__(*args, robot_uids=robot_uids, **kwargs)

    # ------------------------------------------------------------------ configuration
    @property
    def _default_sim_config(self) -> SimConfig:
        return SimConfig(
            gpu_memory_config=GPUMemoryConfig(found_lost_pairs_capacity=2**25, max_rigid_patch_count=2**18)
        )

    @property
    def _default_sensor_configs(self) -> list[CameraConfig]:
        size = self.CAMERA_SIZE_PX
        base_pose = sapien_utils.look_at(eye=list(self.BASE_CAMERA_EYE), target=list(self.BASE_CAMERA_TARGET))
        configs = [
            CameraConfig("base", pose=base_pose, width=size, height=size, fov=self.BASE_CAMERA_FOV_RAD),
            CameraConfig(
                "hand",
                pose=HAND_CAMERA_POSE_IN_HAND,
                width=size,
                height=size,
                fov=self.HAND_CAMERA_FOV_RAD,
                near=0.01,
                far=100,
                mount=self.agent.robot.links_map["panda_hand"],
            ),
        ]
        return [c for c in configs if c.uid in self.camera_names]

    @property
    def _default_human_render_camera_configs(self) -> CameraConfig:
        pose = sapien_utils.look_at([0.6, 0.7, 0.6], [0.0, 0.0, 0.1])
        return CameraConfig("render_camera", pose=pose, width=512, height=512, fov=1, near=0.01, far=100)

    # ------------------------------------------------------------------ scene
    def _load_agent(self, options: dict) -> None:
        super()._load_agent(options, ROBOT_BASE_POSE)

    def _load_scene(self, options: dict) -> None:
        self.table_scene = TableSceneBuilder(env=self, robot_init_qpos_noise=self.robot_init_qpos_noise)
        self.table_scene.build()
        n, k = self.num_envs, len(self.SUBGOAL_NAMES)
        self.subgoals = torch.zeros((n, k), dtype=torch.bool, device=self.device)
        self.subgoal_steps = torch.full((n, k), -1, dtype=torch.int32, device=self.device)
        self.fail_reason = torch.zeros(n, dtype=torch.int32, device=self.device)
        self.all_latched = torch.zeros(n, dtype=torch.bool, device=self.device)

    def _initialize_episode(self, env_idx: torch.Tensor, options: dict) -> None:
        # TableSceneBuilder.initialize draws the robot noise from env 0's RNG with a batch-size
        # dependent shape, which would make episode s depend on num_envs; place table and robot here.
        b = len(env_idx)
        self.table_scene.table.set_pose(TABLE_POSE)
        rng = self._batched_episode_rng[env_idx]
        qpos = PANDA_REST_QPOS[None] + rng.normal(
            0, self.robot_init_qpos_noise, len(PANDA_REST_QPOS)
        ).reshape(b, -1)
        qpos[:, -2:] = 0.04
        self.agent.reset(torch.as_tensor(qpos, dtype=torch.float32, device=self.device))
        self.agent.robot.set_pose(ROBOT_BASE_POSE)
        self.subgoals[env_idx] = False
        self.subgoal_steps[env_idx] = -1
        self.fail_reason[env_idx] = int(FailReason.NONE)
        self.all_latched[env_idx] = False

    # ------------------------------------------------------------------ evaluation
    def evaluate(self) -> dict[str, Any]:
        self._update_task_state()
        failures = self._failure_reasons()
        newly_failed = (self.fail_reason == 0) & (failures != 0)
        self.fail_reason = torch.where(newly_failed, failures.to(torch.int32), self.fail_reason)
        alive = self.fail_reason == 0

        conditions = self._subgoal_conditions()
        steps = self.elapsed_steps.to(torch.int32)
        for k in range(len(self.SUBGOAL_NAMES)):
            can_latch = alive & ~self.subgoals[:, k] & conditions[:, k]
            if self.CHAINED_SUBGOALS and k > 0:
                can_latch &= self.subgoals[:, k - 1]
            self.subgoals[:, k] |= can_latch
            self.subgoal_steps[:, k] = torch.where(can_latch, steps, self.subgoal_steps[:, k])

        fail = self.fail_reason != 0
        latched_earlier = self.all_latched & self.subgoals.all(dim=1)
        self.all_latched = self.subgoals.all(dim=1)
        info = dict(
            success=latched_earlier & ~fail,  # an evaluation after the last latch (module docstring, 5)
            fail=fail,
            subgoals=self.subgoals.clone(),
            num_subgoals_done=self.subgoals.sum(dim=1, dtype=torch.int32),
            fail_reason=self.fail_reason.clone(),
        )
        info.update(self._evaluate_extras())
        return info

    def _update_task_state(self) -> None:
        """Latch task-specific events before subgoals are evaluated (default: nothing)."""

    def _subgoal_conditions(self) -> torch.Tensor:
        """bool[N, K]: whether each subgoal's condition holds in the current state."""
        raise NotImplementedError

    def _failure_reasons(self) -> torch.Tensor:
        """int32[N]: a FailReason code per env for a failure that happened now, 0 for none."""
        return torch.zeros(self.num_envs, dtype=torch.int32, device=self.device)

    def _evaluate_extras(self) -> dict[str, torch.Tensor]:
        return {}

    # ------------------------------------------------------------------ observations
    def _get_obs_extra(self, info: dict) -> dict[str, torch.Tensor]:
        obs = dict(tcp_pose=self.agent.tcp.pose.raw_pose)
        if self.obs_mode_struct.use_state:
            obs.update({k: v for k, v in self.privileged_state().items() if k != "tcp_pose"})
        return obs

    def privileged_state(self) -> dict[str, torch.Tensor]:
        """Everything the scripted expert may read, every tensor float32 [N, d].

        Base keys: ``tcp_pose`` [N, 7] (p, wxyz q), ``gripper_width`` [N, 1] (m, sum of the two
        finger joints), ``subgoals`` [N, K] (0/1), ``fail`` [N, 1]; plus the task's own keys.
        """
        finger_qpos = self.agent.robot.get_qpos()[:, -2:]
        state = dict(
            tcp_pose=self.agent.tcp.pose.raw_pose.float(),
            gripper_width=finger_qpos.sum(dim=1, keepdim=True).float(),
            subgoals=self.subgoals.float(),
            fail=(self.fail_reason != 0).float()[:, None],
        )
        state.update({k: v.float() for k, v in self._task_privileged_state().items()})
        return state

    def _task_privileged_state(self) -> dict[str, torch.Tensor]:
        return {}

    @property
    def instructions(self) -> list[str]:
        """Per-env natural-language instruction, formatted from the episode parameters."""
        return [self.INSTRUCTION_TEMPLATE.format(**fields) for fields in self._instruction_fields()]

    def _instruction_fields(self) -> list[dict[str, str]]:
        return [{} for _ in range(self.num_envs)]

    # ------------------------------------------------------------------ rewards
    def compute_dense_reward(self, obs: Any, action: Array, info: dict) -> torch.Tensor:
        """Staged reward: one point per latched subgoal plus shaping towards the next one."""
        done = info["num_subgoals_done"].float()
        progress = self._subgoal_progress().clamp(0.0, 1.0)
        reward = done + progress * (done < len(self.SUBGOAL_NAMES)).float()
        reward = torch.where(info["success"], torch.full_like(reward, self._max_dense_reward), reward)
        return torch.where(info["fail"], torch.zeros_like(reward), reward)

    def compute_normalized_dense_reward(self, obs: Any, action: Array, info: dict) -> torch.Tensor:
        return self.compute_dense_reward(obs=obs, action=action, info=info) / self._max_dense_reward

    @property
    def _max_dense_reward(self) -> float:
        return float(len(self.SUBGOAL_NAMES) + 1)

    def _subgoal_progress(self) -> torch.Tensor:
        """float[N] in [0, 1]: shaping towards the next unlatched subgoal (default 0)."""
        return torch.zeros(self.num_envs, device=self.device)

    # ------------------------------------------------------------------ state dict
    def _task_state_keys(self) -> tuple[str, ...]:
        return self.BASE_STATE_KEYS + self.TASK_STATE_KEYS

    def get_state_dict(self) -> dict:
        state = super().get_state_dict()
        # Every leaf [N, D], per-env scalars [N, 1]: ManiSkill's replay CLI indexes each recorded
        # state leaf as `x[-1, :]` when it converts obs or control modes. `set_state_dict` reshapes back.
        state["task"] = {
            key: getattr(self, key).clone().reshape(self.num_envs, -1) for key in self._task_state_keys()
        }
        return state

    def set_state_dict(self, state: dict, env_idx: torch.Tensor | None = None) -> None:
        sim_state = {k: v for k, v in state.items() if k != "task"}
        super().set_state_dict(sim_state, env_idx)
        if "task" not in state:
            return
        idx = slice(None) if env_idx is None else torch.as_tensor(env_idx, device=self.device).long()
        for key in self._task_state_keys():
            current = getattr(self, key)
            if key == "all_latched" and key not in state["task"]:  # recorded before the key existed
                current[idx] = self.subgoals[idx].all(dim=1)
                continue
            value = torch.as_tensor(state["task"][key], device=self.device).to(current.dtype)
            current[idx] = value.reshape(current[idx].shape)
        self._after_task_state_restored(
            torch.arange(self.num_envs, device=self.device) if env_idx is None else idx
        )

    def _after_task_state_restored(self, env_idx: torch.Tensor) -> None:
        """Re-apply simulator settings derived from task state (default: nothing)."""
