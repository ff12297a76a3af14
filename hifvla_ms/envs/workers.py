"""N `physx_cpu` ManiSkill envs behind the same interface as `ManiSkillSim`: env 0 in this process,
envs 1..N-1 in one worker process each.

ManiSkill refuses `num_envs > 1` on the CPU backend, so CPU parallelism means processes. Each worker
holds a `ManiSkillSim` with one sub-env. Env 0 runs in the driver process (`local=True`, the
default): stepping is synchronous, so the driver would otherwise sit idle while the workers step;
this way it steps env 0 meanwhile, and at N=2 on 2 cores there are two busy processes instead of
three (N=1 needs no worker process at all). Env 0 is the same `ManiSkillSim` writing the same rows,
so keys, dtypes, seeds and partial resets do not depend on where an env runs; its errors come as
the same `RuntimeError` naming env worker 0. We drive our own pipes (rather than gymnasium's
AsyncVectorEnv) because the read-out is a dict of batched tensors plus privileged task state and
instructions, and because partial resets with explicit seeds must reach only the chosen workers.

Data path (the same idea as gymnasium's `AsyncVectorEnv(shared_memory=True)`):
  - At start-up every worker resets once (seed 0) to learn its read-out layout (keys, per-env
    shapes, dtypes) and sends it with its metadata. The driver checks that all workers agree and
    allocates ONE shared-memory block: per key an `[N, ...]` array (worker i owns row i), an
    `[N, action_dim]` float32 action array, and one cache line of step signals per env. The layout
    is fixed from then on; a worker whose read-out ever differs from it fails loudly instead of
    writing a wrong row.
  - A step is one request and one reply per worker: the driver writes all actions into the shared
    action array and raises every worker's request counter (all first, so they step concurrently);
    each worker reads its action row, steps, writes its read-out into its rows and raises its reply
    counter. No observation is pickled. A process that is spinning (below) sees a counter change
    within a microsecond; one that went to sleep on its pipe gets a tiny `"step"`/`"stepped"`
    message as well (each side publishes whether it will look at the counters before it sleeps).
    That is what gymnasium's pipes cost twice a step, ~35 us a message here, and the counters save
    (4% of PushCube-v1 state throughput at N=2: `benchmarks/step_signals.py`). Only on x86
    (stores seen in program order); elsewhere every step travels as messages.
  - A reset sends `("reset", seed)`; the reply carries the new episode's instruction.
  - The pipes carry only these small control messages and error tracebacks; a dead worker shows
    there as a closed pipe, which every wait polls.
  - When every pool process has a core of its own (workers + driver <= cores), a process waiting
    for its next message polls for up to `SPIN_S` before it blocks: on this project's 2-core VM a
    physics step right after the core slept ran 3.1-4.1 ms instead of 2.3 ms (a sleep of 0.5-1.5 ms
    between steps; docs/dev-notes/2026-12-17/issue19.md), and the wake-up adds its own latency.
  - Every simulator (the workers' and env 0) is built and driven under `torch.inference_mode()`:
    nothing differentiates through ManiSkill's many small tensor ops, and skipping autograd's
    bookkeeping makes a state step ~15% cheaper (`benchmarks/sim_inference_mode.py`). Its tensors
    never leave it: each read-out is copied into the shared rows, and what the driver returns are
    normal tensors cloned from those. A simulator must stay in that mode for good (ManiSkill updates
    its own tensors in place, which PyTorch refuses for inference tensors outside the mode), so
    every call into env 0 goes through `_local_call`.

Invariants: the driver's returned tensors are copied out of shared memory (one copy of the rows'
part of the block per step, whose views become the leaves: `_Snapshot`), so a step's tensors never
change when the next step runs. Rows of workers that were not reset keep their last read-out
(TorchRL merges a partial reset by its `"_reset"` mask).
"""

from __future__ import annotations

import contextlib
import multiprocessing as mp
import os
import platform
import time
import traceback
from multiprocessing import shared_memory
from multiprocessing.connection import Connection

import numpy as np
import torch
from tensordict import TensorDict

from hifvla_ms.envs.sim import STEP_ONLY_KEYS, ManiSkillSim, Readout, SimConfig

# Step-only leaves are not in a reset's read-out, so the layout adds them: per-env shape () each.
_STEP_ONLY_DTYPES = {("reward",): "float32", ("terminated",): "bool", ("truncated",): "bool"}
_ALIGN = 64  # bytes; every array starts on a cache line
SPIN_S = 0.003  # seconds a pool process polls for its next message before it blocks (see `_spin`)
# Step signals in shared memory, one cache line per env: the driver's request counter, the worker's
# reply counter, and one flag per side saying "I will look at these counters before I sleep" (a
# side whose flag is 0 gets a pipe message too). See `_next_command` and `CpuWorkerPool._wait_stepped`.
_REQ, _REPLY, _WORKER_LOOKS, _DRIVER_LOOKS = 0, 1, 2, 3
_CTL_WORDS = _ALIGN // 8
# A counter written after the rows it announces is seen after them only where stores become visible
# in program order (x86's TSO); elsewhere every step also travels as a pipe message, whose system
# calls order the memory.
_SHM_SIGNALS = platform.machine().lower() in ("x86_64", "amd64")  # read when a pool starts
_MAX_SLEEP_S = 0.05  # the longest a sleeping pool process waits before it looks at the counters again

Layout = list[tuple[tuple[str, ...], tuple[int, ...], str]]  # (key, per-env shape, numpy dtype str)


class WorkerDiedError(RuntimeError):
    """A CPU env worker process exited or broke its pipe."""


def _layout_of(readout: Readout) -> Layout:
    """The fixed per-env layout of a single-env read-out (plus the step-only leaves)."""
    layout = [(k, tuple(v.shape[1:]), str(v.cpu().numpy().dtype)) for k, v in readout.items()]
    have = {k for k, _, _ in layout}
    layout += [(k, (), d) for k, d in _STEP_ONLY_DTYPES.items() if k not in have]
    return layout


def _block_layout(layout: Layout, action_dim: int) -> Layout:
    """The read-out layout, then the action array, then the step signals (after the rows, so a
    snapshot of the rows copies neither)."""
    return [*layout, (("__action__",), (action_dim,), "float32"), (("__ctl__",), (_CTL_WORDS,), "int64")]


def _views(buf, layout: Layout, n: int, action_dim: int) -> tuple[dict, np.ndarray, np.ndarray]:
    """numpy views `[n, *shape]` of every layout key, of the action array and of the step signals, inside `buf`."""
    views, offset = {}, 0
    for key, shape, dtype in _block_layout(layout, action_dim):
        dt = np.dtype(dtype)
        count = n * int(np.prod(shape, dtype=np.int64))
        views[key] = np.ndarray((n, *shape), dtype=dt, buffer=buf, offset=offset)
        offset += -(-count * dt.itemsize // _ALIGN) * _ALIGN
    return views, views.pop(("__action__",)), views.pop(("__ctl__",))


def _layout_bytes(layout: Layout, n: int, action_dim: int) -> int:
    total = 0
    for _, shape, dtype in _block_layout(layout, action_dim):
        count = n * int(np.prod(shape, dtype=np.int64))
        total += -(-count * np.dtype(dtype).itemsize // _ALIGN) * _ALIGN
    return max(total, 1)


class _Rows:
    """A worker's rows of the shared arrays; `write` checks the read-out against the fixed layout."""

    def __init__(self, shm_name: str, layout: Layout, n: int, index: int, action_dim: int):
        self.shm = shared_memory.SharedMemory(name=shm_name)
        views, actions, ctl = _views(self.shm.buf, layout, n, action_dim)
        self.rows = {k: torch.from_numpy(v[index : index + 1]) for k, v in views.items()}
        self.action = torch.from_numpy(actions[index : index + 1])
        self.ctl = ctl[index]  # this env's step signals (`_REQ`, `_REPLY`, ...)
        self.keys = set(self.rows)

    def write(self, readout: Readout, reset: bool) -> None:
        expected = self.keys - set(STEP_ONLY_KEYS) if reset else self.keys
        if readout.keys() != expected:
            raise RuntimeError(
                "the env's read-out keys changed after start-up, which the fixed shared-memory layout "
                f"cannot hold: extra {sorted(readout.keys() - expected)}, missing {sorted(expected - readout.keys())}"
            )
        for key, value in readout.items():
            row = self.rows[key]
            if value.shape != row.shape:
                raise RuntimeError(
                    f"read-out {key} changed shape from {tuple(row.shape)} to {tuple(value.shape)}"
                )
            row.copy_(value)

    def close(self) -> None:
        self.rows.clear()
        self.action = self.ctl = None
        self.shm.close()


class _Snapshot:
    """A fresh copy of some shared rows as a TensorDict: one memcpy of the shared block, then views.

    Why not `TensorDict.clone()` of a template whose leaves are the shared arrays: it copies leaf by
    leaf through tensordict's generic machinery, 54 us at N=2 on a PushCube state read-out (~90 us
    inside a real step loop), serial with the workers on every step; this copies the whole block at
    once and makes each leaf a strided view of the copy (~25 us). The leaves of one snapshot share
    one new storage (as a consolidated TensorDict's do); nothing else ever writes to it, so a
    snapshot never changes when the next step runs.
    """

    def __init__(self, block: torch.Tensor, template: TensorDict):
        base = block.data_ptr()
        self.block = block
        self.batch_size = template.batch_size
        self.device = template.device
        self.dtypes: list[torch.dtype] = []
        self.leaves: list[tuple[tuple[str, ...], int, tuple[int, ...], tuple[int, ...], int]] = []
        end = 0
        for key, leaf in template.items(True, True):
            offset = leaf.data_ptr() - base
            if not 0 <= offset < block.numel() or offset % leaf.element_size():
                raise RuntimeError(f"template leaf {key} is not an aligned view of the shared block")
            key = key if isinstance(key, tuple) else (key,)
            if leaf.dtype not in self.dtypes:
                self.dtypes.append(leaf.dtype)
            dtype_index = self.dtypes.index(leaf.dtype)
            self.leaves.append(
                (key, dtype_index, tuple(leaf.shape), leaf.stride(), offset // leaf.element_size())
            )
            end = max(end, offset + leaf.numel() * leaf.element_size())
        # The block's regions are _ALIGN-sized, so the copy holds whole elements of every dtype.
        self.nbytes = -(-end // _ALIGN) * _ALIGN

    def __call__(self) -> TensorDict:
        fresh = self.block[: self.nbytes].clone()
        typed = [fresh.view(dtype) for dtype in self.dtypes]
        tree: dict = {}
        for key, dtype_index, shape, stride, offset in self.leaves:
            node = tree
            for name in key[:-1]:
                node = node.setdefault(name, {})
            node[key[-1]] = torch.as_strided(typed[dtype_index], shape, stride, offset)
        return self._nest(tree)

    def _nest(self, tree: dict) -> TensorDict:
        entries = {k: self._nest(v) if type(v) is dict else v for k, v in tree.items()}
        return TensorDict._new_unsafe(entries, batch_size=self.batch_size, device=self.device)


@contextlib.contextmanager
def _env_default(name: str, value: str):
    """Set environment variable `name` to `value` unless it is set, for the duration of the block."""
    if name in os.environ:
        yield
        return
    os.environ[name] = value
    try:
        yield
    finally:
        os.environ.pop(name, None)


def _render_threads(num_envs: int) -> int:
    """Rasteriser threads per worker: each worker's share of the cores this process may use."""
    return max(1, _cores() // num_envs)


def _cores() -> int:
    return len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)


def _spin(conn: Connection, budget_s: float) -> None:
    """Poll `conn` for up to `budget_s` before the caller blocks on it.

    A blocked process sleeps, and on a (virtual) core that went idle the next physics step runs
    slower and the wake-up itself costs time. Spinning is used only when every process of the
    pool has a core of its own (`_spin_budget`), and yields the core to any other runnable thread.
    """
    if budget_s <= 0:
        return
    end = time.perf_counter() + budget_s
    while not conn.poll() and time.perf_counter() < end:
        os.sched_yield()


def _spin_budget(processes: int) -> float:
    """How long a pool process may spin for its next message: `SPIN_S` if each process has a core."""
    return SPIN_S if processes <= _cores() else 0.0


def _next_command(conn: Connection, ctl: np.ndarray | None, last: int, spin_s: float) -> tuple:
    """The worker's next command: `("step", None)` once the driver's request counter `ctl[_REQ]`
    passes `last`, or the next pipe message (the only source when `ctl` is None).

    Spins for up to `spin_s`, then sleeps on the pipe. While it spins or steps, its `_WORKER_LOOKS`
    flag tells the driver that a step request needs no pipe message. Before sleeping it clears the
    flag; a request the driver wrote in the same instant, without a message, is still seen: the
    sleep is a `poll` with a timeout, after which the counter is read again.
    """
    if ctl is None:
        _spin(conn, spin_s)
        return conn.recv()
    end = time.perf_counter() + spin_s
    while True:
        if ctl[_REQ] > last:
            return "step", None
        if conn.poll():
            return conn.recv()
        if time.perf_counter() >= end:
            break
        os.sched_yield()
    ctl[_WORKER_LOOKS] = 0
    sleep = 0.001
    while True:
        if ctl[_REQ] > last:
            break
        if conn.poll(sleep):
            break
        sleep = min(2 * sleep, _MAX_SLEEP_S)
    ctl[_WORKER_LOOKS] = 1
    return ("step", None) if ctl[_REQ] > last else conn.recv()


def _worker_main(
    conn: Connection, cfg: SimConfig, render_threads: int, spin_s: float = 0.0, signals: bool = False
) -> None:
    with torch.inference_mode():  # the whole life of the simulator (see the module docstring)
        _serve(conn, cfg, render_threads, spin_s, signals)


def _serve(conn: Connection, cfg: SimConfig, render_threads: int, spin_s: float, signals: bool) -> None:
    # One worker = one env; more than one torch thread per worker only oversubscribes the cores.
    torch.set_num_threads(1)
    # lavapipe (Mesa's CPU Vulkan driver, which renders when there is no GPU) starts one rasteriser
    # thread per core in every process, so N rendering workers on fewer cores would fight over them;
    # each gets its share instead. Set before the worker creates its renderer; a value the user set wins.
    os.environ.setdefault("LP_NUM_THREADS", str(render_threads))
    rows: _Rows | None = None
    try:
        sim = ManiSkillSim(cfg)
        probe = sim.reset(np.zeros(1, dtype=np.int64))  # every real episode is reset with its own seed
        conn.send(("ok", dict(_meta(sim), layout=_layout_of(probe))))
    except BaseException:
        conn.send(("error", traceback.format_exc()))
        return
    last = 0  # the last step request served
    while True:
        try:
            ctl = rows.ctl if rows is not None and signals else None
            cmd, arg = _next_command(conn, ctl, last, spin_s)
        except (EOFError, KeyboardInterrupt):
            break
        try:
            if cmd == "step":  # from the counter or a pipe message (read after a system call)
                seq = int(rows.ctl[_REQ])
                if seq <= last:  # the message of a request already served through the counter
                    continue
                rows.write(sim.step(rows.action.clone()), reset=False)  # the sim may keep the action
                last = seq
                rows.ctl[_REPLY] = seq  # after the rows: the driver reads them once it sees this
                if not signals or rows.ctl[_DRIVER_LOOKS] == 0:
                    conn.send(("stepped", seq))
                continue
            elif cmd == "reset":  # the new episode's instruction travels in the reply
                rows.write(sim.reset(np.asarray([arg], dtype=np.int64), None), reset=True)
                result = sim.instructions[0]
            elif cmd == "attach":
                rows = _Rows(*arg)
                rows.ctl[_WORKER_LOOKS] = int(signals)
                result = None
            elif cmd == "close":
                sim.close()
                conn.send(("ok", None))
                break
            else:
                raise ValueError(f"unknown worker command {cmd!r}")
            conn.send(("ok", result))
        except BaseException:
            conn.send(("error", traceback.format_exc()))
    if rows is not None:
        rows.close()
    conn.close()


def _meta(sim: ManiSkillSim) -> dict:
    return dict(
        action_low=sim.action_low,
        action_high=sim.action_high,
        max_episode_steps=sim.max_episode_steps,
        cameras=sim.cameras,
    )


class CpuWorkerPool:
    """`num_envs` `physx_cpu` envs (env 0 in this process unless `local=False`, the others in one worker
    process each), sharing one observation block.

    `step`/`reset` return a `TensorDict` (batch `[num_envs]`, nested keys as in `sim.py`) freshly
    copied out of shared memory. Unlike `ManiSkillSim.step`, `step` returns TorchRL's step layout:
    `reward`, `terminated`, `truncated` and `done` `[num_envs, 1]`.
    """

    def __init__(self, cfg: SimConfig, num_envs: int, start_timeout_s: float = 300.0, local: bool = True):
        if num_envs < 1:
            raise ValueError(f"num_envs must be >= 1, got {num_envs}")
        self.cfg = cfg
        self.num_envs = num_envs
        self.device = torch.device("cpu")
        ctx = mp.get_context("spawn")  # fork after torch/Vulkan initialisation is unsafe
        self._conns: dict[int, Connection] = {}  # env index -> pipe of its worker process
        self._procs: dict[int, mp.Process] = {}
        self._shm: shared_memory.SharedMemory | None = None
        self._local: ManiSkillSim | None = None  # env 0 when it runs in this process
        self._local_rows: _Rows | None = None
        worker_cfg = SimConfig(**{**cfg.__dict__, "num_envs": 1, "sim_backend": "physx_cpu"})
        self._first_remote = 1 if local else 0
        self._signals = _SHM_SIGNALS  # step signals in shared memory, else pipe messages only
        self._spin_s = _spin_budget(num_envs - self._first_remote + 1)  # the workers and this process
        for i in range(self._first_remote, num_envs):
            parent, child = ctx.Pipe()
            proc = ctx.Process(
                target=_worker_main,
                args=(child, worker_cfg, _render_threads(num_envs), self._spin_s, self._signals),
                daemon=True,
                name=f"hifvla-env-{i}",
            )
            proc.start()
            child.close()
            self._conns[i] = parent
            self._procs[i] = proc
        self.seeds = np.zeros(num_envs, dtype=np.int64)
        self._seq = 0  # step requests so far (the `_REQ` counter)
        self._acked = dict.fromkeys(self._conns, 0)  # the last step each worker replied by pipe
        self._instructions: list[str] = [""] * num_envs
        try:
            metas = []
            if local:  # built while the worker processes start
                metas.append(
                    self._local_call(lambda: self._start_local(worker_cfg, _render_threads(num_envs)))
                )
            metas += [self._recv(i, timeout=start_timeout_s) for i in self._conns]
            meta = metas[0]
            self.action_low, self.action_high = meta["action_low"], meta["action_high"]
            self.max_episode_steps = meta["max_episode_steps"]
            self.cameras = meta["cameras"]
            self._attach(meta["layout"], [m["layout"] for m in metas])
        except BaseException:
            self.close()  # a worker that failed to start must not leave the others running
            raise

    def _start_local(self, cfg: SimConfig, render_threads: int) -> dict:
        with _env_default("LP_NUM_THREADS", str(render_threads)):  # as in `_worker_main`
            self._local = ManiSkillSim(cfg)
        probe = self._local.reset(np.zeros(1, dtype=np.int64))
        return dict(_meta(self._local), layout=_layout_of(probe))

    def _local_call(self, fn):
        """Run `fn` on env 0 (in this process), under `torch.inference_mode()` as the workers run theirs
        (module docstring); its errors read like a worker's (a RuntimeError naming it)."""
        try:
            with torch.inference_mode():
                return fn()
        except Exception as exc:
            raise RuntimeError(
                f"env worker 0 ({self.cfg.task_id}, in the driver process) failed:\n{traceback.format_exc()}"
            ) from exc

    def _attach(self, layout: Layout, layouts: list[Layout]) -> None:
        for i, other in enumerate(layouts):
            if other != layout:
                raise RuntimeError(
                    f"env worker {i} reads out {other}, worker 0 reads out {layout}; same config expected"
                )
        n, action_dim = self.num_envs, len(self.action_low)
        self._shm = shared_memory.SharedMemory(create=True, size=_layout_bytes(layout, n, action_dim))
        views, actions, self._ctl = _views(self._shm.buf, layout, n, action_dim)
        self._action = torch.from_numpy(actions)
        # The templates' leaves ARE the shared arrays; outputs are snapshots of them (see module docstring).
        leaves = {key if len(key) > 1 else key[0]: torch.from_numpy(v) for key, v in views.items()}
        step_only = {key[0]: leaves.pop(key[0]).view(n, 1) for key in STEP_ONLY_KEYS}
        # through numpy, which holds the buffer: closing the block while a view lives fails loudly
        block = torch.from_numpy(np.ndarray((self._shm.size,), dtype=np.uint8, buffer=self._shm.buf))
        self._reset_snapshot = _Snapshot(block, TensorDict(leaves, batch_size=[n], device=self.device))
        # A step comes out in TorchRL's step layout, so the env adds nothing but the instructions:
        # reward/terminated/truncated [N, 1] (views of the shared rows) and done [N, 1], which
        # `step` computes from the snapshot's flags.
        self._step_snapshot = _Snapshot(
            block, TensorDict({**leaves, **step_only}, batch_size=[n], device=self.device)
        )
        for i in self._conns:
            self._send(i, "attach", (self._shm.name, layout, n, i, action_dim))
        if self._local is not None:
            self._local_rows = _Rows(self._shm.name, layout, n, 0, action_dim)
        for i in self._conns:
            self._recv(i)

    # -- the ManiSkillSim interface ---------------------------------------------------------------
    @property
    def instructions(self) -> list[str]:
        """Per-env instructions as of each worker's last reset."""
        return list(self._instructions)

    def reset(self, seeds: np.ndarray, env_idx: np.ndarray | None = None) -> TensorDict:
        idx = np.arange(self.num_envs) if env_idx is None else np.asarray(env_idx, dtype=np.int64)
        seeds = np.asarray(seeds, dtype=np.int64).reshape(len(idx))
        remote = [(int(i), int(s)) for i, s in zip(idx, seeds, strict=True) if int(i) in self._conns]
        for i, s in remote:
            self._send(i, "reset", s)
        try:
            if self._local is not None and 0 in idx:
                s0 = int(seeds[list(idx).index(0)])
                self._local_call(
                    lambda: self._local_rows.write(
                        self._local.reset(np.asarray([s0], dtype=np.int64)), reset=True
                    )
                )
                self._instructions[0] = self._local_call(lambda: self._local.instructions[0])
                self.seeds[0] = s0
        finally:  # every worker's reply is read, even when env 0 failed, so the pipes stay in step
            for i, s in remote:
                self._instructions[i] = self._recv(i)
                self.seeds[i] = s
        # Envs that were not reset report their last observation (TorchRL merges by the "_reset" mask).
        return self._reset_snapshot()

    def step(self, action: torch.Tensor | np.ndarray) -> TensorDict:
        # `copy_` casts any dtype and device; detached so the shared array never joins a graph.
        action = action.detach() if isinstance(action, torch.Tensor) else torch.as_tensor(action)
        self._action.copy_(action.reshape(self._action.shape))
        self._seq += 1
        for i in self._conns:
            ctl = self._ctl[i]
            ctl[_DRIVER_LOOKS] = 1  # set before the request: the reply may come at once
            ctl[_REQ] = self._seq
            if not self._signals or ctl[_WORKER_LOOKS] == 0:  # the worker sleeps on its pipe
                self._send(i, "step", self._seq)
        try:
            if self._local is not None:  # env 0 steps here while the workers step the others
                rows = self._local_rows
                self._local_call(lambda: rows.write(self._local.step(rows.action.clone()), reset=False))
        finally:
            for i in self._conns:
                self._wait_stepped(i, self._seq)
        out = self._step_snapshot()
        out._set_str(
            "done",
            torch.logical_or(out._get_str("terminated", None), out._get_str("truncated", None)),
            validated=True,
            inplace=False,
            non_blocking=False,
        )
        return out

    def close(self) -> None:
        for i, proc in self._procs.items():
            conn = self._conns[i]
            if proc.is_alive():
                try:
                    self._send(i, "close", None)
                    self._recv(i, timeout=10)
                except (WorkerDiedError, RuntimeError):
                    pass
            proc.join(timeout=5)
            if proc.is_alive():
                proc.kill()
            conn.close()
        self._procs.clear()
        self._conns.clear()
        if self._local is not None:
            if self._local_rows is not None:
                self._local_rows.close()
                self._local_rows = None
            local, self._local = self._local, None
            self._local_call(local.close)
        if self._shm is not None:
            self._step_snapshot = self._reset_snapshot = self._action = self._ctl = None  # drop views first
            self._shm.close()
            self._shm.unlink()
            self._shm = None

    def __del__(self):  # best effort: never leave orphan simulators or shared memory behind
        try:
            if self._procs or self._shm is not None or self._local is not None:
                self.close()
        except Exception:
            pass

    # -- plumbing ----------------------------------------------------------------------------------
    def _send(self, i: int, cmd: str, arg) -> None:
        try:
            self._conns[i].send((cmd, arg))
        except (BrokenPipeError, OSError) as exc:
            raise self._died(i) from exc

    def _recv(self, i: int, timeout: float | None = 600.0):
        conn = self._conns[i]
        while True:
            try:
                _spin(conn, self._spin_s)
                if timeout is not None and not conn.poll(timeout):
                    raise WorkerDiedError(f"env worker {i} did not answer within {timeout:.0f} s")
                status, payload = conn.recv()
            except (EOFError, ConnectionResetError, OSError) as exc:
                raise self._died(i) from exc
            if status == "error":
                raise RuntimeError(f"env worker {i} ({self.cfg.task_id}) failed:\n{payload}")
            if status != "stepped":
                return payload
            self._acked[i] = max(self._acked[i], payload)  # a step's reply that its counter gave first

    def _wait_stepped(self, i: int, seq: int, timeout: float = 600.0) -> None:
        """Wait until worker `i` has served step request `seq`, or raise its error.

        Spins for up to `SPIN_S`, reading the worker's `_REPLY` counter and polling the pipe (errors
        and a dead worker come there), then clears `_DRIVER_LOOKS` and sleeps on the pipe: a worker
        that sees the flag cleared sends its reply as a message too. A reply written in the same
        instant as the flag, without a message, is still seen: the sleep is a `poll` with a timeout.
        Without shared-memory signals only the reply message counts.
        """
        conn, ctl, signals = self._conns[i], self._ctl[i], self._signals

        def served() -> bool:
            return self._acked[i] >= seq or (signals and ctl[_REPLY] >= seq)

        try:
            end = time.perf_counter() + self._spin_s
            while not served():
                if conn.poll():
                    self._read_reply(i)
                elif time.perf_counter() >= end:
                    break
                else:
                    os.sched_yield()
            else:
                return
            ctl[_DRIVER_LOOKS] = 0
            give_up, sleep = time.perf_counter() + timeout, 0.001
            while not served():
                if conn.poll(sleep):
                    self._read_reply(i)
                elif time.perf_counter() > give_up:
                    raise WorkerDiedError(f"env worker {i} did not answer within {timeout:.0f} s")
                sleep = min(2 * sleep, _MAX_SLEEP_S)
        except (EOFError, ConnectionResetError, OSError) as exc:
            raise self._died(i) from exc

    def _read_reply(self, i: int) -> None:
        """Read one pipe message of worker `i` while it steps: a step reply (the counter says which
        step it was) or its error."""
        status, payload = self._conns[i].recv()
        if status == "error":
            raise RuntimeError(f"env worker {i} ({self.cfg.task_id}) failed:\n{payload}")
        if status != "stepped":
            raise RuntimeError(f"env worker {i} sent {status!r} during a step; the pool's protocol is broken")
        self._acked[i] = max(self._acked[i], payload)

    def _died(self, i: int) -> WorkerDiedError:
        proc = self._procs[i]
        proc.join(timeout=1)
        return WorkerDiedError(
            f"env worker {i} (pid {proc.pid}, task {self.cfg.task_id}) died with exit code {proc.exitcode}; "
            "the env is gone, so recreate it with make_env(...). Workers are spawned processes: a script that "
            "creates envs at import time needs an `if __name__ == '__main__':` guard."
        )
