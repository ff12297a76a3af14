"""Motion vectors in HiF-VLA's format: codec extraction (offline and streaming), a torch block
matcher for GPU-parallel envs, the registered motion sources (`sources`: one interface, looked up
by name), the hindsight window, foresight targets and an arrow overlay.

All grids are ``[2, Gh, Gw]`` float32 per frame (x then y, forward displacement), standardised
with HiF-VLA's mean/std unless ``normalize=False``; see `hifvla_ms.motion.codec` for the semantics.
"""

from .blockmatch import BlockMatchMotion
from .constants import BLOCK, DEFAULT_CODEC, DEFAULT_FPS, MV_MEAN, MV_STD
from .history import (
    MotionHistory,
    foresight_targets,
    foresight_targets_all,
    frame_window_index,
    hindsight_window_index,
)
from .normalize import standardize, to_pixels
from .overlay import draw_motion_arrows
from .sources import MOTION_SOURCES, MotionSource, make_motion_source, register_motion_source

# The codec half needs PyAV; import it on first use so the torch block matcher and the history
# buffers work where PyAV is not installed (e.g. a bare GPU machine).
_CODEC_NAMES = (
    "StreamingCodecMotion",
    "extract_video",
    "grid_shape",
    "motion_vectors_to_grid",
    "reencode_window_motion",
)


def __getattr__(name: str):
    if name in _CODEC_NAMES:
        from . import codec

        return getattr(codec, name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


__all__ = [
    "BLOCK",
    "DEFAULT_CODEC",
    "DEFAULT_FPS",
    "MV_MEAN",
    "MOTION_SOURCES",
    "MV_STD",
    "BlockMatchMotion",
    "MotionHistory",
    "MotionSource",
    "StreamingCodecMotion",
    "draw_motion_arrows",
    "extract_video",
    "foresight_targets",
    "foresight_targets_all",
    "frame_window_index",
    "hindsight_window_index",
    "grid_shape",
    "make_motion_source",
    "motion_vectors_to_grid",
    "reencode_window_motion",
    "register_motion_source",
    "standardize",
    "to_pixels",
]
