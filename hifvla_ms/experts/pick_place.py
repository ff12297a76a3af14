"""``PickPlaceExpert``: the pick-and-place phase machine that several experts share.

It runs a sequence of pick-and-place moves (the CoverAndStack and PlaceBlocksOnPlates
experts, for example): move above the grasp point, descend, close, lift, carry the object above its goal, lower, open,
retreat. Carrying and lowering servo the *object* (not the TCP) onto its goal, so a grasp that
sits a few millimetres off-centre still places accurately.
"""

from __future__ import annotations

from typing import ClassVar

import torch

from hifvla_ms.experts.base import ScriptedExpert, gripper_action, reached


class PickPlaceExpert(ScriptedExpert):
    """Batched phase machine over a task-defined sequence of pick-and-place moves.

    Subclasses implement ``_select_move(priv) -> long[N]`` (the move to do next, -1 when nothing
    is left; called while approaching and when done, so the plan stays closed-loop) and
    ``_move_targets(priv, move)`` returning the object's position, the TCP grasp position, the
    grasp yaw and the object position to release at (all world frame, [N, 3] / [N]).
    """

    APPROACH, DESCEND, CLOSE, LIFT, CARRY, LOWER, RELEASE, RETREAT, DONE = range(9)
    NUM_PHASES = 9

    CARRY_Z_M: ClassVar[float] = 0.2  # TCP height while carrying an object between places
    CLEARANCE_M: ClassVar[float] = 0.06  # TCP height above grasp/release points for empty travel
    MAX_POS_STEP_M = 0.05  # free-space travel; contacts use FINE_STEP_M
    REACH_TOL_M: ClassVar[float] = 0.01
    FINE_TOL_M: ClassVar[float] = 0.005
    FINE_STEP_M: ClassVar[float] = 0.012  # per-step cap for the last centimetres of descents
    FINE_ZONE_M: ClassVar[float] = 0.03
    CLOSE_STEPS: ClassVar[int] = 6
    RELEASE_STEPS: ClassVar[int] = 4
    FINE_TIMEOUT_STEPS: ClassVar[int] = 40
    MISSED_GRASP_WIDTH_M: ClassVar[float] = 0.004  # fingers closed on nothing

    def __init__(self, *args, **kwargs):
        super().__init__(*args, **kwargs)
        self.move = torch.full((self.num_envs,), -1, dtype=torch.long, device=self.device)
        self.hold_yaw = torch.zeros(self.num_envs, device=self.device)
        self.retreat_z = torch.zeros(self.num_envs, device=self.device)

    def reset(self, env_idx: torch.Tensor | None = None) -> None:
        super().reset(env_idx)
        idx = slice(None) if env_idx is None else torch.as_tensor(env_idx, device=self.device).long()
        self.move[idx] = -1
        self.hold_yaw[idx] = 0.0
        self.retreat_z[idx] = 0.0

    def _select_move(self, priv: dict[str, torch.Tensor]) -> torch.Tensor:
        raise NotImplementedError

    def _move_targets(
        self, priv: dict[str, torch.Tensor], move: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
        raise NotImplementedError

    def _act(self, priv: dict[str, torch.Tensor]) -> torch.Tensor:
        tcp = priv["tcp_pose"]
        tcp_p = tcp[:, :3]
        phase = self.phase

        # Re-plan while approaching or idle: the next move follows the current state.
        planning = (phase == self.APPROACH) | (phase == self.DONE)
        self.move = torch.where(planning, self._select_move(priv), self.move)
        self.advance(planning & (self.move < 0), self.DONE)
        self.advance((self.phase == self.DONE) & (self.move >= 0), self.APPROACH)

        obj, grasp, yaw, goal = self._move_targets(priv, self.move.clamp_min(0))
        up = torch.tensor([0.0, 0.0, 1.0], device=self.device)
        above_grasp = grasp + self.CLEARANCE_M * up
        carry_z = torch.full_like(tcp_p[:, 2:], self.CARRY_Z_M)
        # Where the TCP must go for the held object to reach the goal: move by the object's error.
        carry_goal = tcp_p + goal - obj
        above_goal = torch.cat([carry_goal[:, :2], carry_z], dim=1)
        lift_to = torch.cat([tcp_p[:, :2], carry_z], dim=1)
        lifted = tcp_p[:, 2] > self.CARRY_Z_M - 4 * self.REACH_TOL_M
        retreat_to = torch.cat([tcp_p[:, :2], self.retreat_z[:, None]], dim=1)
        retreated = tcp_p[:, 2] > self.retreat_z - self.REACH_TOL_M
        fine_timeout = self.phase_steps > self.FINE_TIMEOUT_STEPS
        missed = (priv["gripper_width"][:, 0] < self.MISSED_GRASP_WIDTH_M) & (self.phase_steps > 2)

        p = self.phase
        self.advance((p == self.APPROACH) & reached(tcp_p, above_grasp, self.REACH_TOL_M), self.DESCEND)
        self.advance(
            (p == self.DESCEND) & (reached(tcp_p, grasp, self.FINE_TOL_M) | fine_timeout), self.CLOSE
        )
        self.advance((p == self.CLOSE) & (self.phase_steps >= self.CLOSE_STEPS), self.LIFT)
        self.advance((p == self.LIFT) & lifted, self.CARRY)
        self.advance((p == self.CARRY) & reached(tcp_p, above_goal, self.REACH_TOL_M), self.LOWER)
        self.advance((p == self.LOWER) & (reached(obj, goal, self.FINE_TOL_M) | fine_timeout), self.RELEASE)
        self.advance((p == self.RELEASE) & (self.phase_steps >= self.RELEASE_STEPS), self.RETREAT)
        self.advance((p == self.RETREAT) & retreated, self.APPROACH)
        holding = (p == self.LIFT) | (p == self.CARRY) | (p == self.LOWER)
        self.advance(holding & missed, self.RETREAT)  # dropped or never caught: back off, re-plan

        p = self.phase
        self.retreat_z = torch.where(p == self.RELEASE, tcp_p[:, 2] + self.CLEARANCE_M, self.retreat_z)
        # Keep the yaw the object was grasped with until it is released.
        self.hold_yaw = torch.where(p <= self.DESCEND, yaw, self.hold_yaw)
        target = tcp_p
        for ph, tgt in (
            (self.APPROACH, above_grasp),
            (self.DESCEND, grasp),
            (self.CLOSE, grasp),
            (self.LIFT, lift_to),
            (self.CARRY, above_goal),
            (self.LOWER, carry_goal),
            (self.RETREAT, retreat_to),
        ):
            target = torch.where((p == ph)[:, None], tgt, target)
        fine = ((p == self.DESCEND) | (p == self.LOWER)) & ((target - tcp_p).norm(dim=1) < self.FINE_ZONE_M)
        step = torch.where(fine, self.FINE_STEP_M, self.MAX_POS_STEP_M)
        arm = self.move_action(tcp, target, self.hold_yaw, max_step_m=step)
        arm = torch.where((p == self.DONE)[:, None], torch.zeros_like(arm), arm)
        closed = (p == self.CLOSE) | (p == self.LIFT) | (p == self.CARRY) | (p == self.LOWER)
        return torch.cat([arm, gripper_action(closed)], dim=1)
