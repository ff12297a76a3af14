"""Run in the openpi-client tool venv: drive our server with openpi's own WebsocketClientPolicy.

usage: drive_server.py PORT OBS.npz OUT.json
OBS.npz holds, per observation key K of the server's metadata, an array "K" with "/" written "__"
([T, ...]), and "prompt". Writes the actions of the T steps of one episode, then of its last
observation sent again as a new episode (once with "reset": true, once on a new connection).
"""

import json
import sys

import numpy as np
from openpi_client.websocket_client_policy import WebsocketClientPolicy

port, obs_path, out_path = int(sys.argv[1]), sys.argv[2], sys.argv[3]
data = np.load(obs_path)
client = WebsocketClientPolicy("127.0.0.1", port)
meta = client.get_server_metadata()
keys = list(meta["observation_keys"])
steps = len(data[keys[0].replace("/", "__")])


def obs(t):
    out = {k: data[k.replace("/", "__")][t] for k in keys}
    out[meta["prompt_key"]] = str(data["prompt"])
    return out


replies = [client.infer(obs(t)) for t in range(steps)]
again = client.infer({**obs(steps - 1), "reset": True})
fresh = WebsocketClientPolicy("127.0.0.1", port).infer(obs(steps - 1))
result = dict(
    observation_keys=meta["observation_keys"],
    prompt_key=meta["prompt_key"],
    action_horizon=meta["action_horizon"],
    episode=[r["actions"].tolist() for r in replies],
    dtype=str(replies[0]["actions"].dtype),
    timing_keys=sorted(replies[0]["server_timing"]) + sorted(replies[0]["policy_timing"]),
    reset=again["actions"].tolist(),
    fresh=fresh["actions"].tolist(),
)
with open(out_path, "w") as fh:
    json.dump(result, fh)
