"""The batched-env layer: N parallel ManiSkill envs as one TorchRL `EnvBase` with `batch_size=[N]`.

`make_env` picks the backend: `gpu` holds one `physx_cuda` env with N sub-envs, `cpu` runs N worker
processes with one `physx_cpu` env each. Both produce the same TensorDict keys (see `sim.py`):

  observation, rgb/<cam>, instruction (NonTensor str), episode_seed, info/<key>, privileged/<key>,
  reward [N,1], done/terminated/truncated [N,1]

Partial resets follow TorchRL: a `"_reset"` mask in the tensordict given to `reset()`. Episode seeds
are explicit: a `"reset_seed"` entry (int64 [N]) in that tensordict sets them; otherwise they are
drawn from the env's seeded generator. `reset_seed` is an input only and never appears in outputs,
so a collector that carries observations into the next reset cannot replay an old seed by accident.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Any

import numpy as np
import torch
from tensordict import NonTensorData, NonTensorStack, TensorDict, TensorDictBase, is_tensor_collection
from torchrl.data import Bounded, Categorical, Composite, NonTensor, Unbounded
from torchrl.envs import EnvBase
from torchrl.envs.utils import _StepMDP

from hifvla_ms.envs.sim import STEP_ONLY_KEYS, ManiSkillSim, Readout, SimConfig
from hifvla_ms.envs.workers import CpuWorkerPool

BACKENDS = ("auto", "cpu", "gpu")


class BackendUnavailableError(RuntimeError):
    """The requested simulation backend cannot run on this machine."""


class NonFiniteActionError(ValueError):
    """An action with NaN or inf was about to reach the simulator."""


def _leaf_spec(value: torch.Tensor, device: torch.device):
    shape, dtype = value.shape, value.dtype
    if dtype == torch.bool:
        return Categorical(2, shape=shape, dtype=torch.bool, device=device)
    if dtype == torch.uint8:
        return Bounded(0, 255, shape=shape, dtype=torch.uint8, device=device)
    return Unbounded(shape=shape, dtype=dtype, device=device)


class ManiSkillEnv(EnvBase):
    """TorchRL view of a `ManiSkillSim` (GPU) or a `CpuWorkerPool` (CPU); build it with `make_env`."""

    def __init__(self, sim: ManiSkillSim | CpuWorkerPool, backend: str, seed: int | None = None):
        super().__init__(device=sim.device, batch_size=torch.Size([sim.num_envs]))
        self.sim = sim
        self.backend = backend
        self.task_id = sim.cfg.task_id
        self.num_envs = sim.num_envs
        self._seed_rng = np.random.default_rng(seed)
        self._first_seed = 0 if seed is None else int(seed)
        self._first_reset = True
        self._seed_schedule: Callable[[int], np.ndarray] | None = None
        probe = sim.reset(self._draw_seeds(self.num_envs))
        self._first_reset = True  # the spec probe must not use up the first episodes' seeds
        self._instructions = sim.instructions
        self._make_specs(probe)

    # -- public helpers ---------------------------------------------------------------------------
    @property
    def instructions(self) -> list[str]:
        """Current per-env instructions (they change on reset for tasks that randomise them)."""
        return list(self._instructions)

    @property
    def max_episode_steps(self) -> int | None:
        return self.sim.max_episode_steps

    @property
    def cameras(self) -> tuple[str, ...]:
        return tuple(self.sim.cameras)

    # -- EnvBase hooks ----------------------------------------------------------------------------
    def _make_specs(self, probe: Readout | TensorDictBase) -> None:
        dev = self.device
        n = self.num_envs
        obs = Composite(shape=(n,), device=dev)
        leaves = probe.items(True, True) if isinstance(probe, TensorDictBase) else probe.items()
        for key, value in leaves:
            obs[key] = _leaf_spec(value, dev)
        obs["instruction"] = NonTensor(shape=(n,), example_data=self._instructions[0], device=dev)
        self.observation_spec = obs
        low = torch.as_tensor(self.sim.action_low, device=dev).expand(n, -1)
        high = torch.as_tensor(self.sim.action_high, device=dev).expand(n, -1)
        self.action_spec = Bounded(low=low, high=high, shape=low.shape, dtype=torch.float32, device=dev)
        self.reward_spec = Unbounded(shape=(n, 1), dtype=torch.float32, device=dev)
        flag = Categorical(2, shape=(n, 1), dtype=torch.bool, device=dev)
        self.done_spec = Composite(
            done=flag, terminated=flag.clone(), truncated=flag.clone(), shape=(n,), device=dev
        )

    def set_seed_schedule(self, schedule: Callable[[int], np.ndarray] | None) -> None:
        """Take every later episode seed from `schedule(count) -> int64 [count]` (None: back to the default).

        This lets a caller that does not control the reset calls (TorchRL's `Collector` resets
        finished envs itself) still decide exactly which seeds the episodes get.
        """
        self._seed_schedule = schedule

    def _draw_seeds(self, count: int) -> np.ndarray:
        if self._seed_schedule is not None:
            return np.asarray(self._seed_schedule(count), dtype=np.int64).reshape(count)
        if self._first_reset:
            # The first episode of env i gets seed + i: easy to reproduce by hand.
            self._first_reset = False
            return self._first_seed + np.arange(count, dtype=np.int64)
        return self._seed_rng.integers(0, 2**31 - 1, size=count, dtype=np.int64)

    def _reset(self, tensordict: TensorDictBase | None = None, **kwargs: Any) -> TensorDictBase:
        idx = None
        if tensordict is not None and "_reset" in tensordict:
            mask = tensordict.get("_reset").reshape(self.num_envs, -1).any(-1)
            idx = mask.nonzero().squeeze(-1).cpu().numpy()
        count = self.num_envs if idx is None else len(idx)
        if tensordict is not None and "reset_seed" in tensordict:
            seeds = tensordict.get("reset_seed").reshape(self.num_envs).cpu().numpy()
            seeds = seeds if idx is None else seeds[idx]
        else:
            seeds = self._draw_seeds(count)
        readout = self.sim.reset(seeds, idx)
        self._instructions = self.sim.instructions
        out = self._to_tensordict(readout)
        for key in STEP_ONLY_KEYS:  # ManiSkill's reset has no reward/terminated: EnvBase fills done flags
            out.pop(key, None)
        zeros = torch.zeros(self.num_envs, 1, dtype=torch.bool, device=self.device)
        out.update({"done": zeros, "terminated": zeros.clone(), "truncated": zeros.clone()})
        return out

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        action = tensordict.get("action")
        if not _all_finite(action):
            bad = ~torch.isfinite(action).reshape(self.num_envs, -1).all(-1)
            raise NonFiniteActionError(
                f"non-finite action (NaN/inf) for env(s) {bad.nonzero().flatten().tolist()} of {self.task_id}; "
                "the simulator was not stepped. Sanitise policy outputs before env.step()."
            )
        readout = self.sim.step(action)
        if isinstance(readout, TensorDictBase):  # the CPU pool: a fresh copy, already in TorchRL's layout
            return self._with_instructions(readout)
        out = self._to_tensordict(readout)
        reward = out.pop("reward").reshape(self.num_envs, 1)
        terminated = out.pop("terminated").reshape(self.num_envs, 1)
        truncated = out.pop("truncated").reshape(self.num_envs, 1)
        out.update(
            {
                "reward": reward,
                "terminated": terminated,
                "truncated": truncated,
                "done": terminated | truncated,
            }
        )
        return out

    def _set_seed(self, seed: int | None) -> None:
        self._seed_rng = np.random.default_rng(seed)
        self._first_seed = 0 if seed is None else int(seed)
        self._first_reset = True

    @property
    def _step_mdp(self) -> Callable[[TensorDictBase], TensorDictBase]:
        # TorchRL calls this in `step_and_maybe_reset` (every collector step) to move "next" to the root.
        if self.__dict__.get("_fast_step_mdp") is None:
            self.__dict__["_fast_step_mdp"] = _FastStepMDP(self)
        return self.__dict__["_fast_step_mdp"]

    def maybe_reset(self, tensordict: TensorDictBase) -> TensorDictBase:
        # TorchRL's, after a cheaper look at the done flags of a CPU env (numpy's `any` on the [N, 1]
        # flags instead of torch's `any` and a read-back: ~10 us a step in the step loop).
        done = tensordict._get_str("done", None) if type(tensordict) is TensorDict else None
        if type(done) is torch.Tensor and done.device.type == "cpu" and not done.numpy().any():
            return tensordict
        return super().maybe_reset(tensordict)

    def _reset_proc_data(self, tensordict: TensorDictBase | None, tensordict_reset: TensorDictBase):
        # TorchRL merges a partial reset into `tensordict` in place, members of the instruction
        # stack included; that stack may be shared with the step before it (`_FastStepMDP`), so
        # the merge gets a copy of its own.
        shared = tensordict.get("instruction", None) if tensordict is not None else None
        if isinstance(shared, NonTensorStack):
            self._put_instructions(tensordict, shared.tolist())
        return super()._reset_proc_data(tensordict, tensordict_reset)

    def _step_proc_data(self, next_tensordict_out: TensorDictBase) -> TensorDictBase:
        if self.run_type_checks:
            return super()._step_proc_data(next_tensordict_out)
        # `_step` already returns reward and every done flag as [N, 1]: TorchRL's shape fixes and
        # done completion would find nothing to do, at ~20 us a step.
        return next_tensordict_out

    def _to_tensordict(self, readout: Readout | TensorDictBase) -> TensorDictBase:
        if isinstance(readout, TensorDictBase):  # the CPU pool hands over a fresh copy, already nested
            return self._with_instructions(readout)
        td = TensorDict({}, batch_size=[self.num_envs], device=self.device)
        for key, value in readout.items():
            td.set(key if len(key) > 1 else key[0], value)
        return self._with_instructions(td)

    def _with_instructions(self, td: TensorDictBase) -> TensorDictBase:
        # A fresh stack per step: tensordict writes a stack's members in place (`td[0] = ...`,
        # `update_`, TorchRL's partial-reset merge), so no two steps may share one; a step shares
        # its stack only with the root after it (`_FastStepMDP`). Set unvalidated: it is built with
        # the env's batch size and device, and `set`'s checks cost ~15 us a step in the step loop.
        return self._put_instructions(td, self._instructions)

    def _put_instructions(self, td: TensorDictBase, instructions: list[str]) -> TensorDictBase:
        stack = _instruction_stack(instructions, self.device)
        td._set_str("instruction", stack, validated=True, inplace=False, non_blocking=False)
        return td

    def close(self, *, raise_if_closed: bool = True) -> None:
        if getattr(self, "sim", None) is not None:
            self.sim.close()
            self.sim = None
        super().close(raise_if_closed=raise_if_closed)


class _FastStepMDP:
    """TorchRL's `step_mdp` (next -> root, as `EnvBase.step_and_maybe_reset` does it) for this env's key set.

    Why not TorchRL's own `_StepMDP`: it walks nested key trees and clones the instruction stack
    member by member, ~300 us of the ~750 us a CPU `step_and_maybe_reset` costs the driver at N=2
    (docs/dev-notes/2026-12-17/issue19-s6.md), serial with the workers. Our output is flat and
    known: the top-level observation entries (sub-tensordicts are shallow-copied, as TorchRL does)
    and the done flags come from "next", the rest of the root stays, reward and "_reset" go.
    The instruction stack is shared with "next", as every tensor is, where TorchRL clones it (~25 us
    a step in the step loop, docs/dev-notes/2026-12-17/issue19-s7.md): what writes into it in place
    is a partial reset's merge, and `ManiSkillEnv._reset_proc_data` gives the merge a copy first, so
    a reset never changes the step it follows. Anything outside that shape (a root sub-tensordict
    with keys "next" lacks, a lazy stack, a missing entry) goes to TorchRL's `_StepMDP`;
    tests/test_envs.py checks that both give the same tensordict.
    """

    def __init__(self, env: ManiSkillEnv):
        self.generic = _StepMDP(env, exclude_action=False)
        self.device = env.device
        observations = env.observation_spec.keys(include_nested=True, leaves_only=True)
        tops = [_top(k) for k in [*observations, *env.done_keys]]
        self.from_next = list(dict.fromkeys(tops))  # top-level entries, in spec order
        self.drop = {"next", "_reset", *map(_top, env.reward_keys), *self.from_next}

    def __call__(self, tensordict: TensorDictBase) -> TensorDictBase:
        nxt = tensordict._get_str("next", None) if type(tensordict) is TensorDict else None
        if type(nxt) is not TensorDict:
            return self.generic(tensordict)
        out = {}
        for key, value in tensordict.items():
            if key not in self.drop:
                out[key] = value.copy() if is_tensor_collection(value) else value
        for key in self.from_next:
            value = nxt._get_str(key, None)
            if value is None:
                return self.generic(tensordict)
            if is_tensor_collection(value) and not isinstance(value, NonTensorStack):  # the stack: shared
                root = tensordict._get_str(key, None)
                if type(value) is not TensorDict or (root is not None and not root.keys() <= value.keys()):
                    return self.generic(tensordict)
                value = value.copy()
            out[key] = value
        return TensorDict._new_unsafe(out, batch_size=tensordict.batch_size, device=tensordict.device)


def _all_finite(x: torch.Tensor) -> bool:
    """Whether every element of `x` is finite (no NaN, no inf).

    One reduction and one read-back (~2.6 us on a CPU action, against ~10 us for isfinite + all):
    a NaN or inf always makes the sum non-finite; a sum of finite values can overflow too, so only a
    non-finite sum is checked element by element.
    """
    return math.isfinite(float(x.detach().sum())) or bool(torch.isfinite(x).all())


def _top(key: str | tuple[str, ...]) -> str:
    return key if isinstance(key, str) else key[0]


def _instruction_stack(instructions: list[str], device: torch.device) -> NonTensorStack:
    # Members made on the env's device: a stack of device-less strings would be copied member by
    # member by `set` (~120 us a step against ~25 us here).
    return NonTensorStack(*[_member(s, device) for s in instructions])


def _public_member(value: str, device: torch.device) -> NonTensorData:
    return NonTensorData(data=value, batch_size=[], device=device)


def _pick_member_builder() -> Callable[[str, torch.device], NonTensorData]:
    """`NonTensorData(data=s, batch_size=[], device=d)`, built the fastest way that gives the same object.

    A stack is built for every step (twice for a step that ends in a reset), and the public
    constructor goes through tensorclass's generic `__init__`: tensordict's own direct builder
    (`_flat_ntd`, what `NonTensorStack` uses for plain values) halves the cost, +1.8% PushCube-v1
    state throughput at N=2 (docs/dev-notes/2026-12-17/issue19-s7.md). It is private, so it is used
    only if this tensordict has it and it builds what the public constructor builds.
    """
    try:
        from tensordict.tensorclass import _flat_ntd

        device = torch.device("cpu")
        fast, public = _flat_ntd("probe", device), _public_member("probe", device)
        same = (
            type(fast) is type(public)
            and fast.data == public.data
            and fast.device == public.device
            and fast.batch_size == public.batch_size
            and NonTensorStack(fast, fast.clone()).tolist() == ["probe", "probe"]
        )
    except Exception:  # absent, renamed or changed: the public constructor it is
        return _public_member
    return _flat_ntd if same else _public_member


_member = _pick_member_builder()


def resolve_backend(backend: str) -> str:
    """`auto` -> `gpu` when CUDA is available, else `cpu`; `gpu` without CUDA is a clear error."""
    if backend not in BACKENDS:
        raise ValueError(f"backend must be one of {BACKENDS}, got {backend!r}")
    has_cuda = torch.cuda.is_available()
    if backend == "auto":
        return "gpu" if has_cuda else "cpu"
    if backend == "gpu" and not has_cuda:
        raise BackendUnavailableError(
            "backend='gpu' needs a CUDA device for ManiSkill's physx_cuda simulator, and torch sees none "
            f"(torch {torch.__version__}, cuda available: False). Use backend='cpu' (one worker process per env) "
            "or backend='auto', or install a CUDA build of torch on a machine with an NVIDIA GPU."
        )
    return backend


def make_env(
    task_id: str,
    num_envs: int = 1,
    backend: str = "auto",
    obs: str = "rgb",
    cameras: tuple[str, ...] | list[str] = ("base",),
    image_size: int = 256,
    control_mode: str | None = "pd_ee_delta_pose",
    seed: int | None = None,
    max_episode_steps: int | None = None,
    record_env_states: bool = False,
    privileged: bool = True,
    info_keys: tuple[str, ...] | list[str] | None = None,
    optional_info_keys: tuple[str, ...] | list[str] = (),
    exact_reset: bool = False,
    **env_kwargs: Any,
) -> ManiSkillEnv:
    """Make `num_envs` parallel envs of `task_id` as a TorchRL env with `batch_size=[num_envs]`.

    `record_env_states=True` adds the simulator state (`get_state_dict()`) under `env_states/...` at
    every step, for datasets that replay exactly. Extra keyword arguments go to the ManiSkill task
    (e.g. `cue="none"` for PressButtonsInOrder-v1). `privileged=False` leaves out `privileged/...`
    (only scripted experts read it) and `info_keys` keeps only those `info/...` keys (None: all),
    each of which the task must report, plus those of `optional_info_keys` it reports: both make a
    step cheaper on the CPU workers. `exact_reset=True` (CPU backend) makes a seed's
    episode identical whatever the worker ran before, at a cost per reset
    (`hifvla_ms.envs.sim.EXACT_RESET` says why it is needed; `benchmarks/exact_reset.py` measures it).
    """
    from hifvla_ms.envs.registry import check_task_id

    check_task_id(task_id)  # fail fast, before any worker starts
    if num_envs < 1:
        raise ValueError(f"num_envs must be >= 1, got {num_envs}")
    if image_size < 16:
        raise ValueError(f"image_size must be >= 16 px, got {image_size}")
    # exact_reset exists on the CPU backend only (`EXACT_RESET`): `auto` picks it, `gpu` is refused.
    chosen = "cpu" if exact_reset and backend == "auto" else resolve_backend(backend)
    if exact_reset and chosen == "gpu":
        raise ValueError(
            "exact_reset (--exact-reset) needs the CPU backend: pass backend 'cpu' or 'auto' "
            "(see hifvla_ms.envs.sim.EXACT_RESET for why the GPU backend cannot offer it)"
        )
    cfg = SimConfig(
        task_id=task_id,
        obs=obs,
        cameras=tuple(cameras),
        image_size=image_size,
        control_mode=control_mode,
        sim_backend="physx_cuda" if chosen == "gpu" else "physx_cpu",
        render_backend="gpu" if chosen == "gpu" else "cpu",
        num_envs=num_envs if chosen == "gpu" else 1,
        max_episode_steps=max_episode_steps,
        record_env_states=record_env_states,
        privileged=privileged,
        info_keys=None if info_keys is None else tuple(info_keys),
        optional_info_keys=tuple(optional_info_keys),
        exact_reset=exact_reset,
        env_kwargs=dict(env_kwargs),
    )
    sim = ManiSkillSim(cfg) if chosen == "gpu" else CpuWorkerPool(cfg, num_envs)
    try:
        return ManiSkillEnv(sim, backend=chosen, seed=seed)
    except BaseException:
        sim.close()
        raise
