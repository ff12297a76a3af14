"""Constants of HiF-VLA's motion representation (OpenHelix-Team/HiF-VLA at a1a25e5).

They are part of the data format: a model trained on HiF-VLA's tensors only transfers if these
match, so change them only together with a retrained model.
"""

from __future__ import annotations

# Per-channel (x, y) statistics of the width/height-normalised displacement, from HiF-VLA's
# motion_utils.py. Standardised value = (dx / W - mean) / std.
MV_MEAN: tuple[float, float] = (0.0, 0.0)
MV_STD: tuple[float, float] = (0.0993703, 0.1130276)

# HiF-VLA re-encodes every clip at 6 fps; the frame rate feeds the encoder's rate control, so it
# changes which vectors come out.
DEFAULT_FPS: int = 6

# Pixels per motion-grid cell (the codec macroblock size): 256 px frames give a 16 x 16 grid.
BLOCK: int = 16

DEFAULT_CODEC: str = "mpeg4"
