"""Remote policies over websocket + msgpack-numpy, following openpi's policy-server protocol.

Protocol `hifvla-ms/1`:
1. On connect the server sends a metadata message: `{"protocol", "policy_id", "requirements",
   "action_dim", "chunk"}` (openpi sends its metadata the same way).
2. Each request is one dict for a *batch* of envs (our extension of openpi's one-observation
   requests): `{"session": str, "num_envs": int, "env_ids": [int], "reset": [bool],
   "obs": {"rgb/base": uint8 [B, H, W, 3], "agent/qpos": ..., ...}, "instruction": [str]}`.
   `reset[i]` tells the server that env `env_ids[i]` starts a new episode, so a server-side
   policy can keep its own per-env history.
3. The reply is `{"actions": float32 [B, chunk, A], "server_timing": {"infer_ms": float}}`, or
   `{"error": str}`.

Arrays travel in openpi's msgpack-numpy layout (`__ndarray__`, `data`, `dtype`, `shape`). Nothing
is unpickled: only numeric dtypes are accepted. Messages are size-limited on both sides, and the
server binds to 127.0.0.1 unless told otherwise.
"""

from __future__ import annotations

import contextlib
import threading
import time
import uuid
from collections.abc import Callable
from typing import Any

import msgpack
import numpy as np
import torch
from tensordict import NonTensorStack, TensorDict, TensorDictBase

from hifvla_ms.policies.base import BatchedPolicy, PolicyRequirements

PROTOCOL = "hifvla-ms/1"
DEFAULT_MAX_MESSAGE_BYTES = 64 * 2**20
_SAFE_KINDS = set("biuf")  # bool, int, uint, float: never object or void dtypes


class RemotePolicyError(RuntimeError):
    """The remote policy server is unreachable, timed out, broke the protocol or reported an error."""


# -- msgpack-numpy (openpi-compatible) -----------------------------------------------------------
def _encode(obj: Any) -> Any:
    if isinstance(obj, np.ndarray):
        if obj.dtype.kind not in _SAFE_KINDS:
            raise TypeError(f"refusing to send an array of dtype {obj.dtype}")
        return {
            b"__ndarray__": True,
            b"data": np.ascontiguousarray(obj).tobytes(),
            b"dtype": obj.dtype.str,
            b"shape": list(obj.shape),
        }
    if isinstance(obj, np.generic):
        return {b"__npgeneric__": True, b"data": obj.item(), b"dtype": obj.dtype.str}
    return obj


def _decode(obj: dict) -> Any:
    if b"__ndarray__" in obj:
        dtype = np.dtype(obj[b"dtype"])
        if dtype.kind not in _SAFE_KINDS:
            raise ValueError(f"refusing to decode an array of dtype {dtype}")
        return np.frombuffer(obj[b"data"], dtype=dtype).reshape(obj[b"shape"])
    if b"__npgeneric__" in obj:
        return np.dtype(obj[b"dtype"]).type(obj[b"data"])
    return obj


def packb(obj: Any) -> bytes:
    return msgpack.packb(obj, default=_encode, use_bin_type=True)


def unpackb(data: bytes) -> Any:
    return msgpack.unpackb(data, object_hook=_decode, raw=False)


# -- observation <-> message ---------------------------------------------------------------------
def observation_message(td: TensorDictBase, env_idx: torch.Tensor, req: PolicyRequirements) -> dict:
    """The `obs` dict a remote policy with requirements `req` needs, for envs `env_idx`."""
    roots = {"observation", "agent", "extra", "info", "rgb", "hindsight", "frames"}
    if req.privileged:
        roots.add("privileged")
    idx = env_idx.cpu()
    obs = {}
    for key, value in td.items(include_nested=True, leaves_only=True):
        key = key if isinstance(key, tuple) else (key,)
        if key[0] not in roots or not isinstance(value, torch.Tensor):
            continue
        if key[0] in ("rgb", "hindsight", "frames") and key[-1] not in req.cameras:
            continue
        obs["/".join(key)] = value[idx].cpu().numpy()
    return obs


def observation_tensordict(
    obs: dict, instructions: list[str], num_envs: int, env_ids: list[int]
) -> TensorDict:
    """Rebuild a TensorDict of `num_envs` rows with the sent envs' observations at `env_ids`."""
    td = TensorDict({}, batch_size=[num_envs])
    ids = torch.as_tensor(env_ids, dtype=torch.long)
    for key, value in obs.items():
        arr = torch.from_numpy(np.array(value))
        full = torch.zeros((num_envs, *arr.shape[1:]), dtype=arr.dtype)
        full[ids] = arr
        td.set(tuple(key.split("/")), full)
    names = [""] * num_envs
    for i, s in zip(env_ids, instructions, strict=True):
        names[i] = s
    td.set("instruction", NonTensorStack(*names, batch_size=[num_envs]))
    return td


# -- client --------------------------------------------------------------------------------------
class RemotePolicy(BatchedPolicy):
    """A policy served by `python -m hifvla_ms.serve`; chunks are requested for the envs that need them."""

    def __init__(
        self,
        url: str,
        num_envs: int,
        task_id: str | None = None,
        timeout_s: float = 30.0,
        max_message_bytes: int = DEFAULT_MAX_MESSAGE_BYTES,
    ):
        from websockets.sync.client import connect

        self.url, self.timeout_s = url, timeout_s
        try:
            self._ws = connect(url, open_timeout=timeout_s, max_size=max_message_bytes, compression=None)
            meta = unpackb(self._ws.recv(timeout=timeout_s))
        except Exception as exc:
            raise RemotePolicyError(
                f"cannot reach the policy server at {url}: {type(exc).__name__}: {exc}"
            ) from exc
        if meta.get("protocol") != PROTOCOL:
            raise RemotePolicyError(f"{url} speaks {meta.get('protocol')!r}, expected {PROTOCOL!r}")
        self.metadata = meta
        self.requirements = PolicyRequirements(
            **{**meta["requirements"], "cameras": tuple(meta["requirements"]["cameras"])}
        )
        super().__init__(num_envs=num_envs, action_dim=int(meta["action_dim"]))
        self.policy_id = f"remote:{url}:{meta.get('policy_id')}"
        self.session = uuid.uuid4().hex
        self._reset_pending = torch.ones(num_envs, dtype=torch.bool)
        self.last_server_ms: float | None = None
        self._dead: str | None = None

    def reset_envs(self, env_idx: torch.Tensor) -> None:
        self._reset_pending[env_idx.cpu()] = True

    def predict_chunk(self, td: TensorDictBase, env_idx: torch.Tensor) -> torch.Tensor:
        if self._dead:
            raise RemotePolicyError(self._dead)
        idx = env_idx.cpu()
        instr = td.get("instruction")
        names = (
            [str(getattr(instr[int(i)], "data", instr[int(i)])) for i in idx]
            if instr is not None
            else [""] * len(idx)
        )
        msg = dict(
            session=self.session,
            num_envs=self.num_envs,
            env_ids=idx.tolist(),
            reset=self._reset_pending[idx].tolist(),
            obs=observation_message(td, idx, self.requirements),
            instruction=names,
        )
        try:
            self._ws.send(packb(msg))
            reply = unpackb(self._ws.recv(timeout=self.timeout_s))
        except TimeoutError as exc:
            self._dead = f"policy server {self.url} did not answer within {self.timeout_s:.0f} s"
            raise RemotePolicyError(self._dead) from exc
        except Exception as exc:  # connection closed, refused, reset, message too big
            self._dead = f"policy server {self.url} connection lost: {type(exc).__name__}: {exc}"
            raise RemotePolicyError(self._dead) from exc
        if "error" in reply:
            raise RemotePolicyError(f"policy server {self.url} reported: {reply['error']}")
        self._reset_pending[idx] = False
        self.last_server_ms = float(reply.get("server_timing", {}).get("infer_ms", float("nan")))
        return torch.from_numpy(np.array(reply["actions"], dtype=np.float32))

    def close(self) -> None:
        with contextlib.suppress(Exception):  # closing a dead socket must never mask the evaluation's result
            self._ws.close()


# -- server --------------------------------------------------------------------------------------
class PolicyServer:
    """Serve policies built by `make_policy(num_envs)`: one instance per connection and session."""

    def __init__(
        self,
        make_policy: Callable[[int], BatchedPolicy],
        host: str = "127.0.0.1",
        port: int = 8000,
        max_message_bytes: int = DEFAULT_MAX_MESSAGE_BYTES,
    ):
        self.make_policy = make_policy
        self.host, self.port, self.max_message_bytes = host, port, max_message_bytes
        probe = make_policy(1)
        self.metadata = dict(
            protocol=PROTOCOL,
            policy_id=probe.policy_id,
            requirements=probe.requirements.to_dict(),
            action_dim=probe.action_dim,
            chunk=probe.requirements.chunk,
        )
        self._server = None
        self._thread: threading.Thread | None = None

    def _handle(self, ws) -> None:
        ws.send(packb(self.metadata))
        policies: dict[str, BatchedPolicy] = {}
        for raw in ws:
            try:
                msg = unpackb(raw)
                reply = self._infer(msg, policies)
            except Exception as exc:  # a bad request gets an error reply, not a dropped connection
                reply = {"error": f"{type(exc).__name__}: {exc}"}
            ws.send(packb(reply))

    def _infer(self, msg: dict, policies: dict[str, BatchedPolicy]) -> dict:
        t0 = time.perf_counter()
        n, ids = int(msg["num_envs"]), [int(i) for i in msg["env_ids"]]
        key = f"{msg['session']}:{n}"
        if key not in policies:
            policies[key] = self.make_policy(n)
        policy = policies[key]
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

    def serve_forever(self, on_ready: Callable[[], None] | None = None) -> None:
        """Serve until interrupted; `on_ready()` runs once the socket listens (clients may connect)."""
        from websockets.sync.server import serve

        with serve(
            self._handle, self.host, self.port, max_size=self.max_message_bytes, compression=None
        ) as server:
            self._server = server
            self.port = server.socket.getsockname()[1]
            if on_ready is not None:
                on_ready()
            server.serve_forever()

    def start(self) -> PolicyServer:
        """Serve in a background thread (tests, notebooks); `stop()` ends it."""
        from websockets.sync.server import serve

        self._server = serve(
            self._handle, self.host, self.port, max_size=self.max_message_bytes, compression=None
        )
        self.port = self._server.socket.getsockname()[1]
        self._thread = threading.Thread(target=self._server.serve_forever, daemon=True)
        self._thread.start()
        return self

    def stop(self) -> None:
        if self._server is not None:
            self._server.shutdown()
        if self._thread is not None:
            self._thread.join(timeout=5)
