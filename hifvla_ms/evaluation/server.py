"""`PolicyServer`: serve a `BatchedPolicy` to our evaluator and to any openpi client.

Wire format and request kinds: `hifvla_ms.policies.protocol`. Invariants:

* One `make_policy(n)` instance per (connection, session, num_envs) for batched requests, and one
  `make_policy(1)` per connection for single-observation (openpi) requests; `make_policy` is
  expected to reuse loaded weights (`hifvla_ms.policies.registry.policy_builder` does), so a new
  session never reloads a checkpoint.
* Single-observation requests: the server owns the episode. It counts steps, and a policy that
  needs motion or frame history gets it from a `HistorySupplier` fed with the images of successive
  requests on that connection (streaming codec motion, as the evaluator computes it). A new
  connection, or `"reset": true`, starts a new episode.
* Errors: batched requests get `{"error": str}` and the connection stays open; single-observation
  requests (and undecodable messages) get a text frame with the message and a close with code 1011,
  as openpi's server does, so an openpi client raises instead of reading a reply without actions.
* Limits, each with an error that names the flag: `num_envs` (`--max-num-envs`), `env_ids` in
  range and unique, sessions per connection (`--max-sessions-per-connection`), open connections
  (`--max-connections`: the extra one is closed with code 1013 "try again later"), message size
  (`--max-message-mb`), and an optional API key checked against the `Authorization: Api-Key KEY`
  header that `openpi_client.WebsocketClientPolicy(api_key=...)` sends (HTTP 401 otherwise).
* `GET /healthz` answers 200 (openpi's servers do), with or without an API key.
"""

from __future__ import annotations

import hmac
import os
import threading
import time
import traceback
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import torch
from tensordict import NonTensorStack, TensorDict
from websockets.exceptions import ConnectionClosed

from hifvla_ms.data.state import STATE_KEYS, STATE_WIDTHS
from hifvla_ms.flags import Device, flag
from hifvla_ms.policies.base import BatchedPolicy, PolicyRequirements
from hifvla_ms.policies.history import HistorySupplier
from hifvla_ms.policies.protocol import (
    DEFAULT_MAX_MESSAGE_BYTES,
    ERROR_CLOSE_CODE,
    PROMPT_KEY,
    PROTOCOL,
    RESET_KEY,
    observation_tensordict,
    packb,
    unpackb,
)

BUSY_CLOSE_CODE = 1013  # websocket "try again later"


class RequestError(ValueError):
    """A request the server refuses (bad shape, over a limit); its message is sent to the client."""


@dataclass(frozen=True)
class ServerLimits:
    """What one server accepts; the defaults suit a GPU box serving a few evaluators."""

    max_num_envs: int = 1024
    max_sessions_per_connection: int = 16
    max_connections: int = 64
    max_message_bytes: int = DEFAULT_MAX_MESSAGE_BYTES
    api_key: str | None = None


def single_observation_keys(req: PolicyRequirements) -> dict[str, dict]:
    """`{key: {"shape", "dtype"}}` of one env's observation (no batch dim) that a policy with `req` reads.

    Image policies read their cameras and the proprioception of `hifvla_ms.data.state`; state-only
    policies (random, the privileged scripted experts) declare nothing an openpi client must send.
    """
    if req.obs != "rgb":
        return {}
    keys = {
        f"rgb/{cam}": {"shape": [req.image_size, req.image_size, 3], "dtype": "uint8"} for cam in req.cameras
    }
    for key, dim in zip(STATE_KEYS, STATE_WIDTHS, strict=True):
        keys["/".join(key)] = {"shape": [dim], "dtype": "float32"}
    return keys


class _Episode:
    """The episode of one openpi connection: a 1-env policy, its history and a step counter."""

    def __init__(self, policy: BatchedPolicy):
        self.policy = policy
        self.history = HistorySupplier(policy.requirements, 1)
        self.step = 0

    def restart(self) -> None:
        self.step = 0  # the next request resets the policy; HistorySupplier restarts at elapsed_steps 0


class PolicyServer:
    """Serve policies built by `make_policy(num_envs)` over websocket (see the module docstring)."""

    def __init__(
        self,
        make_policy: Callable[[int], BatchedPolicy],
        host: str = "127.0.0.1",
        port: int = 8000,
        limits: ServerLimits | None = None,
    ):
        self.make_policy = make_policy
        self.host, self.port = host, port
        self.limits = limits or ServerLimits()
        probe = make_policy(1)
        self.observation_keys = single_observation_keys(probe.requirements)
        self.metadata = dict(
            protocol=PROTOCOL,
            policy_id=probe.policy_id,
            requirements=probe.requirements.to_dict(),
            action_dim=probe.action_dim,
            chunk=probe.requirements.chunk,
            action_horizon=probe.requirements.chunk,
            observation_keys=self.observation_keys,
            prompt_key=PROMPT_KEY,
            reset_key=RESET_KEY,
            max_num_envs=self.limits.max_num_envs,
        )
        self._lock = threading.Lock()
        self._connections = 0
        self._server = None
        self._thread: threading.Thread | None = None

    # -- connection --------------------------------------------------------------------------------
    def _check_request(self, connection, request):
        """websockets' `process_request`: health checks and the API key, before the handshake."""
        if request.path.split("?")[0] == "/healthz":
            return connection.respond(200, "OK\n")
        key = self.limits.api_key
        if key is not None:
            given = request.headers.get("Authorization", "")
            if not hmac.compare_digest(given.encode(), f"Api-Key {key}".encode()):
                return connection.respond(
                    401,
                    "missing or wrong API key: send the header 'Authorization: Api-Key KEY' "
                    "(openpi_client.WebsocketClientPolicy(api_key=KEY), or HIFVLA_API_KEY for our evaluator)\n",
                )
        return None

    def _handle(self, ws) -> None:
        with self._lock:
            full = self._connections >= self.limits.max_connections
            if not full:
                self._connections += 1
        if full:
            ws.close(
                BUSY_CLOSE_CODE,
                f"server busy: {self.limits.max_connections} connections open (serve --max-connections)",
            )
            return
        try:
            self._serve_connection(ws)
        except ConnectionClosed:  # openpi's client never closes its socket: a dropped peer is normal
            pass
        finally:
            with self._lock:
                self._connections -= 1

    def _serve_connection(self, ws) -> None:
        ws.send(packb(self.metadata))
        sessions: dict[str, BatchedPolicy] = {}
        episode: _Episode | None = None
        for raw in ws:
            single = True  # until we know: an undecodable message is answered openpi's way
            try:
                if isinstance(raw, str):
                    raise RequestError("requests must be binary msgpack messages, not text frames")
                msg = unpackb(raw)
                if not isinstance(msg, dict):
                    raise RequestError(f"a request must be a dict, got {type(msg).__name__}")
                single = "num_envs" not in msg
                if single:
                    if episode is None:
                        episode = _Episode(self._new_session(sessions, "openpi", 1))
                    elif msg.get(RESET_KEY):
                        episode.restart()
                    reply = self._infer_single(msg, episode)
                else:
                    reply = self._infer_batched(msg, sessions)
            except Exception as exc:  # a bad request gets an error, never a silently dropped connection
                message = f"{type(exc).__name__}: {exc}"
                if not single:
                    ws.send(packb({"error": message}))
                    continue
                # openpi's way: the text (a traceback for unexpected errors), then close 1011
                expected = isinstance(exc, RequestError | KeyError | ValueError)
                ws.send(message if expected else traceback.format_exc())
                ws.close(ERROR_CLOSE_CODE, "internal error")
                return
            ws.send(packb(reply))

    def _new_session(self, sessions: dict, key: str, num_envs: int) -> BatchedPolicy:
        if len(sessions) >= self.limits.max_sessions_per_connection:
            raise RequestError(
                f"this connection already has {len(sessions)} sessions, the limit "
                "(serve --max-sessions-per-connection); reuse a session id or open a new connection"
            )
        sessions[key] = self.make_policy(num_envs)
        return sessions[key]

    # -- requests ----------------------------------------------------------------------------------
    def _infer_batched(self, msg: dict, sessions: dict[str, BatchedPolicy]) -> dict:
        t0 = time.perf_counter()
        n = int(msg["num_envs"])
        if not 1 <= n <= self.limits.max_num_envs:
            raise RequestError(
                f"num_envs={n} is outside 1..{self.limits.max_num_envs} (serve --max-num-envs)"
            )
        ids = [int(i) for i in msg["env_ids"]]
        bad = [i for i in ids if not 0 <= i < n]
        if bad or len(set(ids)) != len(ids):
            raise RequestError(f"env_ids must be distinct and in 0..{n - 1}, got {ids}")
        if len(msg["reset"]) != len(ids) or len(msg["instruction"]) != len(ids):
            raise RequestError("reset and instruction need one entry per env id")
        key = f"{msg['session']}:{n}"
        policy = sessions.get(key) or self._new_session(sessions, key, n)
        env_idx = torch.as_tensor(ids, dtype=torch.long)
        resets = [i for i, r in zip(ids, msg["reset"], strict=True) if r]
        if resets:
            policy.reset(torch.as_tensor(resets))
        td = observation_tensordict(msg["obs"], msg["instruction"], n, ids)
        with torch.no_grad():
            actions = policy.predict_chunk(td, env_idx)
        return {
            "actions": actions.cpu().numpy().astype(np.float32),
            "server_timing": {"infer_ms": (time.perf_counter() - t0) * 1000},
        }

    def _infer_single(self, msg: dict, episode: _Episode) -> dict:
        t0 = time.perf_counter()
        td = TensorDict({}, batch_size=[1])
        for key, spec in self.observation_keys.items():
            if key not in msg:
                raise RequestError(
                    f"the observation lacks {key!r}; this server reads {sorted(self.observation_keys)} "
                    f"and {PROMPT_KEY!r} (its metadata's observation_keys)"
                )
            value = np.asarray(msg[key])
            if list(value.shape) != spec["shape"]:
                raise RequestError(
                    f"observation {key!r} has shape {list(value.shape)}, expected {spec['shape']} "
                    "(one env, no batch dimension)"
                )
            msg[key] = value.astype(spec["dtype"], copy=False)
        for key, value in msg.items():
            if isinstance(value, np.ndarray) and value.dtype.kind in "biuf":
                td.set(tuple(key.split("/")), torch.from_numpy(np.array(value))[None])
        td.set(("info", "elapsed_steps"), torch.tensor([episode.step], dtype=torch.int32))
        td.set("instruction", NonTensorStack(str(msg.get(PROMPT_KEY, "")), batch_size=[1]))
        if episode.step == 0:
            episode.policy.reset()
        t_hist = time.perf_counter()
        episode.history.update(td)
        t_infer = time.perf_counter()
        with torch.no_grad():
            actions = episode.policy.predict_chunk(td, torch.zeros(1, dtype=torch.long))[0]
        t_end = time.perf_counter()
        episode.step += 1
        return {
            "actions": actions.cpu().numpy().astype(np.float32),
            "server_timing": {"infer_ms": (t_end - t0) * 1000},
            "policy_timing": {
                "infer_ms": (t_end - t_infer) * 1000,
                "history_ms": (t_infer - t_hist) * 1000,
            },
        }

    # -- running -----------------------------------------------------------------------------------
    def _serve(self):
        from websockets.sync.server import serve

        return serve(
            self._handle,
            self.host,
            self.port,
            max_size=self.limits.max_message_bytes,
            compression=None,
            process_request=self._check_request,
        )

    def serve_forever(self, on_ready: Callable[[], None] | None = None) -> None:
        """Serve until interrupted; `on_ready()` runs once the socket listens (clients may connect)."""
        with self._serve() as server:
            self._server = server
            self.port = server.socket.getsockname()[1]
            if on_ready is not None:
                on_ready()
            server.serve_forever()

    def start(self) -> PolicyServer:
        """Serve in a background thread (tests, notebooks, benchmarks); `stop()` ends it."""
        self._server = self._serve()
        self.port = self._server.socket.getsockname()[1]
        self._thread = threading.Thread(target=self._server.serve_forever, daemon=True)
        self._thread.start()
        return self

    def stop(self) -> None:
        if self._server is not None:
            self._server.shutdown()
        if self._thread is not None:
            self._thread.join(timeout=5)


@dataclass
class ServeConfig:
    """What `python -m hifvla_ms.serve` serves, and how; the fields are its flags."""

    policy: str = flag("", help="a checkpoint path, or expert | random", required=True)
    task: str | None = flag(None, help="task id (needed for the scripted expert)")
    host: str = flag("127.0.0.1", help="bind address (loopback: this machine only)")
    port: int = flag(8000, help="TCP port (0: any free port)")
    seed: int = flag(0, help="seed of the expert's noise / the random policy")
    device: Device = flag("auto", help="where a checkpoint runs (auto: CUDA where present)")
    max_message_mb: float = flag(DEFAULT_MAX_MESSAGE_BYTES / 2**20, help="largest message accepted, MiB")
    max_num_envs: int = flag(ServerLimits.max_num_envs, help="largest num_envs of a batched session")
    max_sessions_per_connection: int = flag(
        ServerLimits.max_sessions_per_connection, help="batched sessions one connection may open"
    )
    max_connections: int = flag(ServerLimits.max_connections, help="open connections at once")
    api_key: str | None = flag(
        None,
        help="require 'Authorization: Api-Key KEY' (openpi's client header); unset: $HIFVLA_API_KEY",
    )

    def check(self) -> None:
        """Raise ValueError naming the fix for settings that cannot serve."""
        if self.policy == "expert" and not self.task:
            raise ValueError("--policy expert needs --task")
        if min(self.max_num_envs, self.max_sessions_per_connection, self.max_connections) < 1:
            raise ValueError(
                "--max-num-envs, --max-sessions-per-connection and --max-connections must be >= 1"
            )


def server_for(cfg: ServeConfig) -> PolicyServer:
    """The `PolicyServer` of `cfg` (not started); a checkpoint's weights are loaded once, here.

    Raises FileNotFoundError / ValueError for a policy that cannot be built."""
    from hifvla_ms.policies.checkpoint import resolve_device
    from hifvla_ms.policies.registry import policy_builder

    cfg.check()
    kwargs: dict = {"seed": cfg.seed} if cfg.policy in ("expert", "random") else {}
    if "://" not in cfg.policy and cfg.policy not in ("expert", "random"):
        kwargs["device"] = resolve_device(cfg.device)
    api_key = cfg.api_key if cfg.api_key is not None else os.environ.get("HIFVLA_API_KEY")
    return PolicyServer(
        policy_builder(cfg.policy, cfg.task, **kwargs),
        host=cfg.host,
        port=cfg.port,
        limits=ServerLimits(
            max_num_envs=cfg.max_num_envs,
            max_sessions_per_connection=cfg.max_sessions_per_connection,
            max_connections=cfg.max_connections,
            max_message_bytes=int(cfg.max_message_mb * 2**20),
            api_key=api_key or None,
        ),
    )
