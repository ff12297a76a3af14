"""Shared base for the batched scripted experts (`ScriptedExpert`).

An expert is a per-env phase machine in pure torch. It reads only the task's
``privileged_state()`` dict (so it can run in the parent process while envs live in workers) and
returns normalised ``pd_ee_delta_pose`` actions [N, 7] in [-1, 1]:
``[dx, dy, dz, drx, dry, drz, gripper]``.

How to subclass (one module per task in this package; it is discovered, no other edit needed):

1. Set ``TASK_ID`` (the env id the expert solves) and decorate the class with ``@register_expert``
   (``make_expert(task_id, ...)`` then builds it). Read geometry (heights, sizes) from
   ``privileged_state()`` too, never from the env class: the expert must run where no env is.
2. Implement ``_act(priv) -> Tensor[N, 7]``. Typical body: compute a target TCP position / yaw and
   a gripper command per env from ``self.phase``; build the arm part with
   ``self.move_action(priv["tcp_pose"], target_pos, target_yaw)`` and the gripper with
   ``gripper_action(closed)``; advance phases with ``self.advance(mask, next_phase)`` when a
   phase's exit condition holds (e.g. ``reached(...)``) so ``self.phase_steps`` restarts.
3. Optionally extend ``reset(env_idx)`` to clear per-env memory (call super).
4. If the task latches a fact that a single frame does not show (a button that sprang back, a
   cube under a bowl), override ``memoryless_view(priv)``: the same dict with every such fact
   replaced by its best guess from the current frame. ``memoryless=True`` feeds that view to
   ``_act`` at every step; the expert must then also re-derive its own task-level memory (which
   button comes next, which stage of the chain it is in) from the view whenever it plans, and
   act on that guess (re-press, restart the chain, search). It keeps only its motor phase inside
   one primitive (hover-press-lift, grasp-carry-release), as a reactive controller would.
   The memory certificate (``benchmarks/memory_certificate.py``) runs both modes.

The base adds optional Gaussian action noise from a seeded ``torch.Generator`` (same seed, same
trajectory) and clips to [-1, 1].

Controller facts (ManiSkill 3.0.1 Panda ``pd_ee_delta_pose``): position deltas are in the robot
root frame (= world axes here), 0.1 m per action unit, clipped per component; rotation deltas are
axis-angle-like XYZ Euler in the root-aligned frame, 0.1 rad per unit, clipped by norm, and the
controller multiplies them by ``rot_lower = -0.1``, so the sign is inverted: ``ROT_SIGN`` corrects
for that.
"""

from __future__ import annotations

from typing import ClassVar

import torch

POS_SCALE_M = 0.1  # metres per normalised action unit
ROT_SCALE_RAD = 0.1  # radians per normalised action unit
ROT_SIGN = -1.0  # pd_ee_delta_pose scales rotations by rot_lower (< 0), see module docstring
GRIPPER_OPEN = 1.0
GRIPPER_CLOSED = -1.0
# TCP orientation pointing straight down with fingers closing along world y (the Panda rest pose).
TCP_DOWN_QUAT = (0.0, 1.0, 0.0, 0.0)


def quat_mul(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """Hamilton product of wxyz quaternions [..., 4]."""
    aw, ax, ay, az = a.unbind(-1)
    bw, bx, by, bz = b.unbind(-1)
    return torch.stack(
        [
            aw * bw - ax * bx - ay * by - az * bz,
            aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw,
        ],
        dim=-1,
    )


def quat_conj(q: torch.Tensor) -> torch.Tensor:
    return q * torch.tensor([1.0, -1.0, -1.0, -1.0], dtype=q.dtype, device=q.device)


def quat_to_rotvec(q: torch.Tensor) -> torch.Tensor:
    """Rotation vector [..., 3] (axis * angle, angle in [0, pi]) of wxyz quaternions."""
    q = torch.where(q[..., :1] < 0, -q, q)  # shortest rotation
    v = q[..., 1:]
    sin_half = v.norm(dim=-1, keepdim=True)
    angle = 2 * torch.atan2(sin_half, q[..., :1])
    scale = torch.where(sin_half > 1e-8, angle / sin_half.clamp_min(1e-8), torch.full_like(sin_half, 2.0))
    return v * scale


def down_quat_with_yaw(yaw: torch.Tensor) -> torch.Tensor:
    """wxyz [N, 4]: the TCP pointing down, rotated by ``yaw`` (rad) about world z."""
    half = yaw / 2
    zeros = torch.zeros_like(half)
    qz = torch.stack([torch.cos(half), zeros, zeros, torch.sin(half)], dim=-1)
    down = torch.tensor(TCP_DOWN_QUAT, dtype=yaw.dtype, device=yaw.device).expand_as(qz)
    return quat_mul(qz, down)


def wrap_to_half_pi(angle: torch.Tensor) -> torch.Tensor:
    """Wrap an angle to [-pi/4, pi/4): a parallel gripper grasps a cube the same every 90 degrees."""
    quarter = torch.pi / 2
    return torch.remainder(angle + quarter / 2, quarter) - quarter / 2


def reached(pos: torch.Tensor, target: torch.Tensor, tol_m: float) -> torch.Tensor:
    """bool[N]: whether ``pos`` [N, 3] is within ``tol_m`` of ``target``."""
    return (pos - target).norm(dim=-1) < tol_m


def gripper_action(closed: torch.Tensor) -> torch.Tensor:
    """[N, 1] gripper command: -1 (close) where ``closed`` else +1 (open)."""
    return torch.where(closed, GRIPPER_CLOSED, GRIPPER_OPEN).float()[:, None]


EXPERTS: dict[str, type[ScriptedExpert]] = {}
"""Task id -> expert class, filled by ``@register_expert`` when ``hifvla_ms.experts`` is imported."""


def register_expert(cls: type[ScriptedExpert]) -> type[ScriptedExpert]:
    """Class decorator: register ``cls`` as the expert of ``cls.TASK_ID`` (one expert per task id)."""
    if not cls.TASK_ID:
        raise ValueError(f"{cls.__name__} has no TASK_ID; set it to the env id the expert solves")
    known = EXPERTS.get(cls.TASK_ID)
    if known is not None and known.__qualname__ != cls.__qualname__:
        raise ValueError(f"{cls.TASK_ID} already has the expert {known.__qualname__}; one expert per task id")
    EXPERTS[cls.TASK_ID] = cls
    return cls


class ScriptedExpert:
    """Batched closed-loop phase machine over privileged state (see module docstring)."""

    TASK_ID: ClassVar[str] = ""
    POS_GAIN: ClassVar[float] = 1.0  # fraction of the position error commanded per step
    ROT_GAIN: ClassVar[float] = 1.0
    MAX_POS_STEP_M: ClassVar[float] = 0.03  # per-step translation cap; keeps contacts gentle
    MAX_ROT_STEP_RAD: ClassVar[float] = 0.1
    # True when the expert reads nothing a single frame hides, so its memoryless view is `priv`
    # itself; otherwise `memoryless_view` must be implemented (a new expert is never silently
    # "memoryless" while it reads a hidden fact, which would void the memory certificate).
    READS_ONLY_CURRENT_FRAME: ClassVar[bool] = False

    def __init__(
        self,
        num_envs: int,
        device: str | torch.device = "cpu",
        noise_std: float = 0.0,
        seed: int = 0,
        memoryless: bool = False,
    ):
        self.num_envs = num_envs
        self.memoryless = memoryless
        self.device = torch.device(device)
        self.noise_std = noise_std
        self.generator = torch.Generator(device=self.device)
        self.generator.manual_seed(seed)
        self.phase = torch.zeros(num_envs, dtype=torch.long, device=self.device)
        self.phase_steps = torch.zeros(num_envs, dtype=torch.long, device=self.device)

    def reset(self, env_idx: torch.Tensor | None = None) -> None:
        """Restart the phase machine of ``env_idx`` (all envs when None)."""
        idx = slice(None) if env_idx is None else torch.as_tensor(env_idx, device=self.device).long()
        self.phase[idx] = 0
        self.phase_steps[idx] = 0

    def act(self, priv: dict[str, torch.Tensor]) -> torch.Tensor:
        """Actions [N, 7] float32 in [-1, 1] for the current privileged state."""
        priv = {k: v.to(self.device) for k, v in priv.items()}
        if self.memoryless:
            priv = self.memoryless_view(priv)
        action = self._act(priv).float()
        self.phase_steps += 1
        if self.noise_std > 0:
            noise = torch.randn(action.shape, generator=self.generator, device=self.device) * self.noise_std
            noise[:, -1] = 0.0  # gripper commands are binary; noise there only causes slips
            action = action + noise
        return action.clamp(-1.0, 1.0)

    def _act(self, priv: dict[str, torch.Tensor]) -> torch.Tensor:
        raise NotImplementedError

    def memoryless_view(self, priv: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
        """``priv`` as one current frame shows it (latched-but-invisible facts as best guesses).

        The default is ``priv`` itself for experts that declare ``READS_ONLY_CURRENT_FRAME``.
        """
        if not self.READS_ONLY_CURRENT_FRAME:
            raise NotImplementedError(
                f"{type(self).__name__} has no memoryless view: implement memoryless_view (replace what a "
                "single frame hides by its best guess) or set READS_ONLY_CURRENT_FRAME = True if it reads "
                "nothing hidden"
            )
        return priv

    def advance(self, mask: torch.Tensor, next_phase: int | torch.Tensor) -> None:
        """Move envs in ``mask`` to ``next_phase`` and restart their phase step counter."""
        self.phase = torch.where(mask, torch.as_tensor(next_phase, device=self.device), self.phase)
        self.phase_steps = torch.where(mask, torch.zeros_like(self.phase_steps), self.phase_steps)

    def move_action(
        self,
        tcp_pose: torch.Tensor,
        target_pos: torch.Tensor,
        target_yaw: torch.Tensor | None = None,
        max_step_m: float | torch.Tensor | None = None,
    ) -> torch.Tensor:
        """[N, 6] normalised arm action moving the TCP towards ``target_pos`` (world, m).

        Orientation is servoed to point down with ``target_yaw`` (rad about world z; 0 = rest).
        ``max_step_m`` caps the translation per step (scalar or [N]).
        """
        cap = self.MAX_POS_STEP_M if max_step_m is None else max_step_m
        cap = torch.as_tensor(cap, dtype=tcp_pose.dtype, device=tcp_pose.device)
        delta = (target_pos - tcp_pose[:, :3]) * self.POS_GAIN
        norm = delta.norm(dim=-1, keepdim=True).clamp_min(1e-9)
        cap = cap.reshape(-1, 1) if cap.ndim else cap
        delta = delta * torch.clamp(cap / norm, max=1.0)
        if target_yaw is None:
            target_yaw = torch.zeros(tcp_pose.shape[0], dtype=tcp_pose.dtype, device=tcp_pose.device)
        q_target = down_quat_with_yaw(target_yaw)
        rotvec = quat_to_rotvec(quat_mul(q_target, quat_conj(tcp_pose[:, 3:7]))) * self.ROT_GAIN
        rot_norm = rotvec.norm(dim=-1, keepdim=True).clamp_min(1e-9)
        rotvec = rotvec * torch.clamp(self.MAX_ROT_STEP_RAD / rot_norm, max=1.0)
        return torch.cat([delta / POS_SCALE_M, ROT_SIGN * rotvec / ROT_SCALE_RAD], dim=-1)


def rollout_expert(env, expert: ScriptedExpert, seed: int, record_states: bool = False) -> dict:
    """Run one episode of ``expert`` on a ManiSkill ``env`` (gym-made, num_envs=1) from ``seed``.

    Returns ``success`` / ``fail`` (bool), ``fail_reason`` (int), ``length`` (steps), ``subgoal_steps``
    (list[int]) and, with ``record_states``, ``states`` (``get_state_dict()`` after reset and every step).
    """
    base = env.unwrapped
    env.reset(seed=seed)
    expert.reset()
    states = [base.get_state_dict()] if record_states else []
    info: dict = {}
    length = 0
    while True:
        _, _, terminated, truncated, info = env.step(expert.act(base.privileged_state()))
        length += 1
        if record_states:
            states.append(base.get_state_dict())
        if bool(terminated.any()) or bool(truncated.any()):
            break
    result = dict(
        success=bool(info["success"][0]),
        fail=bool(info["fail"][0]),
        fail_reason=int(info["fail_reason"][0]),
        length=length,
        subgoal_steps=base.subgoal_steps[0].tolist(),
    )
    if record_states:
        result["states"] = states
    return result
