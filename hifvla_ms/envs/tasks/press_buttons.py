"""PressButtonsInOrder-v1: press three coloured spring buttons in an instructed order."""

from __future__ import annotations

from typing import ClassVar

import numpy as np
import sapien
import torch
from mani_skill.utils.registration import register_env
from mani_skill.utils.structs import Articulation, Pose

from hifvla_ms.envs.tasks.base import FailReason, SubgoalTask
from hifvla_ms.envs.tasks.common import (
    PALETTE_NAMES,
    PALETTE_RGBA,
    add_box,
    check_choice,
    sample_permutations,
    sample_uniform,
)

COLOUR_NAMES: tuple[str, ...] = PALETTE_NAMES[:3]  # red, green, blue
COLOUR_RGB: tuple[tuple[float, ...], ...] = PALETTE_RGBA[:3]
CUES: tuple[str, ...] = ("latch", "none")
# Joint frame x axis is the prismatic axis: rotate it onto world -z so positive qpos = pressed depth.
X_TO_DOWN = [0.7071068, 0.0, 0.7071068, 0.0]


@register_env("PressButtonsInOrder-v1", max_episode_steps=160)
class PressButtonsInOrderEnv(SubgoalTask):
    """
    **Task Description:**
    Three spring-loaded push buttons (red, green, blue caps on prismatic joints) sit on the table.
    The instruction names an order ("press the red button, then the blue button, then the green
    button"); the robot must press all three in that order. With ``cue="latch"`` (default) a
    pressed button stays ``LATCH_DEPTH_M`` lower (its spring target moves down), the only visual
    record of progress; with ``cue="none"`` it springs back fully, so only memory tells.

    **Randomizations:**
    - the three button positions: one per slot at y ~ -0.16 / 0 / 0.16 m with +-0.02 m y jitter
      and x uniform in [-0.08, 0.10] m
    - which colour sits in which slot (random permutation)
    - the instructed order (random permutation of the colours)
    - the robot's initial joint positions (Gaussian noise, ``robot_init_qpos_noise``)

    **Success Conditions:**
    - all three buttons pressed (cap travel past ``PRESS_THRESHOLD_M``) in the instructed order.
    - failure (terminates): a button pressed out of order (``FailReason.WRONG_ORDER``).
    """

    SUBGOAL_NAMES = ("pressed_1st", "pressed_2nd", "pressed_3rd")
    INSTRUCTION_TEMPLATE = "press the {first} button, then the {second} button, then the {third} button"
    TASK_STATE_KEYS = ("order", "pressed")

    HOUSING_HALF_SIZE_M: ClassVar[tuple[float, float, float]] = (0.035, 0.035, 0.015)
    CAP_HALF_SIZE_M: ClassVar[tuple[float, float, float]] = (0.024, 0.024, 0.01)
    CAP_REST_Z_M: ClassVar[float] = 0.045  # cap link centre above the table at rest
    TRAVEL_LIMIT_M: ClassVar[float] = 0.016
    PRESS_THRESHOLD_M: ClassVar[float] = 0.008
    LATCH_DEPTH_M: ClassVar[float] = 0.004  # "a few mm lower": well below the press threshold
    SPRING_STIFFNESS_N_PER_M: ClassVar[float] = 1000.0  # gravity sag of the cap ~0.4 mm
    SPRING_DAMPING_NS_PER_M: ClassVar[float] = 10.0
    SLOT_Y_M: ClassVar[tuple[float, float, float]] = (-0.16, 0.0, 0.16)
    SLOT_Y_JITTER_M: ClassVar[float] = 0.02
    SLOT_X_RANGE_M: ClassVar[tuple[float, float]] = (-0.08, 0.10)

    def __init__(self, *args, cue: str = "latch", **kwargs):
        self.cue = check_choice("cue", cue, CUES)
        super().__init__(*args, **kwargs)

    @property
    def cap_top_rest_z(self) -> float:
        """Height of a cap's top face above the table at rest (m)."""
        return self.CAP_REST_Z_M + self.CAP_HALF_SIZE_M[2]

    def _load_scene(self, options: dict) -> None:
        super()._load_scene(options)
        self.buttons: list[Articulation] = [
            self._build_button(name, rgb, y)
            for name, rgb, y in zip(COLOUR_NAMES, COLOUR_RGB, self.SLOT_Y_M, strict=True)
        ]
        n = self.num_envs
        self.order = torch.zeros((n, 3), dtype=torch.long, device=self.device)  # colour index per rank
        self.pressed = torch.zeros((n, 3), dtype=torch.bool, device=self.device)  # per colour
        self._wrong_press = torch.zeros(n, dtype=torch.bool, device=self.device)

    def _build_button(self, colour: str, rgb: tuple[float, ...], y: float) -> Articulation:
        builder = self.scene.create_articulation_builder()
        builder.initial_pose = sapien.Pose(p=[0.0, y, 0.0])
        housing = builder.create_link_builder(parent=None)
        housing.set_name("housing")
        hz = self.HOUSING_HALF_SIZE_M[2]
        add_box(housing, self.HOUSING_HALF_SIZE_M, (0.35, 0.35, 0.38), pos=(0.0, 0.0, hz))
        cap = builder.create_link_builder(parent=housing)
        cap.set_name("cap")
        add_box(cap, self.CAP_HALF_SIZE_M, rgb)
        cap.set_joint_name("press_joint")
        cap.set_joint_properties(
            "prismatic",
            limits=[[0.0, self.TRAVEL_LIMIT_M]],
            pose_in_parent=sapien.Pose(p=[0.0, 0.0, self.CAP_REST_Z_M], q=X_TO_DOWN),
            pose_in_child=sapien.Pose(q=X_TO_DOWN),
            friction=0.0,
            damping=0.0,
        )
        button = builder.build(name=f"button_{colour}", fix_root_link=True)
        button.active_joints[0].set_drive_properties(
            self.SPRING_STIFFNESS_N_PER_M, self.SPRING_DAMPING_NS_PER_M
        )
        return button

    def _initialize_episode(self, env_idx: torch.Tensor, options: dict) -> None:
        super()._initialize_episode(env_idx, options)
        b = len(env_idx)
        rng = self._batched_episode_rng[env_idx]
        slot_of_colour = sample_permutations(rng, 3)
        order = sample_permutations(rng, 3)
        x = sample_uniform(rng, *self.SLOT_X_RANGE_M, size=(3,))
        y = np.asarray(self.SLOT_Y_M)[None] + sample_uniform(
            rng, -self.SLOT_Y_JITTER_M, self.SLOT_Y_JITTER_M, (3,)
        )
        with torch.device(self.device):
            slot_xy = torch.as_tensor(np.stack([x, y], axis=-1), dtype=torch.float32)  # [b, slot, 2]
            colour_xy = torch.gather(
                slot_xy, 1, torch.as_tensor(slot_of_colour)[..., None].expand(b, 3, 2)
            )  # [b, colour, 2]
            for c, button in enumerate(self.buttons):
                p = torch.zeros((b, 3))
                p[:, :2] = colour_xy[:, c]
                button.set_pose(Pose.create_from_pq(p=p))
                button.set_qpos(torch.zeros((b, 1)))
                button.set_qvel(torch.zeros((b, 1)))
                button.set_joint_drive_targets(torch.zeros((b, 1)), joints=button.active_joints)
            self.order[env_idx] = torch.as_tensor(order)
            self.pressed[env_idx] = False
            self._wrong_press[env_idx] = False

    # ------------------------------------------------------------------ evaluation
    def _button_depth(self) -> torch.Tensor:
        """[N, 3] cap travel below rest (m), per colour."""
        return torch.cat([button.get_qpos() for button in self.buttons], dim=1)

    def _update_task_state(self) -> None:
        now_down = self._button_depth() > self.PRESS_THRESHOLD_M
        new = now_down & ~self.pressed
        # rank_of[c] = position of colour c in the instructed order. The m buttons newly pressed
        # this step are legal iff they are exactly ranks k..k+m-1 (k = presses so far).
        rank_of = torch.argsort(self.order, dim=1)
        k = self.pressed.sum(dim=1, keepdim=True)
        m = new.sum(dim=1, keepdim=True)
        self._wrong_press = (new & (rank_of >= k + m)).any(dim=1)
        self.pressed |= new
        if self.cue == "latch" and new.any():
            self._apply_latch_targets()

    def _apply_latch_targets(self) -> None:
        # The latch is the visual cue: a pressed cap's spring rests LATCH_DEPTH_M lower. GPU writes
        # go to the envs of the scene's reset mask (all envs outside a reset), so pick those rows.
        targets = self.pressed.float() * (self.LATCH_DEPTH_M if self.cue == "latch" else 0.0)
        targets = targets[self.scene._reset_mask] if self.gpu_sim_enabled else targets
        for c, button in enumerate(self.buttons):
            button.set_joint_drive_targets(targets[:, c : c + 1], joints=button.active_joints)

    def _failure_reasons(self) -> torch.Tensor:
        return torch.where(self._wrong_press, int(FailReason.WRONG_ORDER), int(FailReason.NONE)).to(
            torch.int32
        )

    def _subgoal_conditions(self) -> torch.Tensor:
        return torch.gather(self.pressed, 1, self.order)

    def _evaluate_extras(self) -> dict[str, torch.Tensor]:
        return dict(buttons_pressed=self.pressed.clone())

    def _after_task_state_restored(self, env_idx: torch.Tensor) -> None:
        self._wrong_press[env_idx] = False
        self._apply_latch_targets()

    # ------------------------------------------------------------------ expert / language
    def _cap_top_positions(self) -> torch.Tensor:
        """[N, 3, 3] rest position of each colour's cap top face (world, m)."""
        roots = torch.stack([button.pose.p for button in self.buttons], dim=1)
        return roots + torch.tensor([0.0, 0.0, self.cap_top_rest_z], device=self.device)

    def _task_privileged_state(self) -> dict[str, torch.Tensor]:
        """``button_pos`` [N, 9] cap-top rest positions (red, green, blue), ``button_depth`` [N, 3]
        (m), ``order`` [N, 3] (colour index per rank), ``pressed`` [N, 3] (per colour);
        ``press_threshold`` and ``latch_depth`` [N, 1] (m): the cap travel that registers a press and
        the depth a latched cap rests at (whatever the cue)."""
        ones = torch.ones(self.num_envs, 1, device=self.device)
        return dict(
            press_threshold=ones * self.PRESS_THRESHOLD_M,
            latch_depth=ones * self.LATCH_DEPTH_M,
            button_pos=self._cap_top_positions().reshape(self.num_envs, 9),
            button_depth=self._button_depth(),
            order=self.order,
            pressed=self.pressed,
        )

    def _instruction_fields(self) -> list[dict[str, str]]:
        return [
            dict(zip(("first", "second", "third"), (COLOUR_NAMES[c] for c in row), strict=True))
            for row in self.order.cpu().tolist()
        ]

    def _subgoal_progress(self) -> torch.Tensor:
        rank = self.subgoals.sum(dim=1).clamp(max=2)
        colour = torch.gather(self.order, 1, rank[:, None])[:, 0]
        top = self._cap_top_positions()[torch.arange(self.num_envs, device=self.device), colour]
        reach = 1 - torch.tanh(5 * (self.agent.tcp.pose.p - top).norm(dim=1))
        depth = torch.gather(self._button_depth(), 1, colour[:, None])[:, 0]
        return 0.5 * reach + 0.5 * (depth / self.PRESS_THRESHOLD_M).clamp(0, 1)
