"""A small stand-in for a ManiSkill `physx_cuda` env, so the GPU code path runs in CPU tests.

What it shares with a real GPU env (ManiSkill 3.0.1 on `physx_cuda`), and what the tests rely on:
- `num_envs = N > 1` sub-envs in one process, every tensor batched over envs on `device`;
- camera output is the *same* tensor every step, overwritten in place: ManiSkill's GPU camera
  obs is a view of SAPIEN's CUDA picture buffer ("make a copy if needed");
- `reset(seed=[s_0..s_N-1], options={"env_idx": idx})`: every env's episode RNG is rebuilt from
  the full seed list, only `idx` are re-initialised, and an empty `idx` fails (ManiSkill's
  `BatchedRNG` of size 0 raises `IndexError`; the CPU backend never sends one);
- `step(action)` wants `action` on `device` (PhysX GPU does; the tests use TorchRL's `lazy`
  device as a second device that really computes, see `second_device`).

The "task": a point moves by the first three action components towards a per-env target drawn
from the episode seed; success when it is within `SUCCESS_RADIUS`. `TargetPolicy` solves it from
the privileged state, like our scripted experts. Rendering draws a ramp shifted by the point's
position, so frames change while it moves.
"""

from __future__ import annotations

from types import SimpleNamespace

import gymnasium as gym
import numpy as np
import torch
from tensordict import TensorDictBase

from hifvla_ms.envs.batched import ManiSkillEnv
from hifvla_ms.envs.sim import ManiSkillSim, SimConfig
from hifvla_ms.policies.base import BatchedPolicy, PolicyRequirements

TASK_ID = "GpuStandIn-v1"
STEP_M = 0.25  # how far one unit action moves the point
SUCCESS_RADIUS = 0.2


def second_device() -> torch.device:
    """A device other than the CPU that computes for real: CUDA where present, else TorchRL-free
    `lazy` (TorchScript lazy tensors). Mixing it with CPU tensors raises, as mixing CUDA and CPU does."""
    if torch.cuda.is_available():
        return torch.device("cuda")
    from torch._lazy import ts_backend

    ts_backend.init()
    return torch.device("lazy", 0)


class StandInGpuEnv:
    """The env object `gym.make` would return (it is its own `unwrapped`)."""

    def __init__(
        self,
        num_envs: int,
        device: str | torch.device = "cpu",
        obs_mode: str = "rgb",
        cameras: tuple[str, ...] = ("base", "hand"),
        image_size: int = 8,
        max_episode_steps: int = 12,
    ):
        self.unwrapped = self
        self.num_envs = num_envs
        self.device = torch.device(device)
        self.obs_mode = obs_mode
        self.spec = SimpleNamespace(id=TASK_ID)
        self.single_action_space = gym.spaces.Box(-1.0, 1.0, (7,), dtype=np.float32)
        self._max_episode_steps = max_episode_steps
        self._sensors = {name: None for name in cameras}
        n, dev = num_envs, self.device
        self.pos = torch.zeros(n, 3, device=dev)
        self.target = torch.zeros(n, 3, device=dev)
        self.elapsed = torch.zeros(n, dtype=torch.int32, device=dev)
        self._episode_seed = np.zeros(n, dtype=np.int64)
        # The renderer's picture buffers: allocated once, overwritten by every render.
        self._pictures = {
            c: torch.zeros(n, image_size, image_size, 3, dtype=torch.uint8, device=dev) for c in cameras
        }
        self.render_calls = 0
        self.reset_calls: list[np.ndarray] = []  # env_idx of each reset, for the tests

    # -- ManiSkill API ----------------------------------------------------------------------------
    @property
    def instructions(self) -> list[str]:
        return [f"reach target {i}" for i in range(self.num_envs)]

    def reset(self, seed=None, options=None):
        options = options or {}
        idx = options.get("env_idx", torch.arange(self.num_envs, device=self.device))
        idx = np.asarray(torch.as_tensor(idx).cpu(), dtype=np.int64).reshape(-1)
        if seed is not None:
            seeds = np.asarray(seed if np.iterable(seed) else [seed], dtype=np.int64)
            if len(seeds) != self.num_envs:
                raise ValueError(f"a seed list must have num_envs={self.num_envs} entries, got {len(seeds)}")
            self._episode_seed = seeds
        if len(idx) == 0:  # ManiSkill: _initialize_episode draws from an empty BatchedRNG
            raise IndexError("list index out of range (BatchedRNG of size 0: reset with an empty env_idx)")
        self.reset_calls.append(idx)
        for i in idx:  # one RNG per env from its seed, as BatchedRNG.from_seeds
            draws = np.random.RandomState(int(self._episode_seed[i])).uniform(-1, 1, size=6)
            self.pos[int(i)] = torch.as_tensor(draws[:3], dtype=torch.float32, device=self.device)
            self.target[int(i)] = torch.as_tensor(draws[3:], dtype=torch.float32, device=self.device)
            self.elapsed[int(i)] = 0
        info = self._evaluate()
        return self._obs(info), dict(info, reconfigure=False)

    def step(self, action: torch.Tensor):
        if not isinstance(action, torch.Tensor) or action.device.type != self.device.type:
            raise RuntimeError(
                f"Expected all tensors to be on the same device ({self.device}), got the action on "
                f"{getattr(action, 'device', type(action).__name__)}"
            )
        self.pos += action[:, :3].clamp(-1, 1) * STEP_M
        self.elapsed += 1
        info = self._evaluate()
        reward = -(self.pos - self.target).norm(dim=-1)
        truncated = self.elapsed >= self._max_episode_steps
        return self._obs(info), reward, info["success"] | info["fail"], truncated, info

    def privileged_state(self) -> dict[str, torch.Tensor]:
        return {"pos": self.pos.clone(), "target": self.target.clone()}

    def get_state_dict(self) -> dict:
        return {"actors": {"point": self.pos.clone()}, "task": {"target": self.target.clone()}}

    def close(self) -> None:
        pass

    # -- internals --------------------------------------------------------------------------------
    def _evaluate(self) -> dict[str, torch.Tensor]:
        return dict(
            success=(self.pos - self.target).norm(dim=-1) < SUCCESS_RADIUS,
            fail=torch.zeros(self.num_envs, dtype=torch.bool, device=self.device),
            elapsed_steps=self.elapsed.clone(),
        )

    def _obs(self, info):
        if self.obs_mode == "state":
            return torch.cat([self.pos, self.target], dim=-1)
        self.render_calls += 1
        for k, picture in enumerate(self._pictures.values()):
            picture.copy_(render(self.pos, k, picture.shape[1]))  # in place, like SAPIEN's CUDA buffer
        return dict(
            agent=dict(qpos=self.pos.clone()),
            extra=dict(goal=self.target.clone()),
            sensor_data={name: {"rgb": picture} for name, picture in self._pictures.items()},
        )


def render(pos: torch.Tensor, camera_index: int, size: int) -> torch.Tensor:
    """The stand-in's picture of points `pos` [N, 3]: uint8 [N, size, size, 3], a horizontal ramp
    shifted by x (so it changes whenever the point moves) and by the camera's index."""
    ramp = torch.arange(size, device=pos.device, dtype=torch.float32)
    shift = pos[:, :1].float() * 1000 + 10 * camera_index  # [N, 1]
    value = (ramp[None, :] * 16 + shift) % 256  # [N, W]
    return value[:, None, :, None].expand(-1, size, -1, 3).to(torch.uint8)


def make_standin_env(
    num_envs: int = 4,
    device: str | torch.device = "cpu",
    obs: str = "rgb",
    cameras: tuple[str, ...] = ("base",),
    seed: int | None = 0,
    **kwargs,
) -> ManiSkillEnv:
    """`make_env(..., backend="gpu")` with the stand-in in place of the physx_cuda env."""
    cfg = SimConfig(
        task_id=TASK_ID,
        obs=obs,
        cameras=tuple(cameras),
        num_envs=num_envs,
        sim_backend="physx_cuda",
        render_backend="gpu",
    )
    standin = StandInGpuEnv(num_envs, device=device, obs_mode=obs, **kwargs)
    return ManiSkillEnv(ManiSkillSim(cfg, env=standin), backend="gpu", seed=seed)


class TargetPolicy(BatchedPolicy):
    """Moves the point straight at its target (reads the privileged state, like our experts)."""

    requirements = PolicyRequirements(obs="state", chunk=1, privileged=True)
    policy_id = "standin-expert"

    def predict_chunk(self, td: TensorDictBase, env_idx: torch.Tensor) -> torch.Tensor:
        target, pos = td.get(("privileged", "target")), td.get(("privileged", "pos"))
        idx = env_idx.to(target.device)
        delta = target[idx] - pos[idx]
        action = torch.zeros(len(idx), 1, self.action_dim, device=target.device)
        action[:, 0, :3] = (delta / STEP_M).clamp(-1, 1)
        return action
