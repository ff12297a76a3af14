"""Evaluation videos: frames annotated with outcome and subgoal events, tiled, written as MP4.

MP4s are encoded with PyAV (H.264 where libx264 is built in). Where PyAV is not installed (the GPU
device machine: its 26 MiB wheel does not fit the 60 MiB device bundle beside SAPIEN), OpenCV's
FFmpeg-backed `VideoWriter` writes MPEG-4 Part 2 instead, so `eval --video` works there too.
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np


def annotate_frame(frame: np.ndarray, res) -> np.ndarray:
    """Upscale a frame to >= 256 px and write step, success and reached subgoals on it."""
    img = np.ascontiguousarray(frame[..., :3])
    scale = max(1, 256 // img.shape[0])
    if scale > 1:
        img = cv2.resize(img, (img.shape[1] * scale, img.shape[0] * scale), interpolation=cv2.INTER_NEAREST)
    done = sum(1 for s in res.subgoal_steps if s > 0)
    lines = [f"seed {res.seed} step {res.length}", f"subgoals {done}/{len(res.subgoal_steps) or '?'}"]
    if res.success_once:
        lines.append("SUCCESS")
    for k, text in enumerate(lines):
        color = (40, 220, 40) if text == "SUCCESS" else (255, 255, 255)
        cv2.putText(img, text, (6, 18 + 18 * k), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (0, 0, 0), 3, cv2.LINE_AA)
        cv2.putText(img, text, (6, 18 + 18 * k), cv2.FONT_HERSHEY_SIMPLEX, 0.5, color, 1, cv2.LINE_AA)
    return img


def tile(episodes: list[list[np.ndarray]]) -> list[np.ndarray]:
    """Tile K episodes' frame lists into one frame list (grid, shorter ones hold their last frame)."""
    k = len(episodes)
    cols = int(np.ceil(np.sqrt(k)))
    rows = int(np.ceil(k / cols))
    h, w = episodes[0][0].shape[:2]
    length = max(len(e) for e in episodes)
    out = []
    for t in range(length):
        canvas = np.zeros((rows * h, cols * w, 3), np.uint8)
        for j, ep in enumerate(episodes):
            r, c = divmod(j, cols)
            canvas[r * h : (r + 1) * h, c * w : (c + 1) * w] = ep[min(t, len(ep) - 1)]
        out.append(canvas)
    return out


def write_mp4(frames: list[np.ndarray], path: Path, fps: int = 20) -> Path:
    """Encode RGB frames as H.264 (or MPEG-4 where libx264 is missing) with PyAV, or as MPEG-4 with
    OpenCV where PyAV is not installed."""
    path.parent.mkdir(parents=True, exist_ok=True)
    h, w = frames[0].shape[:2]
    h2, w2 = h - h % 2, w - w % 2  # yuv420p needs even sizes
    try:
        import av
    except ImportError:
        return _write_mp4_opencv(frames, path, fps, (h2, w2))
    codec = "libx264" if "libx264" in av.codecs_available else "mpeg4"
    with av.open(str(path), "w") as container:
        stream = container.add_stream(codec, rate=fps)
        stream.width, stream.height, stream.pix_fmt = w2, h2, "yuv420p"
        for f in frames:
            for packet in stream.encode(
                av.VideoFrame.from_ndarray(np.ascontiguousarray(f[:h2, :w2]), format="rgb24")
            ):
                container.mux(packet)
        for packet in stream.encode():
            container.mux(packet)
    return path


def _write_mp4_opencv(frames: list[np.ndarray], path: Path, fps: int, size: tuple[int, int]) -> Path:
    h2, w2 = size
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"mp4v"), fps, (w2, h2))
    if not writer.isOpened():
        raise RuntimeError(
            f"neither PyAV nor OpenCV can write {path}: install PyAV (`pip install av`) or an "
            "OpenCV build with FFmpeg"
        )
    try:
        for f in frames:
            writer.write(cv2.cvtColor(np.ascontiguousarray(f[:h2, :w2, :3]), cv2.COLOR_RGB2BGR))
    finally:
        writer.release()
    return path
