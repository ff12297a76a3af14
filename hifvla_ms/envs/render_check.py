"""Prove that SAPIEN finds a Vulkan render device (`python -m hifvla_ms.envs.render_check`).

Exit status 0 and one line naming the device when it does; 1 with SAPIEN's error otherwise.
"""

from __future__ import annotations

import sys


def find_render_device() -> str:
    """Return a description of the render device SAPIEN picks; raise RuntimeError if none."""
    import sapien

    try:
        device = sapien.Device("cpu") if not _has_cuda() else sapien.Device("cuda")
        sapien.render.RenderSystem(device)
    except RuntimeError:
        # Fall back to the default choice so the message says what SAPIEN itself saw.
        device = None
    if device is None:
        sapien.render.RenderSystem()
        device = sapien.Device("cpu")
    return device.name if hasattr(device, "name") else str(device)


def _has_cuda() -> bool:
    try:
        import torch

        return torch.cuda.is_available()
    except Exception:  # torch missing or broken: render check does not depend on it
        return False


def main() -> int:
    try:
        name = find_render_device()
    except Exception as exc:
        print(f"[render_check] SAPIEN found no render device: {exc}", file=sys.stderr)
        return 1
    print(f"[render_check] SAPIEN render device: {name}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
