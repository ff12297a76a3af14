"""PlaceBlocksOnPlates-v1: put each coloured block on the plate of the same colour."""

from __future__ import annotations

from typing import Any, ClassVar

import numpy as np
import sapien
import torch
from mani_skill.utils.registration import register_env
from mani_skill.utils.structs import Actor, Pose

from hifvla_ms.envs.tasks.base import FailReason, SubgoalTask
from hifvla_ms.envs.tasks.common import (
    PALETTE_NAMES,
    X_TO_Z,
    apply_colours,
    recolourable_builder,
    rest_reward,
    sample_permutations,
    sample_separated_xy,
    sample_uniform,
    yaw_quat,
)


@register_env("PlaceBlocksOnPlates-v1", max_episode_steps=250)
class PlaceBlocksOnPlatesEnv(SubgoalTask):
    """
    **Task Description:**
    ``num_blocks`` (3 by default, 2 allowed) coloured blocks and as many flat plates of the same
    colours lie on the table. Instruction: "put each block on the plate of the same colour". The
    plates are kinematic (they do not move); the blocks are 4 cm cubes.

    There is one subgoal per block, in block order (``block_<i>_on_plate``); the order in which the
    robot places them does not matter (``CHAINED_SUBGOALS = False``), so ``num_subgoals_done``
    counts the blocks placed so far.

    **Randomizations:**
    - colours: ``num_blocks`` distinct colours from a 6-colour palette; block i and plate i share one
    - xy positions of all blocks and plates in ``SPAWN_LOW_M``..``SPAWN_HIGH_M`` with footprints at
      least ``SPAWN_MARGIN_M`` apart (room for the open fingers); the blocks' yaw
    - the robot's initial joint positions (Gaussian noise, ``robot_init_qpos_noise``)

    **Success Conditions:**
    - block i on plate i (latched): the block rests on its matching plate (centre within
      ``ON_PLATE_XY_TOL_M`` of the plate's axis, height on the plate's top face within
      ``ON_PLATE_Z_TOL_M``), static, and not grasped. A block on a plate of another colour does not
      count (``info["on_wrong_plate"]`` reports it).
    - success: every block's subgoal latched at an earlier step (the base's rule: ManiSkill's
      env-state replay reproduces it), and every block on its plate and released now, so a block
      knocked off while placing another does not count. The now-check reads positions, not the
      static threshold the latch used: the replayed step off a restored state (no contact warm
      start) can move a resting block over 1 cm/s (measured: 1.04 cm/s against 0.5 recorded).
    - failure: a block off the table (``OBJECT_OFF_TABLE``).
    """

    INSTRUCTION_TEMPLATE = "put each block on the plate of the same colour"
    TASK_STATE_KEYS = ("colour_ids",)
    CHAINED_SUBGOALS = False
    NUM_BLOCKS_ALLOWED: ClassVar[tuple[int, ...]] = (2, 3)

    BLOCK_HALF_SIZE_M: ClassVar[float] = 0.02
    BLOCK_FOOTPRINT_RADIUS_M: ClassVar[float] = 0.029  # half diagonal
    PLATE_RADIUS_M: ClassVar[float] = 0.045
    PLATE_THICKNESS_M: ClassVar[float] = 0.01

    SPAWN_LOW_M: ClassVar[tuple[float, float]] = (-0.14, -0.24)
    SPAWN_HIGH_M: ClassVar[tuple[float, float]] = (0.12, 0.24)
    SPAWN_MARGIN_M: ClassVar[float] = 0.03  # the open fingers reach 4 cm from a block's axis
    SPAWN_TRIES: ClassVar[int] = 512

    ON_PLATE_XY_TOL_M: ClassVar[float] = 0.035  # block centre over the plate, not on its rim
    ON_PLATE_Z_TOL_M: ClassVar[float] = 0.006
    OFF_TABLE_Z_M: ClassVar[float] = -0.05

    def __init__(self, *args: Any, num_blocks: int = 3, **kwargs: Any):
        if num_blocks not in self.NUM_BLOCKS_ALLOWED:
            raise ValueError(f"num_blocks must be one of {self.NUM_BLOCKS_ALLOWED}, got {num_blocks}")
        self.num_blocks = num_blocks
        # One subgoal per block; set before BaseEnv.__init__ builds the scene and task tensors.
        self.SUBGOAL_NAMES = tuple(f"block_{i}_on_plate" for i in range(num_blocks))
        super().__init__(*args, **kwargs)

    @property
    def plate_top_z(self) -> float:
        """Height (m) of a plate's top face above the table."""
        return self.PLATE_THICKNESS_M

    # ------------------------------------------------------------------ scene
    def _load_scene(self, options: dict) -> None:
        super()._load_scene(options)
        half = self.BLOCK_HALF_SIZE_M
        self.blocks: list[Actor] = []
        self.plates: list[Actor] = []
        self._block_materials: list[list[sapien.render.RenderMaterial]] = []
        self._plate_materials: list[list[sapien.render.RenderMaterial]] = []
        for i in range(self.num_blocks):
            y = 0.1 * (i - 1)
            builder = recolourable_builder(self.scene)
            builder.add_box_collision(half_size=[half] * 3)
            builder.add_box_visual(half_size=[half] * 3)
            builder.initial_pose = sapien.Pose(p=[-0.05, y, half])
            self.blocks.append(builder.build(f"block_{i}"))
            self._block_materials.append(builder.materials)

            builder = recolourable_builder(self.scene)
            disc = sapien.Pose([0.0, 0.0, self.PLATE_THICKNESS_M / 2], X_TO_Z)
            builder.add_cylinder_collision(disc, self.PLATE_RADIUS_M, self.PLATE_THICKNESS_M / 2)
            builder.add_cylinder_visual(disc, self.PLATE_RADIUS_M, self.PLATE_THICKNESS_M / 2)
            builder.initial_pose = sapien.Pose(p=[0.08, y, 0.0])
            self.plates.append(builder.build_kinematic(f"plate_{i}"))
            self._plate_materials.append(builder.materials)
        self.colour_ids = torch.zeros((self.num_envs, self.num_blocks), dtype=torch.long, device=self.device)
        self._on_plate_now = torch.zeros(
            (self.num_envs, self.num_blocks), dtype=torch.bool, device=self.device
        )

    def _initialize_episode(self, env_idx: torch.Tensor, options: dict) -> None:
        super()._initialize_episode(env_idx, options)
        b, k = len(env_idx), self.num_blocks
        rng = self._batched_episode_rng[env_idx]
        colours = sample_permutations(rng, len(PALETTE_NAMES))[:, :k]
        self.colour_ids[env_idx] = torch.as_tensor(colours, device=self.device)
        radii = (self.BLOCK_FOOTPRINT_RADIUS_M,) * k + (self.PLATE_RADIUS_M,) * k
        xy = sample_separated_xy(
            rng, radii, self.SPAWN_LOW_M, self.SPAWN_HIGH_M, self.SPAWN_MARGIN_M, tries=self.SPAWN_TRIES
        )
        xy = torch.as_tensor(xy, dtype=torch.float32, device=self.device)
        yaw = torch.as_tensor(
            sample_uniform(rng, 0.0, np.pi / 2, (k,)), dtype=torch.float32, device=self.device
        )
        z = torch.zeros((b, 1), device=self.device)
        for i, (block, plate) in enumerate(zip(self.blocks, self.plates, strict=True)):
            block.set_pose(
                Pose.create_from_pq(
                    p=torch.cat([xy[:, i], z + self.BLOCK_HALF_SIZE_M], 1), q=yaw_quat(yaw[:, i])
                )
            )
            plate.set_pose(Pose.create_from_pq(p=torch.cat([xy[:, k + i], z], 1)))
        self._after_task_state_restored(env_idx)

    def _after_task_state_restored(self, env_idx: torch.Tensor) -> None:
        # Colours are render state: re-apply them on reset and when a recorded state is restored.
        ids = self.colour_ids[env_idx].cpu()
        for i in range(self.num_blocks):
            apply_colours(self._block_materials[i], env_idx.cpu(), ids[:, i])
            apply_colours(self._plate_materials[i], env_idx.cpu(), ids[:, i])

    # ------------------------------------------------------------------ evaluation
    def _resting_on(self) -> torch.Tensor:
        """bool[N, B, P]: block b lies flat on plate p's top face over the plate (any colour)."""
        block_p = torch.stack([blk.pose.p for blk in self.blocks], dim=1)  # [N, B, 3]
        plate_p = torch.stack([plt.pose.p for plt in self.plates], dim=1)  # [N, P, 3]
        offset = block_p[:, :, None] - plate_p[:, None]  # [N, B, P, 3]
        xy_ok = torch.linalg.norm(offset[..., :2], dim=-1) < self.ON_PLATE_XY_TOL_M
        z_ok = (offset[..., 2] - (self.plate_top_z + self.BLOCK_HALF_SIZE_M)).abs() < self.ON_PLATE_Z_TOL_M
        return xy_ok & z_ok

    def _subgoal_conditions(self) -> torch.Tensor:
        resting = torch.diagonal(self._resting_on(), dim1=1, dim2=2)  # [N, B]: plate of its own colour
        grasped = torch.stack([self.agent.is_grasping(blk) for blk in self.blocks], dim=1)
        static = torch.stack([blk.is_static(lin_thresh=1e-2, ang_thresh=0.5) for blk in self.blocks], dim=1)
        released = static & ~grasped
        self._on_plate_now = resting & released
        self._placed_now = resting & ~grasped
        return self._on_plate_now

    def evaluate(self) -> dict[str, Any]:
        info = super().evaluate()
        info["success"] = info["success"] & self._placed_now.all(dim=1)  # class docstring
        return info

    def _failure_reasons(self) -> torch.Tensor:
        lowest = torch.stack([blk.pose.p[:, 2] for blk in self.blocks], dim=1).min(dim=1).values
        off = lowest < self.OFF_TABLE_Z_M
        return torch.where(off, int(FailReason.OBJECT_OFF_TABLE), 0).to(torch.int32)

    def _evaluate_extras(self) -> dict[str, torch.Tensor]:
        resting = self._resting_on()
        own = torch.eye(self.num_blocks, dtype=torch.bool, device=self.device)
        return dict(on_plate=self._on_plate_now.clone(), on_wrong_plate=(resting & ~own).any(dim=2))

    # ------------------------------------------------------------------ observations
    def _task_privileged_state(self) -> dict[str, torch.Tensor]:
        """``block_pose`` [N, 7B] (p, wxyz q per block), ``plate_pos`` [N, 3B], ``block_on_plate`` [N, B];
        geometry: ``block_rest_height`` [N, 1] (a block resting on a plate has its centre this high
        above ``plate_pos``, m)."""
        return dict(
            block_pose=torch.cat([blk.pose.raw_pose for blk in self.blocks], dim=1),
            plate_pos=torch.cat([plt.pose.p for plt in self.plates], dim=1),
            block_on_plate=self._on_plate_now.float(),
            block_rest_height=torch.full(
                (self.num_envs, 1), self.plate_top_z + self.BLOCK_HALF_SIZE_M, device=self.device
            ),
        )

    # ------------------------------------------------------------------ rewards
    def _subgoal_progress(self) -> torch.Tensor:
        """For the first block not yet placed: half for reaching it, half for its distance to its plate."""
        n = self.num_envs
        todo = (~self.subgoals).float().argmax(dim=1)  # first unlatched block (0 when all done)
        rows = torch.arange(n, device=self.device)
        block_p = torch.stack([blk.pose.p for blk in self.blocks], dim=1)[rows, todo]
        plate_p = torch.stack([plt.pose.p for plt in self.plates], dim=1)[rows, todo]
        reach = rest_reward(torch.linalg.norm(self.agent.tcp.pose.p - block_p, dim=1))
        place = rest_reward(torch.linalg.norm(block_p[:, :2] - plate_p[:, :2], dim=1))
        return 0.5 * reach + 0.5 * place
