"""One ManiSkill env (any `num_envs`) read out as a flat dict of batched tensors.

Both backends use this: the GPU backend holds one `physx_cuda` env with N sub-envs, and each CPU
worker process holds one `physx_cpu` env with a single sub-env. Keeping the read-out in one place
is what makes the TensorDict keys identical on both backends.

Read-out keys (tuples are nested TensorDict keys; leading dim is the sub-env):
  ("observation",)          float32 [N, D]   proprioception + task extras (obs="rgb") or full state (obs="state")
  ("rgb", <camera>)         uint8 [N, H, W, 3] one per requested camera (obs="rgb" only)
  ("info", <key>)           per-env task info from `evaluate()` (success, fail, subgoals, ...)
  ("info", <key>) only the `info_keys` asked for (None: all), plus the `optional_info_keys` the task has
  ("privileged", <key>)     privileged task state for scripted experts (tasks that define it; only with privileged=True)
  ("agent", <k>), ("extra", <k>...)  ManiSkill's structured proprioception (obs="rgb"), kept for datasets
  ("env_states", ...)       `get_state_dict()` leaves (only with `record_env_states=True`)
  ("episode_seed",)         int64 [N]
  ("reward",), ("terminated",), ("truncated",)   [N] (step only)
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch

Readout = dict[tuple[str, ...], torch.Tensor]

OBS_MODES = ("rgb", "state")  # our names are ManiSkill's obs_mode names
STEP_ONLY_KEYS = (("reward",), ("terminated",), ("truncated",))  # read-out keys that only a step has


@dataclass
class SimConfig:
    """Everything needed to build the same ManiSkill env in this process or in a worker."""

    task_id: str
    obs: str = "rgb"
    cameras: tuple[str, ...] = ("base",)
    image_size: int = 256
    control_mode: str | None = "pd_ee_delta_pose"
    sim_backend: str = "physx_cpu"
    render_backend: str = "cpu"
    num_envs: int = 1
    max_episode_steps: int | None = None
    record_env_states: bool = False
    # What is read out per step (the simulator computes it either way; skipping saves the copy and,
    # for `privileged`, the extra `privileged_state()` call): experts need privileged state, other
    # policies do not; `info_keys=None` reads every per-env info key. With `info_keys` given, each
    # must be in the task's info (a typo is an error), and `optional_info_keys` are kept where the
    # task has them: the runner's and the collector's bookkeeping flags, which not every task reports.
    privileged: bool = True
    info_keys: tuple[str, ...] | None = None
    optional_info_keys: tuple[str, ...] = ()
    # Exact per-seed reproducibility (see `EXACT_RESET`): PhysX enhanced determinism, and the scene
    # rebuilt at every reset so no solver/contact state of an earlier episode survives.
    exact_reset: bool = False
    env_kwargs: dict[str, Any] = field(default_factory=dict)


EXACT_RESET = """\
Why a seed's trajectory can depend on what ran before: ManiSkill's `reset(seed)` re-poses the
actors and the robot in the existing PhysX scene, so whatever PhysX keeps between steps survives
it (contact pairs and their cached friction/warm-start data, broad-phase pair order, articulation
solver caches). The initial state is the same, but the expert's actions then drift (measured by
`benchmarks/exact_reset.py`: up to 2.6e-3 for PressButtonsInOrder-v1 seed 7 after seeds 3 and 4).
`exact_reset=True` rebuilds the scene at every reset (ManiSkill's `reconfigure=True`, a new PhysX
scene) and turns on PhysX's enhanced determinism (`scene_config.enable_enhanced_determinism`);
with both the difference is exactly 0 (tests/test_determinism.py). Measured apart (the modes of
`benchmarks/exact_reset.py`, 3 interleaved repeats): the determinism flag alone leaves the drift
(2.6e-3), the scene rebuild alone removes it (0): the cause is state the kept scene carries over,
not solver nondeterminism. The flag stays on (alone it cost nothing measurable). Cost: a reset median ~350 ms
instead of ~6 ms, env-steps/s x0.71 over those episodes (state obs, shared 2-core CPU).
CPU backend only: on the GPU all sub-envs share one scene, and ManiSkill documents GPU determinism
only for the same N and the same whole-scene state; that residual remains.
"""


def build_maniskill_env(cfg: SimConfig):
    """`gym.make` the ManiSkill env described by `cfg` (registers our tasks first)."""
    import gymnasium as gym

    from hifvla_ms.envs.registry import check_task_id

    check_task_id(cfg.task_id)
    if cfg.obs not in OBS_MODES:
        raise ValueError(f"obs must be one of {OBS_MODES}, got {cfg.obs!r}")
    kwargs: dict[str, Any] = dict(
        num_envs=cfg.num_envs,
        obs_mode=cfg.obs,
        sim_backend=cfg.sim_backend,
        # State-only envs never render: skipping the render system saves start-up time and memory.
        render_backend=cfg.render_backend if cfg.obs == "rgb" else "none",
        sensor_configs=dict(width=cfg.image_size, height=cfg.image_size),
        **cfg.env_kwargs,
    )
    if cfg.obs == "rgb" and "obs_cameras" not in cfg.env_kwargs and _selects_cameras(cfg.task_id):
        # Build only the requested cameras: every built camera is rendered at every step, and on
        # lavapipe a render is most of an env step. ManiSkill has no option to skip a sensor, so
        # our tasks take `obs_cameras=`; ManiSkill's own tasks keep their (usually single) camera.
        kwargs["obs_cameras"] = tuple(cfg.cameras)
    if cfg.control_mode is not None:
        kwargs["control_mode"] = cfg.control_mode
    if cfg.max_episode_steps is not None:
        kwargs["max_episode_steps"] = cfg.max_episode_steps
    if cfg.exact_reset:
        if cfg.sim_backend != "physx_cpu":
            raise ValueError(
                "exact_reset needs the CPU backend (physx_cpu); see hifvla_ms.envs.sim.EXACT_RESET"
            )
        sim_config = dict(kwargs.pop("sim_config", {}))
        # an explicit `scene_config` in env_kwargs wins (benchmarks/exact_reset.py turns the flag
        # off to measure the scene rebuild alone)
        sim_config["scene_config"] = {
            "enable_enhanced_determinism": True,
            **sim_config.get("scene_config", {}),
        }
        kwargs["sim_config"] = sim_config
    return gym.make(cfg.task_id, **kwargs)


def _selects_cameras(task_id: str) -> bool:
    """Whether the task takes `obs_cameras=` (our `SubgoalTask`s do)."""
    from mani_skill.utils.registration import REGISTERED_ENVS

    from hifvla_ms.envs.tasks.base import SubgoalTask

    spec = REGISTERED_ENVS.get(task_id)
    return spec is not None and issubclass(spec.cls, SubgoalTask)


def resolve_cameras(env, cameras: tuple[str, ...]) -> dict[str, str]:
    """Map requested camera names to the env's sensor names ("base" also matches "base_camera")."""
    sensors = list(env.unwrapped._sensors.keys())
    out = {}
    for name in cameras:
        for candidate in (name, f"{name}_camera"):
            if candidate in sensors:
                out[name] = candidate
                break
        else:
            raise ValueError(
                f"camera {name!r} not found in task {env.unwrapped.spec.id}; its cameras are {sensors}"
            )
    return out


class ManiSkillSim:
    """A ManiSkill env with explicit per-env seeds, read out as `Readout` dicts."""

    def __init__(self, cfg: SimConfig, env=None):
        """Build the env `cfg` describes, or wrap `env` if given (an already built env with the same
        API, e.g. the tests' batched GPU stand-in)."""
        from mani_skill.utils import common

        self._common = common
        self.cfg = cfg
        self.env = build_maniskill_env(cfg) if env is None else env
        self.base = self.env.unwrapped
        self.num_envs = self.base.num_envs
        self.device = self.base.device
        self.cameras = resolve_cameras(self.env, cfg.cameras) if cfg.obs == "rgb" else {}
        self.seeds = np.zeros(self.num_envs, dtype=np.int64)
        self._last: Readout | None = None  # the latest read-out, for resets that reset nothing
        # The info keys that must be reported and those kept (None: all), built once for every read-out.
        self._info_required = None if cfg.info_keys is None else set(cfg.info_keys)
        self._info_kept = None if cfg.info_keys is None else {*cfg.info_keys, *cfg.optional_info_keys}
        space = self.base.single_action_space
        self.action_low = np.asarray(space.low, dtype=np.float32)
        self.action_high = np.asarray(space.high, dtype=np.float32)
        self.max_episode_steps = (
            int(self.env._max_episode_steps) if hasattr(self.env, "_max_episode_steps") else None
        )

    @property
    def instructions(self) -> list[str]:
        """Per-env natural-language instruction (tasks without one get their id)."""
        got = getattr(self.base, "instructions", None)
        if got is None:
            return [self.cfg.task_id] * self.num_envs
        return list(got)

    def reset(self, seeds: np.ndarray, env_idx: np.ndarray | None = None) -> Readout:
        """Reset the sub-envs `env_idx` (all if None) with the given episode seeds."""
        if env_idx is None:
            env_idx = np.arange(self.num_envs)
        env_idx = np.asarray(env_idx, dtype=np.int64).reshape(-1)
        if len(env_idx) == 0 and self._last is not None:
            # Nothing to reset (an all-False "_reset" mask): ManiSkill fails on an empty env_idx,
            # the CPU workers report their last observation, and so do we.
            return {k: v.clone() for k, v in self._last.items() if k not in STEP_ONLY_KEYS}
        self.seeds[env_idx] = np.asarray(seeds, dtype=np.int64)
        options: dict[str, Any] = {"reconfigure": True} if self.cfg.exact_reset else {}
        if len(env_idx) < self.num_envs:
            # ManiSkill rebuilds every env's episode RNG from the full seed list; only env_idx are re-initialised.
            options["env_idx"] = torch.as_tensor(env_idx, device=self.device)
        obs, info = self.env.reset(seed=[int(s) for s in self.seeds], options=options)
        return self._read(obs, info)

    def step(self, action: torch.Tensor | np.ndarray) -> Readout:
        action = torch.as_tensor(action, dtype=torch.float32, device=self.device)
        obs, reward, terminated, truncated, info = self.env.step(action)
        out = self._read(obs, info)
        out[("reward",)] = torch.as_tensor(reward, dtype=torch.float32, device=self.device).reshape(
            self.num_envs
        )
        out[("terminated",)] = torch.as_tensor(terminated, device=self.device).reshape(self.num_envs).bool()
        out[("truncated",)] = torch.as_tensor(truncated, device=self.device).reshape(self.num_envs).bool()
        return out

    def close(self) -> None:
        self.env.close()

    def _read(self, obs, info: dict) -> Readout:
        n, dev = self.num_envs, self.device
        out: Readout = {}
        if self.cfg.obs == "state":
            out[("observation",)] = obs.to(dev, torch.float32).reshape(n, -1)
        else:
            proprio = {k: obs[k] for k in ("agent", "extra") if k in obs}
            flat = self._common.flatten_state_dict(proprio, use_torch=True, device=dev)
            out[("observation",)] = flat.to(torch.float32).reshape(n, -1)
            _flatten_into(out, proprio, ())
            for name, sensor in self.cameras.items():
                # On physx_cuda the camera output is a view of SAPIEN's picture buffer, overwritten by
                # the next render ("make a copy if needed"), and `.to(same device)` does not copy.
                out[("rgb", name)] = obs["sensor_data"][sensor]["rgb"].to(dev, copy=True)
        required, kept = self._info_required, self._info_kept
        if required is not None and not info.keys() >= required:
            raise ValueError(
                f"info_keys {sorted(required - info.keys())} are not in {self.cfg.task_id}'s info "
                f"(it has {sorted(info)}); pass a subset of those, or info_keys=None for all"
            )
        for key, value in info.items():
            if kept is not None and key not in kept:
                continue
            if isinstance(value, torch.Tensor) and value.ndim >= 1 and value.shape[0] == n:
                out[("info", key)] = value.to(dev)
        privileged = getattr(self.base, "privileged_state", None) if self.cfg.privileged else None
        if callable(privileged):
            for key, value in privileged().items():
                out[("privileged", key)] = value.to(dev)
        if self.cfg.record_env_states:
            _flatten_into(out, self.base.get_state_dict(), ("env_states",))
        out[("episode_seed",)] = torch.as_tensor(self.seeds, device=dev)
        self._last = out
        return out


def _flatten_into(out: Readout, tree: dict, prefix: tuple[str, ...]) -> None:
    """Write the tensor leaves of a nested dict into `out` under tuple keys."""
    for key, value in tree.items():
        if isinstance(value, dict):
            _flatten_into(out, value, (*prefix, key))
        elif isinstance(value, torch.Tensor):
            out[(*prefix, key)] = value
