"""ShellGame-v1: a cube under one of three identical cups, shuffled on camera; lift that cup, touch the cube."""

from __future__ import annotations

from typing import Any, ClassVar

import numpy as np
import sapien
import torch
from mani_skill.utils.registration import register_env
from mani_skill.utils.structs import Actor, Pose

from hifvla_ms.envs.tasks.base import FailReason, SubgoalTask
from hifvla_ms.envs.tasks.common import UpturnedBowl, check_choice, is_upright, rest_reward, sample_uniform

CUES: tuple[str, ...] = ("visible_shuffle", "static")
CUP_RGBA = (0.55, 0.45, 0.35, 1.0)  # one colour for all three cups: they must look the same
CUBE_RGBA = (0.85, 0.08, 0.08, 1.0)


@register_env("ShellGame-v1", max_episode_steps=200)
class ShellGameEnv(SubgoalTask):
    """
    **Task Description:**
    The shell game (MIKASA-Robo has one): three identical upturned cups stand in a row, and a cube
    is under one of them. At the start the task itself raises that cup (the cameras see the cube),
    lowers it over the cube and then, with ``cue="visible_shuffle"`` (default), swaps neighbouring
    cups ``NUM_SWAPS`` times along arcs, the cube travelling with its cup. The instruction is "lift
    the cup that hides the cube and touch the cube". After the shuffle all cups look the same, so
    only memory of the motion tells which one to lift. ``cue="static"`` skips the swaps (an easy
    control: only the reveal has to be remembered).

    The cups are dynamic (the robot lifts them by their knobs); during the scripted phase the task
    teleports cups and cube every control step to poses computed from the episode parameters and
    the script's step count ``script_t`` (task state, so a restored state knows whether the script
    is over; nothing is read back from the simulator), in ``_after_control_step`` so observations
    show the scripted pose. On ``physx_cuda`` that write is fetch, write the rows of the scripted
    envs, apply (ManiSkill's own step applies no rigid-body data), so the other envs are untouched.

    **Randomizations:**
    - which cup hides the cube (``cube_cup``)
    - the ``NUM_SWAPS`` swaps: each exchanges slots (0, 1) or (1, 2)
    - the row's x position (``ROW_X_RANGE_M``) and a small y jitter per slot
    - the robot's initial joint positions (Gaussian noise, ``robot_init_qpos_noise``)

    **Success Conditions:**
    - lifted: after the scripted phase, the cup over the cube has its rim ``LIFTED_Z_M`` above the table
    - touched (after lifted): the TCP within ``TOUCH_TOL_M`` of the cube's top face centre
    - failure: lifting another cup (``WRONG_OBJECT``), an object off the table (``OBJECT_OFF_TABLE``)
    """

    SUBGOAL_NAMES = ("lifted_cup", "touched_cube")
    INSTRUCTION_TEMPLATE = "lift the cup that hides the cube and touch the cube"
    TASK_STATE_KEYS = ("cube_cup", "swaps", "slot_xy", "script_t")

    CUBE_HALF_SIZE_M: ClassVar[float] = 0.02
    CUP: ClassVar[UpturnedBowl] = UpturnedBowl()  # all three cups: CoverAndStack's bowl shape

    SLOT_Y_M: ClassVar[tuple[float, float, float]] = (-0.15, 0.0, 0.15)
    SLOT_Y_JITTER_M: ClassVar[float] = 0.01
    ROW_X_RANGE_M: ClassVar[tuple[float, float]] = (-0.04, 0.04)

    # Scripted phase, in control steps (20 Hz): reveal (cup raised over the cube), lower, swaps.
    REVEAL_STEPS: ClassVar[int] = 8
    REVEAL_HEIGHT_M: ClassVar[float] = 0.07  # rim 3 cm above the cube's top face
    LOWER_STEPS: ClassVar[int] = 6
    NUM_SWAPS: ClassVar[int] = 3
    SWAP_STEPS: ClassVar[int] = 10
    SWAP_BULGE_M: ClassVar[float] = 0.075  # x offset mid-swap: the two cups pass 15 cm apart

    LIFTED_Z_M: ClassVar[float] = 0.05
    TOUCH_TOL_M: ClassVar[float] = 0.02
    OFF_TABLE_Z_M: ClassVar[float] = -0.05
    UPRIGHT_COS: ClassVar[float] = 0.966  # cos 15 deg, for the reward's "cup put back down" check

    def __init__(self, *args: Any, cue: str = "visible_shuffle", **kwargs: Any):
        self.cue = check_choice("cue", cue, CUES)
        super().__init__(*args, **kwargs)

    @property
    def knob_top_z(self) -> float:
        """Height (m) of a cup knob's top face above the cup origin."""
        return self.CUP.knob_top_z_m

    @property
    def script_steps(self) -> int:
        """Control steps the task moves the cups itself (the last scripted pose is set at this step)."""
        swaps = self.NUM_SWAPS * self.SWAP_STEPS if self.cue == "visible_shuffle" else 0
        return self.REVEAL_STEPS + self.LOWER_STEPS + swaps

    # ------------------------------------------------------------------ scene
    def _load_scene(self, options: dict) -> None:
        super()._load_scene(options)
        half = self.CUBE_HALF_SIZE_M
        builder = self.scene.create_actor_builder()
        builder.add_box_collision(half_size=[half] * 3)
        builder.add_box_visual(
            half_size=[half] * 3, material=sapien.render.RenderMaterial(base_color=CUBE_RGBA)
        )
        builder.initial_pose = sapien.Pose(p=[0.0, 0.0, half])
        self.cube: Actor = builder.build("cube")
        self.cups: list[Actor] = []
        for i, y in enumerate(self.SLOT_Y_M):
            builder = self.scene.create_actor_builder()
            self.CUP.add_shapes(builder)
            for record in builder.visual_records:
                record.material = sapien.render.RenderMaterial(base_color=CUP_RGBA, roughness=0.6)
            builder.initial_pose = sapien.Pose(p=[0.0, y, self.CUP.spawn_z_m])
            self.cups.append(builder.build(f"cup_{i}"))
        n = self.num_envs
        self.cube_cup = torch.zeros(n, dtype=torch.long, device=self.device)  # cup i starts in slot i
        self.swaps = torch.zeros((n, self.NUM_SWAPS), dtype=torch.long, device=self.device)  # swap (s, s+1)
        self.slot_xy = torch.zeros((n, 3, 2), device=self.device)
        self.script_t = torch.zeros(n, dtype=torch.long, device=self.device)  # scripted steps done

    def _initialize_episode(self, env_idx: torch.Tensor, options: dict) -> None:
        super()._initialize_episode(env_idx, options)
        b = len(env_idx)
        rng = self._batched_episode_rng[env_idx]
        cube_cup = np.asarray(rng.randint(0, 3)).reshape(b)
        swaps = np.asarray(rng.randint(0, 2, size=self.NUM_SWAPS)).reshape(b, self.NUM_SWAPS)
        row_x = sample_uniform(rng, *self.ROW_X_RANGE_M, size=(1,))
        jitter = sample_uniform(rng, -self.SLOT_Y_JITTER_M, self.SLOT_Y_JITTER_M, (3,))
        with torch.device(self.device):
            self.cube_cup[env_idx] = torch.as_tensor(cube_cup).long()
            self.swaps[env_idx] = torch.as_tensor(swaps).long()
            slot_y = torch.tensor(self.SLOT_Y_M, dtype=torch.float32)[None] + torch.as_tensor(jitter).float()
            slot_x = torch.as_tensor(row_x).float().expand(b, 3)
            self.slot_xy[env_idx] = torch.stack([slot_x, slot_y], dim=-1)
            self.script_t[env_idx] = 0
            cups, cube = self._scripted_positions(env_idx, torch.zeros(b, dtype=torch.long))
            for i, cup in enumerate(self.cups):
                cup.set_pose(Pose.create_from_pq(p=cups[:, i]))
            self.cube.set_pose(Pose.create_from_pq(p=cube))

    # ------------------------------------------------------------------ the scripted shuffle
    def _scripted_positions(
        self, env_idx: torch.Tensor, t: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """(cup positions [b, 3, 3], cube position [b, 3]) of envs ``env_idx`` at control step ``t`` [b].

        Pure function of the episode parameters and ``t``: nothing is read from the simulator, so it
        is the same on CPU and GPU (where poses read outside reset may be a step stale).
        """
        b = len(env_idx)
        rows = torch.arange(b, device=self.device)
        slot_xy = self.slot_xy[env_idx]
        cube_cup = self.cube_cup[env_idx]
        t = t.to(self.device).float()
        slot_of_cup = torch.arange(3, device=self.device).repeat(b, 1)
        moving = torch.zeros(b, dtype=torch.bool, device=self.device)
        moving_xy = torch.zeros((b, 2, 2), device=self.device)  # (cup from slot a, cup from slot a+1)
        moving_cups = torch.zeros((b, 2), dtype=torch.long, device=self.device)
        swaps = self.NUM_SWAPS if self.cue == "visible_shuffle" else 0
        for k in range(swaps):
            start = self.REVEAL_STEPS + self.LOWER_STEPS + k * self.SWAP_STEPS
            s = ((t - start) / self.SWAP_STEPS).clamp(0.0, 1.0)  # progress of swap k at step t
            a = self.swaps[env_idx, k]
            cup_a = (slot_of_cup == a[:, None]).long().argmax(dim=1)
            cup_b = (slot_of_cup == (a + 1)[:, None]).long().argmax(dim=1)
            in_progress = (s > 0) & (s < 1)
            u = (1 - torch.cos(torch.pi * s)) / 2  # eased progress along y
            bulge = torch.stack([self.SWAP_BULGE_M * torch.sin(torch.pi * s), torch.zeros_like(s)], dim=1)
            pa, pb = slot_xy[rows, a], slot_xy[rows, a + 1]
            xy_a = pa + (pb - pa) * u[:, None] + bulge
            xy_b = pb + (pa - pb) * u[:, None] - bulge
            moving = moving | in_progress
            moving_xy = torch.where(in_progress[:, None, None], torch.stack([xy_a, xy_b], dim=1), moving_xy)
            moving_cups = torch.where(in_progress[:, None], torch.stack([cup_a, cup_b], dim=1), moving_cups)
            done = (s >= 1)[:, None]
            swapped = slot_of_cup.clone()
            swapped[rows, cup_a], swapped[rows, cup_b] = a + 1, a
            slot_of_cup = torch.where(done, swapped, slot_of_cup)
        xy = torch.gather(slot_xy, 1, slot_of_cup[..., None].expand(b, 3, 2)).clone()  # [b, cup, 2]
        for j in range(2):
            current = xy[rows, moving_cups[:, j]]
            xy[rows, moving_cups[:, j]] = torch.where(moving[:, None], moving_xy[:, j], current)
        # Reveal: the cube's cup hovers over the cube, then comes down over it.
        lower = ((t - self.REVEAL_STEPS) / self.LOWER_STEPS).clamp(0.0, 1.0)
        z = torch.full((b, 3), self.CUP.spawn_z_m, device=self.device)
        z[rows, cube_cup] += (1 - lower) * self.REVEAL_HEIGHT_M
        cups = torch.cat([xy, z[..., None]], dim=-1)
        cube = torch.cat(
            [xy[rows, cube_cup], torch.full((b, 1), self.CUBE_HALF_SIZE_M, device=self.device)], 1
        )
        return cups, cube

    def _after_control_step(self) -> None:
        active = self.script_t < self.script_steps
        if not bool(active.any()):
            return
        self.script_t = torch.where(active, self.script_t + 1, self.script_t)
        idx = active.nonzero()[:, 0]
        cups, cube = self._scripted_positions(idx, self.script_t[idx])
        if self.gpu_sim_enabled:
            # The rigid-body buffer was fetched before this step's simulation: refresh it, write the
            # scripted envs' rows only (through the reset mask, which set_pose honours), push it back.
            self.scene.px.gpu_fetch_rigid_dynamic_data()
            saved_mask = self.scene._reset_mask
            self.scene._reset_mask = active.to(saved_mask.device)
        try:
            zeros = torch.zeros((len(idx), 3), device=self.device)
            for i, cup in enumerate(self.cups):
                cup.set_pose(Pose.create_from_pq(p=cups[:, i]))
                cup.set_linear_velocity(zeros)
                cup.set_angular_velocity(zeros)
            self.cube.set_pose(Pose.create_from_pq(p=cube))
            self.cube.set_linear_velocity(zeros)
            self.cube.set_angular_velocity(zeros)
        finally:
            if self.gpu_sim_enabled:
                self.scene._reset_mask = saved_mask
        if self.gpu_sim_enabled:
            self.scene.px.gpu_apply_rigid_dynamic_data()

    # ------------------------------------------------------------------ evaluation
    def _scripted_now(self) -> torch.Tensor:
        """bool[N]: the task still moves the cups (the robot's actions do not count yet)."""
        return self.script_t < self.script_steps

    def _cup_poses(self) -> torch.Tensor:
        """[N, 3, 7] raw poses of the three cups."""
        return torch.stack([cup.pose.raw_pose for cup in self.cups], dim=1)

    def _target_cup_pose(self) -> torch.Tensor:
        """[N, 7] raw pose of the cup over the cube."""
        return self._cup_poses()[torch.arange(self.num_envs, device=self.device), self.cube_cup]

    def _cube_top(self) -> torch.Tensor:
        return self.cube.pose.p + torch.tensor([0.0, 0.0, self.CUBE_HALF_SIZE_M], device=self.device)

    def _subgoal_conditions(self) -> torch.Tensor:
        free = ~self._scripted_now()
        lifted = free & (self._target_cup_pose()[:, 2] > self.LIFTED_Z_M)
        touched = free & (
            torch.linalg.norm(self.agent.tcp.pose.p - self._cube_top(), dim=1) < self.TOUCH_TOL_M
        )
        return torch.stack([lifted, touched], dim=1)

    def _failure_reasons(self) -> torch.Tensor:
        z = self._cup_poses()[..., 2]  # [N, 3]
        other = torch.ones_like(z, dtype=torch.bool)
        other[torch.arange(self.num_envs, device=self.device), self.cube_cup] = False
        wrong = ~self._scripted_now() & ((z > self.LIFTED_Z_M) & other).any(dim=1)
        reason = torch.where(wrong, int(FailReason.WRONG_OBJECT), int(FailReason.NONE))
        lowest = torch.cat([z, self.cube.pose.p[:, 2:]], dim=1).min(dim=1).values
        return torch.where(lowest < self.OFF_TABLE_Z_M, int(FailReason.OBJECT_OFF_TABLE), reason).to(
            torch.int32
        )

    def _evaluate_extras(self) -> dict[str, torch.Tensor]:
        return dict(shuffling=self._scripted_now())

    # ------------------------------------------------------------------ observations
    def _task_privileged_state(self) -> dict[str, torch.Tensor]:
        """``cube_pose`` and ``target_cup_pose`` (the cup over the cube) [N, 7], ``cup_poses`` [N, 21],
        ``script_steps_left`` [N, 1] (steps the task still moves the cups), ``knob_top_z`` [N, 1] (knob
        top above a cup's origin, m), ``cube_half_size`` [N, 1] (m); what one frame shows of the cube,
        for the memoryless expert: ``cube_hidden`` [N, 1] (0/1: the cup over the cube stands on it,
        rim below the cube's top face, so no camera sees the cube) and ``cube_uncovered`` [N, 1] (0/1:
        that cup stands off the cube in xy, or its rim is above ``LIFTED_Z_M``: the frame shows the
        cup lifted off the cube, the non-latched form of the ``lifted_cup`` condition)."""
        left = self.script_steps - self.script_t
        cup = self._target_cup_pose()
        over = torch.linalg.norm(cup[:, :2] - self.cube.pose.p[:, :2], dim=1) < self.CUP.rim_radius_m
        return dict(
            cube_pose=self.cube.pose.raw_pose,
            target_cup_pose=self._target_cup_pose(),
            cup_poses=self._cup_poses().reshape(self.num_envs, 21),
            script_steps_left=left.float()[:, None],
            knob_top_z=torch.full((self.num_envs, 1), self.knob_top_z, device=self.device),
            cube_half_size=torch.full((self.num_envs, 1), self.CUBE_HALF_SIZE_M, device=self.device),
            cube_hidden=(over & (cup[:, 2] < 2 * self.CUBE_HALF_SIZE_M))[:, None].float(),
            cube_uncovered=(~over | (cup[:, 2] > self.LIFTED_Z_M))[:, None].float(),
        )

    # ------------------------------------------------------------------ rewards
    def _subgoal_progress(self) -> torch.Tensor:
        """Lifting: half for reaching the right knob, half for the cup's height; then reaching the cube."""
        cup = self._target_cup_pose()
        knob = cup[:, :3] + torch.tensor([0.0, 0.0, self.knob_top_z], device=self.device)
        tcp = self.agent.tcp.pose.p
        lift = (cup[:, 2] / self.LIFTED_Z_M).clamp(0, 1) * is_upright(cup[:, 3:], self.UPRIGHT_COS).float()
        lifting = 0.5 * rest_reward(torch.linalg.norm(tcp - knob, dim=1)) + 0.5 * lift
        touching = rest_reward(torch.linalg.norm(tcp - self._cube_top(), dim=1))
        return torch.where(self.subgoals[:, 0], touching, lifting)
