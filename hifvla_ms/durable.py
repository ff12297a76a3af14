"""fsync helpers shared by the dataset writer and the checkpoint writer (POSIX durability).

A file renamed into place is durable only once its bytes and the directory entry are on disk:
fsync the file, rename, then fsync the directory.
"""

from __future__ import annotations

import os
from pathlib import Path


def fsync_path(path: Path) -> None:
    """fsync a file or a directory by path."""
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def durable_replace(tmp: Path, final: Path) -> None:
    """Rename the finished file `tmp` over `final` so that either survives a power cut whole."""
    fsync_path(tmp)
    os.replace(tmp, final)
    fsync_path(final.parent)
