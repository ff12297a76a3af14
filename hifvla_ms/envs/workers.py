"""N `physx_cpu` ManiSkill envs, one per worker process, behind the same interface as `ManiSkillSim`.

ManiSkill refuses `num_envs > 1` on the CPU backend, so CPU parallelism means processes. Each worker
holds a `ManiSkillSim` with one sub-env; the pool sends every command to all workers first and
then gathers, so the workers step concurrently. We drive our own pipes (rather than gymnasium's
AsyncVectorEnv) because the read-out is a dict of batched tensors plus privileged task state and
instructions, and because partial resets with explicit seeds must reach only the chosen workers.
"""

from __future__ import annotations

import multiprocessing as mp
import traceback
from multiprocessing.connection import Connection

import numpy as np
import torch

from hifvla_ms.envs.sim import ManiSkillSim, Readout, SimConfig


class WorkerDiedError(RuntimeError):
    """A CPU env worker process exited or broke its pipe."""


def _worker_main(conn: Connection, cfg: SimConfig) -> None:
    # One worker = one env; more than one torch thread per worker only oversubscribes the cores.
    torch.set_num_threads(1)
    try:
        sim = ManiSkillSim(cfg)
        conn.send(("ok", _meta(sim)))
    except BaseException:
        conn.send(("error", traceback.format_exc()))
        return
    while True:
        try:
            cmd, arg = conn.recv()
        except (EOFError, KeyboardInterrupt):
            break
        try:
            if cmd == "reset":  # the new episode's instruction travels with its first observation
                result = (_to_numpy(sim.reset(np.asarray([arg]), None)), sim.instructions)
            elif cmd == "step":
                result = _to_numpy(sim.step(arg[None]))
            elif cmd == "close":
                sim.close()
                conn.send(("ok", None))
                break
            else:
                raise ValueError(f"unknown worker command {cmd!r}")
            conn.send(("ok", result))
        except BaseException:
            conn.send(("error", traceback.format_exc()))
    conn.close()


def _meta(sim: ManiSkillSim) -> dict:
    return dict(
        action_low=sim.action_low,
        action_high=sim.action_high,
        max_episode_steps=sim.max_episode_steps,
        cameras=sim.cameras,
    )


def _to_numpy(readout: Readout) -> dict:
    return {k: v.cpu().numpy() for k, v in readout.items()}


class CpuWorkerPool:
    """`num_envs` worker processes, each with one `physx_cpu` env; readouts are stacked on the CPU."""

    def __init__(self, cfg: SimConfig, num_envs: int, start_timeout_s: float = 300.0):
        if num_envs < 1:
            raise ValueError(f"num_envs must be >= 1, got {num_envs}")
        self.cfg = cfg
        self.num_envs = num_envs
        self.device = torch.device("cpu")
        ctx = mp.get_context("spawn")  # fork after torch/Vulkan initialisation is unsafe
        self._conns: list[Connection] = []
        self._procs: list[mp.Process] = []
        worker_cfg = SimConfig(**{**cfg.__dict__, "num_envs": 1, "sim_backend": "physx_cpu"})
        for i in range(num_envs):
            parent, child = ctx.Pipe()
            proc = ctx.Process(
                target=_worker_main, args=(child, worker_cfg), daemon=True, name=f"hifvla-env-{i}"
            )
            proc.start()
            child.close()
            self._conns.append(parent)
            self._procs.append(proc)
        metas = [self._recv(i, timeout=start_timeout_s) for i in range(num_envs)]
        meta = metas[0]
        self.action_low, self.action_high = meta["action_low"], meta["action_high"]
        self.max_episode_steps = meta["max_episode_steps"]
        self.cameras = meta["cameras"]
        self.seeds = np.zeros(num_envs, dtype=np.int64)
        self._last: list[dict] = [{} for _ in range(num_envs)]
        self._instructions: list[str] = [""] * num_envs

    # -- the ManiSkillSim interface ---------------------------------------------------------------
    @property
    def instructions(self) -> list[str]:
        """Per-env instructions as of each worker's last reset."""
        return list(self._instructions)

    def reset(self, seeds: np.ndarray, env_idx: np.ndarray | None = None) -> Readout:
        idx = np.arange(self.num_envs) if env_idx is None else np.asarray(env_idx, dtype=np.int64)
        seeds = np.asarray(seeds, dtype=np.int64).reshape(len(idx))
        for i, s in zip(idx, seeds, strict=True):
            self._send(int(i), "reset", int(s))
        for i, s in zip(idx, seeds, strict=True):
            self._last[int(i)], (self._instructions[int(i)],) = self._recv(int(i))
            self.seeds[int(i)] = s
        # Envs that were not reset report their last observation (TorchRL merges by the "_reset" mask).
        return self._stack(reset=True)

    def step(self, action: torch.Tensor | np.ndarray) -> Readout:
        action = np.asarray(torch.as_tensor(action, dtype=torch.float32).cpu(), dtype=np.float32)
        for i in range(self.num_envs):
            self._send(i, "step", action[i])
        for i in range(self.num_envs):
            self._last[i] = self._recv(i)
        return self._stack(reset=False)

    def close(self) -> None:
        for i, (conn, proc) in enumerate(zip(self._conns, self._procs, strict=True)):
            if proc.is_alive():
                try:
                    self._send(i, "close", None)
                    self._recv(i, timeout=10)
                except WorkerDiedError:
                    pass
            proc.join(timeout=5)
            if proc.is_alive():
                proc.kill()
            conn.close()
        self._procs.clear()
        self._conns.clear()

    def __del__(self):  # best effort: never leave orphan simulators behind
        try:
            if self._procs:
                self.close()
        except Exception:
            pass

    # -- plumbing ----------------------------------------------------------------------------------
    def _stack(self, reset: bool) -> Readout:
        keys = [
            k for k in self._last[0] if not (reset and k in (("reward",), ("terminated",), ("truncated",)))
        ]
        return {k: torch.from_numpy(np.concatenate([d[k] for d in self._last], axis=0)) for k in keys}

    def _send(self, i: int, cmd: str, arg) -> None:
        try:
            self._conns[i].send((cmd, arg))
        except (BrokenPipeError, OSError) as exc:
            raise self._died(i) from exc

    def _recv(self, i: int, timeout: float | None = 600.0):
        conn = self._conns[i]
        try:
            if timeout is not None and not conn.poll(timeout):
                raise WorkerDiedError(f"env worker {i} did not answer within {timeout:.0f} s")
            status, payload = conn.recv()
        except (EOFError, ConnectionResetError, OSError) as exc:
            raise self._died(i) from exc
        if status == "error":
            raise RuntimeError(f"env worker {i} ({self.cfg.task_id}) failed:\n{payload}")
        return payload

    def _died(self, i: int) -> WorkerDiedError:
        proc = self._procs[i]
        proc.join(timeout=1)
        return WorkerDiedError(
            f"env worker {i} (pid {proc.pid}, task {self.cfg.task_id}) died with exit code {proc.exitcode}; "
            "the env is gone, so recreate it with make_env(...). Workers are spawned processes: a script that "
            "creates envs at import time needs an `if __name__ == '__main__':` guard."
        )
