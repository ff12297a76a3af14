"""Run in the openpi-client tool venv: the error paths an openpi client sees on our server.

usage: client_errors.py PORT KEY   (the server requires API key KEY)
Prints one JSON line: what the client got with no key, a wrong key, the right key and a bad
observation (openpi's client raises on the text frame; the close code comes after it).
"""

import json
import sys

from openpi_client.websocket_client_policy import WebsocketClientPolicy

port, key = int(sys.argv[1]), sys.argv[2]
out = {}
for name, given in (("no_key", None), ("wrong_key", "nope")):
    try:
        WebsocketClientPolicy("127.0.0.1", port, api_key=given)
        out[name] = "connected"
    except Exception as exc:  # websockets' InvalidStatus: HTTP 401 before the handshake
        out[name] = f"{type(exc).__name__}: {exc} | {exc.response.body.decode()}"
client = WebsocketClientPolicy("127.0.0.1", port, api_key=key)
out["metadata_protocol"] = client.get_server_metadata()["protocol"]
try:
    client.infer({"prompt": "press the red button", "unexpected": 1.0})
    out["bad_observation"] = "no error"
except RuntimeError as exc:
    out["bad_observation"] = str(exc)
try:
    client._ws.recv(timeout=5)
except Exception as exc:  # ConnectionClosedError: the server closed with 1011 after the text frame
    out["close_code"] = exc.rcvd.code if exc.rcvd is not None else None
print(json.dumps(out))
