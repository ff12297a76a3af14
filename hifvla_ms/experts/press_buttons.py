"""Scripted expert for PressButtonsInOrder-v1: hover, press until it registers, lift; next button."""

from __future__ import annotations

from typing import ClassVar

import torch

from hifvla_ms.experts.base import ScriptedExpert, gripper_action, reached, register_expert


@register_expert
class PressButtonsExpert(ScriptedExpert):
    """Phases: HOVER above the button of the current rank, PRESS down until the task's subgoal
    count passes that rank (or a timeout: lift and retry), LIFT back to hover height, DONE.

    Reads ``button_pos`` [N, 9], ``order`` [N, 3], ``subgoals`` [N, 3] and ``tcp_pose``
    (memoryless: also ``button_depth`` [N, 3], ``press_threshold`` and ``latch_depth`` [N, 1]).

    Memoryless: a frame shows each cap's current depth, nothing else about past presses. A cap
    resting at the latch depth or lower counts as pressed (with ``cue="none"`` none does once
    released); the next button is re-chosen from that guess every time the hand hovers, and a
    press ends when the frame shows the cap down past the registration depth. With ``cue="none"``
    the guess says "nothing pressed" after every lift, so the expert re-presses the first button.
    """

    TASK_ID = "PressButtonsInOrder-v1"
    HOVER, PRESS, LIFT, DONE = range(4)

    HOVER_HEIGHT_M: ClassVar[float] = 0.05  # TCP above the cap top while travelling
    PRESS_DEPTH_M: ClassVar[float] = 0.016  # commanded TCP depth below the cap top's rest height
    PRESS_STEP_M: ClassVar[float] = 0.01  # slower descent so the press is gentle
    HOVER_TOL_M: ClassVar[float] = 0.012
    PRESS_TIMEOUT_STEPS: ClassVar[int] = 30
    # Memoryless guess: a cap within this of the latch depth, or deeper, counts as pressed.
    LATCH_GUESS_MARGIN_M: ClassVar[float] = 0.0015

    def __init__(self, *args, **kwargs):
        super().__init__(*args, **kwargs)
        self.rank = torch.zeros(self.num_envs, dtype=torch.long, device=self.device)

    def reset(self, env_idx: torch.Tensor | None = None) -> None:
        super().reset(env_idx)
        idx = slice(None) if env_idx is None else torch.as_tensor(env_idx, device=self.device).long()
        self.rank[idx] = 0

    def _targets(self, priv: dict[str, torch.Tensor]) -> tuple[torch.Tensor, torch.Tensor]:
        """Hover and press TCP targets [N, 3] for the button of each env's current rank."""
        n = self.num_envs
        colour = torch.gather(priv["order"].round().long(), 1, self.rank[:, None])[:, 0]
        top = priv["button_pos"].reshape(n, 3, 3)[torch.arange(n, device=self.device), colour]
        hover = top + torch.tensor([0.0, 0.0, self.HOVER_HEIGHT_M], device=self.device)
        press = top - torch.tensor([0.0, 0.0, self.PRESS_DEPTH_M], device=self.device)
        return hover, press

    def memoryless_view(self, priv: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
        """``pressed`` and ``subgoals`` guessed from the caps' current depths (see the class doc)."""
        pressed = priv["button_depth"] > priv["latch_depth"] - self.LATCH_GUESS_MARGIN_M
        in_order = torch.gather(pressed, 1, priv["order"].round().long())
        subgoals = torch.cumprod(in_order.float(), dim=1)  # the chain counts only an in-order prefix
        return {**priv, "pressed": pressed.float(), "subgoals": subgoals}

    def _act(self, priv: dict[str, torch.Tensor]) -> torch.Tensor:
        tcp = priv["tcp_pose"]
        done = priv["subgoals"].sum(dim=1).round().long()
        if self.memoryless:  # which button is next comes from the frame's guess whenever choosing
            choosing = (self.phase == self.HOVER) | (self.phase == self.DONE)
            self.rank = torch.where(choosing, done.clamp(max=2), self.rank)
            self.advance((self.phase == self.DONE) & (done < 3), self.HOVER)
        hover, _ = self._targets(priv)

        # Phase transitions on the state before acting; the rank moves on once lifted clear.
        at_hover = reached(tcp[:, :3], hover, self.HOVER_TOL_M)
        lifted = (self.phase == self.LIFT) & at_hover
        if self.memoryless:
            self.advance(lifted & (done >= 3), self.DONE)
            self.advance(lifted & (done < 3), self.HOVER)
            self.rank = torch.where(lifted, done.clamp(max=2), self.rank)
            colour = torch.gather(priv["order"].round().long(), 1, self.rank[:, None])
            depth = torch.gather(priv["button_depth"], 1, colour)[:, 0]
            registered = depth > priv["press_threshold"][:, 0]  # seen down past the threshold now
        else:
            self.advance(lifted & (self.rank >= 2), self.DONE)
            self.advance(lifted & (self.rank < 2), self.HOVER)
            self.rank = torch.where(lifted & (self.rank < 2), self.rank + 1, self.rank)
            registered = done > self.rank
        timed_out = self.phase_steps > self.PRESS_TIMEOUT_STEPS
        self.advance((self.phase == self.PRESS) & (registered | timed_out), self.LIFT)
        self.advance((self.phase == self.HOVER) & at_hover & ~lifted, self.PRESS)

        hover, press = self._targets(priv)
        pressing = self.phase == self.PRESS
        target = torch.where(pressing[:, None], press, hover)
        step = torch.where(pressing, self.PRESS_STEP_M, self.MAX_POS_STEP_M)
        arm = self.move_action(tcp, target, max_step_m=step)
        arm = torch.where((self.phase == self.DONE)[:, None], torch.zeros_like(arm), arm)
        closed = torch.ones(self.num_envs, dtype=torch.bool, device=self.device)
        return torch.cat([arm, gripper_action(closed)], dim=1)
