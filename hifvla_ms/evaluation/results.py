"""The `results.json` schema (documented in eval/README.md): aggregation, shard merge, paired compare."""

from __future__ import annotations

import json
import platform
import subprocess
from collections import Counter
from pathlib import Path

import numpy as np

from hifvla_ms.evaluation.foresight import pool_foresight
from hifvla_ms.evaluation.stats import (
    chain_rates,
    mcnemar_exact_p,
    paired_bootstrap_ci,
    percentiles_ms,
    wilson_interval,
)

SCHEMA_VERSION = 1
# Episode reasons that are the harness's or the policy's fault, not the task's outcome: counted
# by `error_rate`, and the eval CLI exits 1 when their share exceeds --max-error-rate.
ERROR_REASONS = ("policy_error", "infra_error")
# `config` fields that must agree for `merge` to pool shards (else it refuses, unless --force);
# `horizon` is compared per task (`tasks.<t>.horizon`).
MERGE_KEYS = (
    "policy_id",
    "suite",
    "backend",
    "git_commit",
    "image_size",
    "latency_mode",
    "latency_ms",
    "exact_reset",
    "max_episode_steps",
    "horizon",
)
# What a shard that predates a key ran with: it is compared as this value, so old shards still
# merge with new ones of the same kind of run without --force.
MERGE_DEFAULTS = {"latency_mode": "sync", "latency_ms": None, "exact_reset": False, "max_episode_steps": None}


class ResultsError(ValueError):
    """A results folder is missing, foreign or incompatible with the operation."""


def summarize(episodes: list[dict], num_subgoals: int | None = None) -> dict:
    """The per-task (or pooled) figures of `results.json` from `per_episode` entries."""
    n = len(episodes)
    k = (
        num_subgoals
        if num_subgoals is not None
        else max((len(e["subgoal_steps"]) for e in episodes), default=0)
    )
    succ = sum(bool(e["success_once"]) for e in episodes)
    lo, hi = wilson_interval(succ, n)
    failures = Counter(e["reason"] for e in episodes if e["reason"] != "success")
    errors = Counter((e["reason"], e.get("detail", "")) for e in episodes if e["reason"] in ERROR_REASONS)
    foresight = pool_foresight([e.get("foresight") or {} for e in episodes])
    return dict(
        episodes=n,
        success_once=round(succ / n, 6) if n else 0.0,
        success_at_end=round(sum(bool(e["success_at_end"]) for e in episodes) / n, 6) if n else 0.0,
        ci95=[round(lo, 6), round(hi, 6)],
        num_subgoals=k,
        mean_subgoals=round(float(np.mean([e["num_subgoals"] for e in episodes])), 6) if n else 0.0,
        chain_rates=[round(r, 6) for r in chain_rates([e["num_subgoals"] for e in episodes], k)],
        mean_length=round(float(np.mean([e["length"] for e in episodes])), 4) if n else 0.0,
        failures=dict(sorted(failures.items())),
        error_rate=round(sum(errors.values()) / n, 6) if n else 0.0,
        errors=[
            dict(reason=r, detail=d, count=c) for (r, d), c in sorted(errors.items(), key=lambda x: -x[1])
        ],
        **({"foresight": foresight} if foresight else {}),
    )


def aggregate(per_task: dict[str, list[dict]]) -> tuple[dict, dict]:
    """(`tasks`, `overall`) sections from per-episode lists keyed by task."""
    tasks = {}
    for task, eps in per_task.items():
        eps = sorted(eps, key=lambda e: e["seed_index"])
        tasks[task] = {**summarize(eps), "per_episode": eps}
    pooled = [e for eps in per_task.values() for e in eps]
    return tasks, summarize(pooled)


def versions() -> dict:
    import importlib.metadata as md

    out = {"python": platform.python_version()}
    for pkg in ("hifvla-ms", "mani-skill", "sapien", "torch", "torchrl", "tensordict", "av"):
        try:
            out[pkg] = md.version(pkg)
        except md.PackageNotFoundError:
            out[pkg] = None
    return out


def git_commit(root: Path | None = None) -> str | None:
    """The commit of the hifvla_ms code that ran, only where the package is a git checkout (an
    editable install); None for an installed wheel (its version is in `versions()`), never the
    commit of whatever repository happens to surround site-packages. `root`: the folder holding
    the `hifvla_ms` package (default: this one's)."""
    root = Path(root) if root is not None else Path(__file__).resolve().parents[2]
    if not (root / ".git").exists() or not (root / "pyproject.toml").exists():
        return None
    try:
        res = subprocess.run(
            ["git", "rev-parse", "HEAD"], capture_output=True, text=True, timeout=5, cwd=root
        )
        return res.stdout.strip() or None
    except (OSError, subprocess.SubprocessError):
        return None


def _merge_value(doc: dict, key: str):
    """`doc`'s value of merge key `key`: its config's, else `MERGE_DEFAULTS[key]` (a shard older
    than the key ran with the default). `horizon` is per task ({task: steps}, from each task's
    `horizon`): shards of one run may hold different tasks, and a shard from before horizons were
    recorded has none (its tasks' own horizons; `max_episode_steps` still checks an override)."""
    if key == "horizon":
        return {t: v["horizon"] for t, v in doc["tasks"].items() if "horizon" in v}
    return doc["config"].get(key, MERGE_DEFAULTS.get(key))


def mismatched_config(docs: list[dict]) -> dict[str, list]:
    """The `MERGE_KEYS` on which results documents disagree, with each document's value (a key a
    document lacks counts as its default: `MERGE_DEFAULTS`)."""
    out = {}
    for key in MERGE_KEYS:
        values = [_merge_value(d, key) for d in docs]
        if key == "horizon":
            tasks = {t for v in values for t in v}
            differs = any(len({v[t] for v in values if t in v}) > 1 for t in tasks)
        else:
            differs = len({json.dumps(v, sort_keys=True) for v in values}) > 1
        if differs:
            out[key] = values
    return out


def latency_section(
    policy_call_s: list[float],
    motion_s: float,
    motion_calls: int,
    warmup: int,
    delay_steps: list[int] | None = None,
) -> dict:
    """Latency figures; `delay_steps` (sim latency mode) adds the control steps each query took."""
    section = dict(
        **percentiles_ms(policy_call_s),
        warmup_calls=warmup,
        motion_ms=round(motion_s / motion_calls * 1000, 4) if motion_calls else 0.0,
    )
    if delay_steps:
        section["sim_delay_steps"] = dict(
            median=float(np.median(delay_steps)), max=int(max(delay_steps)), queries=len(delay_steps)
        )
    return section


def load_results(run_dir: Path) -> dict:
    path = Path(run_dir) / "results.json"
    if not path.exists():
        raise ResultsError(
            f"{path} does not exist: is {run_dir} an output folder of `python -m hifvla_ms.eval`?"
        )
    try:
        doc = json.loads(path.read_text())
    except json.JSONDecodeError as exc:
        raise ResultsError(f"{path} is not valid JSON ({exc})") from exc
    if doc.get("schema_version") != SCHEMA_VERSION or "tasks" not in doc:
        raise ResultsError(
            f"{path} is not a hifvla-ms results file (schema_version {doc.get('schema_version')})"
        )
    return doc


def merge_results(run_dirs: list[Path], force: bool = False) -> dict:
    """Combine shard outputs into one results document (figures recomputed from the episodes).

    Shards of different runs (policy, suite, backend, commit, image size, latency mode, exact
    reset or horizon: `MERGE_KEYS`) are refused unless `force`; then the merged config lists every
    value under `mismatched`."""
    docs = [load_results(d) for d in run_dirs]
    mismatched = mismatched_config(docs)
    if mismatched and not force:
        detail = "; ".join(
            f"{key} differs ({', '.join(f'{d}: {v!r}' for d, v in zip(run_dirs, values, strict=True))})"
            for key, values in mismatched.items()
        )
        raise ResultsError(
            f"refusing to merge results of different runs: {detail} (pass --force to merge anyway)"
        )
    per_task: dict[str, dict[int, dict]] = {}
    for doc in docs:
        for task, t in doc["tasks"].items():
            for ep in t["per_episode"]:
                seen = per_task.setdefault(task, {})
                if ep["seed_index"] in seen:
                    raise ResultsError(f"{task} seed index {ep['seed_index']} appears in two shards")
                seen[ep["seed_index"]] = ep
    tasks, overall = aggregate({t: list(v.values()) for t, v in per_task.items()})
    for doc in docs:  # provenance the episodes do not carry
        for task, t in doc["tasks"].items():
            if "horizon" in t:
                tasks[task].setdefault("horizon", t["horizon"])
    samples = [s for d in run_dirs for s in _timing_samples(Path(d))]
    motion = [
        json.loads((Path(d) / "timings.json").read_text())
        for d in run_dirs
        if (Path(d) / "timings.json").exists()
    ]
    steps = sum(d["throughput"]["env_steps"] for d in docs)
    wall = sum(d["throughput"]["wall_s"] for d in docs)
    n_eps = sum(len(v) for v in per_task.values())
    config = {**docs[0]["config"], "merged_from": [str(d) for d in run_dirs], "shard": None}
    if mismatched:
        config["mismatched"] = mismatched
    return dict(
        schema_version=SCHEMA_VERSION,
        config=config,
        tasks=tasks,
        overall=overall,
        latency=latency_section(
            samples,
            sum(m["motion_s"] for m in motion),
            sum(m["motion_calls"] for m in motion),
            docs[0]["latency"].get("warmup_calls", 0),
        ),
        throughput=dict(
            env_steps=steps,
            wall_s=round(wall, 3),
            env_steps_per_s=round(steps / wall, 3) if wall else None,
            episodes_per_min=round(n_eps / wall * 60, 3) if wall else None,
            note="summed over shards (shards may have run in parallel)",
        ),
    )


def _timing_samples(run_dir: Path) -> list[float]:
    path = run_dir / "timings.json"
    return json.loads(path.read_text())["policy_call_s"] if path.exists() else []


def episode_outcome(metric: str):
    """The per-episode bool that `compare` pairs: `success` (success once) or `subgoals>=K`
    (at least K subgoals done, for chains where few episodes succeed outright)."""
    if metric == "success":
        return lambda e: bool(e["success_once"])
    if metric.startswith("subgoals>="):
        try:
            k = int(metric.split(">=", 1)[1])
        except ValueError:
            k = 0
        if k >= 1:
            return lambda e: int(e.get("num_subgoals", 0)) >= k
    raise ResultsError(f"--metric must be 'success' or 'subgoals>=K' with K >= 1, got {metric!r}")


def compare_results(dir_a: Path, dir_b: Path, resamples: int = 10000, metric: str = "success") -> dict:
    """Paired comparison of two runs on their shared (task, seed) episodes: B minus A.

    `metric` picks the per-episode outcome (`episode_outcome`); the rates in the result are of it.
    """
    outcome = episode_outcome(metric)
    a, b = load_results(dir_a), load_results(dir_b)
    out = {"a": str(dir_a), "b": str(dir_b), "metric": metric, "tasks": {}}
    pooled_a, pooled_b = [], []
    for task in sorted(set(a["tasks"]) & set(b["tasks"])):
        ea = {e["seed"]: e for e in a["tasks"][task]["per_episode"]}
        eb = {e["seed"]: e for e in b["tasks"][task]["per_episode"]}
        shared = sorted(set(ea) & set(eb))
        if not shared:
            continue
        sa = np.array([outcome(ea[s]) for s in shared], bool)
        sb = np.array([outcome(eb[s]) for s in shared], bool)
        pooled_a += sa.tolist()
        pooled_b += sb.tolist()
        out["tasks"][task] = _paired(sa, sb, resamples)
    if not out["tasks"]:
        raise ResultsError(f"{dir_a} and {dir_b} share no (task, seed) episodes to compare")
    out["overall"] = _paired(np.array(pooled_a), np.array(pooled_b), resamples)
    return out


def _paired(sa: np.ndarray, sb: np.ndarray, resamples: int) -> dict:
    lo, hi = paired_bootstrap_ci(sa, sb, resamples=resamples)
    return dict(
        episodes=len(sa),
        success_a=round(float(sa.mean()), 6),
        success_b=round(float(sb.mean()), 6),
        diff=round(float(sb.mean() - sa.mean()), 6),
        diff_ci95=[round(lo, 6), round(hi, 6)],
        only_a=int((sa & ~sb).sum()),
        only_b=int((~sa & sb).sum()),
        mcnemar_p=round(mcnemar_exact_p(sa, sb), 6),
    )
