"""`make demo`: the main job on its embedded default, a few minutes on 2 cores.

1. Collect the default recipe (`collectors/default.toml`: 3 expert episodes of every registered
   task, 2 CPU envs, 128 px, base + hand cameras, MPEG-4 motion vectors) into `outputs/demo/data`.
2. Validate the dataset and print where it went.
3. Evaluate the scripted expert on the default suite (2 episodes per task row, fixed suite seeds,
   one tiled MP4 per task) into `outputs/demo/eval`, and print the path of `report.md`.
4. Train a `hif` policy on the demo dataset for a smoke-sized run (100 steps: it shows the
   pipeline, not a useful policy) into `outputs/demo/train`, and evaluate that checkpoint on the
   same suite (1 episode per task row) into `outputs/demo/eval_hif`.
5. Print the command that opens the viewer on the demo dataset.
"""

from __future__ import annotations

import json
import shutil
import sys
from dataclasses import dataclass
from pathlib import Path

from hifvla_ms.collection import CollectConfig, collect, format_summary
from hifvla_ms.data import validate_dataset
from hifvla_ms.evaluation.pipeline import EvalConfig, evaluate
from hifvla_ms.flags import flag, flag_values, parser_for, warn_deprecated
from hifvla_ms.specs import load_spec

MARKER = ".hifvla-demo.json"  # written into --out by the demo: the folders below are its own
DEMO_PARTS = ("data", "eval", "train", "eval_hif")


@dataclass
class DemoConfig:
    out: Path = flag(Path("outputs/demo"), help="the demo's folder (it removes only what it wrote there)")
    episodes_per_task: int | None = flag(
        None,
        help="override the recipe's episodes per task",
        show=lambda _: "the recipe's",
        deprecated=("--episodes",),
    )


def build_parser():
    return parser_for(DemoConfig, "python -m hifvla_ms.demo", __doc__)


def claim_output(out: Path) -> None:
    """Make `out` the demo's own folder, removing only what an earlier demo run wrote there.

    A folder the demo did not create (no marker) that already holds one of its parts is refused
    with `FileExistsError`, so `--out` pointed at real data never deletes it.
    """
    marker = out / MARKER
    if marker.exists():
        for name in json.loads(marker.read_text())["parts"]:
            if name in DEMO_PARTS and (out / name).exists():
                shutil.rmtree(out / name)  # the demo always starts from scratch
        return
    taken = [name for name in DEMO_PARTS if (out / name).exists()]
    if taken:
        raise FileExistsError(
            f"{out} already holds {', '.join(taken)} that the demo did not write (no {MARKER}); "
            "choose another --out, or remove them yourself"
        )
    out.mkdir(parents=True, exist_ok=True)
    marker.write_text(json.dumps({"parts": list(DEMO_PARTS)}) + "\n")


def main(argv: list[str] | None = None) -> int:
    args = DemoConfig(**flag_values(DemoConfig, build_parser().parse_args(argv)))
    warn_deprecated(sys.argv[1:] if argv is None else argv)
    recipe = load_spec("collectors", "default")["collect"]
    data_dir = args.out / "data"
    try:
        claim_output(args.out)
    except FileExistsError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    cfg = CollectConfig(**{**recipe, "out": data_dir})
    if args.episodes_per_task:
        cfg.episodes_per_task = args.episodes_per_task
    summary = collect(cfg)
    print(format_summary(summary))
    problems, _ = validate_dataset(data_dir)
    print(
        f"[demo] dataset: {data_dir}/ ({'valid' if not problems else f'{len(problems)} problems'}); "
        f"inspect it with `python -m hifvla_ms.data inspect {data_dir}`"
    )
    if problems:
        return 1
    eval_dir = args.out / "eval"
    results = evaluate(
        EvalConfig(
            policy="expert",
            episodes_per_task=2,
            num_envs=cfg.num_envs,
            backend=cfg.backend,
            out=eval_dir,
            video=1,
            image_size=cfg.image_size,
            overwrite=True,  # the demo always starts from scratch
            command="hifvla_ms.demo (expert on the default suite)",
        )
    )
    o = results["overall"]
    print(
        f"[demo] expert: success {o['success_once']:.0%} over {o['episodes']} episodes; "
        f"report: {eval_dir / 'report.md'}"
    )
    from hifvla_ms.training.pipeline import TrainConfig, train

    ckpt = train(
        TrainConfig(
            data=[data_dir],
            out=args.out / "train",
            model="hif",
            cameras=["base"],
            steps=100,
            batch_size=16,
            seed=0,
            log_every=20,
            ckpt_every=100,
        )
    )
    trained = evaluate(
        EvalConfig(
            policy=str(ckpt),
            episodes_per_task=1,
            num_envs=cfg.num_envs,
            backend=cfg.backend,
            out=args.out / "eval_hif",
            overwrite=True,  # the demo always starts from scratch
            command="hifvla_ms.demo (100-step hif on the default suite)",
        )
    )
    t = trained["overall"]
    print(
        f"[demo] hif (100 training steps): success {t['success_once']:.0%} over {t['episodes']} episodes, "
        f"policy p50 {trained['latency']['p50_ms']} ms; report: {args.out / 'eval_hif' / 'report.md'}"
    )
    print(
        f"[demo] open the viewer on the demo dataset: python -m hifvla_ms.view {data_dir} --port 8080 "
        "(then browse to http://127.0.0.1:8080)"
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
