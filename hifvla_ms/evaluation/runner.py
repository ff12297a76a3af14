"""Run a task's evaluation episodes on N parallel envs, refilling envs as episodes finish.

Every episode is a unit (task, seed index) with a fixed seed from the suite, so episode i always
starts from the same state whatever N is. An episode runs to the horizon (ManiSkill's truncation)
ignoring termination on success, as ManiSkill's maintainers recommend, so both `success_once`
and `success_at_end` are measured; it ends early only when the task reports an unrecoverable
failure (e.g. a button pressed out of order) or the policy fails. When an env's episode ends, that
env alone is reset (TorchRL `"_reset"` mask) with the next unit's seed, so N envs stay busy.

Policy output is checked per env before it reaches the simulator: NaN/inf or a wrong shape ends
that env's episode as a `policy_error` with the reason; an exception from the policy (a dead
remote server, a timeout) ends every running episode the same way, and the evaluation goes on.
"""

from __future__ import annotations

import time
from collections import deque
from collections.abc import Callable
from dataclasses import asdict, dataclass, field

import numpy as np
import torch
from tensordict import TensorDict
from torchrl.envs.utils import step_mdp

from hifvla_ms.data.episode import EPISODE_INFO_KEYS, EpisodeBuilder, EpisodeRecord
from hifvla_ms.evaluation.foresight import ForesightScorer
from hifvla_ms.policies.base import BatchedPolicy
from hifvla_ms.policies.history import HistorySupplier


@dataclass
class EpisodeResult:
    """One evaluated episode, as stored in `results.json` `per_episode`."""

    task: str
    seed_index: int
    seed: int
    success_once: bool = False
    success_at_end: bool = False
    subgoal_steps: list[int] = field(default_factory=list)  # 1-based step of each subgoal, -1 if never
    num_subgoals: int = 0  # subgoals done (in order, for chained tasks)
    length: int = 0
    reason: str = "timeout"  # success | timeout | policy_error | a task fail reason (wrong_order, ...)
    detail: str = ""  # e.g. the policy error message
    instruction: str = ""
    foresight: dict = field(default_factory=dict)  # foresight scores (policies that predict motion)

    def to_dict(self) -> dict:
        """The `per_episode` entry; `success` repeats `success_once` for consumers that expect it
        (vla-eval's `metrics.success`)."""
        return {**asdict(self), "success": self.success_once}

    @classmethod
    def from_dict(cls, doc: dict) -> EpisodeResult:
        """The inverse of `to_dict` (the derived `success` is dropped)."""
        return cls(**{k: v for k, v in doc.items() if k != "success"})


@dataclass
class TaskTimings:
    policy_call_s: list[float] = field(default_factory=list)  # chunk queries only
    motion_s: float = 0.0
    motion_calls: int = 0
    env_steps: int = 0
    wall_s: float = 0.0
    delay_steps: list[int] = field(default_factory=list)  # per query, `--latency-mode sim` only


@dataclass
class TaskRun:
    results: list[EpisodeResult]
    timings: TaskTimings
    video_frames: dict[int, list[np.ndarray]]  # seed_index -> annotated frames
    records: list[EpisodeRecord]
    motion_source: str = "mpeg4"  # the policy's (`requirements.motion_source`), for recorded motion
    # what the env really was (provenance): backend, sim_backend, obs, cameras, image_size,
    # max_episode_steps; empty when no env was built (the policy could not be made)
    env_info: dict = field(default_factory=dict)


def _fail_reason_name(code: int) -> str:
    from hifvla_ms.envs.tasks.base import FAIL_REASON_NAMES

    return FAIL_REASON_NAMES.get(int(code), f"fail_{int(code)}")


def run_task(
    task_id: str,
    units: list[tuple[int, int]],
    make_policy: Callable[[int], BatchedPolicy],
    num_envs: int,
    backend: str = "auto",
    image_size: int | None = None,
    cameras: tuple[str, ...] | None = None,
    env_kwargs: dict | None = None,
    video_indices: set[int] | None = None,
    record: bool = False,
    warmup_calls: int = 3,
    max_episode_steps: int | None = None,
    on_episode: Callable[[EpisodeResult], None] | None = None,
    exact_reset: bool = False,
    latency_mode: str = "sync",
    latency_ms: float | None = None,
    control_hz: float | None = None,
) -> TaskRun:
    """Evaluate `units` [(seed_index, seed)] of `task_id` with a policy built by `make_policy(n)`.

    `latency_mode="sim"` runs the policy under simulated latency at `control_hz` (the measured
    time of each query, or a fixed `latency_ms`; see `hifvla_ms.evaluation.latency`).
    """
    from hifvla_ms.envs import make_env
    from hifvla_ms.evaluation.video import annotate_frame

    video_indices = video_indices or set()
    n = max(1, min(num_envs, len(units)))
    try:
        policy = make_policy(n)
    except Exception as exc:  # e.g. the policy server is down: every episode of the task is a policy error
        detail = f"{type(exc).__name__}: {exc}"
        failed = [
            EpisodeResult(task=task_id, seed_index=i, seed=s, reason="policy_error", detail=detail)
            for i, s in units
        ]
        for res in failed:
            if on_episode is not None:
                on_episode(res)
        return TaskRun(results=failed, timings=TaskTimings(), video_frames={}, records=[])
    policy = _with_latency(policy, latency_mode, latency_ms, control_hz)
    req = policy.requirements
    cams = tuple(cameras or req.cameras)
    need_rgb = req.obs == "rgb" or bool(video_indices) or record
    env = make_env(
        task_id,
        num_envs=n,
        backend=backend,
        obs="rgb" if need_rgb else "state",
        cameras=cams,
        image_size=image_size or req.image_size,
        seed=0,
        record_env_states=record,
        privileged=req.privileged,  # only scripted experts read it: skip the read-out for the rest
        info_keys=req.env_info_keys(),  # and of `info` what the policy reads, plus the bookkeeping's
        optional_info_keys=(*_FLAG_KEYS, *EPISODE_INFO_KEYS),
        max_episode_steps=max_episode_steps,
        exact_reset=exact_reset,
        **(env_kwargs or {}),
    )
    env_info = dict(
        backend=env.backend,
        sim_backend="physx_cuda" if env.backend == "gpu" else "physx_cpu",
        obs="rgb" if need_rgb else "state",
        cameras=list(env.cameras) if need_rgb else [],
        image_size=(image_size or req.image_size) if need_rgb else None,
        max_episode_steps=env.max_episode_steps,
    )
    history = HistorySupplier(req, n)
    scorer = ForesightScorer.for_policy(policy, n)
    timings = TaskTimings()
    queue = deque(units)
    slots: list[EpisodeResult | None] = [None] * n
    frames: dict[int, list[np.ndarray]] = {}
    builders = (
        [EpisodeBuilder(task_id, "pd_ee_delta_pose", cams, not need_rgb) for _ in range(n)] if record else []
    )
    records: list[EpisodeRecord] = []
    # Predicted foresight per env and step (policies that expose `last_foresight_by_camera`), so a
    # recording can show what the policy imagined beside what happened (viewer: predicted_foresight).
    foresight: list[dict[str, list[np.ndarray]]] = [{} for _ in range(n)]
    results: list[EpisodeResult] = []
    calls = 0
    t_start = time.perf_counter()

    def start(idx: list[int], td: TensorDict | None) -> TensorDict:
        seeds = torch.zeros(n, dtype=torch.int64, device=env.device)  # built on the env's device: TorchRL
        for i in idx:
            seed_index, seed = queue.popleft()
            slots[i] = EpisodeResult(task=task_id, seed_index=seed_index, seed=seed)
            seeds[i] = seed
        mask = torch.zeros(n, 1, dtype=torch.bool, device=env.device)  # merges resets with `where`
        mask[idx] = True
        base = td if td is not None else TensorDict({}, batch_size=[n], device=env.device)
        out = env.reset(base.set("_reset", mask).set("reset_seed", seeds))
        for i in idx:
            slots[i].instruction = str(env.instructions[i])
            if slots[i].seed_index in video_indices:
                frames[slots[i].seed_index] = [annotate_frame(out["rgb", cams[0]][i].cpu().numpy(), slots[i])]
        return out

    def finish(i: int, reason: str, detail: str = "") -> None:
        res = slots[i]
        if reason:
            res.reason, res.detail = reason, detail
        elif res.success_once:
            res.reason = "success"
        if scorer is not None:
            res.foresight = scorer.episode_summary(i)
        results.append(res)
        slots[i] = None
        if record and builders[i].started:  # ended without a final transition: nothing to save
            builders[i].discard()
            foresight[i] = {}
        if on_episode is not None:
            on_episode(res)

    try:
        td = start(list(range(n)), None)
        while any(s is not None for s in slots):
            history.update(td)
            if scorer is not None:
                scorer.observe(td)
            active = torch.tensor([s is not None for s in slots])
            t0 = time.perf_counter()
            try:
                td = policy(td)
            except Exception as exc:  # a dead server, a timeout, a broken model: end running episodes
                for i in np.flatnonzero(active.numpy()):
                    finish(int(i), "policy_error", f"{type(exc).__name__}: {exc}")
                td.set("action", torch.zeros(n, *env.action_spec.shape[1:], device=env.device))
            else:
                if scorer is not None:
                    scorer.predicted(policy)
                if policy.last_query_count:
                    calls += 1
                    if calls > warmup_calls:
                        timings.policy_call_s.append(time.perf_counter() - t0)
            action = td.get("action")
            bad = _bad_actions(action, n, env.action_spec.shape[-1])
            env_errors = getattr(policy, "env_errors", {})  # per-env reasons (e.g. a remote server's text)
            for i in np.flatnonzero((bad & active).numpy()):
                reason = env_errors.get(int(i)) or _describe_bad(action, int(i), env.action_spec.shape[-1])
                finish(int(i), "policy_error", reason)
            if bad.any():  # the simulator never sees a bad action
                device = action.device if isinstance(action, torch.Tensor) else env.device
                clean = torch.zeros(n, env.action_spec.shape[-1], device=device)
                ok = (~bad).to(device)
                if action.shape[:2] == clean.shape:
                    clean[ok] = action[ok].float()
                td.set("action", clean.to(env.device))
            if not any(s is not None for s in slots):
                if not queue:
                    break
                td = start(list(range(min(n, len(queue)))), td)  # every env ended at once (policy error)
                continue
            td_out = env.step(td)
            timings.env_steps += int(active.sum())
            nxt = td_out["next"]
            # One transfer to the CPU per step of what the bookkeeping reads (and of the frames
            # that are filmed or recorded): no per-env reads of device tensors in the loop below.
            flags = _flags_on_cpu(nxt)
            filmed = [i for i, res in enumerate(slots) if res is not None and res.seed_index in frames]
            film = dict(zip(filmed, nxt["rgb", cams[0]][filmed].cpu().numpy(), strict=True)) if filmed else {}
            if record:
                step_cpu = td_out.to("cpu")
                predicted = {
                    cam: pred.cpu().numpy()
                    for cam, pred in getattr(policy, "last_foresight_by_camera", {}).items()
                }
            for i, res in enumerate(slots):
                if res is None:
                    continue
                res.length += 1
                success = bool(flags["success"][i])
                res.success_once |= success
                if "subgoals" in flags:
                    sg = flags["subgoals"][i]
                    if not res.subgoal_steps:
                        res.subgoal_steps = [-1] * len(sg)
                    res.subgoal_steps = [
                        res.length if (v and s < 0) else s for v, s in zip(sg, res.subgoal_steps, strict=True)
                    ]
                    res.num_subgoals = int(flags["num_subgoals_done"][i])
                failed = bool(flags["fail"][i]) if "fail" in flags else False
                end = failed or bool(flags["truncated"][i])
                if i in film:
                    frames[res.seed_index].append(annotate_frame(film[i], res))
                if record:
                    for cam, pred in predicted.items():
                        foresight[i].setdefault(cam, []).append(pred[i].copy())
                    rec = builders[i].add(step_cpu[i], end=end)
                    if rec is not None:
                        for cam, rows in foresight[i].items():  # T rows (one per action) + the last again
                            rec.obs[f"predicted_foresight/{cam}"] = np.stack([*rows, rows[-1]]).astype(
                                np.float32
                            )
                        foresight[i] = {}
                        records.append(rec)
                if end:
                    res.success_at_end = success
                    reason = (
                        _fail_reason_name(int(flags["fail_reason"][i]))
                        if failed and "fail_reason" in flags
                        else ""
                    )
                    if failed and not reason:
                        reason = "fail"
                    finish(i, reason if (failed and not res.success_once) else "")
            td = step_mdp(td_out)
            refill = [i for i in range(n) if slots[i] is None][: len(queue)]
            if refill:
                td = start(refill, td)
    finally:
        timings.motion_s = history.motion_s
        timings.motion_calls = history.motion_calls
        timings.wall_s = time.perf_counter() - t_start
        timings.delay_steps = list(getattr(policy, "delays", []))
        env.close()
        close = getattr(policy, "close", None)
        if callable(close):
            close()
    results.sort(key=lambda r: r.seed_index)
    return TaskRun(
        results=results,
        timings=timings,
        video_frames=frames,
        records=records,
        motion_source=req.motion_source,
        env_info=env_info,
    )


_FLAG_KEYS = ("success", "fail", "fail_reason", "num_subgoals_done", "subgoals")  # info keys read per step


def _flags_on_cpu(nxt: TensorDict) -> dict[str, np.ndarray]:
    """The per-env flags the bookkeeping reads (`truncated` and the `info` keys in `_FLAG_KEYS` that
    the task has), packed into one int64 tensor so they reach the CPU in a single transfer."""
    n = nxt.batch_size[0]
    info = nxt.get("info")
    cols = {"truncated": nxt.get("truncated")}
    cols.update({k: info.get(k) for k in _FLAG_KEYS if k in info})
    flat = [v.reshape(n, -1).to(torch.int64) for v in cols.values()]
    packed = torch.cat(flat, dim=1).cpu().numpy()
    out, col = {}, 0
    for key, f in zip(cols, flat, strict=True):
        width = f.shape[1]
        out[key] = packed[:, col : col + width] if key == "subgoals" else packed[:, col]
        col += width
    return out


def _with_latency(policy: BatchedPolicy, mode: str, latency_ms: float | None, control_hz: float | None):
    """`policy` itself (sync) or wrapped in `SimulatedLatency` (sim)."""
    from hifvla_ms.evaluation.latency import LATENCY_MODES, SimulatedLatency

    if mode not in LATENCY_MODES:
        raise ValueError(f"latency_mode must be one of {LATENCY_MODES}, got {mode!r}")
    if mode == "sync":
        if latency_ms is not None:
            raise ValueError("latency_ms only applies to latency_mode='sim'")
        return policy
    if control_hz is None:
        raise ValueError("latency_mode='sim' needs control_hz (the suite's control_freq_hz)")
    return SimulatedLatency(policy, control_hz=control_hz, latency_ms=latency_ms)


def _bad_actions(action, n: int, dim: int) -> torch.Tensor:
    """bool [n] on the CPU: envs whose action is missing, of the wrong shape, or not finite."""
    if not isinstance(action, torch.Tensor) or action.shape != (n, dim):
        return torch.ones(n, dtype=torch.bool)
    return (~torch.isfinite(action.float()).all(-1)).cpu()  # on the CPU, with the bookkeeping


def _describe_bad(action, i: int, dim: int) -> str:
    if not isinstance(action, torch.Tensor):
        return f"policy returned {type(action).__name__}, not a tensor"
    if action.ndim != 2 or action.shape[-1] != dim:
        return f"policy returned actions of shape {tuple(action.shape)}, expected [N, {dim}]"
    return f"non-finite action {action[i].tolist()}"
