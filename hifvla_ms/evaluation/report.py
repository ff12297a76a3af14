"""Human-readable outputs beside results.json: report.md and PNG plots."""

from __future__ import annotations

import json
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402


def _pct(x: float) -> str:
    return f"{100 * x:.1f}%"


def plot_success(results: dict, path: Path) -> Path:
    """Bar chart of success_once per task with Wilson 95% CI error bars."""
    tasks = list(results["tasks"])
    vals = [results["tasks"][t]["success_once"] for t in tasks]
    lo = [v - results["tasks"][t]["ci95"][0] for t, v in zip(tasks, vals, strict=True)]
    hi = [results["tasks"][t]["ci95"][1] - v for t, v in zip(tasks, vals, strict=True)]
    fig, ax = plt.subplots(figsize=(max(4, 1.6 * len(tasks)), 3.6))
    ax.bar(range(len(tasks)), vals, yerr=[lo, hi], capsize=5, color="#4C72B0")
    ax.set_xticks(
        range(len(tasks)), [t.replace("-v1", "") for t in tasks], rotation=20, ha="right", fontsize=8
    )
    ax.set_ylim(0, 1.05)
    ax.set_ylabel("success (once), Wilson 95% CI")
    ax.set_title(f"{results['config'].get('policy_id', '')}: {results['overall']['episodes']} episodes")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


def plot_foresight(results: dict, path: Path) -> Path | None:
    """Per task: foresight end-point error and cosine on moving blocks, bars pooled, dots per episode."""
    tasks = [t for t, v in results["tasks"].items() if v.get("foresight")]
    if not tasks:
        return None
    fig, axes = plt.subplots(1, 2, figsize=(max(6, 2.4 * len(tasks)), 3.6))
    for ax, key, label in (
        (axes[0], "epe_moving_px", "end-point error, moving blocks (px)"),
        (axes[1], "cos_moving", "cosine similarity, moving blocks"),
    ):
        pooled = [results["tasks"][t]["foresight"].get(key) for t in tasks]
        ax.bar(range(len(tasks)), [v if v is not None else 0.0 for v in pooled], color="#55A868", alpha=0.7)
        for i, t in enumerate(tasks):
            vals = [
                e["foresight"][key]
                for e in results["tasks"][t]["per_episode"]
                if e.get("foresight", {}).get(key) is not None
            ]
            ax.plot([i] * len(vals), vals, "k.", markersize=3)
        ax.set_xticks(
            range(len(tasks)), [t.replace("-v1", "") for t in tasks], rotation=20, ha="right", fontsize=8
        )
        ax.set_ylabel(label, fontsize=8)
    axes[1].set_ylim(-1.05, 1.05)
    fig.suptitle(f"foresight quality: {results['config'].get('policy_id', '')}", fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


def plot_latency_sweep(sweep: list[dict], path: Path) -> Path:
    """Policy latency (p50, with p95 as a band) against history length, one line per history kind."""
    fig, ax = plt.subplots(figsize=(5, 3.6))
    for kind in sorted({r["kind"] for r in sweep}):
        rows = sorted((r for r in sweep if r["kind"] == kind), key=lambda r: r["h"])
        hs = [r["h"] for r in rows]
        ax.plot(hs, [r["p50_ms"] for r in rows], marker="o", label=f"{kind} (p50)")
        ax.fill_between(hs, [r["p50_ms"] for r in rows], [r["p95_ms"] for r in rows], alpha=0.2)
    ax.set_xlabel("history length h")
    ax.set_ylabel("latency per chunk call (ms)")
    ax.legend()
    ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


def write_report(results: dict, out_dir: Path) -> Path:
    """report.md with the task table, failures, latency, throughput and (when present) the sweep."""
    cfg = results["config"]
    lines = [
        f"# Evaluation: {cfg.get('policy_id')}",
        "",
        f"`{cfg.get('command', '')}`",
        "",
        f"commit `{cfg.get('git_commit')}`, backend {cfg.get('backend')}, {cfg.get('num_envs')} envs, "
        f"image size {cfg.get('image_size')}, cameras {cfg.get('cameras')}, horizon {cfg.get('horizon')}",
        "",
    ]
    if cfg.get("policy_metadata"):  # what the policy server said it is (ws:// and openpi://)
        meta = {k: v for k, v in cfg["policy_metadata"].items() if k != "observation_keys"}
        lines += [f"policy server metadata: `{json.dumps(meta, sort_keys=True)}`", ""]
    if results.get("incomplete"):
        inc = results["incomplete"]
        lines += [
            f"**Incomplete:** {inc['on_record']} of {inc['units']} episodes on record; finish the run with "
            "the same command plus `--resume`.",
            "",
        ]
    lines += [
        "| task | episodes | success once | 95% CI | success at end | mean subgoals | chain rates (>=k) | mean length |",
        "|---|---|---|---|---|---|---|---|",
    ]
    rows = [*results["tasks"].items(), ("**overall**", results["overall"])]
    for task, t in rows:
        chain = " / ".join(_pct(r) for r in t["chain_rates"])
        lines.append(
            f"| {task} | {t['episodes']} | {_pct(t['success_once'])} | [{_pct(t['ci95'][0])}, {_pct(t['ci95'][1])}] "
            f"| {_pct(t['success_at_end'])} | {t['mean_subgoals']:.2f} | {chain} | {t['mean_length']:.1f} |"
        )
    lines += ["", "## Failures", "", "| task | reason | count | detail |", "|---|---|---|---|"]
    for task, t in results["tasks"].items():
        grouped = {}  # policy/infra errors: one row per distinct message
        for e in t.get("errors", []):
            grouped.setdefault(e["reason"], []).append(e)
        for reason, count in t["failures"].items():
            for e in grouped.get(reason, [dict(count=count, detail="")]):
                # one line, the tail of a long traceback (where the error is), pipes escaped
                detail = " ".join(e["detail"].split())[-400:].replace("|", "\\|")
                lines.append(f"| {task} | {reason} | {e['count']} | {detail} |")
    lat, thr = results["latency"], results["throughput"]
    lines += [
        "",
        "## Latency and throughput",
        "",
        f"- policy inference per chunk call: p50 {lat['p50_ms']} ms, p95 {lat['p95_ms']} ms, p99 {lat['p99_ms']} ms "
        f"({lat['calls']} calls after {lat['warmup_calls']} warm-up calls)",
        f"- motion extraction per env step: {lat['motion_ms']} ms",
        f"- {thr['env_steps_per_s']} env-steps/s, {thr['episodes_per_min']} episodes/min ({thr['wall_s']} s)",
    ]
    for node, n in sorted(thr.get("per_node", {}).items()):
        lines.append(
            f"- node `{node}`: {n['episodes']} episodes, {n['env_steps']} env steps, "
            f"{n['episodes_per_min']} episodes/min over {n['wall_s']} s with work running"
        )
    foresight = {t: v["foresight"] for t, v in results["tasks"].items() if v.get("foresight")}
    if foresight:
        lines += [
            "",
            "## Foresight quality",
            "",
            "Predicted future motion against the codec motion of the n frames that followed each query.",
            "",
            "| task | predictions | EPE moving (px) | EPE all (px) | cosine moving |",
            "|---|---|---|---|---|",
        ]
        for task, f in foresight.items():
            epe = "-" if f["epe_moving_px"] is None else f"{f['epe_moving_px']:.3f}"
            cos = "-" if f["cos_moving"] is None else f"{f['cos_moving']:.3f}"
            lines.append(f"| {task} | {f['predictions']} | {epe} | {f['epe_all_px']:.3f} | {cos} |")
        lines += ["", "![foresight](foresight.png)"]
    if results.get("sweep"):
        lines += [
            "",
            "## History sweep",
            "",
            "| kind | h | model | p50 ms | p95 ms | ratio to h=0 | motion ms/step | ratio incl. motion | success "
            "| success under sim latency (delay steps) |",
            "|---|---|---|---|---|---|---|---|---|---|",
        ]
        for r in results["sweep"]:
            succ = "-" if r.get("success") is None else _pct(r["success"])
            sim = (
                "-"
                if r.get("success_sim_latency") is None
                else f"{_pct(r['success_sim_latency'])} ({r['sim_delay_steps']})"
            )
            lines.append(
                f"| {r['kind']} | {r['h']} | {r['model']} | {r['p50_ms']:.3f} | {r['p95_ms']:.3f} | "
                f"{r['ratio_to_h0']:.2f}x | {r['motion_ms']:.3f} | {r['ratio_with_motion']:.2f}x | {succ} | {sim} |"
            )
        lines += [
            "",
            "Success is reported only for the row with the checkpoint's own trained configuration; the other rows "
            "use fresh weights of the same size (latency does not depend on the weights). `ratio incl. motion` adds "
            "the streaming motion extracted between two queries (chunk steps) to both sides. `success under sim "
            "latency` runs the trained checkpoint with every query taking that row's p50 (`--latency-mode sim`): what "
            "that history's latency costs in success.",
            "",
            "![latency](latency_vs_history.png)",
        ]
    lines += ["", "![success](success.png)", ""]
    if (out_dir / "videos").exists():
        lines += ["## Videos", ""] + [
            f"- [{p.name}](videos/{p.name})" for p in sorted((out_dir / "videos").glob("*.mp4"))
        ]
    path = out_dir / "report.md"
    path.write_text("\n".join(lines) + "\n")
    return path
