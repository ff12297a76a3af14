"""The evaluation pipeline: vectorized evaluation with confidence intervals and chain progress.

`evaluate(EvalConfig(...))` is what `python -m hifvla_ms.eval`, the demo, the tests and the
benchmarks run. A task may name a suite variant as `Task-v1:variant` (e.g.
`PressButtonsInOrder-v1:no_cue`). Every finished episode is appended at once to DIR/episodes.jsonl
(fsynced): a killed run loses only the episodes that were running, and `resume` finishes it. An
existing DIR needs `resume` or `overwrite`. Outputs: DIR/results.json (schema in eval/README.md),
DIR/report.md, DIR/success.png, DIR/videos/*.mp4 (`video`), DIR/rollouts/ (`record`, the dataset
format the viewer opens). `EvalConfig`'s `flag(...)` fields are the CLI's flags and the keys of a
protocol's `[protocol]` table (`eval/*.toml`): their help and defaults are spelled only here.
`compare`, `rebuild` and `merge_dirs` are the CLI's other subcommands.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, NamedTuple

from tqdm import tqdm

from hifvla_ms.distributed import RayOptions
from hifvla_ms.evaluation.results import compare_results, git_commit, merge_results, versions
from hifvla_ms.flags import Backend, Device, flag
from hifvla_ms.policies.registry import BUILTIN_POLICIES
from hifvla_ms.specs import load_spec, resolve_task_key, task_file_stem


def parse_shard(text: str) -> tuple[int, int]:
    """`i/k` -> (i, k): share i of a k-way split."""
    try:
        i, k = (int(x) for x in text.split("/"))
    except ValueError as exc:
        raise argparse.ArgumentTypeError(f"--shard must look like i/k (e.g. 0/4), got {text!r}") from exc
    if not 0 <= i < k:
        raise argparse.ArgumentTypeError(f"--shard i/k needs 0 <= i < k, got {text!r}")
    return i, k


@dataclass
class EvalConfig(RayOptions):
    """One evaluation run. The `flag(...)` fields are `python -m hifvla_ms.eval`'s flags and the keys
    of a protocol's `[protocol]` table."""

    policy: str = flag(
        "expert",
        help="expert | random | checkpoint path | ws://host:port | openpi://host:port",
        show=lambda _: "none, give one here or in the protocol",
    )
    tasks: list[str] = flag(
        default_factory=list,
        name="--task",
        comma=True,
        help="task ids, comma-separated (Task-v1 or Task-v1:variant)",
        show=lambda _: "every task and variant of the suite",
    )
    suite: str = flag("hifvla_suite", help="tasks/<suite>.toml or a name: the fixed seeds and variants")
    episodes_per_task: int = flag(10, help="episodes of each task row")
    num_envs: int = flag(2, help="envs stepped together")
    backend: Backend = flag("auto", help="simulator (auto: the GPU where present)")
    device: Device = flag("auto", help="where a checkpoint runs (auto: CUDA where present)")
    seed: int = flag(0, help="seed of the policy, and of the episodes of tasks the suite has no seeds for")
    out: Path = flag(Path("outputs/eval"), help="output folder")
    video: int = flag(0, help="write a tiled MP4 of the first K episodes per task")
    record: bool = flag(False, help="save rollouts in the dataset format")
    shard: tuple[int, int] = flag(
        (0, 1),
        parse=parse_shard,
        help="run share i of k of the episode units",
        show=lambda v: f"{v[0]}/{v[1]}",
    )
    image_size: int | None = flag(None, help="camera image size", show=lambda _: "the policy's")
    warmup_calls: int = flag(3, help="policy calls before latency is timed")
    max_episode_steps: int | None = flag(
        None, help="override the tasks' horizons (smoke runs)", show=lambda _: "the tasks' own"
    )
    history_sweep: list[int] = flag(
        default_factory=list, comma=True, help="e.g. 0,1,2,4,8: latency against history length (checkpoints)"
    )
    history_kinds: list[str] = flag(
        default_factory=lambda: ["motion", "frames"],
        name="--history-kind",
        comma=True,
        choices=("motion", "frames"),
        help="history kinds of the sweep, comma-separated",
    )
    sweep_episodes: int = flag(2, help="episodes of the first task per sweep row")
    obs_map: str = flag("libero", help="openpi:// only: eval/openpi_<NAME>.toml or a path")
    replan_steps: int | None = flag(
        None, help="openpi:// only: actions run per reply", show=lambda _: "all H of the reply"
    )
    max_error_rate: float = flag(
        0.2, help="the CLI exits 1 when policy/infra errors end more than this share of episodes"
    )
    exact_reset: bool = flag(
        False,
        help="rebuild the PhysX scene per episode (CPU): a seed's result independent of --num-envs and order",
    )
    latency_mode: str = flag(
        "sync",
        choices=("sync", "sim"),
        help="sync: the sim waits for each policy call; sim: the env keeps acting meanwhile "
        "(hifvla_ms/evaluation/latency.py)",
    )
    latency_ms: float | None = flag(
        None, help="with --latency-mode sim: a fixed time per query (ms)", show=lambda _: "the measured time"
    )
    resume: bool = flag(False, help="finish the evaluation in --out: skip the episodes on record")
    overwrite: bool = flag(False, help="replace the evaluation in --out (deletes its outputs)")
    command: str = ""  # the command line, recorded in results.json

    def __post_init__(self) -> None:
        self.out = Path(self.out)  # a protocol gives a string
        self.shard = tuple(self.shard)

    def check(self) -> None:
        """Raise ValueError / FileNotFoundError naming the fix for a run that cannot start; builds
        nothing (the policy spec and the tasks are only looked up)."""
        if self.resume and self.overwrite:
            raise ValueError("--resume and --overwrite contradict each other: give one")
        if self.episodes_per_task < 1 or self.num_envs < 1:
            raise ValueError("--episodes-per-task and --num-envs must be >= 1")
        if self.ray is not None and (self.video or self.record):
            raise ValueError("--video and --record are not supported with --ray yet: run them without --ray")
        self.check_ray()
        if self.replan_steps is not None and self.replan_steps < 1:
            raise ValueError(f"--replan-steps must be >= 1, got {self.replan_steps}")
        if self.latency_ms is not None and (self.latency_mode != "sim" or self.latency_ms < 0):
            raise ValueError(
                "--latency-ms needs --latency-mode sim and a value >= 0 (milliseconds per query)"
            )
        if self.history_sweep and (self.policy in BUILTIN_POLICIES or "://" in self.policy):
            raise ValueError(
                "--history-sweep rebuilds a checkpoint's architecture per history length: give --policy CKPT"
            )
        resolve_tasks(self)
        policy_factory(self.policy, "", self.seed, self.device, self.obs_map, self.replan_steps)


class PolicyLoadError(ValueError):
    """`--policy` names something that cannot be built (not a checkpoint, no server, no expert)."""


def resolve_tasks(cfg: EvalConfig) -> list[tuple[str, str, dict, list[int]]]:
    """[(row key, task id, env kwargs, seeds)] for the run: suite seeds, or seed + i off-suite."""
    suite = load_spec("tasks", cfg.suite)
    suite_tasks = suite.get("tasks", {})
    keys = cfg.tasks or [
        k for t, spec in suite_tasks.items() for k in [t, *(f"{t}:{v}" for v in spec.get("variants", {}))]
    ]
    rows = []
    for key in keys:
        task_id, kwargs = resolve_task_key(key, cfg.suite)
        spec = suite_tasks.get(task_id, {})
        seeds = list(spec.get("eval_seeds", []))
        if len(seeds) < cfg.episodes_per_task:
            # Off-suite tasks (or more episodes than the suite fixes): deterministic continuation.
            start = seeds[-1] + 1 if seeds else cfg.seed
            seeds += list(range(start, start + cfg.episodes_per_task - len(seeds)))
        rows.append((key, task_id, kwargs, seeds[: cfg.episodes_per_task]))
    return rows


def policy_factory(
    spec: str,
    task_id: str,
    seed: int,
    device: str = "auto",
    obs_map: str = "libero",
    replan_steps: int | None = None,
):
    """A function n -> BatchedPolicy for `spec` (expert | random | ws://... | openpi://... | a checkpoint);
    a checkpoint's model runs on `device` (auto | cpu | cuda; auto = CUDA where present), an
    openpi:// server gets observations through `obs_map` and runs `replan_steps` actions per reply."""
    from hifvla_ms.policies.checkpoint import resolve_device
    from hifvla_ms.policies.registry import load_policy

    if "://" not in spec and spec not in BUILTIN_POLICIES and not Path(spec).exists():
        raise FileNotFoundError(
            f"--policy {spec!r}: not one of {', '.join(BUILTIN_POLICIES)}, a ws:// or openpi:// URL or an "
            "existing checkpoint path"
        )
    kwargs = {"seed": seed} if spec in BUILTIN_POLICIES else {}
    if "://" not in spec and spec not in BUILTIN_POLICIES:
        kwargs["device"] = resolve_device(device)
    if spec.startswith("openpi://"):
        from hifvla_ms.policies.client import load_obs_map

        kwargs = dict(obs_map=load_obs_map(obs_map), replan_steps=replan_steps)
    return lambda n: load_policy(spec, num_envs=n, task_id=task_id, **kwargs)


def policy_for_task(spec: str, seed: int, device: str, obs_map: str, replan_steps: int | None, task_id: str):
    """`policy_factory` with the task last: what a Ray shard calls, inside its actor, per task row."""
    return policy_factory(spec, task_id, seed, device, obs_map, replan_steps)


class UpFrontPolicy(NamedTuple):
    """What `build_policy_up_front` built: the row it is for, the policy (None under `--ray`, where
    the actors build their own) and what a policy server sent on connect (else None)."""

    key: str
    policy: Any
    metadata: dict | None


def build_policy_up_front(cfg: EvalConfig, rows: list, todo: list) -> UpFrontPolicy | None:
    """Build the policy of the first row with episodes to run, before anything is written, so a bad
    `--policy` (a folder that is not a checkpoint, a server that is not there) fails at once with
    the loader's own message (`PolicyLoadError`) instead of as a `policy_error` in every episode.

    Returns an `UpFrontPolicy` for that row to use (built for the same number of envs
    `run_task` uses, so a server sees no extra connection), or None when nothing is left to run.
    `metadata` is what a policy server sent on connect (its identity, for `results.json`), else None.
    With `--ray` the policies are built inside the actors: this one is only a check and is closed at
    once (policy None)."""
    first = next(((key, task_id) for key, task_id, _, _ in rows if any(kk == key for kk, _ in todo)), None)
    if first is None:
        return None
    key, task_id = first
    n = 1 if cfg.ray is not None else max(1, min(cfg.num_envs, sum(kk == key for kk, _ in todo)))
    try:
        policy = policy_factory(cfg.policy, task_id, cfg.seed, cfg.device, cfg.obs_map, cfg.replan_steps)(n)
    except Exception as exc:  # any loader failure: its message is what the user needs to see
        raise PolicyLoadError(f"--policy {cfg.policy!r} cannot be used: {type(exc).__name__}: {exc}") from exc
    metadata = policy_metadata(policy)
    if cfg.ray is not None:
        _close(policy)
        return UpFrontPolicy(key, None, metadata)
    return UpFrontPolicy(key, policy, metadata)


def policy_metadata(policy) -> dict | None:
    """A JSON-safe copy of the metadata a remote policy's server sent (ws:// and openpi://), or None."""
    meta = getattr(policy, "metadata", None)
    return json.loads(json.dumps(meta, default=str)) if isinstance(meta, dict) else None


def _close(policy) -> None:
    close = getattr(policy, "close", None)
    if callable(close):
        close()


def control_hz(suite: str) -> float:
    """The suite's control rate ([suite] control_freq_hz), which `--latency-mode sim` steps at."""
    return float(load_spec("tasks", suite).get("suite", {}).get("control_freq_hz", 20))


def policy_id(spec: str) -> str:
    return spec if spec in BUILTIN_POLICIES or "://" in spec else f"checkpoint:{Path(spec).resolve()}"


def run_config(cfg: EvalConfig, rows: list, units: int) -> tuple[dict, dict]:
    """(`results.json` `config` section, identity checked by `--resume`) of a run."""
    from hifvla_ms.evaluation.durable import IDENTITY_KEYS

    i, k = cfg.shard
    config = dict(
        command=cfg.command,
        policy=cfg.policy,
        policy_id=policy_id(cfg.policy),
        suite=cfg.suite,
        tasks=[r[0] for r in rows],
        episodes_per_task=cfg.episodes_per_task,
        num_envs=cfg.num_envs,
        backend=cfg.backend,
        seed=cfg.seed,
        shard=f"{i}/{k}" if k > 1 else None,
        image_size=cfg.image_size,
        max_episode_steps=cfg.max_episode_steps,
        exact_reset=cfg.exact_reset,
        warmup_calls=cfg.warmup_calls,
        latency_mode=cfg.latency_mode,
        latency_ms=cfg.latency_ms,
        units=units,
        ray=dict(address=cfg.ray, shards=cfg.ray_shards, retries=cfg.ray_retries) if cfg.ray else None,
        versions=versions(),
        git_commit=git_commit(),
    )
    identity = {key: config[key] for key in IDENTITY_KEYS}
    if cfg.exact_reset:  # changes the trajectories; only when on, so older records still resume
        identity["exact_reset"] = True
    if cfg.latency_mode != "sync":  # the same: only sim latency changes the trajectories
        identity.update(latency_mode=cfg.latency_mode, latency_ms=cfg.latency_ms)
    return config, identity


def evaluate(cfg: EvalConfig, on_episode_done=None) -> dict:
    """Run the evaluation described by `cfg`; write DIR/results.json and friends; return the results.

    Each finished episode is appended to DIR/episodes.jsonl at once (`hifvla_ms.evaluation.durable`);
    with `cfg.resume` the units on record are skipped. `on_episode_done(EpisodeResult)`, if given, is
    called as each episode finishes.
    """
    from hifvla_ms.data.motion import attach_motion
    from hifvla_ms.data.writer import DatasetWriter
    from hifvla_ms.evaluation.durable import done_units, open_record, task_segment, write_outputs
    from hifvla_ms.evaluation.runner import run_task
    from hifvla_ms.evaluation.video import tile, write_mp4

    if cfg.ray is not None and (cfg.video or cfg.record):
        raise ValueError("--video and --record are not supported with --ray yet: run them without --ray")
    out = Path(cfg.out)
    rows = resolve_tasks(cfg)
    i, k = cfg.shard
    units = [(key, idx) for key, _, _, seeds in rows for idx in range(len(seeds))][i::k]
    done = done_units(out) if cfg.resume else set()
    todo = [u for u in units if u not in done]
    first = build_policy_up_front(cfg, rows, todo)  # before anything is written
    config, identity = run_config(cfg, rows, len(units))
    config["policy_metadata"] = first.metadata if first is not None else None  # a server's identity
    if first is not None and first.policy is None:
        first = None  # --ray: the check's policy is closed; the actors build their own
    try:
        record = open_record(out, config, identity, resume=cfg.resume, overwrite=cfg.overwrite)
    except BaseException:
        if first is not None:
            _close(first.policy)
        raise
    bar = tqdm(
        total=len(units),
        initial=len(units) - len(todo),
        desc="episodes",
        unit="ep",
        dynamic_ncols=True,
        file=sys.stderr,
    )
    env_steps, episodes = 0, 0
    latency_kwargs = dict(
        latency_mode=cfg.latency_mode, latency_ms=cfg.latency_ms, control_hz=control_hz(cfg.suite)
    )
    t0 = time.perf_counter()
    successes = 0

    def on_episode(key: str, res) -> None:
        nonlocal successes, episodes
        record.append_episode(key, res.to_dict())  # durable before it is counted
        episodes += 1
        successes += res.success_once
        bar.update(1)
        bar.set_postfix(task=key.split("-")[0][:14], success=f"{successes / max(episodes, 1):.0%}")
        if on_episode_done is not None:
            on_episode_done(res)

    def on_segment(segment: dict) -> None:
        nonlocal env_steps
        record.append_segment(segment)
        env_steps += segment.get("env_steps", 0)

    try:
        if cfg.ray is not None:
            _evaluate_on_ray(cfg, rows, todo, on_episode, on_segment, latency_kwargs)
        in_process = rows if cfg.ray is None else []  # with --ray the shards ran every row
        for key, task_id, kwargs, seeds in in_process:
            mine = [(idx, seeds[idx]) for kk, idx in todo if kk == key]
            if not mine:
                continue
            make_policy = policy_factory(
                cfg.policy, task_id, cfg.seed, cfg.device, cfg.obs_map, cfg.replan_steps
            )
            if first is not None and first.key == key:  # the policy built up front, for as many envs
                make_policy, first = (lambda n, built=first.policy: built), None
            run = run_task(
                task_id,
                mine,
                make_policy,
                cfg.num_envs,
                backend=cfg.backend,
                image_size=cfg.image_size,
                env_kwargs=kwargs,
                video_indices={idx for idx, _ in mine if idx < cfg.video},
                record=cfg.record,
                warmup_calls=cfg.warmup_calls,
                max_episode_steps=cfg.max_episode_steps,
                on_episode=lambda res, key=key: on_episode(key, res),
                exact_reset=cfg.exact_reset,
                **latency_kwargs,
            )
            on_segment(task_segment(key, run.timings, len(run.results), env=run.env_info))
            if run.video_frames:
                clips = [run.video_frames[idx] for idx in sorted(run.video_frames)]
                write_mp4(tile(clips), out / "videos" / f"{task_file_stem(key)}.mp4")
            if run.records:
                writer = DatasetWriter(
                    out / "rollouts",
                    task_id,
                    dict(
                        env_id=task_id,
                        env_kwargs=dict(
                            obs_mode=run.env_info["obs"],
                            control_mode="pd_ee_delta_pose",
                            sim_backend=run.env_info["sim_backend"],
                            render_mode="rgb_array",
                            sensor_configs=dict(
                                width=run.env_info["image_size"], height=run.env_info["image_size"]
                            ),
                            **kwargs,
                        ),
                        max_episode_steps=run.env_info["max_episode_steps"],
                    ),
                    name=task_file_stem(key),
                )
                for n, rec in enumerate(run.records):  # motion as the policy saw it (its source)
                    cams = tuple(c.split("/")[1] for c in rec.obs if c.startswith("sensor_data/"))
                    attach_motion(rec, cams, run.motion_source)
                    writer.write_episode(rec, n)
                writer.consolidate()
        wall = time.perf_counter() - t0
        record.append_segment(
            dict(kind="session", wall_s=round(wall, 3), episodes=episodes, env_steps=env_steps)
        )
    finally:
        bar.close()
    if cfg.history_sweep:
        from hifvla_ms.evaluation.durable import write_json_atomic
        from hifvla_ms.evaluation.sweep import run_sweep

        sweep = run_sweep(
            cfg.policy,
            cfg.history_kinds,
            cfg.history_sweep,
            rows[0],
            cfg.sweep_episodes,
            cfg.num_envs,
            cfg.backend,
            cfg.warmup_calls,
            cfg.device,
            control_hz=control_hz(cfg.suite),
            max_episode_steps=cfg.max_episode_steps,
        )
        write_json_atomic(out / "sweep.json", sweep)
    return write_outputs(out)


def _evaluate_on_ray(
    cfg: EvalConfig, rows: list, todo: list, on_episode, on_segment, latency_kwargs: dict
) -> None:
    """The units in `todo` as `cfg.ray_shards` Ray actors (`hifvla_ms.evaluation.ray_shards`)."""
    from functools import partial

    from hifvla_ms.evaluation.ray_shards import TaskUnits, run_shards

    work = [
        TaskUnits(key, task_id, kwargs, [(idx, seeds[idx]) for kk, idx in todo if kk == key])
        for key, task_id, kwargs, seeds in rows
    ]
    run_shards(
        [w for w in work if w.units],
        # A shard takes a GPU only when it reserved one (`--backend gpu`), so `auto` follows the backend.
        partial(
            policy_for_task,
            cfg.policy,
            cfg.seed,
            cfg.device if cfg.device != "auto" else ("cuda" if cfg.backend == "gpu" else "cpu"),
            cfg.obs_map,
            cfg.replan_steps,
        ),
        dict(
            image_size=cfg.image_size,
            warmup_calls=cfg.warmup_calls,
            max_episode_steps=cfg.max_episode_steps,
            exact_reset=cfg.exact_reset,
            **latency_kwargs,
        ),
        on_episode,
        on_segment,
        backend=cfg.backend,
        num_envs=cfg.num_envs,
        **cfg.ray_kwargs(),
    )


def comparison_table(a: Path, b: Path, metric: str = "success") -> tuple[dict, str]:
    """(`compare_results` of two evaluation folders, the table the CLI prints)."""
    cmp = compare_results(a, b, metric=metric)
    label = "success once" if metric == "success" else metric
    lines = [
        f"B = {b} minus A = {a} ({label}, paired on shared seeds)",
        f"{'task':<34} {'n':>4} {'A':>7} {'B':>7} {'B-A':>7} {'95% CI':>18} {'McNemar p':>10}",
    ]
    for task, r in [*cmp["tasks"].items(), ("overall", cmp["overall"])]:
        ci = f"[{r['diff_ci95'][0]:+.3f}, {r['diff_ci95'][1]:+.3f}]"
        lines.append(
            f"{task:<34} {r['episodes']:>4} {r['success_a']:>7.3f} {r['success_b']:>7.3f} "
            f"{r['diff']:>+7.3f} {ci:>18} {r['mcnemar_p']:>10.4f}"
        )
    return cmp, "\n".join(lines)


def rebuild(out: Path) -> str:
    """Rebuild results.json, report.md and the plots of `out` from its episode record; one summary line."""
    from hifvla_ms.evaluation.durable import write_outputs

    rebuilt = write_outputs(out)
    inc = rebuilt.get("incomplete")
    note = f" (incomplete: {inc['on_record']}/{inc['units']}; finish with --resume)" if inc else ""
    return f"{rebuilt['overall']['episodes']} episodes{note} -> {out / 'report.md'}"


def merge_dirs(dirs: list[Path], out: Path, force: bool = False) -> str:
    """Merge the shard folders `dirs` into `out` (results.json, success.png, report.md); one summary
    line. Shards of different runs (`MERGE_KEYS`: policy, suite, backend, commit, image size, latency
    mode, exact reset, horizon) are refused (`ResultsError`) unless `force`."""
    from hifvla_ms.evaluation.report import plot_foresight, plot_success, write_report

    merged = merge_results(dirs, force=force)
    out.mkdir(parents=True, exist_ok=True)
    (out / "results.json").write_text(json.dumps(merged, indent=2))
    plot_success(merged, out / "success.png")
    plot_foresight(merged, out / "foresight.png")
    return (
        f"merged {len(dirs)} shards: {merged['overall']['episodes']} episodes -> {write_report(merged, out)}"
    )
