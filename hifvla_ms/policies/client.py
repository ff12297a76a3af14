"""Remote policies for the evaluator: our batched server (`ws://`) and any openpi server (`openpi://`).

* `RemotePolicy` speaks our batched protocol to `python -m hifvla_ms.serve`: one connection, one
  request per chunk boundary for all the envs that need actions, history computed here.
* `OpenpiPolicy` speaks openpi's protocol (`openpi_client.WebsocketClientPolicy`'s) to any openpi
  policy server (`scripts/serve_policy.py` serving pi0, pi0.5, ...; or ours): one connection per
  env, since such servers take one unbatched observation per request, with the requests of a step
  sent concurrently. An `ObsMap` (`eval/openpi_<name>.toml`) says which of our observation keys go
  to which server key, resized and cast. Each env runs the first `replan_steps` actions of the
  reply's `[H, A]` open-loop, then asks again. A reply of the wrong shape, a non-finite action or
  a server error (openpi's text frame) ends only that env's episode, as a `policy_error` whose
  detail the runner reads from `env_errors`.

Wire format: `hifvla_ms.policies.protocol`. An API key comes from `api_key=` or the
`HIFVLA_API_KEY` environment variable and is sent as openpi's client sends it
(`Authorization: Api-Key KEY`).
"""

from __future__ import annotations

import contextlib
import os
import re
import sys
import uuid
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np
import torch
from tensordict import TensorDictBase

from hifvla_ms.policies.base import BatchedPolicy, PolicyRequirements
from hifvla_ms.policies.checkpoint import instruction_strings
from hifvla_ms.policies.protocol import (
    DEFAULT_MAX_MESSAGE_BYTES,
    PROTOCOL,
    RemotePolicyError,
    observation_message,
    packb,
    unpackb,
)

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover
    import tomli as tomllib

API_KEY_ENV = "HIFVLA_API_KEY"
MAX_ERROR_CHARS = 2000  # a server's traceback is cut to its last lines in the report


def _connect(url: str, timeout_s: float, max_message_bytes: int | None, api_key: str | None):
    """Open a websocket to a policy server and read its metadata; errors name the cause."""
    from websockets.exceptions import InvalidStatus
    from websockets.sync.client import connect

    key = api_key if api_key is not None else os.environ.get(API_KEY_ENV)
    headers = {"Authorization": f"Api-Key {key}"} if key else None
    try:
        ws = connect(
            url,
            open_timeout=timeout_s,
            max_size=max_message_bytes,
            compression=None,
            additional_headers=headers,
        )
        first = ws.recv(timeout=timeout_s)
    except InvalidStatus as exc:  # e.g. 401 wrong API key: the body says what to do
        body = exc.response.body.decode(errors="replace").strip() if exc.response.body else ""
        raise RemotePolicyError(
            f"policy server {url} refused the connection (HTTP {exc.response.status_code}): {body}"
        ) from exc
    except Exception as exc:
        raise RemotePolicyError(
            f"cannot reach the policy server at {url}: {type(exc).__name__}: {exc}"
        ) from exc
    if isinstance(first, str):
        ws.close()
        raise RemotePolicyError(f"policy server {url} reported: {first[-MAX_ERROR_CHARS:].strip()}")
    meta = unpackb(first)
    if not isinstance(meta, dict):
        ws.close()
        raise RemotePolicyError(f"{url} sent {type(meta).__name__} as its metadata, expected a dict")
    return ws, meta


def _exchange(ws, url: str, message: bytes, timeout_s: float):
    """Send one request and return the decoded reply; raise `RemotePolicyError` for anything else."""
    try:
        ws.send(message)
        reply = ws.recv(timeout=timeout_s)
    except TimeoutError as exc:
        raise RemotePolicyError(f"policy server {url} did not answer within {timeout_s:.0f} s") from exc
    except Exception as exc:  # connection closed, refused, reset, message too big
        raise RemotePolicyError(f"policy server {url} connection lost: {type(exc).__name__}: {exc}") from exc
    if isinstance(reply, str):  # openpi's error: a text frame (then a close with code 1011)
        raise RemotePolicyError(f"policy server {url} reported: {reply[-MAX_ERROR_CHARS:].strip()}")
    return unpackb(reply)


# -- our batched protocol ------------------------------------------------------------------------
class RemotePolicy(BatchedPolicy):
    """A policy served by `python -m hifvla_ms.serve`; chunks are requested for the envs that need them."""

    def __init__(
        self,
        url: str,
        num_envs: int,
        task_id: str | None = None,
        timeout_s: float = 30.0,
        max_message_bytes: int = DEFAULT_MAX_MESSAGE_BYTES,
        api_key: str | None = None,
    ):
        self.url, self.timeout_s = url, timeout_s
        self._ws, meta = _connect(url, timeout_s, max_message_bytes, api_key)
        if meta.get("protocol") != PROTOCOL:
            self._ws.close()
            hint = " (an openpi server: use --policy openpi://HOST:PORT)" if "protocol" not in meta else ""
            raise RemotePolicyError(f"{url} speaks {meta.get('protocol')!r}, expected {PROTOCOL!r}{hint}")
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
        names = instruction_strings(td, td.batch_size[0])
        msg = dict(
            session=self.session,
            num_envs=self.num_envs,
            env_ids=idx.tolist(),
            reset=self._reset_pending[idx].tolist(),
            obs=observation_message(td, idx, self.requirements),
            instruction=[names[int(i)] for i in idx],
        )
        try:
            reply = _exchange(self._ws, self.url, packb(msg), self.timeout_s)
        except RemotePolicyError as exc:
            self._dead = str(exc)
            raise
        if "error" in reply:
            raise RemotePolicyError(f"policy server {self.url} reported: {reply['error']}")
        self._reset_pending[idx] = False
        self.last_server_ms = float(reply.get("server_timing", {}).get("infer_ms", float("nan")))
        return torch.from_numpy(np.array(reply["actions"], dtype=np.float32))

    def close(self) -> None:
        with contextlib.suppress(Exception):  # closing a dead socket must never mask the evaluation's result
            self._ws.close()


# -- openpi's protocol ---------------------------------------------------------------------------
_SOURCE = re.compile(r"^(?P<key>[A-Za-z0-9_/]+)(\[(?P<lo>-?\d*):(?P<hi>-?\d*)\])?$")
_SOURCE_ROOTS = ("rgb", "agent", "extra", "observation")


@dataclass(frozen=True)
class MapEntry:
    """One server key: built from our `sources` (concatenated), resized (images) and cast."""

    server_key: str
    sources: tuple[tuple[tuple[str, ...], slice | None], ...]
    resize: tuple[int, int] | None  # (height, width)
    dtype: str


@dataclass(frozen=True)
class ObsMap:
    """Which of our observation keys an openpi server gets under which name (`eval/openpi_*.toml`)."""

    name: str
    image_size: int  # px our cameras render at
    prompt_key: str
    entries: tuple[MapEntry, ...]

    @property
    def cameras(self) -> tuple[str, ...]:
        cams = [k[1] for e in self.entries for k, _ in e.sources if k[0] == "rgb"]
        return tuple(dict.fromkeys(cams))

    def build(self, td: TensorDictBase, i: int, instruction: str) -> dict:
        """The unbatched openpi observation of env `i` of `td`."""
        import cv2

        obs: dict = {}
        for e in self.entries:
            parts = []
            for key, sl in e.sources:
                value = td.get(key)[i].cpu().numpy()
                parts.append(value.reshape(-1)[sl] if sl is not None else value)
            arr = parts[0] if len(parts) == 1 else np.concatenate([p.reshape(-1) for p in parts])
            if e.resize is not None and arr.shape[:2] != e.resize:
                arr = cv2.resize(arr, (e.resize[1], e.resize[0]), interpolation=cv2.INTER_AREA)
            obs[e.server_key] = np.ascontiguousarray(arr.astype(e.dtype, copy=False))
        obs[self.prompt_key] = instruction
        return obs


def _map_error(path: Path, what: str) -> ValueError:
    return ValueError(f"observation map {path}: {what}")


def load_obs_map(name: str | Path) -> ObsMap:
    """An `ObsMap` from a TOML path, or a name `X` for `eval/openpi_X.toml` (`libero`, `droid`)."""
    from hifvla_ms.specs import find_spec

    given = Path(name)
    path = given if given.suffix == ".toml" and given.exists() else None
    if path is None:
        try:
            path = find_spec("eval", f"openpi_{given.stem}" if given.suffix == ".toml" else f"openpi_{name}")
        except FileNotFoundError as exc:
            raise FileNotFoundError(
                f"no observation map {str(name)!r}: give a TOML path or a name X of eval/openpi_X.toml "
                "(shipped: libero, droid)"
            ) from exc
    with open(path, "rb") as fh:
        try:
            doc = tomllib.load(fh)
        except tomllib.TOMLDecodeError as exc:
            raise _map_error(path, f"not valid TOML: {exc}") from exc
    unknown = set(doc) - {"env", "prompt", "keys"}
    if unknown:
        raise _map_error(path, f"unknown tables {sorted(unknown)}; known: env, prompt, keys")
    entries = []
    for server_key, spec in doc.get("keys", {}).items():
        bad = set(spec) - {"source", "resize", "dtype"}
        if bad or "source" not in spec:
            raise _map_error(
                path, f"keys.{server_key!r} needs 'source' (optional resize, dtype); got {sorted(spec)}"
            )
        sources = []
        for text in [spec["source"]] if isinstance(spec["source"], str) else spec["source"]:
            m = _SOURCE.match(text)
            if not m or text.split("/")[0] not in _SOURCE_ROOTS:
                raise _map_error(
                    path,
                    f"source {text!r} of {server_key!r} must be one of our keys under {_SOURCE_ROOTS}, "
                    "e.g. 'rgb/base' or 'agent/qpos[7:9]'",
                )
            sl = None
            if m.group("lo") is not None:
                sl = slice(
                    int(m.group("lo")) if m.group("lo") else None,
                    int(m.group("hi")) if m.group("hi") else None,
                )
            sources.append((tuple(m.group("key").split("/")), sl))
        resize = spec.get("resize")
        if resize is not None and (len(resize) != 2 or not all(isinstance(x, int) and x > 0 for x in resize)):
            raise _map_error(path, f"resize of {server_key!r} must be [height, width], got {resize}")
        dtype = spec.get("dtype", "float32")
        try:
            np.dtype(dtype)
        except TypeError as exc:
            raise _map_error(path, f"dtype {dtype!r} of {server_key!r} is not a numpy dtype") from exc
        entries.append(MapEntry(server_key, tuple(sources), tuple(resize) if resize else None, dtype))
    if not entries:
        raise _map_error(path, "no [keys.'server/key'] tables: nothing would be sent")
    return ObsMap(
        name=path.stem,
        image_size=int(doc.get("env", {}).get("image_size", 256)),
        prompt_key=str(doc.get("prompt", {}).get("key", "prompt")),
        entries=tuple(entries),
    )


class _Connection:
    """One env's openpi connection: opened lazily, closed and reopened after a server error."""

    def __init__(self, url: str, timeout_s: float, api_key: str | None):
        self.url, self.timeout_s, self.api_key = url, timeout_s, api_key
        self.ws = None
        self.metadata: dict | None = None

    def open(self) -> dict:
        if self.ws is None:
            self.ws, self.metadata = _connect(self.url, self.timeout_s, None, self.api_key)
        return self.metadata

    def infer(self, obs: dict) -> dict:
        self.open()
        try:
            return _exchange(self.ws, self.url, packb(obs), self.timeout_s)
        except RemotePolicyError:
            self.close()  # openpi's server closes after an error: the next episode reconnects
            raise

    def close(self) -> None:
        if self.ws is not None:
            with contextlib.suppress(Exception):
                self.ws.close()
        self.ws = None


class OpenpiPolicy(BatchedPolicy):
    """Any openpi-protocol policy server as a `BatchedPolicy`: `openpi://HOST:PORT` (see module docstring)."""

    def __init__(
        self,
        url: str,
        num_envs: int,
        task_id: str | None = None,
        obs_map: ObsMap | str | Path = "libero",
        replan_steps: int | None = None,
        timeout_s: float = 60.0,
        api_key: str | None = None,
        action_dim: int = 7,
    ):
        if not url.startswith("openpi://"):
            raise ValueError(f"OpenpiPolicy needs an openpi://HOST:PORT url, got {url!r}")
        if replan_steps is not None and replan_steps < 1:
            raise ValueError(f"replan_steps must be >= 1, got {replan_steps}")
        self.url = url
        self.ws_url = "ws://" + url.split("://", 1)[1]
        self.obs_map = obs_map if isinstance(obs_map, ObsMap) else load_obs_map(obs_map)
        self._conns = [_Connection(self.ws_url, timeout_s, api_key) for _ in range(num_envs)]
        self._pool = ThreadPoolExecutor(max_workers=num_envs, thread_name_prefix="openpi")
        try:
            metas = list(self._pool.map(lambda c: c.open(), self._conns))
        except BaseException:
            self.close()
            raise
        self.metadata = metas[0]
        horizon = self.metadata.get("action_horizon")
        self.replan_steps = replan_steps
        # Without --replan-steps the whole reply runs open-loop: its length is the server's
        # action_horizon if it says so, else the first reply's H (openpi's servers rarely say).
        self._chunk_known = bool(replan_steps or horizon)
        self.requirements = PolicyRequirements(
            obs="rgb",
            cameras=self.obs_map.cameras,
            image_size=self.obs_map.image_size,
            chunk=int(replan_steps or horizon or 1),
        )
        super().__init__(num_envs=num_envs, action_dim=action_dim)
        self.policy_id = f"openpi:{self.ws_url}:{self.metadata.get('policy_id', 'unnamed')}"
        self.reset_key = self.metadata.get("reset_key")  # our server keeps per-episode history
        self._reset_pending = [True] * num_envs
        self.env_errors: dict[int, str] = {}

    def reset_envs(self, env_idx: torch.Tensor) -> None:
        for i in env_idx.cpu().tolist():
            self._reset_pending[i] = True
            self.env_errors.pop(i, None)

    def _set_chunk(self, h: int) -> None:
        self.requirements = replace(self.requirements, chunk=h)
        self._chunk = torch.zeros(self.num_envs, h, self.action_dim)
        self._cursor = torch.full((self.num_envs,), h, dtype=torch.long)
        self._chunk_known = True

    def _request(self, i: int, obs: dict) -> np.ndarray | str:
        """Env `i`'s actions [H, A], or the reason it has none."""
        if self.reset_key and self._reset_pending[i]:
            obs[self.reset_key] = True
        try:
            reply = self._conns[i].infer(obs)
        except RemotePolicyError as exc:
            return str(exc)
        self._reset_pending[i] = False
        actions = reply.get("actions") if isinstance(reply, dict) else None
        if not isinstance(actions, np.ndarray) or actions.dtype.kind not in "biuf":
            return f"policy server {self.ws_url} replied without an 'actions' array (keys: {sorted(reply) if isinstance(reply, dict) else type(reply).__name__})"
        if actions.ndim != 2 or actions.shape[1] != self.action_dim:
            return f"policy server {self.ws_url} returned actions of shape {list(actions.shape)}, expected [H, {self.action_dim}]"
        return actions.astype(np.float32)

    def predict_chunk(self, td: TensorDictBase, env_idx: torch.Tensor) -> torch.Tensor:
        names = instruction_strings(td, td.batch_size[0])
        ids = env_idx.cpu().tolist()
        obs = [self.obs_map.build(td, i, names[i]) for i in ids]
        replies = list(self._pool.map(self._request, ids, obs))
        if not self._chunk_known:
            first = next((r for r in replies if isinstance(r, np.ndarray)), None)
            if first is not None:
                self._set_chunk(len(first))
        k = self.requirements.chunk
        out = torch.full((len(ids), k, self.action_dim), float("nan"))
        for j, (i, r) in enumerate(zip(ids, replies, strict=True)):
            if isinstance(r, np.ndarray) and len(r) < k:
                r = f"policy server {self.ws_url} returned {len(r)} actions, fewer than the {k} to run (--replan-steps)"
            if isinstance(r, str):
                self.env_errors[i] = r
            elif not np.isfinite(r[:k]).all():
                self.env_errors[i] = f"policy server {self.ws_url} returned non-finite actions"
            else:
                out[j] = torch.from_numpy(r[:k])
        return out

    def close(self) -> None:
        for c in self._conns:
            c.close()
        self._pool.shutdown(wait=False, cancel_futures=True)


__all__ = ["ObsMap", "OpenpiPolicy", "RemotePolicy", "RemotePolicyError", "load_obs_map"]
