"""Configuration of the HiF-VLA-style policy network and its two baselines (LeRobot style).

One network, three ways of feeding it history (`model`):

  hif         motion history `hindsight/<cam>` [h, 2, G, G] -> Conv3d + transformer -> one vector that
              modulates the joint expert through AdaLN (scale, shift, gate)
  markov      no history: AdaLN reads a learned constant vector (same code path)
  framestack  the h past RGB frames `frames/<cam>` go through the vision encoder; their tokens are
              appended to the insight tokens; AdaLN reads the learned constant

Ablations: `no_foresight` drops the foresight queries, the motion stream and the motion head;
`history_at_input` (hif only) gives the motion tokens to the insight transformer instead of AdaLN.

Every size is a field, so the small CPU default scales up on a GPU by editing the config.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field, fields
from typing import Literal

MODELS = ("hif", "markov", "framestack")
ModelKind = Literal["hif", "markov", "framestack"]


@dataclass
class HifConfig:
    """Architecture and loss of one policy network; saved as `config.json` next to the weights."""

    model: ModelKind = "hif"
    # Inputs and outputs
    cameras: tuple[str, ...] = ("base",)
    image_size: int = 128  # px, square RGB
    history: int = 8  # h: motion grids (hif) or past frames (framestack); ignored by markov
    chunk: int = 8  # n: actions per query, and foresight steps
    action_dim: int = 7
    state_dim: int = 25  # agent qpos + qvel + tcp pose (loader STATE_KEYS)
    motion_grid: int = 8  # G: image_size / 16 px blocks
    vocab_size: int = 2  # set from the training instructions (pad + unk + words)
    max_words: int = 24  # instruction tokens kept
    # Widths and depths
    dim: int = 64  # d: token width everywhere
    heads: int = 4
    mlp_ratio: float = 2.0
    vision_channels: tuple[int, ...] = (32, 64, 64, 64)  # stride-2 conv stages
    vision_grid: int = 4  # vision tokens per frame = vision_grid ** 2
    insight_layers: int = 2
    hindsight_channels: int = 16
    hindsight_layers: int = 1  # HiF-VLA uses 4 on top of a 7B backbone
    expert_layers: int = 2  # L joint double-stream blocks
    rope_base: float = 10000.0
    # Ablations
    no_foresight: bool = False
    history_at_input: bool = False
    # Loss
    motion_loss_weight: float = 0.01  # lambda on the foresight L1

    def __post_init__(self) -> None:
        self.cameras = tuple(self.cameras)
        self.vision_channels = tuple(int(c) for c in self.vision_channels)
        if self.model not in MODELS:
            raise ValueError(f"model must be one of {MODELS}, got {self.model!r}")
        if self.dim % self.heads or (self.dim // self.heads) % 2:
            raise ValueError(f"dim ({self.dim}) must split into {self.heads} heads of even width (RoPE)")
        if self.history < 0 or self.chunk < 1:
            raise ValueError(f"history must be >= 0 and chunk >= 1, got {self.history}, {self.chunk}")
        if self.history_at_input and self.model != "hif":
            raise ValueError("history_at_input only applies to model='hif' (the others take no motion)")

    # -- derived -----------------------------------------------------------------------------------
    @property
    def history_kind(self) -> str:
        """What the env-side `HistorySupplier` must provide: none | motion | frames."""
        if self.history == 0 or self.model == "markov":
            return "none"
        return "motion" if self.model == "hif" else "frames"

    @property
    def uses_motion(self) -> bool:
        return self.history_kind == "motion"

    @property
    def uses_frames(self) -> bool:
        return self.history_kind == "frames"

    def to_dict(self) -> dict:
        d = asdict(self)
        d["cameras"] = list(self.cameras)
        d["vision_channels"] = list(self.vision_channels)
        return d

    @classmethod
    def from_dict(cls, d: dict) -> HifConfig:
        known = {f.name for f in fields(cls)}
        unknown = sorted(set(d) - known)
        if unknown:
            raise ValueError(f"unknown HifConfig fields {unknown} (checkpoint from a newer version?)")
        return cls(**d)


@dataclass
class NormStats:
    """Normalisation statistics and the instruction vocabulary; saved as `stats.json`."""

    action_mean: list[float] = field(default_factory=lambda: [0.0] * 7)
    action_std: list[float] = field(default_factory=lambda: [1.0] * 7)
    state_mean: list[float] = field(default_factory=lambda: [0.0] * 25)
    state_std: list[float] = field(default_factory=lambda: [1.0] * 25)
    vocab: list[str] = field(default_factory=lambda: ["<pad>", "<unk>"])
    instructions: list[str] = field(default_factory=list)  # training instructions, for reference

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict) -> NormStats:
        return cls(**{f.name: d[f.name] for f in fields(cls) if f.name in d})


__all__ = ["MODELS", "HifConfig", "ModelKind", "NormStats"]
