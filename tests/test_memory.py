"""Memory: memoryless experts and the certificate, the sim-latency runner mode, foresight scores."""

from __future__ import annotations

import pytest
import torch

from hifvla_ms.eval import parse_args
from hifvla_ms.evaluation.certificate import certificate_markdown, certificate_rows
from hifvla_ms.evaluation.pipeline import EvalConfig, evaluate
from hifvla_ms.experts import make_expert
from hifvla_ms.policies.base import BatchedPolicy, PolicyRequirements

BUTTONS = "PressButtonsInOrder-v1"


def _press_priv(depths: list[float], order: list[int]) -> dict[str, torch.Tensor]:
    return dict(
        button_depth=torch.tensor([depths]),
        order=torch.tensor([order], dtype=torch.float32),
        pressed=torch.ones(1, 3),  # the latched truth, which the memoryless view must not keep
        subgoals=torch.ones(1, 3),
        latch_depth=torch.tensor([[0.004]]),
        press_threshold=torch.tensor([[0.008]]),
    )


def test_press_memoryless_view_reads_only_current_cap_depths():
    expert = make_expert(BUTTONS, num_envs=1, memoryless=True)
    # Order green, red, blue; green rests at the latch depth, red and blue are up.
    view = expert.memoryless_view(_press_priv([0.0, 0.0041, 0.0], [1, 0, 2]))
    assert view["pressed"].tolist() == [[0.0, 1.0, 0.0]]
    assert view["subgoals"].tolist() == [[1.0, 0.0, 0.0]]
    # A latched cap out of order does not count for the chain (only an in-order prefix does).
    view = expert.memoryless_view(_press_priv([0.0, 0.0, 0.0041], [1, 0, 2]))
    assert view["subgoals"].tolist() == [[0.0, 0.0, 0.0]]
    # cue="none": a pressed button sprang back, so the frame says nothing was pressed.
    view = expert.memoryless_view(_press_priv([0.0004, 0.0004, 0.0004], [0, 1, 2]))
    assert view["subgoals"].sum() == 0


def test_cover_memoryless_view_guesses_the_hidden_cube_under_the_cover_bowl():
    expert = make_expert("CoverAndStack-v1", num_envs=2, memoryless=True)
    priv = dict(
        # env 0: the cover bowl stands over the cube now; env 1: nothing is done now.
        cube_pose=torch.tensor([[0.01, 0.0, 0.02, 1, 0, 0, 0], [0.0, 0.0, 0.02, 1, 0, 0, 0]]),
        cover_bowl_pose=torch.tensor([[0.0, 0.0, 0.001, 1, 0, 0, 0], [0.1, 0.2, 0.001, 1, 0, 0, 0]]),
        subgoals_now=torch.tensor([[1.0, 0.0], [0.0, 0.0]]),
        subgoals=torch.tensor([[1.0, 1.0], [1.0, 1.0]]),  # the latch, which the view replaces
    )
    view = expert.memoryless_view(priv)
    assert view["subgoals"].tolist() == [[1.0, 0.0], [0.0, 0.0]]
    assert view["cube_pose"][0, :2].tolist() == [0.0, 0.0]  # guessed at the cover bowl's axis
    assert torch.equal(view["cube_pose"][1], priv["cube_pose"][1])  # a visible cube is where it is


def test_memoryless_expert_is_registered_and_rejected_names_list_it(capsys):
    cfg = parse_args(["--policy", "expert-memoryless", "--task", BUTTONS])
    assert cfg.policy == "expert-memoryless"
    with pytest.raises(SystemExit):
        parse_args(["--policy", "expert-memoryles", "--task", BUTTONS])
    assert "expert-memoryless" in capsys.readouterr().err


def _results(successes: dict[str, list[bool]], seeds: list[int] | None = None) -> dict:
    tasks = {}
    for key, outcome in successes.items():
        eps = [
            dict(
                seed=(seeds or list(range(len(outcome))))[i],
                success_once=s,
                reason="success" if s else "timeout",
            )
            for i, s in enumerate(outcome)
        ]
        tasks[key] = dict(
            per_episode=eps, failures={"timeout": outcome.count(False)} if False in outcome else {}
        )
    return dict(tasks=tasks)


def test_certificate_rows_gap_and_verdict():
    with_mem = _results({"A": [True] * 20, "B": [True] * 20})
    without = _results({"A": [False] * 20, "B": [True] * 19 + [False]})
    rows = {r["task"]: r for r in certificate_rows(with_mem, without)}
    assert rows["A"]["memory_gap"] == 1.0 and rows["A"]["memory_task"]
    assert rows["B"]["memory_gap"] == pytest.approx(0.05) and not rows["B"]["memory_task"]
    assert rows["A"]["memoryless_ci95"][1] < 0.2  # Wilson upper bound of 0/20 is ~16%
    table = certificate_markdown(list(rows.values()))
    assert "| A | 100% [84%, 100%] | 0% [0%, 16%] | +100% | yes | timeout 20 |" in table
    assert "no (CIs overlap)" in table
    broken = _results({"A": [False] * 20, "B": [True] * 20})
    broken["tasks"]["A"]["failures"] = {"policy_error": 20}  # e.g. an expert with no memoryless view
    row = certificate_rows(with_mem, broken)[0]
    assert row["memory_task"] is None
    assert "no verdict" in certificate_markdown([row])
    with pytest.raises(ValueError, match="different seeds"):
        certificate_rows(with_mem, _results({"A": [True] * 20, "B": [True] * 20}, seeds=list(range(1, 21))))
    with pytest.raises(ValueError, match="different tasks"):
        certificate_rows(with_mem, _results({"A": [True] * 20}))


@pytest.mark.slow
def test_memoryless_expert_re_presses_without_the_cue_and_solves_with_it(tmp_path):
    def run(policy: str) -> dict:
        cfg = EvalConfig(
            policy=policy,
            tasks=[BUTTONS, f"{BUTTONS}:no_cue"],
            episodes_per_task=2,
            num_envs=2,
            backend="cpu",
            out=tmp_path / policy,
        )
        return evaluate(cfg)["tasks"]

    with_mem, without = run("expert"), run("expert-memoryless")
    assert with_mem[BUTTONS]["success_once"] == 1.0 and with_mem[f"{BUTTONS}:no_cue"]["success_once"] == 1.0
    assert without[BUTTONS]["success_once"] == 1.0  # the latch shows progress: nothing to remember
    no_cue = without[f"{BUTTONS}:no_cue"]
    assert no_cue["success_once"] == 0.0 and no_cue["failures"] == {"timeout": 2}
    # It pressed the first button (then, seeing nothing latched, kept re-pressing it).
    assert all(e["num_subgoals"] == 1 for e in no_cue["per_episode"])


class _CountingChunks(BatchedPolicy):
    """Chunk q (0-based query count) holds actions [q, j, obs step, 0, 0, 0, gripper] for j < 4."""

    requirements = PolicyRequirements(obs="state", chunk=4)

    def __init__(self, num_envs: int):
        super().__init__(num_envs=num_envs)
        self.queries = 0

    def predict_chunk(self, td, env_idx):
        step = td.get(("info", "elapsed_steps"))[env_idx].float().reshape(-1)
        out = torch.zeros(len(env_idx), 4, 7)
        out[:, :, 0] = self.queries
        out[:, :, 1] = torch.arange(4).float()
        out[:, :, 2] = step[:, None]
        out[:, :, 6] = -1.0
        self.queries += 1
        return out


def _drive(latency_ms: float, steps: int) -> list[list[float]]:
    from tensordict import TensorDict

    from hifvla_ms.evaluation.latency import SimulatedLatency

    sim = SimulatedLatency(_CountingChunks(1), control_hz=20.0, latency_ms=latency_ms)
    actions = []
    for t in range(steps):
        td = TensorDict({("info", "elapsed_steps"): torch.tensor([[t]])}, batch_size=[1])
        actions.append(sim(td)["action"][0].tolist())
    return actions


def test_sim_latency_runs_exactly_two_old_chunk_steps_before_each_new_chunk():
    acts = _drive(latency_ms=100.0, steps=14)  # 100 ms at 20 Hz = 2 control steps
    held = [0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0]  # zero arm deltas, the gripper as it was (open)
    assert acts[0] == held and acts[1] == held  # the first chunk is 2 steps away: hold still
    chunk_of = [int(a[0]) if a != held else None for a in acts]
    index_of = [int(a[1]) for a in acts]
    assert chunk_of == [None, None, 0, 0, 0, 0, 1, 1, 1, 1, 2, 2, 2, 2]
    assert index_of[2:] == [0, 1, 2, 3] * 3  # every chunk runs whole, from its first action
    # Chunk q was computed from the observation 2 steps before it started: the query at step 4
    # (chunk 1) let exactly 2 actions of chunk 0 run (steps 4 and 5) before chunk 1 began.
    assert [int(acts[t][2]) for t in (2, 6, 10)] == [0, 4, 8]
    # Zero latency is the synchronous schedule: a new chunk every 4 steps from that step's obs.
    sync = _drive(latency_ms=0.0, steps=8)
    assert [int(a[0]) for a in sync] == [0, 0, 0, 0, 1, 1, 1, 1]
    assert [int(a[2]) for a in sync] == [0, 0, 0, 0, 4, 4, 4, 4]


def test_delay_steps_and_bad_latency_flags(capsys):
    from hifvla_ms.evaluation.latency import delay_steps

    assert delay_steps(0.1, 20) == 2 and delay_steps(0.101, 20) == 3 and delay_steps(0.0, 20) == 0
    with pytest.raises(SystemExit):
        parse_args(["--policy", "expert", "--task", BUTTONS, "--latency-ms", "100"])
    assert "--latency-mode sim" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        parse_args(["--policy", "expert", "--task", BUTTONS, "--latency-mode", "sim", "--latency-ms", "-1"])
    cfg = parse_args(
        ["--policy", "expert", "--task", BUTTONS, "--latency-mode", "sim", "--latency-ms", "100"]
    )
    assert (cfg.latency_mode, cfg.latency_ms) == ("sim", 100.0)


@pytest.mark.slow
def test_sim_latency_slows_the_expert_in_a_real_evaluation(tmp_path):
    def run(name: str, **kw) -> dict:
        cfg = EvalConfig(
            policy="expert", tasks=[BUTTONS], episodes_per_task=2, backend="cpu", out=tmp_path / name, **kw
        )
        return evaluate(cfg)

    sync = run("sync")
    sim = run("sim", latency_mode="sim", latency_ms=100.0)
    assert sim["config"]["latency_mode"] == "sim" and sim["latency"]["sim_delay_steps"]["median"] == 2.0
    assert "sim_delay_steps" not in sync["latency"]
    # One action per 2 steps (the expert's chunk is 1): the chain takes longer, or does not finish.
    first = [e["subgoal_steps"][0] for e in sim["tasks"][BUTTONS]["per_episode"]]
    first_sync = [e["subgoal_steps"][0] for e in sync["tasks"][BUTTONS]["per_episode"]]
    assert all(s < 0 or s > f for s, f in zip(first, first_sync, strict=True))


class _ForesightOracle(BatchedPolicy):
    """Replays a recorded episode's actions; its foresight is the recorded future motion (x sign)."""

    predicts_foresight = True

    def __init__(self, num_envs: int, actions, motion, history: str, sign: float = 1.0):
        self.requirements = PolicyRequirements(
            obs="rgb", cameras=("base",), image_size=64, history=history, history_length=2, chunk=4
        )
        super().__init__(num_envs=num_envs)
        self.actions, self.motion, self.sign = torch.as_tensor(actions), torch.as_tensor(motion), sign
        g = self.motion.shape[-1]
        self.last_foresight_by_camera = {"base": torch.zeros(num_envs, 4, 2, g, g)}

    def predict_chunk(self, td, env_idx):
        t = int(td.get(("info", "elapsed_steps"))[env_idx[0]].reshape(-1)[0])
        steps = torch.arange(t, t + 4)
        acts = self.actions[steps.clamp(max=len(self.actions) - 1)]
        future = self.motion[(steps + 1).clamp(max=len(self.motion) - 1)]
        self.last_foresight_by_camera["base"][env_idx] = self.sign * future
        return acts[None].float()


@pytest.fixture(scope="module")
def recorded_press():
    """One short expert episode at 64 px (base camera) and its codec motion, as the loader sees it."""
    from hifvla_ms.evaluation.runner import run_task
    from hifvla_ms.motion import extract_video
    from hifvla_ms.policies import ExpertPolicy

    run = run_task(
        BUTTONS,
        [(0, 10000)],
        lambda n: ExpertPolicy(BUTTONS, n),
        1,
        backend="cpu",
        image_size=64,
        cameras=("base",),
        record=True,
        max_episode_steps=28,
    )
    rec = run.records[0]
    return rec.actions, extract_video(rec.rgb("base"))


@pytest.mark.slow
@pytest.mark.parametrize("history", ["motion", "none"])
def test_foresight_of_an_oracle_scores_zero_error(recorded_press, history, tmp_path):
    from hifvla_ms.evaluation.runner import run_task

    actions, motion = recorded_press

    def score(sign: float) -> dict:
        run = run_task(
            BUTTONS,
            [(0, 10000)],
            lambda n: _ForesightOracle(n, actions, motion, history, sign),
            1,
            backend="cpu",
            max_episode_steps=28,
        )
        return run.results[0].foresight

    oracle = score(1.0)
    # Queries at steps 0, 4, ..., 20 see their 4 future frames inside the 28 observed frames.
    assert oracle["predictions"] == 6 and oracle["moving_blocks"] > 0
    assert oracle["epe_moving_px"] < 1e-4 and oracle["epe_all_px"] < 1e-4
    assert oracle["cos_moving"] > 0.9999
    flipped = score(-1.0)  # the same motion pointing the wrong way: the score must say so
    assert flipped["cos_moving"] < -0.5 and flipped["epe_moving_px"] > 0.5


def test_foresight_pooling_report_and_plot(tmp_path):
    from hifvla_ms.evaluation.foresight import pool_foresight
    from hifvla_ms.evaluation.report import plot_foresight, write_report
    from hifvla_ms.evaluation.results import aggregate

    eps = [
        dict(
            seed_index=0,
            seed=1,
            success_once=False,
            success_at_end=False,
            subgoal_steps=[-1],
            num_subgoals=0,
            length=5,
            reason="timeout",
            foresight=dict(
                predictions=2, moving_blocks=10, blocks=40, epe_all_px=0.5, epe_moving_px=1.0, cos_moving=0.8
            ),
        ),
        dict(
            seed_index=1,
            seed=2,
            success_once=True,
            success_at_end=True,
            subgoal_steps=[3],
            num_subgoals=1,
            length=5,
            reason="success",
            foresight=dict(
                predictions=1, moving_blocks=30, blocks=40, epe_all_px=1.5, epe_moving_px=2.0, cos_moving=0.4
            ),
        ),
    ]
    pooled = pool_foresight([e["foresight"] for e in eps])
    assert pooled["epe_moving_px"] == pytest.approx(1.75)  # weighted by moving blocks: (10*1 + 30*2) / 40
    assert pooled["cos_moving"] == pytest.approx(0.5) and pooled["epe_all_px"] == pytest.approx(1.0)
    assert pool_foresight([{}, {}]) == {}
    tasks, overall = aggregate({"T-v1": eps})
    assert tasks["T-v1"]["foresight"] == pooled and overall["foresight"]["predictions"] == 3
    assert "foresight" not in aggregate({"T-v1": [{**e, "foresight": {}} for e in eps]})[0]["T-v1"]
    results = dict(
        config=dict(policy_id="hif"),
        tasks=tasks,
        overall=overall,
        latency=dict(p50_ms=1, p95_ms=1, p99_ms=1, calls=1, warmup_calls=0, motion_ms=0),
        throughput=dict(env_steps_per_s=1, episodes_per_min=1, wall_s=1),
    )
    assert plot_foresight(results, tmp_path / "foresight.png").stat().st_size > 0
    assert "| T-v1 | 3 | 1.750 | 1.000 | 0.500 |" in write_report(results, tmp_path).read_text()


def test_window_index_rule():
    from hifvla_ms.motion import frame_window_index, hindsight_window_index

    stream, pos, zero = hindsight_window_index([0, 2, 3, 7, 13], h=2, stride=3)
    assert stream.tolist() == [0, 2, 0, 1, 1]  # t mod S: the stream of frames S apart ending at t
    assert pos.tolist() == [[1, 1], [1, 1], [1, 1], [1, 2], [3, 4]]  # positions k-h+1..k, k = t // S
    assert zero.tolist() == [True, True, False, False, False]  # k = 0 is that stream's I-frame
    assert frame_window_index([0, 4, 10], h=2, stride=3).tolist() == [[0, 0], [0, 1], [4, 7]]
    # S = 1 is HiF-VLA's rule: grids of frames max(1, t-h+1)..t, frames t-h..t-1.
    assert hindsight_window_index([5], 3)[1].tolist() == [[3, 4, 5]]
    assert frame_window_index([5], 3).tolist() == [[2, 3, 4]]
    with pytest.raises(ValueError, match="stride"):
        hindsight_window_index([1], 2, stride=0)


@pytest.mark.slow
def test_strided_history_training_and_inference_windows_agree(tmp_path):
    """The loader (offline codec on each subsampled stream) and the supplier (streaming, per env)
    give the same windows on a real recorded episode."""
    from tensordict import TensorDict

    from hifvla_ms.data.loader import WindowDataset
    from hifvla_ms.policies.history import HistorySupplier

    evaluate(
        EvalConfig(
            policy="expert",
            tasks=[BUTTONS],
            episodes_per_task=1,
            num_envs=1,
            backend="cpu",
            out=tmp_path / "rec",
            record=True,
            image_size=64,
            max_episode_steps=30,
        )
    )
    h, stride = 2, 3
    ds = WindowDataset(tmp_path / "rec" / "rollouts", history=h, chunk=2, cameras=("base",), stride=stride)
    # The trainer passes the stride to the loader and into the model config the policy runs with.
    from hifvla_ms.policies.checkpoint import requirements_of
    from hifvla_ms.policies.models import HifConfig
    from hifvla_ms.train import parse_args as train_args
    from hifvla_ms.training.pipeline import TrainConfig, build_model, make_dataset

    tcfg = TrainConfig(data=[tmp_path / "rec" / "rollouts"], history=h, history_stride=stride, chunk=2)
    assert make_dataset(tcfg).stride == stride
    config = build_model(tcfg, ds).config
    assert HifConfig.from_dict(config.to_dict()).history_stride == stride
    assert requirements_of(config).history_stride == stride
    assert train_args(["--data", "d", "--out", "o", "--history-stride", "12"]).history_stride == 12
    frames = ds.episodes[0]["rgb"]["base"]
    suppliers = {
        kind: HistorySupplier(
            PolicyRequirements(
                obs="rgb",
                cameras=("base",),
                image_size=64,
                history=kind,
                history_length=h,
                history_stride=stride,
            ),
            num_envs=1,
        )
        for kind in ("motion", "frames")
    }
    moving = 0
    for t in range(len(ds)):
        td = TensorDict(
            {
                ("rgb", "base"): torch.from_numpy(frames[t][None]),
                ("info", "elapsed_steps"): torch.tensor([[t]]),
            },
            batch_size=[1],
        )
        for supplier in suppliers.values():
            supplier.update(td)
        window = ds[t]
        assert torch.equal(td["hindsight", "base"][0], window["hindsight", "base"]), f"hindsight at t={t}"
        assert torch.equal(td["frames", "base"][0], window["frames", "base"]), f"frames at t={t}"
        moving += int(window["hindsight", "base"].abs().sum() > 0)
    assert moving > len(ds) // 2  # the windows carry real motion, not zeros
    # The strided grids are the codec's motion between frames 3 apart, not the per-step grids.
    assert not torch.equal(
        ds[12]["hindsight", "base"],
        WindowDataset(tmp_path / "rec" / "rollouts", history=h, chunk=2, cameras=("base",))[12][
            "hindsight", "base"
        ],
    )


@pytest.fixture(scope="module")
def tiny_hif(tmp_path_factory):
    """An untrained, deterministic hif checkpoint (64 px, 2-step motion history, chunk 4)."""
    from hifvla_ms.policies.checkpoint import save_checkpoint
    from hifvla_ms.policies.models import HifConfig, HifPolicyModel, NormStats
    from hifvla_ms.policies.models.vocab import build_vocab

    vocab = build_vocab(["press the red button, then the green button, then the blue button"])
    cfg = HifConfig(image_size=64, motion_grid=4, history=2, chunk=4, vocab_size=len(vocab))
    torch.manual_seed(0)
    return save_checkpoint(
        tmp_path_factory.mktemp("ckpt") / "ckpt", HifPolicyModel(cfg, NormStats(vocab=vocab))
    )


@pytest.mark.slow
def test_hif_checkpoint_gets_foresight_scores_and_runs_under_sim_latency(tiny_hif, tmp_path):
    ckpt = tiny_hif
    res = evaluate(
        EvalConfig(
            policy=str(ckpt),
            tasks=[BUTTONS],
            episodes_per_task=1,
            num_envs=1,
            backend="cpu",
            out=tmp_path / "eval",
            max_episode_steps=24,
            latency_mode="sim",
            latency_ms=100.0,
        )
    )
    fs = res["tasks"][BUTTONS]["foresight"]
    assert fs["predictions"] >= 3 and fs["epe_all_px"] > 0  # untrained: scored, and not perfect
    assert res["tasks"][BUTTONS]["per_episode"][0]["foresight"]["predictions"] == fs["predictions"]
    assert res["latency"]["sim_delay_steps"]["median"] == 2.0
    assert (tmp_path / "eval" / "foresight.png").exists()
    assert "Foresight quality" in (tmp_path / "eval" / "report.md").read_text()


@pytest.mark.slow
def test_history_sweep_reports_success_under_each_rows_latency(tiny_hif, tmp_path):
    ckpt = tiny_hif
    from hifvla_ms.evaluation.latency import delay_steps
    from hifvla_ms.evaluation.pipeline import resolve_tasks
    from hifvla_ms.evaluation.sweep import run_sweep

    row = resolve_tasks(EvalConfig(tasks=[BUTTONS], episodes_per_task=1))[0]
    rows = run_sweep(
        str(ckpt), ["motion"], [0, 2], row, 1, 1, "cpu", 0, control_hz=20.0, max_episode_steps=12
    )
    for r in rows:
        assert r["success_sim_latency"] == 0.0  # an untrained net: the column is there and honest
        assert r["sim_delay_steps"] == delay_steps(r["p50_ms"] / 1000, 20.0) >= 1  # ceil(p50 x 20 Hz)


def test_an_expert_without_a_memoryless_view_is_refused():
    from hifvla_ms.experts.base import ScriptedExpert

    class Hidden(ScriptedExpert):
        TASK_ID = "Hidden-v1"

        def _act(self, priv):
            return torch.zeros(self.num_envs, 7)

    with pytest.raises(NotImplementedError, match="READS_ONLY_CURRENT_FRAME"):
        Hidden(num_envs=1, memoryless=True).act({"tcp_pose": torch.zeros(1, 7)})
    assert Hidden(num_envs=1).act({"tcp_pose": torch.zeros(1, 7)}).shape == (1, 7)  # with memory: fine


def _pose(x: float, y: float, z: float) -> list[float]:
    return [x, y, z, 1.0, 0.0, 0.0, 0.0]


def test_shell_game_memoryless_view_guesses_a_cup_and_reads_lifted_from_the_frame():
    expert = make_expert("ShellGame-v1", num_envs=3, memoryless=True)
    # env 0: all cups down, the cube under the cup at y=+0.15: the frame shows three like cups.
    # env 1: the cup at y=+0.15 is raised (in the hand), the cube still hidden under another cup.
    # env 2: the cube's cup stands 14 cm aside after the lift: the cube is in view, lifted done.
    cups = torch.tensor(
        [
            [*_pose(0.0, 0.15, 0.001), *_pose(0.0, -0.15, 0.001), *_pose(0.0, 0.0, 0.001)],
            [*_pose(0.0, -0.15, 0.001), *_pose(0.0, 0.0, 0.001), *_pose(0.0, 0.15, 0.1)],
            [*_pose(0.0, -0.15, 0.001), *_pose(-0.14, 0.0, 0.001), *_pose(0.0, 0.15, 0.001)],
        ]
    )
    target = torch.tensor([_pose(0.0, 0.15, 0.001), _pose(0.0, -0.15, 0.001), _pose(-0.14, 0.0, 0.001)])
    cube = torch.tensor([_pose(0.0, 0.15, 0.02), _pose(0.0, -0.15, 0.02), _pose(0.0, 0.0, 0.02)])
    priv = dict(
        cup_poses=cups,
        target_cup_pose=target,
        cube_pose=cube,
        cube_hidden=torch.tensor([[1.0], [1.0], [0.0]]),
        cube_uncovered=torch.tensor([[0.0], [0.0], [1.0]]),
        script_steps_left=torch.zeros(3, 1),
        cube_half_size=torch.full((3, 1), 0.02),
        subgoals=torch.tensor([[1.0, 0.0], [1.0, 0.0], [1.0, 0.0]]),  # the latch, which the view replaces
    )
    view = expert.memoryless_view(priv)
    assert view["target_cup_pose"][0, :3].tolist() == pytest.approx([0.0, 0.0, 0.001])  # the middle cup
    assert view["target_cup_pose"][1, :3].tolist() == pytest.approx([0.0, 0.15, 0.1])  # the raised cup
    assert torch.equal(view["target_cup_pose"][2], target[2])  # a visible cube: its cup is known
    assert view["cube_pose"][0, :3].tolist() == pytest.approx([0.0, 0.0, 0.02])  # under the guess
    assert torch.equal(view["cube_pose"][2], cube[2])
    assert view["subgoals"].tolist() == [[0.0, 0.0], [0.0, 0.0], [1.0, 0.0]]
    # While the task still shuffles, nothing counts as lifted, whatever the frame shows.
    shuffling = expert.memoryless_view({**priv, "script_steps_left": torch.ones(3, 1)})
    assert shuffling["subgoals"][:, 0].tolist() == [0.0, 0.0, 0.0]
