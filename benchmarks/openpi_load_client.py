"""Load generator for benchmarks/openpi_server.py; runs in the openpi-client tool venv.

    python benchmarks/openpi_load_client.py --port P --mode openpi|batched --clients C --seconds S

openpi: C threads, each with openpi's own `WebsocketClientPolicy` on its own connection, sending
one observation (the server's `observation_keys`, a sliding texture) per request back to back.
batched: one connection sending our batched requests of C envs (`hifvla-ms/1`), with the motion
history the client would compute sent as an array (its cost is not counted here).
Prints one JSON line: per-request latencies (ms) after warm-up, requests, observations, wall time.
"""

import argparse
import json
import threading
import time

import numpy as np
from openpi_client import msgpack_numpy
from openpi_client.websocket_client_policy import WebsocketClientPolicy
from websockets.sync.client import connect

PROMPT = "press the red button, then the green button, then the blue button"
WARMUP = 3


def frames(size: int, n: int = 32) -> np.ndarray:
    tex = np.random.default_rng(0).integers(0, 256, (size, size + 2 * n, 3), dtype=np.uint8)
    return np.stack([tex[:, 2 * t : 2 * t + size] for t in range(n)])


def observation(meta: dict, clip: np.ndarray, t: int) -> dict:
    obs = {}
    for key, spec in meta["observation_keys"].items():
        if key.startswith("rgb/"):
            obs[key] = clip[t % len(clip)]
        else:
            obs[key] = np.full(spec["shape"], 0.01 * (t % 7), np.float32)
    obs[meta["prompt_key"]] = PROMPT
    return obs


def run_openpi(port: int, clients: int, seconds: float) -> dict:
    policies = [WebsocketClientPolicy("127.0.0.1", port) for _ in range(clients)]
    meta = policies[0].get_server_metadata()
    clip = frames(meta["requirements"]["image_size"])
    lat: list[list[float]] = [[] for _ in range(clients)]
    start = threading.Barrier(clients + 1)
    stop = [0.0]

    def worker(i: int) -> None:
        for t in range(WARMUP):
            policies[i].infer(observation(meta, clip, t))
        start.wait()
        t = WARMUP
        while time.perf_counter() < stop[0] or stop[0] == 0.0:
            t0 = time.perf_counter()
            policies[i].infer(observation(meta, clip, t))
            lat[i].append((time.perf_counter() - t0) * 1000)
            t += 1

    threads = [threading.Thread(target=worker, args=(i,)) for i in range(clients)]
    for th in threads:
        th.start()
    start.wait()
    t_begin = time.perf_counter()
    stop[0] = t_begin + seconds
    for th in threads:
        th.join()
    wall = time.perf_counter() - t_begin
    flat = [x for row in lat for x in row]
    return dict(latencies_ms=flat, requests=len(flat), observations=len(flat), wall_s=wall)


def run_batched(port: int, clients: int, seconds: float) -> dict:
    ws = connect(f"ws://127.0.0.1:{port}", compression=None, max_size=None)
    meta = msgpack_numpy.unpackb(ws.recv())
    req = meta["requirements"]
    size, h = req["image_size"], req["history_length"]
    grid = size // 16
    clip = frames(size)

    def message(t: int) -> dict:
        single = observation(meta, clip, t)
        obs = {k: np.stack([v] * clients) for k, v in single.items() if isinstance(v, np.ndarray)}
        obs["info/elapsed_steps"] = np.full(clients, t, np.int32)
        if req["history"] == "motion":
            for cam in req["cameras"]:
                obs[f"hindsight/{cam}"] = np.full((clients, h, 2, grid, grid), 0.1, np.float32)
        msg = dict(
            session="bench", num_envs=clients, env_ids=list(range(clients)), reset=[t == 0] * clients,
            obs=obs, instruction=[PROMPT] * clients,
        )  # fmt: skip
        return msg

    for t in range(WARMUP):
        ws.send(msgpack_numpy.packb(message(t)))
        ws.recv()
    lat, t = [], WARMUP
    t_begin = time.perf_counter()
    while time.perf_counter() < t_begin + seconds:
        msg = message(t)
        t0 = time.perf_counter()  # from packing, as WebsocketClientPolicy.infer packs inside its call
        ws.send(msgpack_numpy.packb(msg))
        reply = msgpack_numpy.unpackb(ws.recv())
        lat.append((time.perf_counter() - t0) * 1000)
        assert reply["actions"].shape[0] == clients, reply
        t += 1
    wall = time.perf_counter() - t_begin
    ws.close()
    return dict(latencies_ms=lat, requests=len(lat), observations=len(lat) * clients, wall_s=wall)


if __name__ == "__main__":
    p = argparse.ArgumentParser()
    p.add_argument("--port", type=int, required=True)
    p.add_argument("--mode", choices=("openpi", "batched"), required=True)
    p.add_argument("--clients", type=int, required=True)
    p.add_argument("--seconds", type=float, default=8.0)
    a = p.parse_args()
    run = run_openpi if a.mode == "openpi" else run_batched
    print(json.dumps(run(a.port, a.clients, a.seconds)))
