"""Codec motion vectors in HiF-VLA's layout, offline (`extract_video`) and live (`StreamingCodecMotion`).

HiF-VLA (OpenHelix-Team/HiF-VLA at a1a25e5, `motion_utils.py` for training, `robot_utils.py` for
evaluation) builds its motion tensors this way, and this module follows it literally:

1. encode the RGB clip with MPEG-4 Part 2 at 6 fps, no B-frames, one I-frame at the start;
2. decode with ffmpeg's ``flags2=+export_mvs`` and read each frame's ``AVMotionVector`` side data;
3. per vector, forward displacement ``source * motion_xy / motion_scale`` (pixels), divided by the
   frame width/height and standardised with ``MV_MEAN``/``MV_STD``;
4. write it at the block centre ``(dst_x, dst_y)`` (clipped into the frame) of an H x W map that is
   -10000 elsewhere, pad that map bottom/right with -10000 to a multiple of 16, max-pool 16 x 16,
   and set what stays below -1000 (cells without any vector: I-frames, intra blocks) to 0.

Sign convention. ffmpeg documents ``src = dst + motion / motion_scale`` with ``source < 0`` for a
past reference, so for P-frames ``source * motion / motion_scale = dst - src``: where the block's
content moved *to* minus where it came *from*. A square moving +x gives positive x in its cells.

Max-pool. The pooling is the plain maximum of signed values, per channel: a cell whose vectors all
point left keeps its largest (least negative) x, and x and y may come from different vectors of the
same cell. That is HiF-VLA's tensor, so it is ours; see `motion_vectors_to_grid`.
"""

from __future__ import annotations

from collections.abc import Sequence
from fractions import Fraction
from typing import Any

import av
import numpy as np

from ._utils import check_frames, env_indices
from .constants import BLOCK, DEFAULT_CODEC, DEFAULT_FPS
from .normalize import standardize

# Our codec name -> (PyAV encoder, PyAV decoder, encoder options). Threads are pinned to one so the
# bitstream, and thus the vectors, are deterministic and a packet leaves the encoder per frame.
_CODECS: dict[str, tuple[str, str, dict[str, str]]] = {
    # ffmpeg's mpeg4 defaults (200 kb/s, scene-change detection on) are what HiF-VLA's CLI used.
    "mpeg4": ("mpeg4", "mpeg4", {}),
    # zerolatency drops x264's lookahead so each frame comes out at once. refs=1: ffmpeg's side
    # data only says "past" (source=-1), not which past frame, so with x264's default of 3
    # references some vectors would span 2-3 frames (seen: doubled displacements).
    "h264": ("libx264", "h264", {"tune": "zerolatency", "x264-params": "ref=1:bframes=0"}),
}
# Far beyond any episode: the only I-frame is frame 0 (HiF-VLA sets -g to the clip length).
_GOP = 1 << 20
# The sentinel HiF-VLA fills its dense map with; anything below _EMPTY_BELOW after pooling is empty.
_FILL = -10000.0
_EMPTY_BELOW = -1000.0


def grid_shape(height: int, width: int, block: int = BLOCK) -> tuple[int, int]:
    """Grid rows and columns for a frame: ceil(H / block) x ceil(W / block), as HiF-VLA pads."""
    return -(-height // block), -(-width // block)


def motion_vectors_to_grid(
    mvs: np.ndarray | None,
    width: int,
    height: int,
    *,
    block: int = BLOCK,
    normalize: bool = True,
) -> np.ndarray:
    """Turn one frame's ``AVMotionVector`` records into HiF-VLA's ``[2, Gh, Gw]`` float32 grid.

    The one conversion shared by offline extraction, streaming and window re-encoding, so they
    cannot disagree. ``mvs`` is PyAV's ``MotionVectors.to_ndarray()`` structured array (or None /
    empty for a frame without vectors, which gives all zeros). With ``normalize=False`` the values
    are raw pixel displacements instead of standardised ones; the pooling is the same.

    HiF-VLA writes each vector into a dense per-pixel map, so when two vectors land on the same
    clipped pixel the later one wins (this happens only at the right/bottom edge of frames whose
    size is not a multiple of 16). We keep the last one per pixel too, then take the per-cell,
    per-channel maximum.
    """
    gh, gw = grid_shape(height, width, block)
    if mvs is None or len(mvs) == 0:
        return np.zeros((2, gh, gw), dtype=np.float32)
    # float64 in HiF-VLA's order of operations, cast to float32 at the end as HiF-VLA does.
    src = mvs["source"].astype(np.float64)
    scale = mvs["motion_scale"].astype(np.float64)
    dx = src * mvs["motion_x"] / scale
    dy = src * mvs["motion_y"] / scale
    if normalize:
        dx, dy = standardize(dx, dy, width, height)
    raw_x, raw_y = mvs["dst_x"].astype(np.int64), mvs["dst_y"].astype(np.int64)
    px, py = np.clip(raw_x, 0, width - 1), np.clip(raw_y, 0, height - 1)
    if (px != raw_x).any() or (py != raw_y).any():
        # Last write per pixel wins: unique over the reversed order keeps each pixel's last vector.
        # Only clipping can make two vectors share a pixel (block centres are distinct, and there
        # are no B-frames), so unclipped frames skip this sort: it runs at every live step.
        pixel = py * width + px
        _, first_in_reversed = np.unique(pixel[::-1], return_index=True)
        keep = len(pixel) - 1 - first_in_reversed
        px, py, dx, dy = px[keep], py[keep], dx[keep], dy[keep]
    cell = (py // block) * gw + px // block
    pooled = np.full((2, gh * gw), _FILL, dtype=np.float64)
    np.maximum.at(pooled[0], cell, dx)
    np.maximum.at(pooled[1], cell, dy)
    pooled[pooled < _EMPTY_BELOW] = 0.0
    return pooled.reshape(2, gh, gw).astype(np.float32)


def as_frames(frames: Any, *, name: str = "frames", size: tuple[int, int] | None = None) -> np.ndarray:
    """Check and convert frames to a C-contiguous uint8 numpy array ``[T, H, W, 3]`` (RGB).

    Accepts numpy arrays or torch tensors (any device). Raises ValueError that says what was
    expected and how to fix it, because a float or CHW frame would otherwise encode silently into
    garbage vectors.
    """
    if hasattr(frames, "detach") and hasattr(frames, "cpu"):  # torch tensor, without importing torch
        frames = frames.detach().cpu().numpy()
    if not isinstance(frames, np.ndarray):
        raise ValueError(f"{name} must be a numpy array or torch tensor, got {type(frames).__name__}")
    check_frames(frames, name=name, size=size)
    return np.ascontiguousarray(frames)


def _codec_names(codec: str) -> tuple[str, str, dict[str, str]]:
    if codec not in _CODECS:
        raise ValueError(f"codec must be one of {sorted(_CODECS)}, got {codec!r}")
    return _CODECS[codec]


def _open_pair(codec: str, height: int, width: int, fps: int) -> tuple[Any, Any]:
    """A fresh encoder and decoder with HiF-VLA's settings: one I-frame, no B-frames."""
    enc_name, dec_name, options = _codec_names(codec)
    if codec == "h264" and (height % 2 or width % 2):
        raise ValueError(
            f"h264 needs even frame sizes for yuv420p, got {height} x {width}; use codec='mpeg4'"
        )
    enc = av.CodecContext.create(enc_name, "w")
    enc.width, enc.height, enc.pix_fmt = width, height, "yuv420p"
    enc.time_base = Fraction(1, fps)
    enc.framerate = Fraction(fps)
    enc.gop_size = _GOP
    enc.max_b_frames = 0
    enc.thread_count = 1
    enc.options = dict(options)
    enc.open()
    if enc.options:  # libavcodec hands back the options it did not use: a typo would go unnoticed
        raise RuntimeError(f"{enc_name} ignored options {dict(enc.options)}")
    dec = av.CodecContext.create(dec_name, "r")
    dec.options = {"flags2": "+export_mvs"}
    dec.thread_count = 1
    dec.open()
    return enc, dec


def _to_yuv(frame: np.ndarray, pts: int) -> av.VideoFrame:
    # Bicubic chroma subsampling, as ffmpeg's command line (HiF-VLA's encoder) does by default.
    vf = av.VideoFrame.from_ndarray(frame, format="rgb24").reformat(format="yuv420p", interpolation="BICUBIC")
    vf.pts = pts
    return vf


def _frame_grid(decoded: av.VideoFrame, block: int, normalize: bool) -> np.ndarray:
    side = decoded.side_data.get("MOTION_VECTORS")
    mvs = side.to_ndarray() if side is not None else None
    return motion_vectors_to_grid(mvs, decoded.width, decoded.height, block=block, normalize=normalize)


def extract_video(
    frames: Any,
    codec: str = DEFAULT_CODEC,
    fps: int = DEFAULT_FPS,
    block: int = BLOCK,
    *,
    normalize: bool = True,
) -> np.ndarray:
    """Motion grids for a whole episode, the tensors HiF-VLA trains on: ``[T, 2, Gh, Gw]`` float32.

    ``frames`` is uint8 RGB ``[T, H, W, 3]`` (numpy or torch). The clip is encoded in one pass (one
    I-frame at frame 0, no B-frames), then decoded, exactly like HiF-VLA's offline pipeline; row 0
    is therefore all zeros. Channel 0 is x (right positive), channel 1 is y (down positive).

    Sizes that are not a multiple of 16 are encoded as they are (the codec pads macroblocks
    internally) and the motion map is padded bottom/right to ceil(H/16) x ceil(W/16) cells, with
    padding that never wins the max-pool: HiF-VLA's ``MotionVectorProcessor`` pads with -10000.
    HiF-VLA then resizes the grid to 16 x 16 (bicubic), which is the identity at its 256 px frames;
    we do not resize, so other sizes give other grid sizes.

    ``normalize=False`` returns raw pixel displacements (same pooling) instead of standardised
    values. ``codec="h264"`` uses libx264 (quarter-pel, variable block sizes); HiF-VLA uses mpeg4.
    """
    frames = as_frames(frames)
    t, height, width, _ = frames.shape
    enc, dec = _open_pair(codec, height, width, fps)
    packets = [p for i in range(t) for p in enc.encode(_to_yuv(frames[i], i))]
    packets += enc.encode(None)
    decoded = [f for p in packets for f in dec.decode(p)]
    decoded += dec.decode(None)
    if len(decoded) != t:
        raise RuntimeError(f"decoder returned {len(decoded)} frames for {t} encoded frames")
    return np.stack([_frame_grid(f, block, normalize) for f in decoded])


class _Stream:
    """One live encoder/decoder pair: a frame in, that frame's grid out, at constant cost."""

    def __init__(self, codec: str, height: int, width: int, fps: int, block: int, normalize: bool) -> None:
        self._args = (codec, height, width, fps)
        self._block, self._normalize = block, normalize
        self.restart()

    def restart(self) -> None:
        self._enc, self._dec = _open_pair(*self._args)
        self._pts = 0

    def push(self, frame: np.ndarray) -> np.ndarray:
        packets = self._enc.encode(_to_yuv(frame, self._pts))
        self._pts += 1
        decoded = [f for p in packets for f in self._dec.decode(p)]
        if len(decoded) != 1:
            # Would mean the codec buffers frames (lookahead or B-frames), breaking per-step output.
            raise RuntimeError(f"codec returned {len(decoded)} frames for one input frame; it must not delay")
        return _frame_grid(decoded[0], self._block, self._normalize)


class StreamingCodecMotion:
    """Live codec motion for N envs: one persistent encoder/decoder per env, one frame per step.

    Each `step` costs one frame's encode + decode per env, whatever the history length, whereas
    HiF-VLA's evaluation re-encodes the last h+1 frames at every query (`reencode_window_motion`).
    Because the encoder state carries over exactly as in a one-pass encode, the grids equal
    `extract_video` on the same frames bit for bit. The first frame after construction or `reset`
    is the stream's I-frame and gives all zeros.
    """

    def __init__(
        self,
        num_envs: int,
        size: int | tuple[int, int],
        codec: str = DEFAULT_CODEC,
        fps: int = DEFAULT_FPS,
        block: int = BLOCK,
        *,
        normalize: bool = True,
    ) -> None:
        if num_envs < 1:
            raise ValueError(f"num_envs must be >= 1, got {num_envs}")
        self.size = (size, size) if isinstance(size, int) else (int(size[0]), int(size[1]))
        self.num_envs = num_envs
        self.grid = grid_shape(*self.size, block)
        self._streams = [_Stream(codec, *self.size, fps, block, normalize) for _ in range(num_envs)]

    def step(self, frames: Any) -> np.ndarray:
        """Feed one uint8 RGB frame per env ``[N, H, W, 3]``; get this step's ``[N, 2, Gh, Gw]``."""
        frames = as_frames(frames, size=self.size)
        if frames.shape[0] != self.num_envs:
            raise ValueError(
                f"frames must have one frame per env: leading dim {self.num_envs}, got {frames.shape[0]}"
            )
        return np.stack([s.push(f) for s, f in zip(self._streams, frames, strict=True)])

    def reset(self, env_idx: int | Sequence[int] | np.ndarray | None = None) -> None:
        """Restart the streams of `env_idx` (all when None): their next frame is a new I-frame."""
        for i in env_indices(env_idx, self.num_envs):
            self._streams[i].restart()


def reencode_window_motion(
    frames_window: Any,
    h: int,
    codec: str = DEFAULT_CODEC,
    fps: int = DEFAULT_FPS,
    block: int = BLOCK,
) -> np.ndarray:
    """HiF-VLA's evaluation-time history: re-encode the last up to h+1 frames, return ``[h, 2, Gh, Gw]``.

    Mirrors ``get_mv_feat`` in HiF-VLA's ``run_libero_eval.py``: one frame gives zeros; k <= h
    frames give their k-1 vectors with the first repeated at the front; h+1 frames give the last h.
    The window's first frame becomes an I-frame, so frame t-h+1's vectors are coded against a
    fresh intra reference and can differ from the one-pass (training) encode; the cost grows with
    h. Kept for the benchmark and for comparison; unlike HiF-VLA we do not resize to 256 px first.
    """
    frames_window = as_frames(frames_window, name="frames_window")
    k = frames_window.shape[0]
    if k > h + 1:
        raise ValueError(f"frames_window holds at most h+1 = {h + 1} frames, got {k}")
    gh, gw = grid_shape(frames_window.shape[1], frames_window.shape[2], block)
    if k == 1:
        return np.zeros((h, 2, gh, gw), dtype=np.float32)
    mv = extract_video(frames_window, codec, fps, block)[1:]
    return np.concatenate([np.repeat(mv[:1], h - mv.shape[0], axis=0), mv])
