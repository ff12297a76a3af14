"""Issue #18's stride comparison: hif with a strided hindsight vs markov vs framestack, same h and S.

    python benchmarks/stride_comparison.py --out runs/stride                # the whole comparison
    python benchmarks/stride_comparison.py --out runs/stride --print        # its commands, as a script
    python benchmarks/stride_comparison.py --out /tmp/stride_smoke --smoke  # the same chain, tiny
    python benchmarks/stride_comparison.py --out /tmp/stride_cost --measure # per-step costs -> estimate

The chain, for each variant of the button task, `cue=latch` (PressButtonsInOrder-v1, where the
frame shows progress and the mechanics are learnable) first, then `cue=none`
(PressButtonsInOrder-v1:no_cue, the one memory task of tasks/README.md's certificate):

1. collect expert demonstrations (`python -m hifvla_ms.collect`, 96 px, base camera, mpeg4, noise);
2. train hif, markov and framestack at the same h = 8 and stride S = 12, so that hif's hindsight
   and framestack's frames span h*S = 96 steps, about a whole button chain
   (`python -m hifvla_ms.train --history 8 --history-stride 12`);
3. evaluate each final checkpoint on its variant's 50 suite seeds. The evaluator takes h and S
   from the checkpoint (`PolicyRequirements.history_stride`), so `eval` has no stride flag; this
   script checks that every checkpoint carries S;
4. `python -m hifvla_ms.eval compare`: markov vs hif and framestack vs hif on each variant (success
   and `subgoals>=1`, paired on the seeds, McNemar p). Whether hif's no-cue success approaches its
   latch success: `compare` pairs episodes of one task key only, so the summary pairs hif's two
   variants on the suite seeds they share (the same scenes, with and without the cue).

Every stage is resumable: run the script again and it continues (collect/train/eval `--resume`).
OUT/summary.md gets the table (success, Wilson CI, chain rates, training CPU time) and the
comparisons. The issue asks for at least 30% first press on latch; the summary says whether that
was reached (if not: more steps, DAgger, or evaluate the intermediate checkpoints in
RUN/ckpt/<step>/, saved every 2500 steps).

Cost (`--measure`, 2026-12-17, on the shared 2-core CPU machine; benchmarks/results/
stride_comparison_cost.txt): collect 7.6 s per episode, training 0.23 s per step for hif and markov
and 2.25 s for framestack (one thread, batch 32, 96 px), eval about 10 s per episode: about 33 hours
of jobs in all, 25 of them framestack's two trainings. On a GPU (`--device cuda`) training is the
part that shrinks. The loader holds each dataset in memory: about 1.5 GB of 96 px frames for 500
episodes (measured episodes: 107 steps on average).

`--smoke` runs the same chain with 2 episodes per variant, h = 2, S = 3, 2 training steps and
12-step evaluations: 361 s on the shared 2-core CPU machine (2026-12-17), almost all of it the
start-up of the 2 collections and 6 evaluations (about 35-40 s each: CPU env worker processes),
so it is run by hand, not by the tests (tests/test_stride_comparison.py checks the plan). `--measure` collects a few full-size
episodes, trains each model a few steps at the full settings and evaluates each for 2 full-horizon
episodes, and prints the CPU-hour estimate of the whole comparison from those per-step costs.
"""

from __future__ import annotations

import argparse
import importlib
import json
import shlex
import sys
import time
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

VARIANTS = {"latch": ("PressButtonsInOrder-v1", 0), "none": ("PressButtonsInOrder-v1:no_cue", 1)}
MODELS = ("hif", "markov", "framestack")
# (A, B) pairs of `eval compare` (B minus A), per variant, then across variants for hif.
PAIRS = (("markov", "hif"), ("framestack", "hif"))
METRICS = ("success", "subgoals>=1")


@dataclass(frozen=True)
class Settings:
    episodes: int = 500  # collected per variant
    image_size: int = 96
    history: int = 8
    stride: int = 12
    chunk: int = 8
    steps: int = 20000
    batch_size: int = 32
    ckpt_every: int = 2500
    eval_episodes: int = 50
    eval_max_steps: int | None = None  # None: the tasks' own horizons
    num_envs: int = 2
    backend: str = "cpu"
    device: str | None = None  # training/eval device; None: the CLIs' default (auto)


FULL = Settings()
SMOKE = Settings(
    episodes=2, image_size=64, history=2, stride=3, chunk=4, steps=2, batch_size=4, ckpt_every=2,
    eval_episodes=2, eval_max_steps=12,
)  # fmt: skip


@dataclass(frozen=True)
class Stage:
    name: str
    module: str  # hifvla_ms.collect / train / eval
    argv: list[str]

    def command(self) -> str:
        return shlex.join(["python", "-m", self.module, *self.argv])


def data_dir(out: Path, variant: str) -> Path:
    return out / f"data_{variant}"


def run_dir(out: Path, variant: str, model: str) -> Path:
    return out / f"train_{variant}_{model}"


def eval_dir(out: Path, variant: str, model: str) -> Path:
    return out / f"eval_{variant}_{model}"


def collect_stage(s: Settings, out: Path, variant: str, resume: bool = False) -> Stage:
    task, seed = VARIANTS[variant]
    argv = ["--task", task, "--episodes-per-task", str(s.episodes), "--num-envs", str(s.num_envs)]
    argv += ["--backend", s.backend, "--image-size", str(s.image_size), "--cameras", "base"]
    argv += ["--motion", "mpeg4", "--expert-noise", "0.05", "--seed", str(seed)]
    argv += ["--out", str(data_dir(out, variant))] + (["--resume"] if resume else [])
    return Stage(f"collect {variant}", "hifvla_ms.collect", argv)


def train_stage(
    s: Settings, out: Path, variant: str, model: str, resume: bool = False, steps: int | None = None
) -> Stage:
    argv = ["--data", str(data_dir(out, variant)), "--model", model, "--history", str(s.history)]
    argv += ["--history-stride", str(s.stride), "--chunk", str(s.chunk)]
    argv += ["--steps", str(steps or s.steps), "--batch-size", str(s.batch_size), "--lr", "5e-4"]
    argv += ["--seed", "0", "--num-threads", "1", "--ckpt-every", str(s.ckpt_every)]
    argv += ["--log-every", str(min(10, steps or s.steps))]
    argv += (["--device", s.device] if s.device else []) + ["--out", str(run_dir(out, variant, model))]
    return Stage(f"train {variant} {model}", "hifvla_ms.train", argv + (["--resume"] if resume else []))


def eval_stage(
    s: Settings, out: Path, variant: str, model: str, resume: bool = False, episodes: int | None = None
) -> Stage:
    argv = ["--policy", str(run_dir(out, variant, model) / "ckpt"), "--task", VARIANTS[variant][0]]
    argv += ["--episodes-per-task", str(episodes or s.eval_episodes), "--num-envs", str(s.num_envs)]
    argv += ["--backend", s.backend] + (["--device", s.device] if s.device else [])
    if s.eval_max_steps is not None:
        argv += ["--max-episode-steps", str(s.eval_max_steps)]
    argv += ["--out", str(eval_dir(out, variant, model))] + (["--resume"] if resume else [])
    return Stage(f"eval {variant} {model}", "hifvla_ms.eval", argv)


def compare_stages(out: Path) -> list[Stage]:
    stages = []
    for variant in VARIANTS:
        for a, b in PAIRS:
            for metric in METRICS:
                tag = f"{variant}_{a}_vs_{b}_{metric.replace('>=', 'ge')}"
                argv = ["compare", str(eval_dir(out, variant, a)), str(eval_dir(out, variant, b))]
                argv += ["--metric", metric, "--out", str(out / f"compare_{tag}.json")]
                stages.append(Stage(f"compare {tag}", "hifvla_ms.eval", argv))
    return stages


def collected(out: Path, variant: str) -> int:
    """Episodes in the variant's dataset (0 before its collection finished once)."""
    path = data_dir(out, variant) / "summary.json"
    return sum(t["episodes"] for t in json.loads(path.read_text())["tasks"].values()) if path.exists() else 0


def plan(s: Settings, out: Path, resume_from_disk: bool = True) -> list[Stage]:
    """Every stage in order; with `resume_from_disk`, a stage whose output exists gets --resume, and
    a collection that holds its count already is left out (`collect --resume` would still start
    its env workers)."""
    from hifvla_ms.policies.checkpoint import has_checkpoint

    stages = []
    for variant in VARIANTS:
        if not (resume_from_disk and collected(out, variant) >= s.episodes):
            stages.append(
                collect_stage(s, out, variant, resume_from_disk and data_dir(out, variant).exists())
            )
        for model in MODELS:
            ckpt = run_dir(out, variant, model) / "ckpt"
            stages.append(train_stage(s, out, variant, model, resume_from_disk and has_checkpoint(ckpt)))
        for model in MODELS:
            done = (eval_dir(out, variant, model) / "run.json").exists()
            stages.append(eval_stage(s, out, variant, model, resume_from_disk and done))
    return stages + compare_stages(out)


def run_stage(stage: Stage) -> float:
    """Run `stage` in this process (its CLI's `main`); its wall seconds. Exits on a failed stage."""
    print(f"\n== {stage.name}: {stage.command()}", file=sys.stderr, flush=True)
    t0 = time.perf_counter()
    rc = importlib.import_module(stage.module).main(stage.argv)
    if rc != 0:
        raise SystemExit(f"stage '{stage.name}' exited {rc}: {stage.command()}")
    return time.perf_counter() - t0


def check_stride(s: Settings, run: Path) -> None:
    """A trained checkpoint runs with the h and S of the comparison (the evaluator takes them from it)."""
    from hifvla_ms.policies.checkpoint import load_checkpoint

    config = load_checkpoint(run / "ckpt", "cpu").config
    got = (config.history, config.history_stride)
    if got != (s.history, s.stride):
        raise SystemExit(f"{run}: the checkpoint has (h, S) = {got}, not {(s.history, s.stride)}")


def train_seconds(run: Path) -> float | None:
    """Training wall seconds of a run (the last `elapsed_s` of its log.jsonl; a resumed run restarts
    the clock, so the segments are summed)."""
    path = run / "log.jsonl"
    if not path.exists():
        return None
    total, last = 0.0, 0.0
    for line in path.read_text().splitlines():
        row = json.loads(line) if line.strip() else {}
        if "elapsed_s" not in row:
            continue
        if row["elapsed_s"] < last:  # a resumed segment
            total += last
        last = row["elapsed_s"]
    return total + last


def hif_latch_vs_none(out: Path) -> list[str]:
    """hif on latch vs hif on none, paired on the suite seeds the two variants share (a variant is
    evaluated on its task's seeds; `eval compare` pairs episodes of one task key only)."""
    from hifvla_ms.evaluation.results import episode_outcome
    from hifvla_ms.evaluation.stats import mcnemar_exact_p, paired_bootstrap_ci

    eps = {}
    for variant, (task, _) in VARIANTS.items():
        res = json.loads((eval_dir(out, variant, "hif") / "results.json").read_text())["tasks"][task]
        eps[variant] = {e["seed"]: e for e in res["per_episode"]}
    seeds = sorted(set(eps["latch"]) & set(eps["none"]))
    lines = [f"hif, none minus latch, paired on {len(seeds)} shared seeds:"]
    for metric in METRICS:
        outcome = episode_outcome(metric)
        a = np.array([outcome(eps["latch"][x]) for x in seeds], bool)
        b = np.array([outcome(eps["none"][x]) for x in seeds], bool)
        lo, hi = paired_bootstrap_ci(a, b, resamples=10000) if seeds else (0.0, 0.0)
        p = mcnemar_exact_p(a, b) if seeds else 1.0
        lines.append(
            f"- {metric}: latch {a.mean() if seeds else 0:.0%}, none {b.mean() if seeds else 0:.0%}, "
            f"difference {(b.mean() - a.mean()) if seeds else 0:+.2f} [{lo:+.2f}, {hi:+.2f}], McNemar p = {p:.4f}"
        )
    return lines


def summary(s: Settings, out: Path, walls: dict[str, float]) -> str:
    """OUT/summary.md: the per-model table and the comparisons (also printed)."""
    from hifvla_ms.evaluation.pipeline import comparison_table

    lines = [
        f"# Stride comparison (h = {s.history}, S = {s.stride}: windows span {s.history * s.stride} steps)",
        "",
        f"{s.episodes} expert episodes per variant, {s.steps} training steps (batch {s.batch_size}), "
        f"{s.eval_episodes} evaluation episodes per row. Commands: `--print`.",
        "",
        "| variant | model | success | 95% CI | >= 1 button | >= 2 | mean subgoals | failures | train s |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    first_press = {}
    for variant, (task, _) in VARIANTS.items():
        for model in MODELS:
            res = json.loads((eval_dir(out, variant, model) / "results.json").read_text())["tasks"][task]
            rates = res["chain_rates"] + [0.0, 0.0]
            first_press[variant, model] = rates[0]
            fails = ", ".join(f"{k} {v}" for k, v in res["failures"].items()) or "-"
            secs = train_seconds(run_dir(out, variant, model))
            lines.append(
                f"| {task} | {model} | {res['success_once']:.0%} | [{res['ci95'][0]:.0%}, {res['ci95'][1]:.0%}] "
                f"| {rates[0]:.0%} | {rates[1]:.0%} | {res['mean_subgoals']:.2f} | {fails} "
                f"| {'-' if secs is None else f'{secs:.0f}'} |"
            )
    best = max(first_press[("latch", m)] for m in MODELS)
    lines += [
        "",
        f"First press on latch, best model: {best:.0%} "
        + ("(>= 30%, as the issue asks)" if best >= 0.3 else "(< 30%: the mechanics are not learnt yet)"),
        "",
    ]
    lines += [*hif_latch_vs_none(out), ""]
    for stage in compare_stages(out):
        a, b = Path(stage.argv[1]), Path(stage.argv[2])
        _, table = comparison_table(a, b, metric=stage.argv[4])
        lines += ["```", table, "```", ""]
    if walls:
        lines += ["Stage wall seconds (this invocation):", ""]
        lines += [f"- {name}: {secs:.0f}" for name, secs in walls.items()]
    text = "\n".join(lines) + "\n"
    (out / "summary.md").write_text(text)
    return text


def run_chain(s: Settings, out: Path) -> str:
    out.mkdir(parents=True, exist_ok=True)
    walls: dict[str, float] = {}
    for stage in plan(s, out):
        if stage.module == "hifvla_ms.eval" and stage.argv[0] == "--policy":
            check_stride(s, Path(stage.argv[1]).parent)
        walls[stage.name] = run_stage(stage)
    return summary(s, out, walls)


# -- measurement: per-step costs of the full settings, and the estimate -------------------------


def measure(s: Settings, out: Path, episodes: int = 6, steps: int = 30, eval_episodes: int = 2) -> dict:
    """Per-episode collection, per-step training and per-episode evaluation cost at `s`, scaled to
    the whole comparison. Runs on the latch variant (the no-cue one costs the same per step). A
    stage whose output is in `out` already is not run again (the estimate is recomputed from it)."""
    from hifvla_ms.policies.checkpoint import has_checkpoint
    from hifvla_ms.training.pipeline import TrainConfig, make_dataset

    out.mkdir(parents=True, exist_ok=True)
    if not (data_dir(out, "latch") / "summary.json").exists():
        run_stage(collect_stage(replace(s, episodes=episodes), out, "latch"))
    collected = json.loads((data_dir(out, "latch") / "summary.json").read_text())["tasks"]
    (task,) = collected.values()  # the collector's own wall time (env built, episodes, written)
    cost: dict = dict(collect_s_per_episode=task["wall_s"] / task["episodes"], train_s_per_step={})
    cost.update(data_s_per_episode={}, eval_s_per_episode={}, eval_startup_s={})
    for model in MODELS:
        t0 = time.perf_counter()
        make_dataset(TrainConfig(data=[data_dir(out, "latch")], out=out / "x", model=model,
                                 history=s.history, history_stride=s.stride, chunk=s.chunk))  # fmt: skip
        cost["data_s_per_episode"][model] = (time.perf_counter() - t0) / task["episodes"]
        if not has_checkpoint(run_dir(out, "latch", model) / "ckpt"):
            run_stage(train_stage(s, out, "latch", model, steps=steps))
        rows = [json.loads(x) for x in (run_dir(out, "latch", model) / "log.jsonl").read_text().splitlines()]
        rows = [r for r in rows if "elapsed_s" in r]
        (a, b) = rows[0], rows[-1]  # from the first logged row: its steps hold the warm-up
        cost["train_s_per_step"][model] = (b["elapsed_s"] - a["elapsed_s"]) / (b["step"] - a["step"])
        if not (eval_dir(out, "latch", model) / "results.json").exists():
            run_stage(
                eval_stage(replace(s, eval_max_steps=None), out, "latch", model, episodes=eval_episodes)
            )
        res = json.loads((eval_dir(out, "latch", model) / "results.json").read_text())
        # The episodes' own time (`per_node`: while work ran), apart from the start-up of the env
        # workers and the policy, which a 50-episode run pays once.
        nodes = res["throughput"].get("per_node") or {}
        busy = sum(n["wall_s"] for n in nodes.values()) or res["throughput"]["wall_s"]
        cost["eval_s_per_episode"][model] = busy / res["overall"]["episodes"]
        cost["eval_startup_s"][model] = res["throughput"]["wall_s"] - busy
    n = len(VARIANTS)
    hours = dict(
        collect=n * s.episodes * cost["collect_s_per_episode"] / 3600,
        data=n * s.episodes * sum(cost["data_s_per_episode"].values()) / 3600,
        train={m: n * s.steps * v / 3600 for m, v in cost["train_s_per_step"].items()},
        eval=n
        * sum(s.eval_episodes * v + cost["eval_startup_s"][m] for m, v in cost["eval_s_per_episode"].items())
        / 3600,
    )
    hours["total"] = hours["collect"] + hours["data"] + sum(hours["train"].values()) + hours["eval"]
    result = dict(
        settings=s.__dict__,
        measured_on=dict(episodes=task["episodes"], steps=steps, eval_episodes=eval_episodes),
        cost=cost,
        hours=hours,
    )
    (out / "cost.json").write_text(json.dumps(result, indent=2))
    return result


def estimate_text(r: dict) -> str:
    """The estimate as a markdown table: hours of one job each (collect and eval step N = 2 env
    worker processes, so they keep about 2 cores busy; training runs on one thread)."""
    c, h, s, m_on = r["cost"], r["hours"], r["settings"], r["measured_on"]
    n_var = len(VARIANTS)
    lines = [
        f"measured on {m_on['episodes']} collected episodes, {m_on['steps']} training steps and "
        f"{m_on['eval_episodes']} evaluation episodes per model; {s['image_size']} px, h = {s['history']}, "
        f"S = {s['stride']}, batch {s['batch_size']}",
        "",
        "| item | measured cost | count (both variants) | hours |",
        "|---|---|---|---|",
        f"| collect (N = {s['num_envs']} workers) | {c['collect_s_per_episode']:.2f} s per episode "
        f"| {n_var * s['episodes']} episodes | {h['collect']:.2f} |",
        f"| loader (S codec streams), per run | {sum(c['data_s_per_episode'].values()):.3f} s per episode "
        f"over the 3 models | {n_var * s['episodes']} episodes | {h['data']:.2f} |",
    ]
    for m in MODELS:
        lines.append(
            f"| train {m} (1 thread) | {c['train_s_per_step'][m]:.3f} s per step | {n_var * s['steps']} steps "
            f"| {h['train'][m]:.2f} |"
        )
    per_ep = ", ".join(f"{m} {v:.1f}" for m, v in c["eval_s_per_episode"].items())
    start = max(c["eval_startup_s"].values())
    lines += [
        f"| eval (N = {s['num_envs']} workers; untrained checkpoints) | {per_ep} s per episode, "
        f"start-up <= {start:.0f} s | {s['eval_episodes']} episodes x 6 | {h['eval']:.2f} |",
        f"| total | | | {h['total']:.1f} |",
    ]
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--out", type=Path, required=True)
    mode = parser.add_mutually_exclusive_group()
    parser.add_argument(
        "--smoke", action="store_true", help="the whole chain, tiny (with --print: its commands)"
    )
    mode.add_argument("--print", action="store_true", help="print the commands (a shell script); run nothing")
    mode.add_argument("--measure", action="store_true", help="measure per-step costs; print the estimate")
    parser.add_argument("--backend", default=None, help="simulator of collect/eval (default: cpu)")
    parser.add_argument("--device", default=None, help="where training and checkpoints run (default: auto)")
    parser.add_argument("--steps", type=int, default=None, help="training steps (default: 20000)")
    parser.add_argument(
        "--episodes", type=int, default=None, help="episodes collected per variant (default: 500)"
    )
    args = parser.parse_args(argv)
    s = SMOKE if args.smoke else FULL
    s = replace(
        s,
        backend=args.backend or s.backend,
        device=args.device or s.device,
        steps=args.steps or s.steps,
        episodes=args.episodes or s.episodes,
    )
    if args.print:
        print("set -e")
        for stage in plan(s, args.out, resume_from_disk=False):
            print(stage.command())
        return 0
    if args.measure:
        print(estimate_text(measure(s, args.out)))
        return 0
    print(run_chain(s, args.out))
    return 0


if __name__ == "__main__":
    sys.exit(main())
