"""The tool environment with the real `openpi-client`, for tests and benchmarks.

openpi-client 0.1.2 pins numpy < 2, so it can never share our venv. This creates it once under
`.cache/openpi-client-venv` (git-ignored; about 15 s with PyPI reachable) and reuses it after.

    python scripts/openpi_venv.py        # create it (if needed) and print its python
"""

from __future__ import annotations

import fcntl
import subprocess
import venv
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
VENV = ROOT / ".cache" / "openpi-client-venv"
PACKAGES = ["openpi-client==0.1.2", "websockets>=12", "typing_extensions", "msgpack>=1.0"]


class OpenpiVenvError(RuntimeError):
    """The tool venv could not be created (no network, no pip)."""


def openpi_python() -> Path:
    """The tool venv's python, created on first use; raises `OpenpiVenvError` if it cannot be."""
    python = VENV / "bin" / "python"
    VENV.parent.mkdir(parents=True, exist_ok=True)
    with open(VENV.parent / "openpi-client-venv.lock", "w") as lock:  # parallel runs build it once
        fcntl.flock(lock, fcntl.LOCK_EX)
        done = VENV / ".installed"
        if done.exists() and done.read_text().split() == PACKAGES:
            return python
        try:
            venv.create(VENV, with_pip=True, clear=True)
            subprocess.run(
                [str(python), "-m", "pip", "install", "-q", "--disable-pip-version-check", *PACKAGES],
                check=True,
                capture_output=True,
                text=True,
                timeout=600,
            )
        except (subprocess.CalledProcessError, subprocess.TimeoutExpired, OSError) as exc:
            detail = (getattr(exc, "stderr", "") or str(exc)).strip()[-500:]
            raise OpenpiVenvError(f"cannot install {' '.join(PACKAGES)} into {VENV}: {detail}") from exc
        done.write_text(" ".join(PACKAGES) + "\n")
    return python


if __name__ == "__main__":
    print(openpi_python())
