"""Evaluation and collection on a local Ray instance (2 CPUs): layout invariance, a killed shard
retried, infra errors, a collection with distinct seeds.

One Ray instance serves the module (Ray start-up costs seconds on 2 cores).
"""

from __future__ import annotations

import pytest

ray = pytest.importorskip("ray", reason="Ray is the optional extra hifvla-ms[ray]")

from hifvla_ms.evaluation.durable import EPISODES_FILE, read_jsonl  # noqa: E402
from hifvla_ms.evaluation.pipeline import EvalConfig, evaluate  # noqa: E402
from hifvla_ms.evaluation.ray_shards import ACTOR_PREFIX  # noqa: E402
from hifvla_ms.evaluation.results import merge_results  # noqa: E402

BUTTONS = "PressButtonsInOrder-v1"
EPISODES = 4

pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def local_ray():
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False)
    yield ray
    ray.shutdown()


def _cfg(out, **kw) -> EvalConfig:
    return EvalConfig(
        **{
            "policy": "expert",
            "tasks": [BUTTONS],
            "episodes_per_task": EPISODES,
            "num_envs": 1,
            "backend": "cpu",
            "out": out,
            **kw,
        }
    )


def _episodes(results: dict) -> list[dict]:
    return results["tasks"][BUTTONS]["per_episode"]


def _kill_one_shard(no_restart: bool):
    """An on_episode_done hook that ray.kills one shard actor after the first finished episode."""
    state = {"killed": None}

    def hook(_res) -> None:
        if state["killed"] is None:
            name = sorted(n for n in ray.util.list_named_actors() if n.startswith(ACTOR_PREFIX))[-1]
            ray.kill(ray.get_actor(name), no_restart=no_restart)
            state["killed"] = name

    return hook, state


def test_layout_invariance_local_by_hand_and_ray(local_ray, tmp_path):
    """Ray adds no difference of its own: 1 shard equals the in-process run, 2 shards equal the same
    split run by hand with --shard. (Across shard counts physx_cpu itself may move a subgoal step by
    one: a worker that ran other episodes first drifts slightly, as ManiSkill's maintainers note for
    its determinism; `--exact-reset` removes that, next test.)"""
    local = evaluate(_cfg(tmp_path / "local"))
    for i in range(2):
        evaluate(_cfg(tmp_path / f"hand{i}", shard=(i, 2)))
    by_hand = merge_results([tmp_path / "hand0", tmp_path / "hand1"])
    one = evaluate(_cfg(tmp_path / "ray1", ray="local", ray_shards=1))
    two = evaluate(_cfg(tmp_path / "ray2", ray="local", ray_shards=2))
    assert [e["seed"] for e in _episodes(local)] == [10000 + i for i in range(EPISODES)]
    assert _episodes(one) == _episodes(local) and one["overall"] == local["overall"]
    assert _episodes(two) == _episodes(by_hand) and two["overall"] == by_hand["overall"]
    for a, b in zip(_episodes(two), _episodes(local), strict=True):  # same units, same outcome class
        assert (a["seed"], a["reason"], a["num_subgoals"]) == (b["seed"], b["reason"], b["num_subgoals"])
    assert two["config"]["ray"] == dict(address="local", shards=2, retries=1)
    (node,) = two["throughput"]["per_node"].values()  # one machine: one node, all episodes
    assert node["episodes"] == EPISODES and node["episodes_per_min"] > 0


def test_with_exact_reset_results_do_not_depend_on_the_layout(local_ray, tmp_path):
    """With `--exact-reset` (a fresh PhysX scene per episode) a seed's episode no longer depends on
    what its worker ran before: in-process on 1 env (4 episodes in a row), on 2 envs, and on Ray with
    2 shards (2 episodes each) give identical per-episode records, subgoal steps included."""
    local = evaluate(_cfg(tmp_path / "local", exact_reset=True))
    wide = evaluate(_cfg(tmp_path / "wide", exact_reset=True, num_envs=2))
    two = evaluate(_cfg(tmp_path / "ray2", exact_reset=True, ray="local", ray_shards=2))
    assert [e["seed"] for e in _episodes(local)] == [10000 + i for i in range(EPISODES)]
    assert _episodes(wide) == _episodes(local)
    assert _episodes(two) == _episodes(local) and two["overall"] == local["overall"]


def test_killed_shard_is_retried_and_the_run_completes(local_ray, tmp_path):
    reference = evaluate(_cfg(tmp_path / "ref", episodes_per_task=6, max_episode_steps=40))
    hook, state = _kill_one_shard(no_restart=False)
    res = evaluate(
        _cfg(tmp_path / "killed", episodes_per_task=6, max_episode_steps=40, ray="local", ray_shards=2),
        on_episode_done=hook,
    )
    assert state["killed"] and res["throughput"]["shard_retries"] == 1
    eps = _episodes(res)
    assert [e["seed"] for e in eps] == [e["seed"] for e in _episodes(reference)]  # every episode
    assert not [e for e in eps if e["reason"] == "infra_error"], eps
    assert [e["num_subgoals"] for e in eps] == [e["num_subgoals"] for e in _episodes(reference)]
    lines = read_jsonl(tmp_path / "killed" / EPISODES_FILE)
    assert sorted(e["seed_index"] for e in lines) == list(range(6))  # no unit recorded twice


def test_shard_that_fails_again_is_reported_as_infra_error_and_resume_reruns_it(local_ray, tmp_path):
    out = tmp_path / "lost"
    cfg = _cfg(out, episodes_per_task=6, max_episode_steps=40, ray="local", ray_shards=2, ray_retries=1)
    hook, _ = _kill_one_shard(no_restart=True)  # the actor never comes back: the retry fails too
    res = evaluate(cfg, on_episode_done=hook)
    eps = _episodes(res)
    lost = [e for e in eps if e["reason"] == "infra_error"]
    assert len(eps) == 6 and lost and all("shard" in e["detail"] for e in lost)
    assert res["tasks"][BUTTONS]["failures"]["infra_error"] == len(lost)
    resumed = evaluate(_cfg(out, episodes_per_task=6, max_episode_steps=40, resume=True))
    assert all(e["reason"] != "infra_error" for e in _episodes(resumed))
    assert len(read_jsonl(out / EPISODES_FILE)) == 6 + len(lost)  # only the lost units ran again


def test_collect_on_ray_writes_one_dataset_with_distinct_seeds(local_ray, tmp_path):
    import json

    from hifvla_ms.collection import CollectConfig, collect
    from hifvla_ms.data import validate_dataset

    out = tmp_path / "data"
    cfg = CollectConfig(
        tasks=[BUTTONS],
        episodes_per_task=4,
        num_envs=1,
        backend="cpu",
        obs="state",
        motion="none",
        seed=0,
        out=out,
    )
    summary = collect(CollectConfig(**{**cfg.__dict__, "ray": "local", "ray_shards": 2}))
    task = summary["tasks"][BUTTONS]
    assert task["episodes"] == 4 and sum(task["per_node"].values()) == task["attempts"]
    assert validate_dataset(out) == ([], [])
    seeds = [e["episode_seed"] for e in json.loads((out / f"{BUTTONS}.json").read_text())["episodes"]]
    assert len(set(seeds)) == 4  # no seed recorded twice across the shards
    assert not list((out / ".shards" / BUTTONS).glob("seed_*.h5"))  # one consolidation absorbed them all


def test_an_openpi_server_on_ray_gets_the_obs_map_and_replan_steps(local_ray, tmp_path):
    """A Ray shard builds the openpi:// policy with the run's --obs-map and --replan-steps (it used
    to fall back to the LIBERO map and all H actions)."""
    import json

    from openpi_tools import openpi_python, start_script

    openpi_python()
    log = tmp_path / "requests.jsonl"
    server = start_script("toy_openpi_server.py", str(log), "good")
    try:
        port = int(server.stdout.readline())
        cfg = _cfg(
            tmp_path / "ray", policy=f"openpi://127.0.0.1:{port}", episodes_per_task=2,
            max_episode_steps=4, image_size=64, obs_map="droid", replan_steps=2, ray="local", ray_shards=1,
        )  # fmt: skip
        results = evaluate(cfg)
    finally:
        server.kill()
        server.wait()
    requests = [json.loads(x) for x in log.read_text().splitlines()]
    assert len(_episodes(results)) == 2
    assert len(requests) == 2 * 2  # 4 steps at 2 actions per reply, 2 episodes
    assert all("observation/exterior_image_1_left" in r["keys"] for r in requests)  # DROID's keys
    assert results["config"]["policy_metadata"] == {"policy_name": "toy-openpi", "mode": "good"}
