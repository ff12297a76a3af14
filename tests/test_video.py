"""Evaluation MP4s: written with PyAV, and with OpenCV where PyAV is missing (the GPU device)."""

from __future__ import annotations

import sys

import cv2
import numpy as np
import pytest

from hifvla_ms.evaluation.video import write_mp4


def _frames(n: int = 12, size: tuple[int, int] = (65, 96)) -> list[np.ndarray]:
    h, w = size
    out = []
    for t in range(n):
        f = np.zeros((h, w, 3), np.uint8)
        f[:, : min(8 * (t + 1), w)] = (200, 40, 40)  # a red bar that grows: frames differ
        out.append(f)
    return out


def _read_back(path) -> list[np.ndarray]:
    cap = cv2.VideoCapture(str(path))
    frames = []
    while True:
        ok, f = cap.read()
        if not ok:
            break
        frames.append(cv2.cvtColor(f, cv2.COLOR_BGR2RGB))
    cap.release()
    return frames


@pytest.mark.parametrize("pyav", [True, False], ids=["pyav", "opencv-without-pyav"])
def test_mp4_holds_every_frame_at_even_size(tmp_path, monkeypatch, pyav):
    if not pyav:
        monkeypatch.setitem(sys.modules, "av", None)  # `import av` raises ImportError
    frames = _frames()
    path = write_mp4(frames, tmp_path / "v" / "clip.mp4")
    got = _read_back(path)
    assert len(got) == len(frames)
    assert got[0].shape == (64, 96, 3)  # yuv420p: odd height cropped to even
    # The red bar is where it was written (lossy codec: compare coarse colour, not bytes).
    assert got[-1][:, :40, 0].mean() > 150 and got[0][:, 40:, 0].mean() < 30
