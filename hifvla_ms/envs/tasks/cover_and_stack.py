"""CoverAndStack-v1: cover a cube with one bowl, then stack the other bowl on that bowl."""

from __future__ import annotations

from typing import ClassVar

import numpy as np
import sapien
import torch
from mani_skill.utils.registration import register_env
from mani_skill.utils.structs import Actor, Pose

from hifvla_ms.envs.tasks import common
from hifvla_ms.envs.tasks.base import FailReason, SubgoalTask
from hifvla_ms.envs.tasks.common import PALETTE_NAMES, UpturnedBowl, is_upright, rest_reward


@register_env("CoverAndStack-v1", max_episode_steps=160)
class CoverAndStackEnv(SubgoalTask):
    """
    **Task Description:**
    A cube and two bowls stand on the table; the bowls start upside down (rim down, like cups),
    each with a small knob on its base. The instruction names the cover bowl and the stack bowl:
    "cover the <colour> cube with the <colour> bowl, then stack the <colour> bowl on it". The robot
    picks the cover bowl by its knob and puts it over the cube (which is then hidden from every
    camera), then picks the other bowl and places it on top of the first.

    A bowl is one dynamic actor made of convex pieces: a flat base disc, a ring of
    ``BOWL.num_wall_segments`` thin box walls that flare out towards the rim, and a cylindrical
    knob; the visual shapes are the same pieces. The base disc overhangs the wall, so a bowl placed
    on another rests on that lip with the lower bowl's knob inside it.

    **Randomizations:**
    - colours: cube and bowls get three distinct colours from a 6-colour palette
    - which bowl is the cover bowl (the other is the stack bowl)
    - xy positions of cube and bowls in ``SPAWN_LOW_M``..``SPAWN_HIGH_M``, bowl footprints (the
      cube counts as one: the cover bowl goes there) at least ``SPAWN_MARGIN_M`` apart; cube yaw
    - the robot's initial joint positions (Gaussian noise, ``robot_init_qpos_noise``)

    **Success Conditions:**
    - covered: the cover bowl rests rim down on the table (upright within ``UPRIGHT_COS``, static,
      not grasped) with the cube on the table within ``COVER_XY_TOL_M`` of its axis
    - stacked (after covered): the stack bowl rests rim down on the cover bowl (axes within
      ``STACK_XY_TOL_M``, height offset ``bowl_stack_offset`` +- ``STACK_Z_TOL_M``, static, not
      grasped) while the cube is still covered
    - failure: the stack bowl put over the cube first (``WRONG_ORDER``), a bowl tipped over
      (``OBJECT_DROPPED``), or an object off the table (``OBJECT_OFF_TABLE``)
    """

    SUBGOAL_NAMES = ("covered", "stacked")
    INSTRUCTION_TEMPLATE = "cover the {cube} cube with the {cover} bowl, then stack the {stack} bowl on it"
    TASK_STATE_KEYS = ("colour_ids", "cover_idx")

    CUBE_HALF_SIZE_M: ClassVar[float] = 0.02
    BOWL: ClassVar[UpturnedBowl] = UpturnedBowl()  # both bowls (common.UpturnedBowl)

    SPAWN_LOW_M: ClassVar[tuple[float, float]] = (-0.12, -0.22)
    SPAWN_HIGH_M: ClassVar[tuple[float, float]] = (0.10, 0.22)
    SPAWN_MARGIN_M: ClassVar[float] = 0.02  # gap between footprints: room for the fingers

    COVER_XY_TOL_M: ClassVar[float] = 0.025  # rim inner radius - cube half diagonal ~ 0.027
    STACK_XY_TOL_M: ClassVar[float] = 0.02
    STACK_Z_TOL_M: ClassVar[float] = 0.008
    ON_TABLE_Z_M: ClassVar[float] = 0.008  # bowl origin height that counts as resting on the table
    UPRIGHT_COS: ClassVar[float] = 0.966  # cos 15 deg
    TIPPED_COS: ClassVar[float] = 0.5  # cos 60 deg: a bowl past this has fallen over
    OFF_TABLE_Z_M: ClassVar[float] = -0.05

    @property
    def bowl_stack_offset(self) -> float:
        """Height (m) of a bowl resting on another above the lower bowl's origin."""
        return self.BOWL.stack_offset_m

    @property
    def knob_top_z(self) -> float:
        """Height (m) of the knob's top face above the bowl origin."""
        return self.BOWL.knob_top_z_m

    # ------------------------------------------------------------------ scene
    def _load_scene(self, options: dict) -> None:
        super()._load_scene(options)
        builder = common.recolourable_builder(self.scene)
        half = self.CUBE_HALF_SIZE_M
        builder.add_box_collision(half_size=[half] * 3)
        builder.add_box_visual(half_size=[half] * 3)
        builder.initial_pose = sapien.Pose(p=[0.0, 0.0, half])
        self.cube: Actor = builder.build("cube")
        self._cube_materials = builder.materials

        self.bowls: list[Actor] = []
        self._bowl_materials: list[list[sapien.render.RenderMaterial]] = []
        for i in range(2):
            builder = common.recolourable_builder(self.scene)
            self.BOWL.add_shapes(builder)
            builder.initial_pose = sapien.Pose(p=[0.0, 0.2 * (2 * i - 1), self.BOWL.spawn_z_m])
            self.bowls.append(builder.build(f"bowl_{i}"))
            self._bowl_materials.append(builder.materials)

        n = self.num_envs
        self.colour_ids = torch.zeros((n, 3), dtype=torch.long, device=self.device)  # cube, bowl_0, bowl_1
        self.cover_idx = torch.zeros(n, dtype=torch.long, device=self.device)  # which bowl covers

    def _initialize_episode(self, env_idx: torch.Tensor, options: dict) -> None:
        super()._initialize_episode(env_idx, options)
        b = len(env_idx)
        rng = self._batched_episode_rng[env_idx]
        colours = torch.as_tensor(
            common.sample_permutations(rng, len(PALETTE_NAMES))[:, :3], device=self.device
        )
        self.colour_ids[env_idx] = colours
        self.cover_idx[env_idx] = torch.as_tensor(rng.randint(0, 2), device=self.device).reshape(b).long()
        # The cube gets a bowl-sized footprint too: the cover bowl will stand there, and it must
        # not touch the stack bowl.
        bowl_r = self.BOWL.base_radius_m
        xy = common.sample_separated_xy(
            rng, (bowl_r,) * 3, self.SPAWN_LOW_M, self.SPAWN_HIGH_M, self.SPAWN_MARGIN_M
        )
        cube_yaw = common.sample_uniform(rng, 0.0, np.pi / 2, (1,))[:, 0]
        xy = torch.as_tensor(xy, dtype=torch.float32, device=self.device)
        z = torch.zeros((b, 1), device=self.device)
        self.cube.set_pose(
            Pose.create_from_pq(
                p=torch.cat([xy[:, 0], z + self.CUBE_HALF_SIZE_M], dim=1),
                q=common.yaw_quat(torch.as_tensor(cube_yaw, dtype=torch.float32, device=self.device)),
            )
        )
        for i, bowl in enumerate(self.bowls):
            bowl.set_pose(Pose.create_from_pq(p=torch.cat([xy[:, i + 1], z + self.BOWL.spawn_z_m], dim=1)))
        self._after_task_state_restored(env_idx)

    def _after_task_state_restored(self, env_idx: torch.Tensor) -> None:
        # Colours are render state, not physical state: re-apply them whenever the episode
        # parameters change (reset or set_state_dict of a recorded state).
        ids = self.colour_ids[env_idx].cpu()
        common.apply_colours(self._cube_materials, env_idx.cpu(), ids[:, 0])
        for i, materials in enumerate(self._bowl_materials):
            common.apply_colours(materials, env_idx.cpu(), ids[:, i + 1])

    # ------------------------------------------------------------------ evaluation
    def _bowl_roles(self) -> tuple[Pose, Pose]:
        """(cover bowl raw pose [N, 7], stack bowl raw pose [N, 7]) chosen per env by ``cover_idx``."""
        poses = torch.stack([bowl.pose.raw_pose for bowl in self.bowls], dim=1)  # [N, 2, 7]
        rows = torch.arange(self.num_envs, device=self.device)
        return poses[rows, self.cover_idx], poses[rows, 1 - self.cover_idx]

    def _bowl_states(self) -> tuple[torch.Tensor, torch.Tensor]:
        """(grasped, static) bool[N, 2], columns reordered to (cover bowl, stack bowl)."""
        rows = torch.arange(self.num_envs, device=self.device)
        roles = torch.stack([self.cover_idx, 1 - self.cover_idx], dim=1)  # [N, 2] bowl index per role
        grasped = torch.stack([self.agent.is_grasping(bowl) for bowl in self.bowls], dim=1)
        static = torch.stack([bowl.is_static(lin_thresh=1e-2, ang_thresh=0.5) for bowl in self.bowls], dim=1)
        return grasped[rows[:, None], roles], static[rows[:, None], roles]

    def _covers_cube(self, bowl_pose: torch.Tensor) -> torch.Tensor:
        """bool[N]: the bowl stands rim down on the table around the (table-resting) cube."""
        cube_p = self.cube.pose.p
        xy_ok = torch.linalg.norm(bowl_pose[:, :2] - cube_p[:, :2], dim=1) < self.COVER_XY_TOL_M
        on_table = bowl_pose[:, 2] < self.ON_TABLE_Z_M
        cube_down = cube_p[:, 2] < self.CUBE_HALF_SIZE_M + 0.005
        return xy_ok & on_table & cube_down & is_upright(bowl_pose[:, 3:], self.UPRIGHT_COS)

    def _subgoal_conditions(self) -> torch.Tensor:
        cover, stack = self._bowl_roles()
        grasped, static = self._bowl_states()
        self._grasped_now = grasped  # reused by _evaluate_extras (runs after this in evaluate)
        covered = self._covers_cube(cover) & static[:, 0] & ~grasped[:, 0]
        offset = stack[:, :3] - cover[:, :3]
        stacked = (
            (torch.linalg.norm(offset[:, :2], dim=1) < self.STACK_XY_TOL_M)
            & ((offset[:, 2] - self.bowl_stack_offset).abs() < self.STACK_Z_TOL_M)
            & is_upright(stack[:, 3:], self.UPRIGHT_COS)
            & static[:, 1]
            & ~grasped[:, 1]
            & covered  # the final state keeps the cube covered
        )
        return torch.stack([covered, stacked], dim=1)

    def _failure_reasons(self) -> torch.Tensor:
        cover, stack = self._bowl_roles()
        reason = torch.zeros(self.num_envs, dtype=torch.int32, device=self.device)
        wrong_bowl = self._covers_cube(stack) & ~self.subgoals[:, 0]
        reason = torch.where(wrong_bowl, int(FailReason.WRONG_ORDER), reason)
        tipped = ~is_upright(cover[:, 3:], self.TIPPED_COS) | ~is_upright(stack[:, 3:], self.TIPPED_COS)
        reason = torch.where(tipped, int(FailReason.OBJECT_DROPPED), reason)
        lowest = torch.stack([self.cube.pose.p[:, 2], cover[:, 2], stack[:, 2]], dim=1).min(dim=1).values
        return torch.where(lowest < self.OFF_TABLE_Z_M, int(FailReason.OBJECT_OFF_TABLE), reason)

    def _evaluate_extras(self) -> dict[str, torch.Tensor]:
        grasped = self._grasped_now
        return dict(is_cover_bowl_grasped=grasped[:, 0], is_stack_bowl_grasped=grasped[:, 1])

    # ------------------------------------------------------------------ observations
    def _task_privileged_state(self) -> dict[str, torch.Tensor]:
        """``cube_pose``, ``cover_bowl_pose``, ``stack_bowl_pose``: [N, 7] (p, wxyz q), bowls by role;
        geometry: ``knob_top_z`` [N, 1] (knob top above a bowl's origin, m) and ``bowl_stack_offset``
        [N, 1] (a bowl resting on another sits this high above the lower bowl's origin, m);
        ``subgoals_now`` [N, 2]: the subgoal conditions in the current state, not latched (what one
        frame shows, for the memoryless expert)."""
        cover, stack = self._bowl_roles()
        ones = torch.ones((self.num_envs, 1), device=self.device)
        return dict(
            cube_pose=self.cube.pose.raw_pose,
            cover_bowl_pose=cover,
            stack_bowl_pose=stack,
            knob_top_z=ones * self.knob_top_z,
            bowl_stack_offset=ones * self.bowl_stack_offset,
            subgoals_now=self._subgoal_conditions(),
        )

    def _instruction_fields(self) -> list[dict[str, str]]:
        ids = self.colour_ids.cpu()
        cover = self.cover_idx.cpu()
        return [
            dict(
                cube=PALETTE_NAMES[ids[i, 0]],
                cover=PALETTE_NAMES[ids[i, 1 + cover[i]]],
                stack=PALETTE_NAMES[ids[i, 2 - cover[i]]],
            )
            for i in range(self.num_envs)
        ]

    # ------------------------------------------------------------------ rewards
    def _subgoal_progress(self) -> torch.Tensor:
        """Half for bringing the TCP to the active bowl's knob, half for the bowl reaching its goal."""
        cover, stack = self._bowl_roles()
        stacking = self.subgoals[:, 0]
        bowl = torch.where(stacking[:, None], stack, cover)
        goal_xy = torch.where(stacking[:, None], cover[:, :2], self.cube.pose.p[:, :2])
        knob = bowl[:, :3] + torch.tensor([0.0, 0.0, self.knob_top_z], device=self.device)
        reach = rest_reward(torch.linalg.norm(self.agent.tcp.pose.p - knob, dim=1))
        place = rest_reward(torch.linalg.norm(bowl[:, :2] - goal_xy, dim=1))
        return 0.5 * reach + 0.5 * place
