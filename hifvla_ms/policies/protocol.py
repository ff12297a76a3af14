"""The wire format of our policy server: msgpack-numpy (openpi's bytes) and the two request kinds.

On connect the server sends a metadata dict (openpi's handshake). Then each binary message is one
request, answered by one reply. Two request kinds share a connection:

* **Batched** (`hifvla-ms/1`, our evaluator): a message with `num_envs` is one request for a batch
  of envs: `{"session": str, "num_envs": int, "env_ids": [int], "reset": [bool],
  "obs": {"rgb/base": uint8 [B, H, W, 3], "agent/qpos": ..., ...}, "instruction": [str]}`.
  `reset[i]` says env `env_ids[i]` starts a new episode. The client computes any motion or frame
  history itself and sends it under `hindsight/...`, `frames/...`. Reply:
  `{"actions": float32 [B, chunk, A], "server_timing": {"infer_ms": float}}`, or `{"error": str}`.
* **Single observation** (openpi's protocol, `openpi_client.WebsocketClientPolicy`): a message
  without `num_envs` is one env's observation: the metadata's `observation_keys` at the top level
  (no batch dimension) plus `"prompt"` (the instruction), and optionally `"reset": true`. The
  server keeps that connection's episode, motion and frame history itself. Reply:
  `{"actions": float32 [chunk, A], "server_timing": {...}, "policy_timing": {...}}`. An error is
  a text frame with the message, then a close with code 1011, as openpi's server does.

Arrays travel in openpi's msgpack-numpy layout (`__ndarray__`, `data`, `dtype`, `shape`), so
`openpi_client.msgpack_numpy` and this module read each other's bytes. Nothing is unpickled: only
numeric dtypes are accepted.
"""

from __future__ import annotations

from typing import Any

import msgpack
import numpy as np
import torch
from tensordict import NonTensorStack, TensorDict, TensorDictBase

from hifvla_ms.policies.base import PolicyRequirements

PROTOCOL = "hifvla-ms/1"
DEFAULT_MAX_MESSAGE_BYTES = 64 * 2**20
PROMPT_KEY = "prompt"  # openpi's name for the instruction in a single-observation request
RESET_KEY = "reset"  # single-observation requests: true starts a new episode on that connection
ERROR_CLOSE_CODE = 1011  # websocket "internal error": openpi's server closes with it after an error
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
    """The batched `obs` dict a remote policy with requirements `req` needs, for envs `env_idx`."""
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
        if arr.ndim == 0 or arr.shape[0] != len(env_ids):
            raise ValueError(
                f"obs[{key!r}] has shape {tuple(arr.shape)}: its first dimension must be one row per "
                f"env id ({len(env_ids)})"
            )
        full = torch.zeros((num_envs, *arr.shape[1:]), dtype=arr.dtype)
        full[ids] = arr
        td.set(tuple(key.split("/")), full)
    names = [""] * num_envs
    for i, s in zip(env_ids, instructions, strict=True):
        names[i] = str(s)
    td.set("instruction", NonTensorStack(*names, batch_size=[num_envs]))
    return td
