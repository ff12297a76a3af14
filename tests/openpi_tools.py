"""Run openpi's own code (the `openpi-client` tool venv, `scripts/openpi_venv.py`) from tests.

Tests run `tests/openpi_scripts/*.py` there in a subprocess: openpi's `WebsocketClientPolicy`
against our server, or a toy openpi server for our evaluator. Skipped, with the reason, only when
openpi-client cannot be installed.
"""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "scripts"))
from openpi_venv import OpenpiVenvError  # noqa: E402
from openpi_venv import openpi_python as _openpi_python  # noqa: E402

SCRIPTS = Path(__file__).parent / "openpi_scripts"


def openpi_python() -> Path:
    """The tool venv's python; skips the calling test if openpi-client cannot be installed."""
    try:
        return _openpi_python()
    except OpenpiVenvError as exc:
        pytest.skip(str(exc))


def run_script(name: str, *args: str, timeout: float = 120) -> subprocess.CompletedProcess:
    """Run tests/openpi_scripts/<name> with the tool venv's python; fail with its output."""
    proc = subprocess.run(
        [str(openpi_python()), str(SCRIPTS / name), *args], capture_output=True, text=True, timeout=timeout
    )
    assert proc.returncode == 0, f"{name} failed:\n{proc.stdout}\n{proc.stderr}"
    return proc


def start_script(name: str, *args: str) -> subprocess.Popen:
    """Start tests/openpi_scripts/<name> in the tool venv (a server that prints its port first)."""
    return subprocess.Popen(
        [str(openpi_python()), str(SCRIPTS / name), *args],
        stdout=subprocess.PIPE,
        stderr=sys.stderr,
        text=True,
    )
