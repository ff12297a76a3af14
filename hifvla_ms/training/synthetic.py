"""In-memory windows with `WindowDataset`'s keys, for tests and the latency benchmark.

Actions are a fixed function of the state, so a model can learn them in a few dozen steps.
"""

from __future__ import annotations

import numpy as np
import torch
from tensordict import TensorDict

from hifvla_ms.data.state import STATE_DIM

INSTRUCTIONS = (
    "press the red button, then the green button, then the blue button",
    "press the blue button, then the red button, then the green button",
)


class SyntheticWindows:
    """`num_windows` random training windows (uint8 frames, motion grids, state-driven actions)."""

    def __init__(
        self,
        num_windows: int = 16,
        image_size: int = 64,
        history: int = 4,
        chunk: int = 8,
        cameras: tuple[str, ...] = ("base",),
        state_dim: int = STATE_DIM,
        action_dim: int = 7,
        seed: int = 0,
    ):
        g = torch.Generator().manual_seed(seed)
        grid = image_size // 16
        self.cameras, self.history, self.chunk = tuple(cameras), history, chunk
        self.instructions = list(INSTRUCTIONS)
        self.task_ids = ["PressButtonsInOrder-v1"]
        self.motion_source = "mpeg4"  # as WindowDataset: the provenance of the motion grids
        state = torch.randn(num_windows, state_dim, generator=g)
        actions = torch.tanh(state[:, :action_dim, None] + 0.1 * torch.arange(chunk)).transpose(1, 2)
        self._items = []
        for i in range(num_windows):
            td = TensorDict(
                {
                    "actions": actions[i].contiguous(),
                    "state": state[i],
                    "instruction_id": torch.tensor(i % len(INSTRUCTIONS)),
                    "task_id": torch.tensor(0),
                },
                batch_size=[],
            )
            for cam in self.cameras:
                td.set(
                    ("rgb", cam),
                    torch.randint(0, 256, (image_size, image_size, 3), generator=g, dtype=torch.uint8),
                )
                td.set(
                    ("frames", cam),
                    torch.randint(
                        0, 256, (history, image_size, image_size, 3), generator=g, dtype=torch.uint8
                    ),
                )
                td.set(("hindsight", cam), torch.randn(history, 2, grid, grid, generator=g))
                td.set(("foresight", cam), torch.randn(chunk, 2, grid, grid, generator=g))
            self._items.append(td)
        # Raw per-step arrays, as WindowDataset exposes them (used for the statistics)
        self.episodes = [dict(actions=actions[:, 0].numpy(), state=np.asarray(state.numpy()))]

    def __len__(self) -> int:
        return len(self._items)

    def __getitem__(self, index: int) -> TensorDict:
        return self._items[index].clone()


__all__ = ["SyntheticWindows"]


# The smallest sensible network (HifConfig overrides): for tests and smoke runs on 2 cores.
TINY_MODEL = dict(
    dim=32,
    heads=2,
    vision_channels=(8, 16, 16, 16),
    hindsight_channels=8,
    insight_layers=1,
    hindsight_layers=1,
    expert_layers=2,
)
