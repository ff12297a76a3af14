"""Latency against history length: the project's version of HiF-VLA's latency table.

For each (history kind, h) the checkpoint's architecture is rebuilt with that history (`hif` with
h motion grids for kind "motion", `framestack` with h past frames for kind "frames", `markov` at
h = 0) and driven through real evaluation episodes, so inference runs on real observations and
the history is supplied exactly as in evaluation (streaming codec motion, or a frame window).
Rows whose configuration equals the checkpoint's use its trained weights and report success;
the others use freshly initialised weights of the same size (latency does not depend on the
weights), and their success is reported as null rather than as a meaningless figure.

Latency is per batched chunk call over the run's N envs (`p50_ms`, `p95_ms`), after warm-up.
`motion_ms` is the streaming motion extraction per env step, counted separately; `ratio_to_h0`
compares inference alone, `ratio_with_motion` adds the motion extracted between two queries
(chunk steps) to both sides.

`success_sim_latency` (when the sweep knows the control rate) is what each row's latency costs:
the checkpoint's own trained policy, run under `--latency-mode sim` with every query taking that
row's measured `p50_ms` (`sim_delay_steps` control steps), on the same episodes. A history whose
inference is slow shows here as lost success even though its own weights are untrained.
"""

from __future__ import annotations

import torch

from hifvla_ms.evaluation.stats import percentiles_ms


def history_variants(checkpoint: str, kinds: list[str], lengths: list[int], device: str = "cpu"):
    """[(kind, h, model, trained)] for the sweep, built from the checkpoint's config, on `device`
    (`--device`: `auto` is CUDA where present), so latency is timed where evaluation runs."""
    from hifvla_ms.policies.checkpoint import load_checkpoint, resolve_device
    from hifvla_ms.policies.models import PolicyConfig

    dev = resolve_device(device)
    trained = load_checkpoint(checkpoint, dev)
    base = trained.config
    rows = []
    for kind in kinds:
        if kind not in ("motion", "frames"):
            raise ValueError(f"--history-kind must be motion and/or frames, got {kind!r}")
        for h in lengths:
            cls = PolicyConfig.for_history("none" if h == 0 else kind)  # the registry picks the type
            fields = {**base.to_dict(), "type": cls.type, "history": h if h else base.history}
            fields["history_at_input"] = base.history_at_input and cls.HISTORY_KIND == "motion"
            cfg = PolicyConfig.from_dict(fields)
            same = cfg == base
            if same:
                model = trained
            else:
                torch.manual_seed(0)
                model = cfg.model_class()(cfg, trained.stats).to(dev).eval()
            rows.append((kind, h, model, same))
    return rows


def run_sweep(
    checkpoint: str,
    kinds: list[str],
    lengths: list[int],
    task_row: tuple,
    episodes: int,
    num_envs: int,
    backend: str,
    warmup_calls: int,
    device: str = "cpu",
    control_hz: float | None = None,
    max_episode_steps: int | None = None,
) -> list[dict]:
    """Evaluate every history variant on `episodes` episodes of one task row; return the sweep rows.

    With `control_hz`, each row also gets `success_sim_latency` (module docstring).
    """
    from hifvla_ms.evaluation.latency import delay_steps
    from hifvla_ms.evaluation.runner import run_task
    from hifvla_ms.policies.checkpoint import CheckpointPolicy, load_checkpoint, resolve_device

    key, task_id, kwargs, seeds = task_row
    units = list(enumerate(seeds[:episodes]))
    rows = []
    for kind, h, model, trained in history_variants(checkpoint, kinds, lengths, device):
        run = run_task(
            task_id,
            units,
            lambda n, m=model, k=kind, hh=h: CheckpointPolicy(m, n, policy_id=f"{k}:h{hh}"),
            num_envs,
            backend=backend,
            env_kwargs=kwargs,
            warmup_calls=warmup_calls,
            max_episode_steps=max_episode_steps,
        )
        lat = percentiles_ms(run.timings.policy_call_s)
        motion_ms = (
            run.timings.motion_s / run.timings.motion_calls * 1000 if run.timings.motion_calls else 0.0
        )
        success = sum(r.success_once for r in run.results) / len(run.results) if trained else None
        rows.append(
            dict(
                kind=kind,
                h=h,
                model=model.config.model,
                trained=trained,
                task=key,
                episodes=len(units),
                p50_ms=lat["p50_ms"],
                p95_ms=lat["p95_ms"],
                calls=lat["calls"],
                motion_ms=round(motion_ms, 4),
                chunk=model.config.chunk,
                success=success,
            )
        )
    if control_hz is not None:
        trained_model = load_checkpoint(checkpoint, resolve_device(device))
        for r in rows:
            run = run_task(
                task_id,
                units,
                lambda n: CheckpointPolicy(trained_model, n),
                num_envs,
                backend=backend,
                env_kwargs=kwargs,
                warmup_calls=warmup_calls,
                latency_mode="sim",
                latency_ms=r["p50_ms"],
                control_hz=control_hz,
                max_episode_steps=max_episode_steps,
            )
            r["sim_delay_steps"] = delay_steps(r["p50_ms"] / 1000, control_hz)
            r["success_sim_latency"] = sum(x.success_once for x in run.results) / len(run.results)
    for kind in kinds:
        mine = [r for r in rows if r["kind"] == kind]
        h0 = next((r for r in mine if r["h"] == 0), mine[0])
        for r in mine:
            r["ratio_to_h0"] = round(r["p50_ms"] / h0["p50_ms"], 4)
            per_query = r["p50_ms"] + r["chunk"] * r["motion_ms"]
            r["ratio_with_motion"] = round(per_query / (h0["p50_ms"] + h0["chunk"] * h0["motion_ms"]), 4)
    return rows
