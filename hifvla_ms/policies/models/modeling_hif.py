"""The HiF-VLA-style policy network (`HifPolicyModel`) and its `markov` / `framestack` variants.

Data flow for a batch of B observations (see `configuration_hif.py` for the knobs):

  insight tokens   conv vision encoder on rgb/<cam> (uint8 HWC)       [B, cams * P, d]
                   (+ framestack: the h past frames, time-embedded)  [B, cams * h * P, d]
                   instruction word tokens (learned embedding)        [B, W, d]
                   proprio state token                                [B, 1, d]
                   (+ history_at_input: hindsight motion tokens)
  queries          n foresight queries + n action queries, learnable, appended to the insight
                   tokens; a pre-norm transformer reads them out
  hindsight        Conv3d over [h, 2, G, G] per camera -> tokens -> transformer -> cls vector c
                   (markov / framestack / history_at_input: c is a learned constant)
  joint expert     L double-stream blocks: motion stream (from the foresight queries) and action
                   stream (from the action queries), each with its own norms, QKV and MLP; joint
                   attention over both with RoPE on the step index; AdaLN (shift, scale, gate) from c
  heads            actions [B, n, A] (normalised, L1) and foresight motion [B, n, cams, 2, G, G]
                   (L1, weight lambda)
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from hifvla_ms.policies.models.configuration_hif import HifConfig, NormStats

IMAGE_MEAN, IMAGE_STD = 0.5, 0.25


def _encoder(cfg: HifConfig, layers: int) -> nn.TransformerEncoder:
    layer = nn.TransformerEncoderLayer(
        cfg.dim,
        cfg.heads,
        int(cfg.dim * cfg.mlp_ratio),
        dropout=0.0,
        activation="gelu",
        batch_first=True,
        norm_first=True,
    )
    return nn.TransformerEncoder(layer, layers, enable_nested_tensor=False)


def _param(*shape: int) -> nn.Parameter:
    return nn.Parameter(torch.randn(*shape) * 0.02)


# -- insight ----------------------------------------------------------------------------------------
class VisionEncoder(nn.Module):
    """uint8 [B, H, W, 3] -> tokens [B, vision_grid**2, d]: stride-2 conv stages, pooled, projected."""

    def __init__(self, cfg: HifConfig):
        super().__init__()
        layers, c_in = [], 3
        for i, c in enumerate(cfg.vision_channels):
            k = 5 if i == 0 else 3
            layers += [nn.Conv2d(c_in, c, k, stride=2, padding=k // 2), nn.GroupNorm(min(8, c), c), nn.GELU()]
            c_in = c
        self.net = nn.Sequential(*layers)
        self.pool = nn.AdaptiveAvgPool2d(cfg.vision_grid)
        self.proj = nn.Linear(c_in, cfg.dim)
        self.pos = _param(cfg.vision_grid**2, cfg.dim)

    def forward(self, rgb: torch.Tensor) -> torch.Tensor:
        x = rgb.permute(0, 3, 1, 2).float().div(255.0).sub(IMAGE_MEAN).div(IMAGE_STD)
        x = self.pool(self.net(x)).flatten(2).transpose(1, 2)  # [B, P, C]
        return self.proj(x) + self.pos


class HindsightEncoder(nn.Module):
    """Motion history [B, cams, h, 2, G, G] -> (conditioning vector [B, d], motion tokens [B, T, d]).

    A 3x3x3 Conv3d mixes neighbouring steps and cells; a second Conv3d patchifies each grid into
    2 x 2 tokens and, for even h, merges pairs of steps (HiF-VLA's shallow 3D convolutions "reduce
    temporal redundancy"); a small transformer with a cls token pools the h/2 * 4 tokens per camera.
    Kept lean on purpose (one position table, no pooling op when the grid divides evenly): its cost
    is what hif adds to markov at every query.
    """

    SPATIAL = 2  # motion tokens per grid = SPATIAL ** 2

    def __init__(self, cfg: HifConfig):
        super().__init__()
        c, d = cfg.hindsight_channels, cfg.dim
        patch = max(cfg.motion_grid // self.SPATIAL, 1)
        stride_t = 2 if cfg.history % 2 == 0 else 1
        steps = cfg.history // stride_t  # tokens per cell along time
        self.conv = nn.Sequential(
            nn.Conv3d(2, c, 3, padding=1),
            nn.GELU(),
            nn.Conv3d(c, d, (stride_t, patch, patch), stride=(stride_t, patch, patch)),
        )
        exact = cfg.motion_grid == patch * self.SPATIAL
        self.pool = None if exact else nn.AdaptiveAvgPool3d((steps, self.SPATIAL, self.SPATIAL))
        # Learned position of every token: camera x time x cell, one table.
        self.pos = _param(len(cfg.cameras), steps * self.SPATIAL**2, d)
        self.cls = _param(1, 1, d)
        self.transformer = _encoder(cfg, cfg.hindsight_layers)
        self.norm = nn.LayerNorm(d)

    def forward(self, motion: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        b, cams = motion.shape[:2]
        x = self.conv(motion.flatten(0, 1).transpose(1, 2))  # [B*cams, d, h', S, S]
        if self.pool is not None:
            x = self.pool(x)
        x = x.flatten(2).transpose(1, 2).unflatten(0, (b, cams)) + self.pos  # [B, cams, h'*S*S, d]
        out = self.transformer(torch.cat([self.cls.expand(b, -1, -1), x.flatten(1, 2)], dim=1))
        return self.norm(out[:, 0]), out[:, 1:]


# -- joint expert -----------------------------------------------------------------------------------
def rope(x: torch.Tensor, pos: torch.Tensor, base: float) -> torch.Tensor:
    """Rotary position embedding of x [B, H, T, Dh] at integer positions pos [T] (rotate-half form)."""
    half = x.shape[-1] // 2
    freqs = base ** (-torch.arange(half, device=x.device, dtype=torch.float32) / half)
    angles = pos.to(torch.float32)[:, None] * freqs[None]  # [T, half]
    cos, sin = angles.cos().to(x.dtype), angles.sin().to(x.dtype)
    x1, x2 = x[..., :half], x[..., half:]
    return torch.cat([x1 * cos - x2 * sin, x1 * sin + x2 * cos], dim=-1)


def modulate(x: torch.Tensor, shift: torch.Tensor, scale: torch.Tensor) -> torch.Tensor:
    return x * (1 + scale[:, None]) + shift[:, None]


class Stream(nn.Module):
    """One stream's own parameters: norms, QKV, output projection, MLP and AdaLN modulation."""

    def __init__(self, d: int, mlp_ratio: float):
        super().__init__()
        self.norm1 = nn.LayerNorm(d, elementwise_affine=False)
        self.qkv = nn.Linear(d, 3 * d)
        self.proj = nn.Linear(d, d)
        self.norm2 = nn.LayerNorm(d, elementwise_affine=False)
        self.mlp = nn.Sequential(
            nn.Linear(d, int(d * mlp_ratio)), nn.GELU(), nn.Linear(int(d * mlp_ratio), d)
        )
        self.ada = nn.Sequential(nn.SiLU(), nn.Linear(d, 6 * d))  # shift/scale/gate for attn and MLP


class JointBlock(nn.Module):
    """Double-stream block: per-stream norms/QKV/MLP, joint attention with RoPE, AdaLN from `cond`."""

    def __init__(self, cfg: HifConfig, num_streams: int):
        super().__init__()
        self.heads, self.rope_base = cfg.heads, cfg.rope_base
        self.streams = nn.ModuleList(Stream(cfg.dim, cfg.mlp_ratio) for _ in range(num_streams))

    def forward(self, xs: list[torch.Tensor], cond: torch.Tensor, pos: torch.Tensor) -> list[torch.Tensor]:
        b, d = cond.shape
        mods = [s.ada(cond).chunk(6, dim=-1) for s in self.streams]
        qkv = []
        for x, s, (shift, scale, _, _, _, _) in zip(xs, self.streams, mods, strict=True):
            qkv.append(s.qkv(modulate(s.norm1(x), shift, scale)).view(b, x.shape[1], 3, self.heads, -1))
        q, k, v = torch.cat(qkv, dim=1).permute(2, 0, 3, 1, 4)  # each [B, H, T, Dh]
        q, k = rope(q, pos, self.rope_base), rope(k, pos, self.rope_base)
        attn = F.scaled_dot_product_attention(q, k, v).transpose(1, 2).reshape(b, -1, d)
        out, start = [], 0
        for x, s, (_, _, gate1, shift2, scale2, gate2) in zip(xs, self.streams, mods, strict=True):
            a = attn[:, start : start + x.shape[1]]
            start += x.shape[1]
            x = x + gate1[:, None] * s.proj(a)
            x = x + gate2[:, None] * s.mlp(modulate(s.norm2(x), shift2, scale2))
            out.append(x)
        return out


# -- the policy network -----------------------------------------------------------------------------
class HifPolicyModel(nn.Module):
    """Observation batch (a TensorDict) in; normalised action chunk and foresight motion out.

    Batch keys: `rgb/<cam>` uint8 [B, H, W, 3], `state` float [B, D] (raw), `instruction_tokens`
    int64 [B, W], and by history kind `hindsight/<cam>` [B, h, 2, G, G] or `frames/<cam>`
    [B, h, H, W, 3]. Training adds `actions` [B, n, A] (raw), `foresight/<cam>` [B, n, 2, G, G]
    and optionally `motion_mask` [B] (0 where no foresight target exists, e.g. DAgger samples).
    Normalisation statistics live in the model (buffers, from `NormStats`), so the policy and the
    trainer cannot disagree about them.
    """

    def __init__(self, config: HifConfig, stats: NormStats | None = None):
        super().__init__()
        cfg = self.config = config
        self.stats = stats or NormStats(
            action_mean=[0.0] * cfg.action_dim,
            action_std=[1.0] * cfg.action_dim,
            state_mean=[0.0] * cfg.state_dim,
            state_std=[1.0] * cfg.state_dim,
        )
        s = self.stats
        self.register_buffer("action_mean", torch.tensor(s.action_mean, dtype=torch.float32))
        self.register_buffer("action_std", torch.tensor(s.action_std, dtype=torch.float32))
        self.register_buffer("state_mean", torch.tensor(s.state_mean, dtype=torch.float32))
        self.register_buffer("state_std", torch.tensor(s.state_std, dtype=torch.float32))
        d, n, cams = cfg.dim, cfg.chunk, len(cfg.cameras)
        # Insight
        self.vision = VisionEncoder(cfg)
        self.camera_emb = _param(cams, 1, d)
        if cfg.uses_frames:
            self.frame_time = _param(cfg.history, 1, d)  # past frame j of h (the current frame has none)
        self.word_emb = nn.Embedding(cfg.vocab_size, d, padding_idx=0)
        self.word_pos = _param(cfg.max_words, d)
        self.state_proj = nn.Linear(cfg.state_dim, d)
        self.action_queries = _param(n, d)
        if not cfg.no_foresight:
            self.foresight_queries = _param(n, d)
        self.insight = _encoder(cfg, cfg.insight_layers)
        # Hindsight (or the learned constant that replaces it, so the AdaLN path is the same)
        if cfg.uses_motion:
            self.hindsight = HindsightEncoder(cfg)
        if not cfg.uses_motion or cfg.history_at_input:
            self.cond_const = _param(d)
        # Joint expert and heads
        streams = 1 if cfg.no_foresight else 2
        self.blocks = nn.ModuleList(JointBlock(cfg, streams) for _ in range(cfg.expert_layers))
        self.action_head = nn.Sequential(nn.LayerNorm(d), nn.Linear(d, cfg.action_dim))
        if not cfg.no_foresight:
            self.motion_head = nn.Sequential(nn.LayerNorm(d), nn.Linear(d, cams * 2 * cfg.motion_grid**2))

    # -- helpers -----------------------------------------------------------------------------------
    def input_keys(self) -> list:
        return self.config.input_keys()  # the config owns the data contract

    def target_keys(self) -> list:
        keys = ["actions"]
        if not self.config.no_foresight:
            keys += [("foresight", c) for c in self.config.cameras]
        return keys

    def normalize_actions(self, a: torch.Tensor) -> torch.Tensor:
        return (a - self.action_mean) / self.action_std

    def unnormalize_actions(self, a: torch.Tensor) -> torch.Tensor:
        return a * self.action_std + self.action_mean

    def _motion(self, batch) -> torch.Tensor:
        cfg = self.config
        m = torch.stack([batch.get(("hindsight", c)) for c in cfg.cameras], dim=1).float()
        if m.shape[2] != cfg.history:
            raise ValueError(
                f"hindsight has {m.shape[2]} steps, the model was built for history={cfg.history}"
            )
        return m

    # -- forward -----------------------------------------------------------------------------------
    def forward(self, batch) -> dict[str, torch.Tensor]:
        cfg = self.config
        state = batch.get("state").float()
        b = state.shape[0]
        # History: AdaLN conditioning vector and (history_at_input) motion tokens
        motion_tokens = None
        if cfg.uses_motion:
            cond, motion_tokens = self.hindsight(self._motion(batch))
            if cfg.history_at_input:
                cond = self.cond_const.expand(b, -1)
            else:
                motion_tokens = None
        else:
            cond = self.cond_const.expand(b, -1)
        # Insight tokens
        tokens = []
        for i, cam in enumerate(cfg.cameras):
            tokens.append(self.vision(batch.get(("rgb", cam))) + self.camera_emb[i])
            if cfg.uses_frames:
                frames = batch.get(("frames", cam))  # [B, h, H, W, 3]
                past = self.vision(frames.flatten(0, 1)).unflatten(0, (b, cfg.history))
                past = past + self.frame_time + self.camera_emb[i]
                tokens.append(past.flatten(1, 2))
        words = batch.get("instruction_tokens").long()[:, : cfg.max_words]
        word_start = sum(t.shape[1] for t in tokens)
        tokens.append(self.word_emb(words) + self.word_pos[: words.shape[1]])
        tokens.append(self.state_proj((state - self.state_mean) / self.state_std)[:, None])
        if motion_tokens is not None:
            tokens.append(motion_tokens)
        queries = [self.action_queries] if cfg.no_foresight else [self.foresight_queries, self.action_queries]
        queries = torch.cat(queries).expand(b, -1, -1)
        x = torch.cat(tokens + [queries], dim=1)
        pad = torch.zeros(b, x.shape[1], dtype=torch.bool, device=x.device)
        pad[:, word_start : word_start + words.shape[1]] = words == 0
        x = self.insight(x, src_key_padding_mask=pad)[:, -queries.shape[1] :]
        # Joint expert: motion stream + action stream, RoPE on the chunk step index
        n = cfg.chunk
        streams = [x] if cfg.no_foresight else [x[:, :n], x[:, n:]]
        pos = torch.arange(n, device=x.device).repeat(len(streams))
        for block in self.blocks:
            streams = block(streams, cond, pos)
        out = {"actions": self.action_head(streams[-1])}  # normalised [B, n, A]
        if not cfg.no_foresight:
            g = cfg.motion_grid
            out["foresight"] = self.motion_head(streams[0]).view(b, n, len(cfg.cameras), 2, g, g)
        return out

    def compute_loss(self, batch) -> tuple[torch.Tensor, dict[str, float]]:
        """L1(actions, normalised) + lambda * L1(foresight motion); returns (loss, metrics)."""
        out = self(batch)
        target = self.normalize_actions(batch.get("actions").float())
        action_loss = F.l1_loss(out["actions"], target)
        loss, metrics = action_loss, {"action_l1": action_loss.item()}
        if "foresight" in out:
            fs = torch.stack([batch.get(("foresight", c)) for c in self.config.cameras], dim=2).float()
            per_sample = (out["foresight"] - fs).abs().flatten(1).mean(1)
            mask = batch.get("motion_mask", None)
            mask = torch.ones_like(per_sample) if mask is None else mask.float().reshape(-1)
            motion_loss = (per_sample * mask).sum() / mask.sum().clamp_min(1.0)
            loss = loss + self.config.motion_loss_weight * motion_loss
            metrics["motion_l1"] = motion_loss.item()
        metrics["loss"] = loss.item()
        return loss, metrics

    @torch.no_grad()
    def predict(self, batch) -> tuple[torch.Tensor, torch.Tensor | None]:
        """(actions [B, n, A] in env units, foresight [B, n, cams, 2, G, G] or None)."""
        out = self(batch)
        return self.unnormalize_actions(out["actions"]), out.get("foresight")


def num_parameters(model: nn.Module) -> int:
    return sum(p.numel() for p in model.parameters())


__all__ = ["HifPolicyModel", "HindsightEncoder", "JointBlock", "VisionEncoder", "num_parameters", "rope"]
