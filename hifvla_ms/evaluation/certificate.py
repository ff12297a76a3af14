"""The memory certificate: the scripted expert with and without memory on the same episodes.

A task (or variant) needs memory when the expert that sees only the current frame
(``expert-memoryless``) succeeds clearly less often than the expert with its memory (``expert``).
"Clearly" means the two 95% Wilson intervals do not overlap; otherwise the table says the task is
not a memory task. A row where the memoryless run had policy errors (an expert without a
memoryless view refuses to run) gets no verdict. Both inputs are ``results.json`` dicts of the evaluator on the same seeds.
"""

from __future__ import annotations

from hifvla_ms.evaluation.stats import wilson_interval


def certificate_rows(with_memory: dict, memoryless: dict) -> list[dict]:
    """One row per task key of both results: successes, Wilson CIs, the gap and the verdict."""
    missing = sorted(set(with_memory["tasks"]) ^ set(memoryless["tasks"]))
    if missing:
        raise ValueError(f"the two runs cover different tasks ({missing}): run both on the same --task list")
    rows = []
    for key in with_memory["tasks"]:
        a, b = with_memory["tasks"][key], memoryless["tasks"][key]
        seeds_a = [e["seed"] for e in a["per_episode"]]
        seeds_b = [e["seed"] for e in b["per_episode"]]
        if seeds_a != seeds_b:
            raise ValueError(f"{key}: the two runs used different seeds; run both with the same suite")
        k_a = sum(bool(e["success_once"]) for e in a["per_episode"])
        k_b = sum(bool(e["success_once"]) for e in b["per_episode"])
        n = len(seeds_a)
        ci_a, ci_b = wilson_interval(k_a, n), wilson_interval(k_b, n)
        rows.append(
            dict(
                task=key,
                episodes=n,
                with_memory=k_a / n if n else 0.0,
                with_memory_ci95=list(ci_a),
                memoryless=k_b / n if n else 0.0,
                memoryless_ci95=list(ci_b),
                memory_gap=(k_a - k_b) / n if n else 0.0,
                memory_task=None if b.get("failures", {}).get("policy_error") else bool(ci_a[0] > ci_b[1]),
                memoryless_failures=b.get("failures", {}),
            )
        )
    return rows


VERDICTS = {True: "yes", False: "no (CIs overlap)", None: "no verdict (memoryless run failed)"}


def certificate_markdown(rows: list[dict]) -> str:
    """The certificate as a Markdown table (the one in tasks/README.md)."""

    def pct(p: float, ci: list[float]) -> str:
        return f"{p:.0%} [{ci[0]:.0%}, {ci[1]:.0%}]"

    lines = [
        "| task | with memory | memoryless | memory gap = with - without | memory task? | memoryless failures |",
        "|---|---|---|---|---|---|",
    ]
    for r in rows:
        fails = ", ".join(f"{k} {v}" for k, v in r["memoryless_failures"].items()) or "-"
        lines.append(
            f"| {r['task']} | {pct(r['with_memory'], r['with_memory_ci95'])} "
            f"| {pct(r['memoryless'], r['memoryless_ci95'])} | {r['memory_gap']:+.0%} "
            f"| {VERDICTS[r['memory_task']]} | {fails} |"
        )
    return "\n".join(lines) + "\n"
