"""StowCubeInDrawer-v1: open a drawer, put a cube in it and close it (a LIBERO-Long style chain)."""

from __future__ import annotations

from typing import ClassVar

import numpy as np
import sapien
import torch
from mani_skill.utils.building import actors
from mani_skill.utils.registration import register_env
from mani_skill.utils.structs import Articulation, Pose

from hifvla_ms.envs.tasks.base import FailReason, SubgoalTask
from hifvla_ms.envs.tasks.common import add_box, sample_ranges, yaw_quat

# The drawer slides along the cabinet's local -x (towards the robot): rotate the joint's x onto -x.
X_TO_MINUS_X = [0.0, 0.0, 0.0, 1.0]
WOOD = (0.55, 0.38, 0.22)
DRAWER_WOOD = (0.78, 0.62, 0.42)
HANDLE_METAL = (0.15, 0.15, 0.17)


@register_env("StowCubeInDrawer-v1", max_episode_steps=360)
class StowCubeInDrawerEnv(SubgoalTask):
    """
    **Task Description:**
    A small cabinet with one drawer stands on the table, its front facing the robot, next to a
    cube. The robot must open the drawer (pull its bar handle), put the cube in the drawer and
    close it: "open the drawer, put the cube in the drawer and close it".

    **Randomizations:**
    - cabinet position: x in [0.10, 0.14] m, y in [0.12, 0.16] m; yaw in [-10, 10] degrees
    - cube position: x in [-0.15, -0.02] m, y in [-0.22, -0.12] m; yaw in [-45, 45] degrees
    - the robot's initial joint positions (Gaussian noise, ``robot_init_qpos_noise``)

    **Success Conditions:**
    - subgoals in order: ``opened`` (drawer pulled out past ``OPEN_THRESHOLD_M``),
      ``cube_inside`` (cube at rest inside the drawer tray, released), ``closed_with_cube``
      (drawer pushed back within ``CLOSED_THRESHOLD_M`` of shut with the cube inside).
    - failure (terminates): the cube falls off the table (``FailReason.OBJECT_OFF_TABLE``).
    """

    SUBGOAL_NAMES = ("opened", "cube_inside", "closed_with_cube")
    INSTRUCTION_TEMPLATE = "open the drawer, put the cube in the drawer and close it"
    BASE_CAMERA_EYE = (-0.3, -0.45, 0.5)
    BASE_CAMERA_TARGET = (0.0, 0.05, 0.02)

    # Cabinet geometry in its local frame (origin on the table under the body centre, front = -x).
    BODY_HALF_SIZE_M: ClassVar[tuple[float, float, float]] = (0.10, 0.12, 0.06)
    WALL_M: ClassVar[float] = 0.01
    TRAY_HALF_SIZE_M: ClassVar[tuple[float, float]] = (0.085, 0.102)  # x, y half extents of the tray
    TRAY_FLOOR_TOP_Z_M: ClassVar[float] = 0.02
    TRAY_WALL_TOP_Z_M: ClassVar[float] = 0.08
    FRONT_PANEL_THICKNESS_M: ClassVar[float] = 0.012
    HANDLE_STANDOFF_M: ClassVar[float] = 0.045  # panel face to bar centre
    HANDLE_Z_M: ClassVar[float] = 0.085
    HANDLE_HALF_LENGTH_M: ClassVar[float] = 0.06
    HANDLE_HALF_THICKNESS_M: ClassVar[float] = 0.0075
    DRAWER_TRAVEL_M: ClassVar[float] = 0.16
    DRAWER_FRICTION: ClassVar[float] = 0.3  # N of joint friction: the drawer stays where it is left
    DRAWER_DAMPING_NS_PER_M: ClassVar[float] = 5.0
    OPEN_THRESHOLD_M: ClassVar[float] = 0.10
    CLOSED_THRESHOLD_M: ClassVar[float] = 0.015
    CUBE_HALF_SIZE_M: ClassVar[float] = 0.02
    CUBE_REST_SPEED_M_PER_S: ClassVar[float] = 0.05
    OFF_TABLE_Z_M: ClassVar[float] = -0.05

    CABINET_X_RANGE_M: ClassVar[tuple[float, float]] = (0.10, 0.14)
    CABINET_Y_RANGE_M: ClassVar[tuple[float, float]] = (0.12, 0.16)
    CABINET_YAW_RANGE_RAD: ClassVar[tuple[float, float]] = (-np.deg2rad(10), np.deg2rad(10))
    CUBE_X_RANGE_M: ClassVar[tuple[float, float]] = (-0.15, -0.02)
    CUBE_Y_RANGE_M: ClassVar[tuple[float, float]] = (-0.22, -0.12)
    CUBE_YAW_RANGE_RAD: ClassVar[tuple[float, float]] = (-np.pi / 4, np.pi / 4)

    @property
    def tray_front_x(self) -> float:
        """Local x of the tray's front edge (inner face of the front panel) when shut."""
        return -self.BODY_HALF_SIZE_M[0]

    @property
    def handle_local_x(self) -> float:
        return self.tray_front_x - self.FRONT_PANEL_THICKNESS_M - self.HANDLE_STANDOFF_M

    def _load_scene(self, options: dict) -> None:
        super()._load_scene(options)
        self.cabinet: Articulation = self._build_cabinet()
        self.drawer_link = self.cabinet.links_map["drawer"]
        self.drawer_joint = self.cabinet.active_joints[0]
        self.cube = actors.build_cube(
            self.scene,
            half_size=self.CUBE_HALF_SIZE_M,
            color=np.array([12, 42, 160, 255]) / 255,
            name="cube",
            body_type="dynamic",
            initial_pose=sapien.Pose(p=[-0.1, -0.15, self.CUBE_HALF_SIZE_M]),
        )

    def _build_cabinet(self) -> Articulation:
        bx, by, bz = self.BODY_HALF_SIZE_M
        w = self.WALL_M / 2
        builder = self.scene.create_articulation_builder()
        builder.initial_pose = sapien.Pose(p=[0.12, 0.14, 0.0])
        body = builder.create_link_builder(parent=None)
        body.set_name("body")
        add_box(body, (bx, by, w), WOOD, pos=(0, 0, w))  # bottom
        add_box(body, (bx, by, w), WOOD, pos=(0, 0, 2 * bz - w))  # top
        for side in (-1, 1):
            add_box(body, (bx, w, bz), WOOD, pos=(0, side * (by - w), bz))
        add_box(body, (w, by, bz), WOOD, pos=(bx - w, 0, bz))  # back

        drawer = builder.create_link_builder(parent=body)
        drawer.set_name("drawer")
        tx, ty = self.TRAY_HALF_SIZE_M
        cx = self.tray_front_x + tx  # tray centre x when shut
        floor_z = self.TRAY_FLOOR_TOP_Z_M
        wall_hz = (self.TRAY_WALL_TOP_Z_M - floor_z) / 2
        add_box(drawer, (tx, ty, w), DRAWER_WOOD, pos=(cx, 0, floor_z - w))
        for side in (-1, 1):
            add_box(drawer, (tx, w, wall_hz), DRAWER_WOOD, pos=(cx, side * (ty - w), floor_z + wall_hz))
        add_box(drawer, (w, ty, wall_hz), DRAWER_WOOD, pos=(cx + tx - w, 0, floor_z + wall_hz))
        panel_hx = self.FRONT_PANEL_THICKNESS_M / 2
        add_box(drawer, (panel_hx, by, bz - w), DRAWER_WOOD, pos=(self.tray_front_x - panel_hx, 0, bz))
        # Bar handle on two posts: the gripper hooks behind the bar to pull, pushes its front to close.
        hx, ht = self.handle_local_x, self.HANDLE_HALF_THICKNESS_M
        add_box(drawer, (ht, self.HANDLE_HALF_LENGTH_M, ht), HANDLE_METAL, pos=(hx, 0, self.HANDLE_Z_M))
        post_hx = (self.HANDLE_STANDOFF_M - ht) / 2
        post_x = self.tray_front_x - self.FRONT_PANEL_THICKNESS_M - post_hx
        for side in (-1, 1):
            y = side * (self.HANDLE_HALF_LENGTH_M - ht)
            add_box(drawer, (post_hx, ht, ht), HANDLE_METAL, pos=(post_x, y, self.HANDLE_Z_M))
        drawer.set_joint_name("drawer_joint")
        drawer.set_joint_properties(
            "prismatic",
            limits=[[0.0, self.DRAWER_TRAVEL_M]],
            pose_in_parent=sapien.Pose(q=X_TO_MINUS_X),
            pose_in_child=sapien.Pose(q=X_TO_MINUS_X),
            friction=self.DRAWER_FRICTION,
            damping=self.DRAWER_DAMPING_NS_PER_M,
        )
        return builder.build(name="cabinet", fix_root_link=True)

    def _initialize_episode(self, env_idx: torch.Tensor, options: dict) -> None:
        super()._initialize_episode(env_idx, options)
        b = len(env_idx)
        rng = self._batched_episode_rng[env_idx]
        cab = sample_ranges(rng, self.CABINET_X_RANGE_M, self.CABINET_Y_RANGE_M, self.CABINET_YAW_RANGE_RAD)
        cube = sample_ranges(rng, self.CUBE_X_RANGE_M, self.CUBE_Y_RANGE_M, self.CUBE_YAW_RANGE_RAD)
        with torch.device(self.device):
            cab = torch.as_tensor(cab, dtype=torch.float32)
            cube = torch.as_tensor(cube, dtype=torch.float32)
            p = torch.zeros((b, 3))
            p[:, :2] = cab[:, :2]
            self.cabinet.set_pose(Pose.create_from_pq(p=p, q=yaw_quat(cab[:, 2])))
            self.cabinet.set_qpos(torch.zeros((b, 1)))
            self.cabinet.set_qvel(torch.zeros((b, 1)))
            p = torch.full((b, 3), self.CUBE_HALF_SIZE_M)
            p[:, :2] = cube[:, :2]
            self.cube.set_pose(Pose.create_from_pq(p=p, q=yaw_quat(cube[:, 2])))

    # ------------------------------------------------------------------ evaluation
    def _drawer_opening(self) -> torch.Tensor:
        """[N] how far the drawer is pulled out (m)."""
        return self.cabinet.get_qpos()[:, 0]

    def _cube_in_drawer_frame(self) -> torch.Tensor:
        """[N, 3] cube centre in the drawer link's frame (= cabinet frame when shut)."""
        return (self.drawer_link.pose.inv() * self.cube.pose).p

    def _cube_inside(self) -> torch.Tensor:
        local = self._cube_in_drawer_frame()
        tx, ty = self.TRAY_HALF_SIZE_M
        cx = self.tray_front_x + tx
        margin = self.CUBE_HALF_SIZE_M * 0.5  # allow the cube's edge to touch a wall
        within_x = (local[:, 0] - cx).abs() < tx - margin
        within_y = local[:, 1].abs() < ty - margin
        within_z = (local[:, 2] > self.TRAY_FLOOR_TOP_Z_M) & (local[:, 2] < self.TRAY_WALL_TOP_Z_M)
        return within_x & within_y & within_z

    def _subgoal_conditions(self) -> torch.Tensor:
        opening = self._drawer_opening()
        inside = self._cube_inside()
        resting = self.cube.linear_velocity.norm(dim=1) < self.CUBE_REST_SPEED_M_PER_S
        released = ~self.agent.is_grasping(self.cube)
        return torch.stack(
            [
                opening > self.OPEN_THRESHOLD_M,
                inside & resting & released,
                inside & (opening < self.CLOSED_THRESHOLD_M),
            ],
            dim=1,
        )

    def _failure_reasons(self) -> torch.Tensor:
        off_table = self.cube.pose.p[:, 2] < self.OFF_TABLE_Z_M
        return torch.where(off_table, int(FailReason.OBJECT_OFF_TABLE), int(FailReason.NONE)).to(torch.int32)

    def _evaluate_extras(self) -> dict[str, torch.Tensor]:
        return dict(drawer_opening=self._drawer_opening(), cube_inside=self._cube_inside())

    # ------------------------------------------------------------------ expert / language
    def _drawer_point(self, local: tuple[float, float, float]) -> torch.Tensor:
        """[N, 3] world position of a point fixed on the drawer, given in drawer-link coords."""
        offset = torch.tensor([local], dtype=torch.float32, device=self.device).expand(self.num_envs, 3)
        return (self.drawer_link.pose * Pose.create_from_pq(p=offset)).p

    def _task_privileged_state(self) -> dict[str, torch.Tensor]:
        """``handle_pos`` [N, 3] bar centre, ``open_dir`` [N, 3] unit pull direction,
        ``drawer_opening`` [N, 1] (m), ``place_pos`` [N, 3] tray floor point just inside the front
        panel, ``cube_pose`` [N, 7], ``cabinet_yaw`` [N, 1] (rad), ``cube_half_size`` [N, 1] (m),
        ``cube_in_tray`` [N, 1] (0/1, the cube within the tray now, released or not)."""
        q = self.cabinet.pose.q
        yaw = 2 * torch.atan2(q[:, 3], q[:, 0])
        open_dir = torch.stack([-torch.cos(yaw), -torch.sin(yaw), torch.zeros_like(yaw)], dim=1)
        place_local = (self.tray_front_x + 0.055, 0.0, self.TRAY_FLOOR_TOP_Z_M)
        return dict(
            handle_pos=self._drawer_point((self.handle_local_x, 0.0, self.HANDLE_Z_M)),
            open_dir=open_dir,
            drawer_opening=self._drawer_opening()[:, None],
            place_pos=self._drawer_point(place_local),
            cube_pose=self.cube.pose.raw_pose,
            cabinet_yaw=yaw[:, None],
            cube_half_size=torch.full((self.num_envs, 1), self.CUBE_HALF_SIZE_M, device=self.device),
            cube_in_tray=self._cube_inside()[:, None],
        )

    def _subgoal_progress(self) -> torch.Tensor:
        done = self.subgoals.sum(dim=1)
        opening = self._drawer_opening()
        to_cube = (self.agent.tcp.pose.p - self.cube.pose.p).norm(dim=1)
        place = self._drawer_point((self.tray_front_x + 0.055, 0.0, self.TRAY_FLOOR_TOP_Z_M))
        to_place = (self.cube.pose.p - place).norm(dim=1)
        stages = torch.stack(
            [
                opening / self.OPEN_THRESHOLD_M,
                0.5 * (1 - torch.tanh(5 * to_cube)) + 0.5 * (1 - torch.tanh(5 * to_place)),
                1 - opening / self.OPEN_THRESHOLD_M,
            ],
            dim=1,
        )
        return torch.gather(stages, 1, done.clamp(max=2)[:, None].long())[:, 0]
