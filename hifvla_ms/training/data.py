"""Offline training data: normalisation statistics, the model config a dataset implies, batches."""

from __future__ import annotations

import numpy as np
import torch
from tensordict import TensorDict

from hifvla_ms.policies.models import NormStats, PolicyConfig, build_vocab, clean_instruction, tokenize

MIN_STD = 1e-2  # constant dimensions (the gripper of button pressing) keep a finite scale


def compute_stats(dataset) -> NormStats:
    """Action/state mean and std over every step of `dataset`, and its instruction vocabulary."""
    if hasattr(dataset, "episodes"):  # WindowDataset: use the raw arrays, every step once
        actions = np.concatenate([e["actions"] for e in dataset.episodes])
        states = np.concatenate([e["state"] for e in dataset.episodes])
    else:
        windows = [dataset[i] for i in range(len(dataset))]
        actions = torch.stack([w["actions"][0] for w in windows]).numpy()
        states = torch.stack([w["state"] for w in windows]).numpy()
    instructions = [clean_instruction(s) for s in dataset.instructions]
    return NormStats(
        action_mean=actions.mean(0).tolist(),
        action_std=np.maximum(actions.std(0), MIN_STD).tolist(),
        state_mean=states.mean(0).tolist(),
        state_std=np.maximum(states.std(0), MIN_STD).tolist(),
        vocab=build_vocab(instructions),
        instructions=instructions,
    )


def model_config_for(dataset, stats: NormStats, model: str = "hif", **overrides) -> PolicyConfig:
    """The config of registered policy type `model` with input/output shapes matching `dataset`
    (image size, grid, dims, vocab)."""
    sample = dataset[0]
    cams = tuple(overrides.pop("cameras", None) or dataset.cameras)
    rgb = sample.get(("rgb", cams[0]))
    grid = sample.get(("foresight", cams[0])).shape[-1]
    return PolicyConfig.get_choice_class(model)(
        cameras=cams,
        image_size=int(rgb.shape[0]),
        motion_grid=int(grid),
        action_dim=int(sample["actions"].shape[-1]),
        state_dim=int(sample["state"].shape[-1]),
        vocab_size=len(stats.vocab),
        motion_source=dataset.motion_source,
        **overrides,
    )


class OfflineBatches:
    """Random training batches from a `WindowDataset`, drawn with a seeded `torch.Generator`.

    Each batch holds exactly the model's input and target keys, plus `motion_mask` = 1 (these
    windows have true foresight targets).
    """

    def __init__(self, dataset, keys: list, vocab: list[str], max_words: int, seed: int = 0):
        self.dataset, self.keys = dataset, keys
        self.generator = torch.Generator().manual_seed(seed)
        texts = [clean_instruction(s) for s in dataset.instructions]
        self.instruction_tokens = tokenize(texts, vocab, max_words)  # [num_instructions, W]

    def sample(self, batch_size: int) -> TensorDict:
        idx = torch.randint(len(self.dataset), (batch_size,), generator=self.generator)
        windows = torch.stack([self.dataset[int(i)] for i in idx])
        windows.set("instruction_tokens", self.instruction_tokens[windows["instruction_id"]])
        batch = windows.select(*[k for k in self.keys if k != "instruction_tokens"], "instruction_tokens")
        batch.set("motion_mask", torch.ones(batch_size))
        return batch


def check_motion_source(checkpoint_source: str, data_source: str, allow: bool = False) -> None:
    """Stop when a checkpoint trained on `checkpoint_source` motion meets data of another source."""
    if checkpoint_source != data_source and not allow:
        raise MotionSourceMismatch(
            f"the checkpoint was trained on {checkpoint_source} motion but the data holds "
            f"{data_source} motion (sources differ in search precision and vector choice). Use data "
            f"collected with --motion {checkpoint_source}, or pass --allow-motion-mismatch"
        )


class MotionSourceMismatch(ValueError):
    """A checkpoint and a dataset whose motion vectors come from different sources."""


__all__ = [
    "MIN_STD",
    "MotionSourceMismatch",
    "OfflineBatches",
    "check_motion_source",
    "compute_stats",
    "model_config_for",
]
