"""Scripted expert for StowCubeInDrawer-v1: hook and pull the handle, pick and place the cube in the
drawer, push the drawer shut."""

from __future__ import annotations

from typing import ClassVar

import torch

from hifvla_ms.experts.base import ScriptedExpert, gripper_action, reached, register_expert, wrap_to_half_pi


@register_expert
class StowDrawerExpert(ScriptedExpert):
    """Phase machine over ``handle_pos``, ``open_dir``, ``drawer_opening``, ``place_pos``,
    ``cube_pose``, ``cabinet_yaw``, ``cube_half_size``, ``gripper_width`` and ``tcp_pose``.

    The pull hooks closed fingers behind the bar (between bar and front panel) and drags it along
    ``open_dir``; the push puts the closed fingers in front of the bar and drives it back. A lost
    cube (gripper closes on nothing) sends the machine back to the cube; a stalled pull or push
    restarts that stage.

    Memoryless: the phase machine's order is memory (after the place it "knows" the cube is in).
    Instead, at the start of every stage (``HOOK_ABOVE``, ``CUBE_ABOVE``, ``PUSH_ABOVE``, ``DONE``)
    the stage is re-chosen from the frame: cube in the tray -> push shut (or done when shut);
    else drawer open -> fetch the cube; else open the drawer (restart the chain). A cube out of
    sight in this scene can only be in the drawer, so the frame's best guess for a hidden cube
    is "inside", which is where it is: the view is ``priv`` itself (``cube_in_tray`` is the
    current state, not a latch).
    """

    TASK_ID = "StowCubeInDrawer-v1"
    (
        HOOK_ABOVE,
        HOOK_DOWN,
        PULL,
        UNHOOK,
        CUBE_ABOVE,
        CUBE_DOWN,
        GRASP,
        LIFT,
        TO_DRAWER,
        PLACE_DOWN,
        RELEASE,
        PLACE_UP,
        PUSH_ABOVE,
        PUSH_DOWN,
        PUSH,
        DONE,
    ) = range(16)

    HOOK_OFFSET_M: ClassVar[float] = 0.024  # behind the bar centre, towards the panel
    HOOK_DEPTH_M: ClassVar[float] = 0.012  # TCP below the bar centre while hooked
    PUSH_OFFSET_M: ClassVar[float] = 0.03  # in front of the bar centre, towards the robot
    APPROACH_HEIGHT_M: ClassVar[float] = 0.09
    CARRY_Z_M: ClassVar[float] = 0.17  # TCP height while carrying the cube
    OPEN_TARGET_M: ClassVar[float] = 0.14
    SHUT_TARGET_M: ClassVar[float] = 0.004
    CARROT_M: ClassVar[float] = 0.04  # look-ahead of the pull / push target along the slide
    PLACE_CLEARANCE_M: ClassVar[float] = 0.012  # cube bottom above the tray floor at release
    TOL_M: ClassVar[float] = 0.01
    GRASP_STEPS: ClassVar[int] = 6
    RELEASE_STEPS: ClassVar[int] = 5
    EMPTY_GRIPPER_M: ClassVar[float] = 0.01  # finger gap below this: nothing in the hand
    STALL_STEPS: ClassVar[int] = 80

    def _act(self, priv: dict[str, torch.Tensor]) -> torch.Tensor:
        tcp = priv["tcp_pose"]
        pos = tcp[:, :3]
        up = torch.tensor([0.0, 0.0, 1.0], device=self.device)
        open_dir = priv["open_dir"]
        opening = priv["drawer_opening"][:, 0]
        cube = priv["cube_pose"][:, :3]
        # Grasp yaw: the cube's yaw (mod 90 deg) turned a quarter so the long hand lies along the
        # slide direction, away from the open drawer beside the cube.
        cube_yaw = (
            wrap_to_half_pi(2 * torch.atan2(priv["cube_pose"][:, 6], priv["cube_pose"][:, 3])) + torch.pi / 2
        )
        hook = priv["handle_pos"] - self.HOOK_OFFSET_M * open_dir - self.HOOK_DEPTH_M * up
        push = priv["handle_pos"] + self.PUSH_OFFSET_M * open_dir
        place = priv["place_pos"] + (priv["cube_half_size"] + self.PLACE_CLEARANCE_M) * up

        targets = {
            self.HOOK_ABOVE: hook + self.APPROACH_HEIGHT_M * up,
            self.HOOK_DOWN: hook,
            self.PULL: hook + self.CARROT_M * open_dir,
            self.UNHOOK: hook + self.APPROACH_HEIGHT_M * up,
            self.CUBE_ABOVE: cube + self.APPROACH_HEIGHT_M * up,
            self.CUBE_DOWN: cube,
            self.GRASP: cube,
            self.LIFT: torch.cat([cube[:, :2], torch.full_like(cube[:, :1], self.CARRY_Z_M)], dim=1),
            self.TO_DRAWER: torch.cat([place[:, :2], torch.full_like(place[:, :1], self.CARRY_Z_M)], dim=1),
            self.PLACE_DOWN: place,
            self.RELEASE: place,
            self.PLACE_UP: torch.cat([place[:, :2], torch.full_like(place[:, :1], self.CARRY_Z_M)], dim=1),
            self.PUSH_ABOVE: push + self.APPROACH_HEIGHT_M * up,
            self.PUSH_DOWN: push,
            self.PUSH: push - self.CARROT_M * open_dir,
            self.DONE: push + self.APPROACH_HEIGHT_M * up,
        }
        at = reached(pos, self._select(targets), self.TOL_M)
        holding = priv["gripper_width"][:, 0] > self.EMPTY_GRIPPER_M
        stalled = self.phase_steps > self.STALL_STEPS
        p = self.phase
        transitions = [
            # (condition, next phase); evaluated against the phase at the start of this step.
            ((p == self.HOOK_ABOVE) & at, self.HOOK_DOWN),
            ((p == self.HOOK_DOWN) & at, self.PULL),
            ((p == self.PULL) & (opening > self.OPEN_TARGET_M), self.UNHOOK),
            ((p == self.PULL) & stalled, self.UNHOOK),
            ((p == self.UNHOOK) & at & (opening > self.OPEN_TARGET_M - 0.02), self.CUBE_ABOVE),
            ((p == self.UNHOOK) & at & (opening <= self.OPEN_TARGET_M - 0.02), self.HOOK_ABOVE),
            ((p == self.CUBE_ABOVE) & at, self.CUBE_DOWN),
            ((p == self.CUBE_DOWN) & at, self.GRASP),
            ((p == self.GRASP) & (self.phase_steps >= self.GRASP_STEPS), self.LIFT),
            ((p == self.LIFT) & ~holding, self.CUBE_ABOVE),
            ((p == self.LIFT) & at, self.TO_DRAWER),
            ((p == self.TO_DRAWER) & ~holding, self.CUBE_ABOVE),
            ((p == self.TO_DRAWER) & at, self.PLACE_DOWN),
            ((p == self.PLACE_DOWN) & (at | stalled), self.RELEASE),
            ((p == self.RELEASE) & (self.phase_steps >= self.RELEASE_STEPS), self.PLACE_UP),
            ((p == self.PLACE_UP) & at, self.PUSH_ABOVE),
            ((p == self.PUSH_ABOVE) & at, self.PUSH_DOWN),
            ((p == self.PUSH_DOWN) & at, self.PUSH),
            ((p == self.PUSH) & (opening < self.SHUT_TARGET_M), self.DONE),
            ((p == self.PUSH) & stalled, self.PUSH_ABOVE),
        ]
        for condition, next_phase in transitions:
            self.advance(condition, next_phase)
        if self.memoryless:
            self._replan_stage(priv)

        target = self._select(targets)
        yaw = torch.where(
            self._in(self.CUBE_ABOVE, self.CUBE_DOWN, self.GRASP), cube_yaw, priv["cabinet_yaw"][:, 0]
        )
        slow = self._in(self.HOOK_DOWN, self.PULL, self.PUSH_DOWN, self.PUSH, self.CUBE_DOWN, self.PLACE_DOWN)
        arm = self.move_action(
            tcp, target, target_yaw=yaw, max_step_m=torch.where(slow, 0.015, self.MAX_POS_STEP_M)
        )
        open_gripper = self._in(self.CUBE_ABOVE, self.CUBE_DOWN, self.RELEASE, self.PLACE_UP)
        holding_phase = self._in(self.GRASP, self.LIFT, self.TO_DRAWER, self.PLACE_DOWN)
        return torch.cat([arm, gripper_action(holding_phase | ~open_gripper)], dim=1)

    def _replan_stage(self, priv: dict[str, torch.Tensor]) -> None:
        """Memoryless: re-choose the stage from the current frame at each stage start."""
        opening = priv["drawer_opening"][:, 0]
        inside = priv["cube_in_tray"][:, 0] > 0.5
        stage = torch.where(
            inside,
            torch.where(opening < self.SHUT_TARGET_M, self.DONE, self.PUSH_ABOVE),
            torch.where(opening > self.OPEN_TARGET_M - 0.02, self.CUBE_ABOVE, self.HOOK_ABOVE),
        )
        starting = self._in(self.HOOK_ABOVE, self.CUBE_ABOVE, self.PUSH_ABOVE, self.DONE)
        self.advance(starting & (stage != self.phase), stage)

    def _in(self, *phases: int) -> torch.Tensor:
        return torch.isin(self.phase, torch.tensor(phases, device=self.device))

    def _select(self, targets: dict[int, torch.Tensor]) -> torch.Tensor:
        """[N, 3] the target of each env's current phase."""
        stacked = torch.stack([targets[k] for k in range(len(targets))], dim=1)
        return stacked[torch.arange(self.num_envs, device=self.device), self.phase]
