"""Checkpoints of trained policy networks, and `CheckpointPolicy`: a trained model as a `BatchedPolicy`.

Checkpoint layout (a folder; readable without this code, no pickle anywhere):

  config.json            {"format": "hifvla-ms/policy", "version": 1, "config": HifConfig fields}
  stats.json             NormStats: action/state mean and std, instruction vocabulary
  model.safetensors      the network's parameters and buffers
  optimizer.safetensors  (training runs) optimizer tensors, key "state.<param>.<name>"
  training.json          (training runs) step, optimizer param_groups, trainer config
  rng.safetensors        (training runs) torch RNG states as uint8 tensors, for exact resumes

A training run keeps its checkpoints as `RUN/ckpt/<step>/` (8-digit step) and a symlink
`RUN/ckpt/last` to the newest, as LeRobot's `checkpoints/<step>/` + `checkpoints/last`: each
folder is written whole under a temporary name, fsynced and renamed, and only then is `last`
switched (a new link renamed over the old one), so a crash mid-save never pairs new weights with
an old `training.json` or optimizer state. `RUN`, `RUN/ckpt` and `RUN/ckpt/last` all load; so does
the older layout with the files directly in `RUN/ckpt/`.
"""

from __future__ import annotations

import json
import os
import shutil
from pathlib import Path

import torch
from safetensors.torch import load_file, save_file
from tensordict import TensorDict, TensorDictBase

from hifvla_ms.data.state import STATE_KEYS
from hifvla_ms.durable import fsync_path
from hifvla_ms.policies.base import BatchedPolicy, PolicyRequirements
from hifvla_ms.policies.models import HifConfig, HifPolicyModel, NormStats, PolicyConfig, tokenize

FORMAT, VERSION = "hifvla-ms/policy", 1
LAST = "last"  # RUN/ckpt/last -> RUN/ckpt/<step>
ENV_STATE_KEYS = STATE_KEYS  # hifvla_ms.data.state: the one spelling the loader uses too


class CheckpointError(ValueError):
    """A folder that is not a readable policy checkpoint."""


def _write_json(path: Path, obj) -> None:
    tmp = path.with_suffix(path.suffix + ".tmp")
    tmp.write_text(json.dumps(obj, indent=2) + "\n")
    os.replace(tmp, path)


def save_tensors(path: Path, tensors: dict[str, torch.Tensor]) -> None:
    """Write `tensors` to the safetensors file `path` atomically (a temporary file, then rename)."""
    tmp = path.with_suffix(".tmp")
    save_file({k: v.detach().contiguous().cpu() for k, v in tensors.items()}, str(tmp))
    os.replace(tmp, path)


def save_checkpoint(
    path: str | Path,
    model: HifPolicyModel,
    optimizer: torch.optim.Optimizer | None = None,
    training: dict | None = None,
    rng: dict[str, torch.Tensor] | None = None,
) -> Path:
    """Write `model` (and, for training runs, the optimizer, trainer state and RNG) to folder `path`."""
    path = Path(path)
    path.mkdir(parents=True, exist_ok=True)
    save_tensors(path / "model.safetensors", model.state_dict())
    _write_json(
        path / "config.json", {"format": FORMAT, "version": VERSION, "config": model.config.to_dict()}
    )
    _write_json(path / "stats.json", model.stats.to_dict())
    if optimizer is not None:
        tensors, meta = optimizer_to_tensors(optimizer)
        save_tensors(path / "optimizer.safetensors", tensors)
        training = dict(training or {}, optimizer=meta)
    if rng:
        save_tensors(path / "rng.safetensors", rng)
    if training is not None:
        _write_json(path / "training.json", training)
    return path


def save_run_checkpoint(root: str | Path, step: int, model: HifPolicyModel, **kwargs) -> Path:
    """Write `root/<step>/` whole (see the module docstring), then point `root/last` at it.

    `kwargs` go to `save_checkpoint`; `extra_files`, a function of the folder being written, adds
    more files to it first (the DAgger replay buffer). Returns the new step folder.
    """
    root = Path(root)
    root.mkdir(parents=True, exist_ok=True)
    final, tmp = root / f"{step:08d}", root / f".{step:08d}.tmp"
    if (root / LAST).is_symlink() and os.readlink(root / LAST) == final.name:
        raise FileExistsError(f"{final} is already the last checkpoint of this run")
    for stale in (tmp, final):  # a save that crashed before `last` pointed at it: never referenced
        if stale.exists():
            shutil.rmtree(stale)
    tmp.mkdir()
    extra_files = kwargs.pop("extra_files", None)
    if extra_files is not None:
        extra_files(tmp)
    save_checkpoint(tmp, model, **kwargs)
    for f in tmp.iterdir():
        fsync_path(f)
    fsync_path(tmp)
    os.replace(tmp, final)
    link = root / f".{LAST}.tmp"
    link.unlink(missing_ok=True)
    os.symlink(final.name, link)
    os.replace(link, root / LAST)  # the switch: atomic on POSIX
    fsync_path(root)
    return final


def has_checkpoint(path: str | Path) -> bool:
    """Whether `path` (a run's `ckpt/` folder) already holds a checkpoint, in either layout."""
    path = Path(path)
    return (path / LAST).exists() or (path / "config.json").exists()


def resolve_checkpoint_dir(path: str | Path) -> Path:
    """A checkpoint folder from a folder, a run folder (with `ckpt/`), a run's `ckpt/` (follows
    `last`) or a file inside a checkpoint."""
    path = Path(path)
    if path.is_file():
        path = path.parent
    if not (path / "config.json").exists() and has_checkpoint(path / "ckpt"):
        path = path / "ckpt"
    if (path / LAST).exists():
        path = (path / LAST).resolve()
    if not (path / "config.json").exists() or not (path / "model.safetensors").exists():
        raise CheckpointError(f"{path} is not a policy checkpoint (needs config.json and model.safetensors)")
    return path


DEVICES = ("auto", "cpu", "cuda")


def resolve_device(device: str | torch.device = "auto") -> torch.device:
    """Where a model runs: `auto` -> CUDA where torch sees it, else the CPU; `cuda[:k]` without CUDA
    is an error that names the fix."""
    name = str(device)
    if name not in DEVICES and not name.startswith("cuda:"):
        raise ValueError(f"--device must be one of {DEVICES} (or cuda:K), got {name!r}")
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if name.startswith("cuda") and not torch.cuda.is_available():
        raise ValueError(
            f"--device {name}: torch {torch.__version__} sees no CUDA device; use --device cpu or auto, "
            "or install a CUDA build of torch on a machine with an NVIDIA GPU"
        )
    return torch.device(name)


def load_checkpoint(path: str | Path, device: str | torch.device = "cpu") -> HifPolicyModel:
    """The model saved in `path` (a checkpoint folder, a run folder or a file in one), in eval mode."""
    path = resolve_checkpoint_dir(path)
    doc = json.loads((path / "config.json").read_text())
    if doc.get("format") != FORMAT:
        raise CheckpointError(
            f"{path}/config.json is not a {FORMAT} checkpoint (format={doc.get('format')!r})"
        )
    try:
        config = PolicyConfig.from_dict(doc["config"])  # `type` picks the registered class
    except (TypeError, ValueError) as exc:
        raise CheckpointError(f"{path}/config.json: {exc}") from exc
    stats = NormStats.from_dict(json.loads((path / "stats.json").read_text()))
    model = config.model_class()(config, stats)
    model.load_state_dict(load_file(str(path / "model.safetensors")))
    return model.to(device).eval()


def load_training_state(
    path: str | Path, optimizer: torch.optim.Optimizer | None = None
) -> tuple[dict, dict[str, torch.Tensor]]:
    """(training.json, RNG tensors) of a run checkpoint; loads the optimizer state into `optimizer`."""
    path = resolve_checkpoint_dir(path)
    training = json.loads((path / "training.json").read_text()) if (path / "training.json").exists() else {}
    if optimizer is not None and (path / "optimizer.safetensors").exists():
        optimizer_from_tensors(
            optimizer, load_file(str(path / "optimizer.safetensors")), training["optimizer"]
        )
    rng = load_file(str(path / "rng.safetensors")) if (path / "rng.safetensors").exists() else {}
    return training, rng


def optimizer_to_tensors(optimizer: torch.optim.Optimizer) -> tuple[dict[str, torch.Tensor], dict]:
    """Flatten `optimizer.state_dict()` into safetensors-ready tensors plus JSON metadata."""
    sd = optimizer.state_dict()
    tensors, scalars = {}, {}
    for pid, state in sd["state"].items():
        for name, value in state.items():
            if torch.is_tensor(value):
                tensors[f"state.{pid}.{name}"] = value
            else:
                scalars[f"{pid}.{name}"] = value
    return tensors, {"param_groups": sd["param_groups"], "scalars": scalars}


def optimizer_from_tensors(
    optimizer: torch.optim.Optimizer, tensors: dict[str, torch.Tensor], meta: dict
) -> None:
    state: dict[int, dict] = {}
    for key, value in tensors.items():
        _, pid, name = key.split(".", 2)
        state.setdefault(int(pid), {})[name] = value
    for key, value in meta.get("scalars", {}).items():
        pid, name = key.split(".", 1)
        state.setdefault(int(pid), {})[name] = value
    optimizer.load_state_dict({"state": state, "param_groups": meta["param_groups"]})


def requirements_of(config: HifConfig) -> PolicyRequirements:
    """What the env and `HistorySupplier` must give a model built from `config`."""
    return PolicyRequirements(
        obs="rgb",
        cameras=tuple(config.cameras),
        image_size=config.image_size,
        history=config.history_kind,
        history_length=config.history if config.history_kind != "none" else 0,
        history_stride=config.history_stride,
        chunk=config.chunk,
        motion_source=config.motion_source,
        info_keys=("elapsed_steps",),  # episode starts; the model reads no other info
    )


def instruction_strings(td: TensorDictBase, n: int) -> list[str]:
    """The `instruction` entry of an env TensorDict of batch n as n plain strings."""
    value = td.get("instruction", None)
    if value is None:
        return [""] * n
    if hasattr(value, "tolist"):
        value = value.tolist()
    elif hasattr(value, "data"):
        value = value.data
    if isinstance(value, str):
        return [value] * n
    return [str(v) for v in value]


def env_state(td: TensorDictBase) -> torch.Tensor:
    """Proprioception [N, D] from env keys agent/qpos, agent/qvel, extra/tcp_pose (the loader's order)."""
    missing = [k for k in ENV_STATE_KEYS if k not in td.keys(include_nested=True)]
    if missing:
        raise KeyError(
            f"the observation lacks {missing}; build the env with obs='rgb' (hifvla_ms.envs.make_env)"
        )
    n = td.batch_size[0]
    return torch.cat([td.get(k).reshape(n, -1).float() for k in ENV_STATE_KEYS], dim=-1)


def model_inputs(model: HifPolicyModel, td: TensorDictBase) -> TensorDict:
    """The model's input batch built from an env observation TensorDict (after `HistorySupplier.update`)."""
    cfg = model.config
    n = td.batch_size[0]
    out = TensorDict(
        {
            "state": env_state(td),
            "instruction_tokens": tokenize(instruction_strings(td, n), model.stats.vocab, cfg.max_words),
        },
        batch_size=[n],
    )
    for key in model.input_keys():
        if key in ("state", "instruction_tokens"):
            continue
        value = td.get(key, None)
        if value is None:
            hint = (
                " (run HistorySupplier.update(td) before the policy)"
                if key[0] in ("hindsight", "frames")
                else ""
            )
            raise KeyError(f"the observation lacks {'/'.join(key)}{hint}")
        out.set(key, value)
    return out.to(model.action_mean.device)


class CheckpointPolicy(BatchedPolicy):
    """A trained `HifPolicyModel` driving N envs: predicts action chunks, exposes its foresight.

    `last_foresight` [N, n, 2, G, G] (first camera) and `last_foresight_by_camera` hold the motion
    the model predicted at each env's latest query (zeros before the first, or with no_foresight).
    Actions are un-normalised with the checkpoint's statistics and clipped to [-1, 1].
    """

    def __init__(self, model: HifPolicyModel, num_envs: int, policy_id: str | None = None):
        self.requirements = requirements_of(model.config)  # read by BatchedPolicy.__init__
        super().__init__(num_envs=num_envs, action_dim=model.config.action_dim)
        self.model = model.eval()
        cfg = model.config
        self.policy_id = policy_id or f"{cfg.model}:h{cfg.history}"
        self.in_keys = [("info", "elapsed_steps"), "instruction", *ENV_STATE_KEYS] + [
            k for k in model.input_keys() if k not in ("state", "instruction_tokens")
        ]
        g = cfg.motion_grid
        self.last_foresight_by_camera = {c: torch.zeros(num_envs, cfg.chunk, 2, g, g) for c in cfg.cameras}

    @classmethod
    def from_checkpoint(
        cls, path: str | Path, num_envs: int, device: str | torch.device = "cpu"
    ) -> CheckpointPolicy:
        path = resolve_checkpoint_dir(path)
        return cls(load_checkpoint(path, device), num_envs, policy_id=f"ckpt:{path}")

    @property
    def predicts_foresight(self) -> bool:
        """Whether the model predicts future motion (the evaluator then scores it)."""
        return not self.model.config.no_foresight

    @property
    def last_foresight(self) -> torch.Tensor:
        return self.last_foresight_by_camera[self.model.config.cameras[0]]

    def reset_envs(self, env_idx: torch.Tensor) -> None:
        for v in self.last_foresight_by_camera.values():
            v[env_idx.cpu()] = 0.0

    def predict_chunk(self, td: TensorDictBase, env_idx: torch.Tensor) -> torch.Tensor:
        idx = env_idx.to(td.device) if td.device is not None else env_idx
        batch = model_inputs(self.model, td[idx])
        actions, foresight = self.model.predict(batch)
        if foresight is not None:
            for i, cam in enumerate(self.model.config.cameras):
                self.last_foresight_by_camera[cam][env_idx.cpu()] = foresight[:, :, i].float().cpu()
        return actions.clamp(-1.0, 1.0)


__all__ = [
    "CheckpointError",
    "CheckpointPolicy",
    "env_state",
    "instruction_strings",
    "load_checkpoint",
    "load_training_state",
    "model_inputs",
    "resolve_device",
    "requirements_of",
    "has_checkpoint",
    "resolve_checkpoint_dir",
    "save_checkpoint",
    "save_run_checkpoint",
    "save_tensors",
]
