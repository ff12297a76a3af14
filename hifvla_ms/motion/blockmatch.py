"""Batched block-matching motion in pure torch, for GPU-parallel envs where CPU codecs do not scale.

Same layout, sign and normalisation as the codec grids (`hifvla_ms.motion.codec`): one vector per
16 x 16 block of the current frame, the forward displacement (where the block's content is now
minus where it was in the previous frame), standardised with HiF-VLA's mean/std.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F

from .constants import BLOCK
from .normalize import standardize

# ITU-R BT.601 luma, the plane the codec's motion search runs on.
_LUMA = (0.299, 0.587, 0.114)


class BlockMatchMotion:
    """Exhaustive integer SAD block matching over ``[-radius, radius]^2``, batched over envs.

    Call with ``prev, curr`` of shape ``[N, 3, H, W]`` (uint8 0..255 or float 0..1, any device;
    the output follows the input's device) to get ``[N, 2, Gh, Gw]`` float32. Blocks that reach
    past the frame edge and sizes that are not a multiple of `block` are handled by edge
    replication, as codecs extend reference frames.

    Why the zero bias: in flat regions many displacements tie or nearly tie, and noise would pick
    an arbitrary one; codecs code those blocks as zero motion (skip). A block keeps zero motion
    unless the best displacement beats it by more than ``zero_tol`` mean absolute luma levels
    (0..255 scale) per pixel. Among exact ties the smallest displacement (L1, then L-inf) wins.
    Exact for integer translations of textured content; codec vectors are half-pel (mpeg4) or
    quarter-pel (h264), so expect about 0.25-0.5 px disagreement on real motion.

    `radius` must cover the fastest per-frame motion you care about: the codec searches much
    further, and a fast arm close to the camera moves more than 7 px per step. The cost grows as
    (2 * radius + 1)^2 (one SAD pass per displacement).
    """

    def __init__(
        self, block: int = BLOCK, radius: int = 7, *, zero_tol: float = 0.5, normalize: bool = True
    ) -> None:
        if block < 1 or radius < 0:
            raise ValueError(f"block must be >= 1 and radius >= 0, got block={block}, radius={radius}")
        self.block, self.radius, self.zero_tol, self.normalize = block, radius, zero_tol, normalize
        r = radius
        shifts = [(dy, dx) for dy in range(-r, r + 1) for dx in range(-r, r + 1)]
        # Visit small displacements first so strict '<' keeps the smallest one among ties.
        self._shifts = sorted(shifts, key=lambda s: (abs(s[0]) + abs(s[1]), max(abs(s[0]), abs(s[1])), s))

    def __call__(self, prev: torch.Tensor, curr: torch.Tensor) -> torch.Tensor:
        prev_y, curr_y = self._luma(prev, "prev"), self._luma(curr, "curr")
        if prev_y.shape != curr_y.shape:
            raise ValueError(
                f"prev and curr must have the same shape, got {tuple(prev.shape)} and {tuple(curr.shape)}"
            )
        n, height, width = curr_y.shape
        b, r = self.block, self.radius
        gh, gw = -(-height // b), -(-width // b)
        # Pad curr to whole blocks, and prev by the search radius on top of that.
        pad_h, pad_w = gh * b - height, gw * b - width
        curr_p = F.pad(curr_y[:, None], (0, pad_w, 0, pad_h), mode="replicate")[:, 0]
        prev_p = F.pad(prev_y[:, None], (r, r + pad_w, r, r + pad_h), mode="replicate")[:, 0]
        hp, wp = gh * b, gw * b

        def sad(dy: int, dx: int) -> torch.Tensor:
            # Content moved by (dy, dx): curr block at p matches prev at p - (dy, dx).
            ref = prev_p[:, r - dy : r - dy + hp, r - dx : r - dx + wp]
            return F.avg_pool2d((curr_p - ref).abs()[:, None], b)[:, 0] * (b * b)

        sad0 = sad(0, 0)
        best = sad0.clone()
        best_k = torch.zeros(best.shape, dtype=torch.long, device=best.device)  # index into _shifts
        for k, (dy, dx) in enumerate(self._shifts[1:], start=1):
            cost = sad(dy, dx)
            better = cost < best
            best = torch.minimum(cost, best)
            best_k.masked_fill_(better, k)
        best_k.masked_fill_(sad0 <= best + self.zero_tol * b * b, 0)  # (0, 0) is _shifts[0]
        table = torch.tensor(self._shifts, dtype=torch.float32, device=best.device)  # [S, (dy, dx)]
        dy_px, dx_px = table[best_k, 0], table[best_k, 1]
        if self.normalize:
            dx_px, dy_px = standardize(dx_px, dy_px, width, height)
        return torch.stack([dx_px, dy_px], dim=1).float()

    @staticmethod
    def _luma(x: torch.Tensor, name: str) -> torch.Tensor:
        """``[N, 3, H, W]`` uint8/float -> ``[N, H, W]`` float32 luma on the 0..255 scale."""
        if not isinstance(x, torch.Tensor):
            raise ValueError(f"{name} must be a torch tensor [N, 3, H, W], got {type(x).__name__}")
        if x.ndim != 4 or x.shape[1] != 3:
            hint = " (channels-last? use x.permute(0, 3, 1, 2))" if x.ndim == 4 and x.shape[-1] == 3 else ""
            raise ValueError(f"{name} must have shape [N, 3, H, W], got {tuple(x.shape)}{hint}")
        if x.dtype == torch.uint8:
            x = x.float()
        elif x.is_floating_point():
            x = x.float() * 255.0
        else:
            raise ValueError(f"{name} must be uint8 (0..255) or float (0..1), got {x.dtype}")
        w = torch.tensor(_LUMA, device=x.device, dtype=x.dtype).view(1, 3, 1, 1)
        return (x * w).sum(dim=1)
