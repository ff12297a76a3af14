"""Memory certificate: every suite task and variant, scripted expert with and without memory.

    OMP_NUM_THREADS=1 python benchmarks/memory_certificate.py --episodes 50 --num-envs 2

Runs the evaluator twice on the same suite seeds with state observations: ``--policy expert``
(the expert with its memory) and ``--policy expert-memoryless`` (the same expert seeing only what
the current frame reveals; see ``ScriptedExpert.memoryless_view``). Writes OUT/expert/,
OUT/expert-memoryless/ (ordinary eval folders), OUT/certificate.json and OUT/certificate.md, and
prints the table of tasks/README.md: success with 95% Wilson CIs, the memory gap and the verdict.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from hifvla_ms.evaluation.certificate import certificate_markdown, certificate_rows
from hifvla_ms.evaluation.pipeline import EvalConfig, evaluate


def main(argv: list[str] | None = None) -> list[dict]:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument(
        "--tasks", nargs="*", default=[], help="row keys (Task-v1 or Task-v1:variant); default all"
    )
    parser.add_argument("--episodes", type=int, default=50, help="episodes per row (the suite has 50 seeds)")
    parser.add_argument("--num-envs", type=int, default=2)
    parser.add_argument("--backend", default="cpu")
    parser.add_argument("--out", type=Path, default=Path("outputs/memory_certificate"))
    args = parser.parse_args(argv)
    results = {}
    for policy in ("expert", "expert-memoryless"):
        cfg = EvalConfig(
            policy=policy,
            tasks=list(args.tasks),
            episodes_per_task=args.episodes,
            num_envs=args.num_envs,
            backend=args.backend,
            out=args.out / policy,
            command=f"benchmarks/memory_certificate.py ({policy})",
        )
        results[policy] = evaluate(cfg)
    rows = certificate_rows(results["expert"], results["expert-memoryless"])
    table = certificate_markdown(rows)
    (args.out / "certificate.json").write_text(json.dumps(rows, indent=2))
    (args.out / "certificate.md").write_text(table)
    print(table)
    return rows


if __name__ == "__main__":
    main()
