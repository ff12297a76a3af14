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

A policy type is one registered config class (LeRobot's ``PreTrainedConfig.register_subclass``
pattern): ``@PolicyConfig.register_subclass("name")`` on a dataclass. The class owns its data
contract (``HISTORY_KIND``: what the `HistorySupplier` and the loader must give it, ``STATE_KEYS``,
``input_keys()``) and its network (``model_class()``); ``to_dict`` saves ``type``, ``from_dict``
dispatches on it (checkpoints from before ``type`` carry ``model`` instead, which is read the same
way). ``--model`` choices, checkpoint loading and the history sweep all go through the registry.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field, fields
from typing import Any, ClassVar, Literal

from hifvla_ms.data.state import STATE_DIM, STATE_KEYS

ModelKind = Literal["hif", "markov", "framestack"]
HistoryKind = Literal["none", "motion", "frames"]


class PolicyConfig:
    """Base of the registered policy configs: the registry and the data contract's shape."""

    type: ClassVar[str] = ""
    HISTORY_KIND: ClassVar[HistoryKind] = "none"
    STATE_KEYS: ClassVar[tuple[tuple[str, str], ...]] = STATE_KEYS  # env keys of the state vector
    _registry: ClassVar[dict[str, type[PolicyConfig]]] = {}

    # ---------------------------------------------------------------- registry
    @classmethod
    def register_subclass(cls, name: str):
        """Class decorator: register a config class as policy type ``name`` (its ``type``)."""

        def wrap(sub: type[PolicyConfig]) -> type[PolicyConfig]:
            known = PolicyConfig._registry.get(name)
            if known is not None and known.__qualname__ != sub.__qualname__:
                raise ValueError(f"policy type {name!r} is already {known.__qualname__}")
            sub.type = name
            PolicyConfig._registry[name] = sub
            return sub

        return wrap

    @classmethod
    def get_choice_class(cls, name: str) -> type[PolicyConfig]:
        """The config class of policy type ``name`` (ValueError naming the registered types)."""
        if name not in PolicyConfig._registry:
            raise ValueError(f"unknown policy type {name!r}; registered: {sorted(PolicyConfig._registry)}")
        return PolicyConfig._registry[name]

    @classmethod
    def choices(cls) -> list[str]:
        """Registered policy types, in registration order (the ``--model`` choices)."""
        return list(PolicyConfig._registry)

    @classmethod
    def for_history(cls, kind: HistoryKind) -> type[PolicyConfig]:
        """The first registered type whose history kind is ``kind`` (the sweep's dispatch)."""
        for sub in PolicyConfig._registry.values():
            if kind == sub.HISTORY_KIND:
                return sub
        raise ValueError(f"no registered policy type takes history {kind!r}")

    @staticmethod
    def from_dict(d: dict[str, Any]) -> PolicyConfig:
        """The registered config saved as ``d``: ``type`` picks the class (old dicts: ``model``)."""
        d = dict(d)
        kind = d.pop("type", None)
        legacy = d.pop("model", None)  # checkpoints from before `type` name the kind here
        if kind is not None and legacy is not None and legacy != kind:
            raise ValueError(f"config says type={kind!r} but model={legacy!r}")
        sub = PolicyConfig.get_choice_class(kind or legacy or "hif")
        known = {f.name for f in fields(sub)}
        unknown = sorted(set(d) - known)
        if unknown:
            raise ValueError(f"unknown {sub.__name__} fields {unknown} (checkpoint from a newer version?)")
        return sub(**d)

    # ---------------------------------------------------------------- the data contract
    @property
    def model(self) -> str:
        """The policy type (the name ``--model`` takes); kept for readers of older code."""
        return self.type

    @property
    def history_kind(self) -> HistoryKind:
        """What the env-side `HistorySupplier` (and the loader) must provide: none | motion | frames."""
        return "none" if getattr(self, "history", 0) == 0 else self.HISTORY_KIND

    def input_keys(self) -> list:
        """TensorDict keys of one model input batch (what the loader yields, what the supplier fills)."""
        cams = tuple(getattr(self, "cameras", ()))
        keys: list = [*[("rgb", c) for c in cams], "state", "instruction_tokens"]
        if self.history_kind == "motion":
            keys += [("hindsight", c) for c in cams]
        if self.history_kind == "frames":
            keys += [("frames", c) for c in cams]
        return keys

    def model_class(self) -> type:
        """The network class this config builds (``model_class()(config, stats)``)."""
        raise NotImplementedError


@PolicyConfig.register_subclass("hif")
@dataclass
class HifConfig(PolicyConfig):
    """Architecture and loss of one policy network; saved as `config.json` next to the weights.

    Policy type ``hif``: motion history through the hindsight encoder into AdaLN. Its baselines
    ``markov`` and ``framestack`` are the subclasses below (same network, other history)."""

    HISTORY_KIND: ClassVar[HistoryKind] = "motion"
    # Inputs and outputs
    cameras: tuple[str, ...] = ("base",)
    image_size: int = 128  # px, square RGB
    history: int = 8  # h: motion grids (hif) or past frames (framestack); ignored by markov
    history_stride: int = 1  # S: grids/frames S steps apart, a window spans h*S steps (motion/history.py)
    chunk: int = 8  # n: actions per query, and foresight steps
    action_dim: int = 7
    state_dim: int = STATE_DIM  # agent qpos + qvel + tcp pose (hifvla_ms.data.state)
    motion_grid: int = 8  # G: image_size / 16 px blocks
    # Where the motion the model was trained on came from (the datasets' `obs/motion/<cam>` `codec`
    # attribute: mpeg4 | h264 | blockmatch); evaluation and serving compute live motion the same way.
    # Checkpoints written before this field load as mpeg4, the only source evaluation used then.
    motion_source: str = "mpeg4"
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
        if self.dim % self.heads or (self.dim // self.heads) % 2:
            raise ValueError(f"dim ({self.dim}) must split into {self.heads} heads of even width (RoPE)")
        if self.history < 0 or self.chunk < 1:
            raise ValueError(f"history must be >= 0 and chunk >= 1, got {self.history}, {self.chunk}")
        if self.history_stride < 1:
            raise ValueError(
                f"history_stride must be >= 1 (1: consecutive frames), got {self.history_stride}"
            )
        if self.history_at_input and self.model != "hif":
            raise ValueError("history_at_input only applies to model='hif' (the others take no motion)")

    # -- derived -----------------------------------------------------------------------------------
    def model_class(self) -> type:
        from hifvla_ms.policies.models.modeling_hif import HifPolicyModel

        return HifPolicyModel

    @property
    def uses_motion(self) -> bool:
        return self.history_kind == "motion"

    @property
    def uses_frames(self) -> bool:
        return self.history_kind == "frames"

    def to_dict(self) -> dict:
        d = {"type": self.type, **asdict(self)}
        d["cameras"] = list(self.cameras)
        d["vision_channels"] = list(self.vision_channels)
        return d


@PolicyConfig.register_subclass("markov")
@dataclass
class MarkovConfig(HifConfig):
    """Policy type ``markov``: no history (AdaLN reads a learned constant; same code path)."""

    HISTORY_KIND: ClassVar[HistoryKind] = "none"


@PolicyConfig.register_subclass("framestack")
@dataclass
class FramestackConfig(HifConfig):
    """Policy type ``framestack``: the h past RGB frames through the vision encoder, as extra tokens."""

    HISTORY_KIND: ClassVar[HistoryKind] = "frames"


MODELS = tuple(PolicyConfig.choices())  # ("hif", "markov", "framestack"): registered types


@dataclass
class NormStats:
    """Normalisation statistics and the instruction vocabulary; saved as `stats.json`."""

    action_mean: list[float] = field(default_factory=lambda: [0.0] * 7)
    action_std: list[float] = field(default_factory=lambda: [1.0] * 7)
    state_mean: list[float] = field(default_factory=lambda: [0.0] * STATE_DIM)
    state_std: list[float] = field(default_factory=lambda: [1.0] * STATE_DIM)
    vocab: list[str] = field(default_factory=lambda: ["<pad>", "<unk>"])
    instructions: list[str] = field(default_factory=list)  # training instructions, for reference

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict) -> NormStats:
        return cls(**{f.name: d[f.name] for f in fields(cls) if f.name in d})


__all__ = [
    "MODELS",
    "FramestackConfig",
    "HifConfig",
    "HistoryKind",
    "MarkovConfig",
    "ModelKind",
    "NormStats",
    "PolicyConfig",
]
