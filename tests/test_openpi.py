"""openpi's policy protocol both ways, with the real `openpi-client` (run in a tool venv):
openpi's `WebsocketClientPolicy` drives our server, and our evaluator evaluates an openpi server.
Plus every error, limit and API-key path of the server."""

from __future__ import annotations

import json
import urllib.error
import urllib.request

import numpy as np
import pytest
import torch
from openpi_tools import openpi_python, run_script, start_script
from tensordict import NonTensorStack, TensorDict

from hifvla_ms.eval import parse_args
from hifvla_ms.evaluation.pipeline import EvalConfig, evaluate
from hifvla_ms.evaluation.server import PolicyServer, ServerLimits
from hifvla_ms.policies.checkpoint import CheckpointPolicy, load_checkpoint
from hifvla_ms.policies.client import RemotePolicy, load_obs_map
from hifvla_ms.policies.history import HistorySupplier
from hifvla_ms.policies.protocol import RemotePolicyError, packb, unpackb
from hifvla_ms.policies.registry import policy_builder

BUTTONS = "PressButtonsInOrder-v1"
PROMPT = "press the red button, then the green button, then the blue button"


@pytest.fixture(scope="module")
def hif_checkpoint(tmp_path_factory):
    """A hif checkpoint trained for a few steps on synthetic windows (64 px, 2-step motion, chunk 4)."""
    from hifvla_ms.training.pipeline import TrainConfig, train
    from hifvla_ms.training.synthetic import TINY_MODEL, SyntheticWindows

    out = tmp_path_factory.mktemp("hif") / "run"
    data = SyntheticWindows(num_windows=8, image_size=64, history=2, chunk=4)
    cfg = TrainConfig(
        out=out, model="hif", history=2, chunk=4, steps=3, batch_size=4, log_every=1,
        ckpt_every=1000, model_overrides=dict(TINY_MODEL), seed=0,
    )  # fmt: skip
    train(cfg, dataset=data)
    return out / "ckpt"


def _moving_frames(steps: int, size: int = 64) -> np.ndarray:
    """A random texture sliding 3 px right per step: motion the codec can see."""
    texture = np.random.default_rng(0).integers(0, 256, (size, size + 3 * steps, 3), dtype=np.uint8)
    return np.stack([texture[:, 3 * (steps - t) : 3 * (steps - t) + size] for t in range(steps)])


def test_openpi_client_drives_our_server_with_server_side_history(hif_checkpoint, tmp_path):
    steps = 4
    rng = np.random.default_rng(1)
    obs = {
        "rgb/base": _moving_frames(steps),
        "agent/qpos": rng.standard_normal((steps, 9)).astype(np.float32),
        "agent/qvel": rng.standard_normal((steps, 9)).astype(np.float32),
        "extra/tcp_pose": rng.standard_normal((steps, 7)).astype(np.float32),
    }
    np.savez(tmp_path / "obs.npz", prompt=PROMPT, **{k.replace("/", "__"): v for k, v in obs.items()})
    server = PolicyServer(policy_builder(str(hif_checkpoint)), port=0).start()
    try:
        run_script("drive_server.py", str(server.port), str(tmp_path / "obs.npz"), str(tmp_path / "out.json"))
    finally:
        server.stop()
    got = json.loads((tmp_path / "out.json").read_text())
    assert got["observation_keys"] == {
        "rgb/base": {"shape": [64, 64, 3], "dtype": "uint8"},
        "agent/qpos": {"shape": [9], "dtype": "float32"},
        "agent/qvel": {"shape": [9], "dtype": "float32"},
        "extra/tcp_pose": {"shape": [7], "dtype": "float32"},
    }
    assert got["prompt_key"] == "prompt" and got["action_horizon"] == 4
    assert got["dtype"] == "float32" and {"infer_ms", "history_ms"} <= set(got["timing_keys"])
    episode = np.array(got["episode"])
    assert episode.shape == (steps, 4, 7)

    # The evaluator's own pieces on the same frames: HistorySupplier (streaming codec motion) + policy
    policy = CheckpointPolicy(load_checkpoint(hif_checkpoint), 1)
    history = HistorySupplier(policy.requirements, 1)
    expected = []
    for t in range(steps):
        td = TensorDict({tuple(k.split("/")): torch.from_numpy(v[t])[None] for k, v in obs.items()}, [1])
        td.set(("info", "elapsed_steps"), torch.tensor([t], dtype=torch.int32))
        td.set("instruction", NonTensorStack(PROMPT, batch_size=[1]))
        history.update(td)
        assert t == 0 or td.get(("hindsight", "base")).abs().sum() > 0  # the codec saw the slide
        with torch.no_grad():
            expected.append(policy.predict_chunk(td, torch.zeros(1, dtype=torch.long))[0].numpy())
    np.testing.assert_allclose(episode, np.stack(expected), atol=1e-5)

    # Same last observation as a new episode ("reset": true, or a new connection): no history, so
    # the actions differ from the ones computed with this episode's motion.
    np.testing.assert_allclose(got["reset"], got["fresh"], atol=1e-6)
    assert np.abs(np.array(got["reset"]) - episode[-1]).max() > 1e-4


def test_openpi_client_errors_and_api_key(tmp_path):
    server = PolicyServer(
        policy_builder(str(_tiny_ckpt(tmp_path))), port=0, limits=ServerLimits(api_key="s3cret")
    ).start()
    try:
        got = json.loads(run_script("client_errors.py", str(server.port), "s3cret").stdout)
        with urllib.request.urlopen(f"http://127.0.0.1:{server.port}/healthz", timeout=5) as r:
            assert r.status == 200  # health checks need no key
        with pytest.raises(RemotePolicyError, match="HTTP 401.*Api-Key"):
            RemotePolicy(f"ws://127.0.0.1:{server.port}", 1)
        RemotePolicy(f"ws://127.0.0.1:{server.port}", 1, api_key="s3cret").close()
    finally:
        server.stop()
    for case in ("no_key", "wrong_key"):
        assert "401" in got[case] and "Authorization: Api-Key KEY" in got[case], got
    assert got["metadata_protocol"] == "hifvla-ms/1"
    assert "the observation lacks 'rgb/base'" in got["bad_observation"], got
    assert got["close_code"] == 1011


def _tiny_ckpt(tmp_path):
    from hifvla_ms.policies.checkpoint import save_checkpoint
    from hifvla_ms.policies.models import HifPolicyModel, MarkovConfig, NormStats
    from hifvla_ms.training.synthetic import TINY_MODEL

    cfg = MarkovConfig(image_size=32, motion_grid=2, chunk=2, **TINY_MODEL)
    return save_checkpoint(tmp_path / "ckpt", HifPolicyModel(cfg, NormStats(vocab=["<pad>", "<unk>"])))


def _batched(ws, **overrides) -> dict:
    msg = dict(session="s", num_envs=2, env_ids=[0], reset=[True], obs={}, instruction=[""])
    ws.send(packb({**msg, **overrides}))
    return unpackb(ws.recv(timeout=10))


def test_server_limits_each_have_a_clear_error(tmp_path, monkeypatch):
    from websockets.sync.client import connect

    import hifvla_ms.policies.checkpoint as checkpoint

    loads = []
    real_load = checkpoint.load_checkpoint
    monkeypatch.setattr(checkpoint, "load_checkpoint", lambda *a, **k: loads.append(a) or real_load(*a, **k))
    limits = ServerLimits(max_num_envs=8, max_sessions_per_connection=2, max_connections=2)
    server = PolicyServer(policy_builder("random"), port=0, limits=limits).start()
    try:
        with connect(f"ws://127.0.0.1:{server.port}") as ws:
            meta = unpackb(ws.recv(timeout=10))
            assert meta["max_num_envs"] == 8
            assert "actions" in _batched(ws)
            assert "--max-num-envs" in _batched(ws, num_envs=9)["error"]
            assert "env_ids must be distinct and in 0..1" in _batched(ws, env_ids=[2])["error"]
            assert (
                "env_ids must be distinct"
                in _batched(ws, env_ids=[0, 0], reset=[1, 1], instruction=["", ""])["error"]
            )
            assert "actions" in _batched(ws, session="t")
            assert "--max-sessions-per-connection" in _batched(ws, session="u")["error"]
            assert "actions" in _batched(ws, session="s")  # known sessions still work
            with connect(f"ws://127.0.0.1:{server.port}") as second:
                second.recv(timeout=10)
                with pytest.raises(RemotePolicyError, match="server busy: 2 connections.*--max-connections"):
                    RemotePolicy(f"ws://127.0.0.1:{server.port}", 1)
    finally:
        server.stop()
    # A checkpoint is read once, however many sessions the server opens.
    build = policy_builder(str(_tiny_ckpt(tmp_path)))
    policies = [build(n) for n in (1, 2, 4)]
    assert len(loads) == 1 and policies[0].model is policies[2].model


def _evaluate_toy_server(tmp_path, mode: str, **cfg) -> tuple[dict, list[dict], int]:
    """Evaluate tests/openpi_scripts/toy_openpi_server.py in MODE: (results, its request log, port)."""
    openpi_python()
    log = tmp_path / "requests.jsonl"
    server = start_script("toy_openpi_server.py", str(log), mode)
    try:
        port = int(server.stdout.readline())
        config = EvalConfig(
            policy=f"openpi://127.0.0.1:{port}", tasks=[BUTTONS], backend="cpu", image_size=64,
            out=tmp_path / mode, **cfg,
        )  # fmt: skip
        results = evaluate(config)
    finally:
        server.kill()
        server.wait()
    return results, [json.loads(x) for x in log.read_text().splitlines()], port


def test_evaluator_runs_an_openpi_server(tmp_path):
    results, requests, port = _evaluate_toy_server(
        tmp_path, "good", episodes_per_task=2, num_envs=2, max_episode_steps=6, replan_steps=2
    )
    assert len({r["conn"] for r in requests}) == 2  # one connection per env
    assert len(requests) == 2 * 3  # 6 steps, 2 actions per request, 2 envs
    episodes = results["tasks"][BUTTONS]["per_episode"]
    assert {r["prompt"] for r in requests} == {e["instruction"] for e in episodes}
    for r in requests:
        assert r["keys"] == {
            "observation/image": [[224, 224, 3], "uint8"],
            "observation/wrist_image": [[224, 224, 3], "uint8"],
            "observation/state": [[9], "float32"],
        }
        assert r["other"] == []  # nothing but openpi's LIBERO keys (no reset flag for a stateless server)
    assert all(e["reason"] == "timeout" and e["length"] == 6 for e in episodes)
    saved = json.loads((tmp_path / "good" / "results.json").read_text())
    assert saved["config"]["policy_id"] == f"openpi://127.0.0.1:{port}"
    # Provenance: the server's own metadata is the policy's identity, in results.json and report.md.
    assert saved["config"]["policy_metadata"] == {"policy_name": "toy-openpi", "mode": "good"}
    assert '"policy_name": "toy-openpi"' in (tmp_path / "good" / "report.md").read_text()


def test_evaluator_queries_its_envs_concurrently(tmp_path):
    """One connection per env, and the N requests of a round go out together: a server that takes
    0.5 s per reply sees the three envs' first requests within much less than 2 x 0.5 s."""
    _, requests, _ = _evaluate_toy_server(
        tmp_path, "slow", episodes_per_task=3, num_envs=3, max_episode_steps=2, replan_steps=1
    )
    first = [min(r["t"] for r in requests if r["conn"] == c) for c in {r["conn"] for r in requests}]
    assert len(first) == 3
    assert max(first) - min(first) < 0.4, f"first requests spread over {max(first) - min(first):.2f} s"


def test_evaluator_speaks_openpis_droid_layout(tmp_path):
    results, requests, _ = _evaluate_toy_server(
        tmp_path, "good", episodes_per_task=1, num_envs=1, max_episode_steps=4, obs_map="droid"
    )
    assert requests and all(
        r["keys"]
        == {
            "observation/exterior_image_1_left": [[224, 224, 3], "uint8"],
            "observation/wrist_image_left": [[224, 224, 3], "uint8"],
            "observation/joint_position": [[7], "float32"],
            "observation/gripper_position": [[1], "float32"],
        }
        for r in requests
    )
    assert requests[0]["prompt"] == results["tasks"][BUTTONS]["per_episode"][0]["instruction"]


def test_evaluator_reports_openpi_server_errors_per_env(tmp_path):
    results, _, _ = _evaluate_toy_server(
        tmp_path, "faulty", episodes_per_task=3, num_envs=3, max_episode_steps=8
    )
    details = sorted(e["detail"] for e in results["tasks"][BUTTONS]["per_episode"])
    assert all(e["reason"] == "policy_error" for e in results["tasks"][BUTTONS]["per_episode"])
    assert "returned actions of shape [5, 8], expected [H, 7]" in details[1]
    assert "non-finite" in details[1] or "non-finite" in details[2]
    failed = [e for e in results["tasks"][BUTTONS]["per_episode"] if "reported" in e["detail"]]
    assert failed and "toy failure: the model ran out of memory" in failed[0]["detail"]  # its text frame
    assert failed[0]["length"] == 5  # without --replan-steps all H = 5 actions ran before asking again
    assert "toy failure" in (tmp_path / "faulty" / "report.md").read_text()


def test_obs_map_and_flag_errors(tmp_path, capsys):
    bad = tmp_path / "bad.toml"
    bad.write_text('[keys."observation/image"]\nsource = "privileged/button_pos"\n')
    with pytest.raises(ValueError, match="must be one of our keys"):
        load_obs_map(bad)
    with pytest.raises(FileNotFoundError, match="shipped: libero, droid"):
        load_obs_map("no_such_map")
    assert load_obs_map("droid").cameras == ("base", "hand")
    for argv, needle in (
        (["--obs-map", "no_such_map"], "shipped: libero, droid"),
        (["--replan-steps", "0"], "--replan-steps must be >= 1"),
    ):
        with pytest.raises(SystemExit) as exc:
            parse_args(["--policy", "openpi://127.0.0.1:1", "--task", BUTTONS, *argv])
        assert exc.value.code == 2 and needle in capsys.readouterr().err


def test_serve_cli_rejects_bad_limits(capsys):
    from hifvla_ms.serve import main

    with pytest.raises(SystemExit) as exc:
        main(["--policy", "random", "--max-connections", "0"])
    assert exc.value.code == 2 and "--max-connections" in capsys.readouterr().err
    assert main(["--policy", "/no/such/ckpt"]) == 2
    assert "unknown policy '/no/such/ckpt'" in capsys.readouterr().err


def test_healthz_without_a_key():
    server = PolicyServer(policy_builder("random"), port=0).start()
    try:
        with urllib.request.urlopen(f"http://127.0.0.1:{server.port}/healthz", timeout=5) as r:
            assert r.status == 200 and r.read() == b"OK\n"
        with pytest.raises(urllib.error.HTTPError):  # a plain GET elsewhere is not a websocket upgrade
            urllib.request.urlopen(f"http://127.0.0.1:{server.port}/", timeout=5)
    finally:
        server.stop()
