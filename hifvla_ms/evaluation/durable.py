"""Durable evaluation records: every finished episode is on disk at once, and results are rebuilt from them.

Layout of an evaluation folder `DIR` (`--out`):
- `run.json`: the run's `config` section and its `identity` (the settings that decide which
  episode units run and what they do), written before the first episode.
- `episodes.jsonl`: one line per finished episode, `{"task": <row key>, **EpisodeResult}`.
- `segments.jsonl`: one line per finished task run (`kind: "task"`: policy-call latencies, motion
  time, env steps and wall time of one batched env on one node, and `env`: the backend, obs,
  cameras, image size and horizon it really had), per finished `evaluate` call
  (`kind: "session"`: its wall time, episodes and env steps) and per retried Ray shard
  (`kind: "retry"`, with the error).
- `results.json`, `report.md`, `success.png`, `foresight.png`, `timings.json`: derived, rebuilt by `write_outputs`
  from the files above at the end of every run and by `python -m hifvla_ms.eval report DIR`.

Invariants:
1. Once `append_episode` returns, the line is flushed and fsynced: it survives `kill -9`. A crash
   can leave at most one torn last line; readers skip it, and opening for `--resume` cuts it off
   before anything is appended.
2. A unit is (row key, seed index). Its latest record wins. A record with reason `infra_error`
   (the machine that ran it was lost, not the policy) does not count as done: `--resume` reruns it.
3. `results.json` `tasks`/`overall` are a pure function of the episode records and the row order
   in `run.json`: an evaluation killed and resumed gives the same sections as an uninterrupted one.
4. An existing `--out` that holds an evaluation is never mixed into: without `--resume` the run
   stops (`OutputExistsError`) unless `--overwrite`, which deletes only the files listed in
   `OUTPUT_NAMES`.
"""

from __future__ import annotations

import json
import os
import platform
import shutil
import time
from pathlib import Path

from hifvla_ms.durable import durable_replace  # fsync, rename, fsync the dir
from hifvla_ms.evaluation.results import SCHEMA_VERSION, ResultsError, aggregate, latency_section

RUN_FILE = "run.json"
EPISODES_FILE = "episodes.jsonl"
SEGMENTS_FILE = "segments.jsonl"
INFRA_ERROR = "infra_error"
# Everything an evaluation writes into its --out; --overwrite deletes these and nothing else.
OUTPUT_NAMES = (
    RUN_FILE,
    EPISODES_FILE,
    SEGMENTS_FILE,
    "results.json",
    "report.md",
    "success.png",
    "foresight.png",
    "timings.json",
    "sweep.json",
    "latency_vs_history.png",
    "videos",
    "rollouts",
)
# Settings that decide the units and their outcomes: a resumed run must match them.
IDENTITY_KEYS = (
    "policy_id",
    "suite",
    "tasks",
    "episodes_per_task",
    "seed",
    "shard",
    "backend",
    "image_size",
    "max_episode_steps",
)


class OutputExistsError(ResultsError):
    """`--out` already holds an evaluation and neither `--resume` nor `--overwrite` was given."""


class ResumeMismatchError(ResultsError):
    """`--resume` was asked for with settings that differ from the run on record."""


def write_json_atomic(path: Path, doc: dict) -> None:
    """Write `doc` to a temporary name, then rename it over `path` durably (old or new, never half)."""
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json.dumps(doc, indent=2))
    durable_replace(tmp, path)


def read_jsonl(path: Path) -> list[dict]:
    """The complete lines of a JSON-lines file; a torn last line (a crash mid-write) is skipped."""
    if not path.exists():
        return []
    out = []
    lines = path.read_bytes().split(b"\n")
    for n, line in enumerate(lines):
        if not line.strip():
            continue
        try:
            out.append(json.loads(line))
        except json.JSONDecodeError as exc:
            if n == len(lines) - 1:  # only the last line can be torn by a crash
                break
            raise ResultsError(
                f"{path} line {n + 1} is not valid JSON ({exc}); the record is damaged"
            ) from exc
    return out


def _cut_torn_tail(path: Path) -> None:
    """Drop bytes after the last newline (a line a killed writer left half-written)."""
    if not path.exists():
        return
    data = path.read_bytes()
    end = data.rfind(b"\n") + 1
    if end != len(data):
        with open(path, "r+b") as fh:
            fh.truncate(end)
            os.fsync(fh.fileno())


def holds_evaluation(out: Path) -> bool:
    return any((Path(out) / name).exists() for name in OUTPUT_NAMES)


class EvalRecord:
    """The append-only record of one evaluation folder (see the module docstring)."""

    def __init__(self, out: Path):
        self.out = Path(out)

    def _append(self, name: str, doc: dict) -> None:
        with open(self.out / name, "a") as fh:
            fh.write(json.dumps(doc) + "\n")
            fh.flush()
            os.fsync(fh.fileno())

    def append_episode(self, task: str, episode: dict) -> None:
        """Record one finished episode of row `task` durably (flushed and fsynced on return)."""
        self._append(EPISODES_FILE, {**episode, "task": task})

    def append_segment(self, segment: dict) -> None:
        self._append(SEGMENTS_FILE, segment)


def open_record(out: Path, config: dict, identity: dict, resume: bool, overwrite: bool) -> EvalRecord:
    """Prepare `out` for an evaluation and open its record.

    Fresh folder: writes `run.json`. `resume`: checks that `identity` matches the record, cuts a torn
    last line, and appends. An existing evaluation without either flag: `OutputExistsError`.
    """
    out = Path(out)
    if resume and overwrite:
        raise ResultsError("--resume and --overwrite contradict each other: give one")
    run_path = out / RUN_FILE
    if resume and run_path.exists():
        on_record = json.loads(run_path.read_text()).get("identity", {})
        diff = sorted(k for k in set(identity) | set(on_record) if identity.get(k) != on_record.get(k))
        if diff:
            detail = "; ".join(f"{k}: on record {on_record.get(k)!r}, now {identity.get(k)!r}" for k in diff)
            raise ResumeMismatchError(
                f"--resume: {out} holds a run with other settings ({detail}). Rerun with the settings on "
                "record, or start over with --overwrite or another --out"
            )
        for name in (EPISODES_FILE, SEGMENTS_FILE):
            _cut_torn_tail(out / name)
        return EvalRecord(out)
    if holds_evaluation(out):
        if resume:
            raise ResumeMismatchError(
                f"--resume: {out} has no {RUN_FILE} (not written by this version, or not an evaluation): "
                "use --overwrite or another --out"
            )
        if not overwrite:
            raise OutputExistsError(
                f"{out} already holds an evaluation: pass --resume to finish it, --overwrite to replace it, "
                "or choose another --out"
            )
        for name in OUTPUT_NAMES:
            path = out / name
            if path.is_dir():
                shutil.rmtree(path)
            elif path.exists():
                path.unlink()
    out.mkdir(parents=True, exist_ok=True)
    write_json_atomic(run_path, dict(config=config, identity=identity))
    return EvalRecord(out)


def episodes_on_record(out: Path) -> dict[tuple[str, int], dict]:
    """{(row key, seed index): latest episode record} of a folder."""
    latest: dict[tuple[str, int], dict] = {}
    for ep in read_jsonl(Path(out) / EPISODES_FILE):
        latest[(ep["task"], int(ep["seed_index"]))] = ep
    return latest


def done_units(out: Path) -> set[tuple[str, int]]:
    """Units whose latest record is a real outcome (not `infra_error`): what `--resume` skips."""
    return {u for u, ep in episodes_on_record(out).items() if ep["reason"] != INFRA_ERROR}


def task_segment(task: str, timings, episodes: int, node: str | None = None, env: dict | None = None) -> dict:
    """The `segments.jsonl` line of one finished task run (`timings`: a runner `TaskTimings`; `env`:
    what its env really was, `TaskRun.env_info`, for the provenance in `results.json`)."""
    return dict(
        kind="task",
        task=task,
        node=node or platform.node(),
        env=env or {},
        episodes=episodes,
        env_steps=timings.env_steps,
        wall_s=round(timings.wall_s, 4),
        t_end=round(time.time(), 3),
        policy_call_s=list(timings.policy_call_s),
        motion_s=timings.motion_s,
        motion_calls=timings.motion_calls,
        delay_steps=list(timings.delay_steps),
    )


def _union_length(spans: list[tuple[float, float]]) -> float:
    """Seconds covered by the union of [start, end] spans (shards of one node may overlap in time)."""
    total, end = 0.0, float("-inf")
    for a, b in sorted(spans):
        if b > end:
            total += b - max(a, end)
            end = b
    return total


def _with_env_provenance(config: dict, tasks: dict, task_segs: list[dict]) -> dict:
    """`config` with what the envs really were (from the task segments' `env`): `backend` used
    (`backend_requested` keeps the flag), `image_size` (rgb envs only), `cameras`, `obs`, `horizon`;
    each task gets its own `horizon`. A value every task shares is given once, else per task."""
    envs = {s["task"]: s["env"] for s in task_segs if s.get("env")}  # the latest run of each row
    for key, env in envs.items():
        if key in tasks:
            tasks[key]["horizon"] = env["max_episode_steps"]

    def used(name: str, default=None):
        values = {json.dumps(env[name], sort_keys=True) for env in envs.values()}
        if not values:
            return default
        return next(iter(envs.values()))[name] if len(values) == 1 else {k: e[name] for k, e in envs.items()}

    return {
        **config,
        "backend": used("backend", config.get("backend")),
        "backend_requested": config.get("backend"),
        "image_size": used("image_size", config.get("image_size")),
        "cameras": used("cameras"),
        "obs": used("obs"),
        "horizon": used("max_episode_steps"),
    }


def build_results(out: Path) -> dict:
    """The results document of `out`, computed from `run.json`, `episodes.jsonl` and `segments.jsonl`."""
    out = Path(out)
    run_path = out / RUN_FILE
    if not run_path.exists():
        raise ResultsError(
            f"{run_path} does not exist: is {out} an output folder of `python -m hifvla_ms.eval`?"
        )
    run = json.loads(run_path.read_text())
    config = run["config"]
    episodes = episodes_on_record(out)
    per_task: dict[str, list[dict]] = {key: [] for key in config.get("tasks", [])}
    for (task, _), ep in sorted(episodes.items(), key=lambda kv: kv[0][1]):
        per_task.setdefault(task, []).append(ep)
    per_task = {k: v for k, v in per_task.items() if v}
    tasks, overall = aggregate(per_task)
    segments = read_jsonl(out / SEGMENTS_FILE)
    task_segs = [s for s in segments if s.get("kind") == "task"]
    sessions = [s for s in segments if s.get("kind") == "session"]
    calls = [c for s in task_segs for c in s["policy_call_s"]]
    steps = sum(s["env_steps"] for s in sessions)
    wall = sum(s["wall_s"] for s in sessions)
    n_eps = sum(s["episodes"] for s in sessions)
    per_node: dict[str, dict] = {}
    for s in task_segs:
        node = per_node.setdefault(s["node"], dict(episodes=0, env_steps=0, spans=[]))
        node["episodes"] += s["episodes"]
        node["env_steps"] += s["env_steps"]
        node["spans"].append((s["t_end"] - s["wall_s"], s["t_end"]))
    for node in per_node.values():
        node["wall_s"] = round(_union_length(node.pop("spans")), 3)
        node["episodes_per_min"] = (
            round(node["episodes"] / node["wall_s"] * 60, 3) if node["wall_s"] else None
        )
    config = _with_env_provenance(config, tasks, task_segs)
    results = dict(
        schema_version=SCHEMA_VERSION,
        config=config,
        tasks=tasks,
        overall=overall,
        latency=latency_section(
            calls,
            sum(s["motion_s"] for s in task_segs),
            sum(s["motion_calls"] for s in task_segs),
            config.get("warmup_calls", 0),
            [d for s in task_segs for d in s.get("delay_steps", [])],
        ),
        throughput=dict(
            env_steps=steps,
            wall_s=round(wall, 3),
            env_steps_per_s=round(steps / wall, 3) if wall else None,
            episodes_per_min=round(n_eps / wall * 60, 3) if wall else None,
            sessions=len(sessions),
            per_node=per_node,
            shard_retries=sum(s.get("kind") == "retry" for s in segments),
        ),
    )
    expected = config.get("units")
    if expected is not None and overall["episodes"] < expected:
        results["incomplete"] = dict(units=expected, on_record=overall["episodes"])
    sweep_path = out / "sweep.json"
    if sweep_path.exists():
        results["sweep"] = json.loads(sweep_path.read_text())
    return results


def write_outputs(out: Path) -> dict:
    """Rebuild `results.json`, `timings.json`, `success.png` and `report.md` of `out`; return the results."""
    from hifvla_ms.evaluation.report import plot_foresight, plot_latency_sweep, plot_success, write_report

    out = Path(out)
    results = build_results(out)
    task_segs = [s for s in read_jsonl(out / SEGMENTS_FILE) if s.get("kind") == "task"]
    write_json_atomic(
        out / "timings.json",
        dict(
            policy_call_s=[c for s in task_segs for c in s["policy_call_s"]],
            motion_s=sum(s["motion_s"] for s in task_segs),
            motion_calls=sum(s["motion_calls"] for s in task_segs),
        ),
    )
    write_json_atomic(out / "results.json", results)
    if results["tasks"]:
        plot_success(results, out / "success.png")
        plot_foresight(results, out / "foresight.png")
    if results.get("sweep"):
        plot_latency_sweep(results["sweep"], out / "latency_vs_history.png")
    write_report(results, out)
    return results
