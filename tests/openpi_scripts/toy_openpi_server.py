"""Run in the openpi-client tool venv: a minimal openpi-protocol policy server built from
openpi-client's own msgpack_numpy, as openpi's WebsocketPolicyServer behaves: metadata first, one
unbatched observation per message, `{"actions": [H, A], "server_timing": ...}` back, and an error
as a text frame followed by a close with code 1011.

usage: toy_openpi_server.py LOG.jsonl MODE     (prints its port, then serves until killed)
MODE good: every connection answers zeros [5, 7].
MODE faulty: connection 0 fails on its 2nd request (text frame "toy failure: ..." + 1011),
connection 1 answers shape [5, 8], connection 2 answers NaN; later connections answer zeros.
MODE slow: as good, but each reply takes SLOW_S (a model's inference time), to see concurrency.
Every request is logged as {"conn", "keys": {key: [shape, dtype]}, "prompt", "t": arrival time}.
"""

import itertools
import json
import sys
import threading
import time

import numpy as np
from openpi_client import msgpack_numpy
from websockets.sync.server import serve

log_path, mode = sys.argv[1], sys.argv[2]
counter = itertools.count()
lock = threading.Lock()
H = 5
SLOW_S = 0.5


def handler(ws):
    conn = next(counter)
    ws.send(msgpack_numpy.packb({"policy_name": "toy-openpi", "mode": mode}))
    for n, raw in enumerate(ws):
        obs = msgpack_numpy.unpackb(raw)
        entry = {
            "conn": conn,
            "keys": {k: [list(v.shape), str(v.dtype)] for k, v in obs.items() if isinstance(v, np.ndarray)},
            "prompt": obs.get("prompt"),
            "other": sorted(k for k, v in obs.items() if not isinstance(v, np.ndarray) and k != "prompt"),
            "t": time.time(),
        }
        with lock, open(log_path, "a") as fh:
            fh.write(json.dumps(entry) + "\n")
        actions = np.zeros((H, 7), np.float32)
        if mode == "slow":
            time.sleep(SLOW_S)
        if mode == "faulty" and conn == 0 and n == 1:
            ws.send("Traceback (most recent call last):\n  ...\ntoy failure: the model ran out of memory")
            ws.close(1011, "Internal server error")
            return
        if mode == "faulty" and conn == 1:
            actions = np.zeros((H, 8), np.float32)
        if mode == "faulty" and conn == 2:
            actions[:] = np.nan
        ws.send(msgpack_numpy.packb({"actions": actions, "server_timing": {"infer_ms": 0.1}}))


with serve(handler, "127.0.0.1", 0, compression=None, max_size=None) as server:
    print(server.socket.getsockname()[1], flush=True)
    server.serve_forever()
