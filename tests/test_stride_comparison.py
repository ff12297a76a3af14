"""benchmarks/stride_comparison.py: the prepared stride comparison's plan.

Its `--smoke` (the whole chain, tiny) takes about 6 min on the shared 2-core machine, mostly the
CPU worker start-up of 2 collections and 6 evaluations, so it is not a test: run it by hand
(`python benchmarks/stride_comparison.py --out /tmp/s --smoke`, docs/dev-notes/2026-12-17/issue18.md)."""

from __future__ import annotations

import importlib
import importlib.util
import json
import sys
from pathlib import Path

from hifvla_ms.train import parse_args as train_args

ROOT = Path(__file__).resolve().parents[1]


def _script():
    spec = importlib.util.spec_from_file_location(
        "stride_comparison", ROOT / "benchmarks/stride_comparison.py"
    )
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module  # dataclasses look their module up
    spec.loader.exec_module(module)
    return module


def test_the_printed_plan_trains_every_model_at_the_same_h_and_stride(tmp_path, capsys):
    script = _script()
    assert script.main(["--out", str(tmp_path), "--print"]) == 0
    lines = capsys.readouterr().out.splitlines()
    trains = [line for line in lines if "hifvla_ms.train" in line]
    assert len(trains) == 6 and all("--history 8 --history-stride 12" in line for line in trains)
    assert sum("hifvla_ms.collect" in line and "--episodes-per-task 500" in line for line in lines) == 2
    evals = [line for line in lines if "hifvla_ms.eval --policy" in line]
    assert len(evals) == 6 and all("--episodes-per-task 50" in line for line in evals)
    assert sum("hifvla_ms.eval compare" in line for line in lines) == 8
    assert not tmp_path.joinpath("data_latch").exists()  # --print runs nothing


def test_every_planned_command_parses_with_its_cli(tmp_path):
    script = _script()
    for settings in (script.FULL, script.SMOKE):
        for stage in script.plan(settings, tmp_path):
            if stage.argv[0] == "compare":
                continue
            args = importlib.import_module(stage.module).build_parser().parse_args(stage.argv)
            assert args.out is not None
            if stage.module == "hifvla_ms.train":
                cfg = train_args(stage.argv)
                assert (cfg.history, cfg.history_stride) == (settings.history, settings.stride)
                assert cfg.steps == settings.steps and cfg.model in script.MODELS


def test_hif_latch_and_none_are_paired_on_their_shared_seeds(tmp_path):
    script = _script()
    # latch: seeds 0-3 succeed; none: seeds 1-4, only seed 1 succeeds (seed 4 has no latch twin)
    runs = {"latch": {s: s <= 3 for s in range(4)}, "none": {s: s == 1 for s in range(1, 5)}}
    for variant, outcomes in runs.items():
        task = script.VARIANTS[variant][0]
        eps = [dict(seed=s, success_once=ok, num_subgoals=3 if ok else 1) for s, ok in outcomes.items()]
        path = script.eval_dir(tmp_path, variant, "hif")
        path.mkdir(parents=True)
        (path / "results.json").write_text(json.dumps({"tasks": {task: {"per_episode": eps}}}))
    head, success, first = script.hif_latch_vs_none(tmp_path)
    assert "paired on 3 shared seeds" in head
    assert "latch 100%, none 33%, difference -0.67" in success
    assert "latch 100%, none 100%, difference +0.00" in first  # every episode pressed one button
