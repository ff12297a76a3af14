"""Prove that SAPIEN can render (`python -m hifvla_ms.envs.render_check`).

Builds a tiny SAPIEN scene (a red box, a light and a camera), renders one frame and checks that the
box is visible. Exit status 0 with the render device's name; 1 with what to install otherwise.
"""

from __future__ import annotations

import sys

import numpy as np


def render_probe_frame(size: int = 64) -> tuple[str, np.ndarray]:
    """Render one RGB frame of a red box; return (render device description, uint8 [H, W, 3])."""
    import sapien

    device = "cuda" if _has_cuda() else "cpu"
    sapien.render.set_global_config(max_num_materials=64, max_num_textures=64)
    scene = sapien.Scene([sapien.physx.PhysxCpuSystem(), sapien.render.RenderSystem(sapien.Device(device))])
    scene.set_ambient_light([0.5, 0.5, 0.5])
    scene.add_directional_light([0, 0.5, -1], [1.0, 1.0, 1.0])
    builder = scene.create_actor_builder()
    builder.add_box_visual(
        half_size=[0.2, 0.2, 0.2], material=sapien.render.RenderMaterial(base_color=[1, 0, 0, 1])
    )
    builder.build_kinematic(name="probe_box")
    cam = scene.add_camera("probe", size, size, 1.0, 0.01, 10.0)
    cam.set_local_pose(sapien.Pose([-1.0, 0, 0]))
    scene.update_render()
    cam.take_picture()
    rgb = (np.clip(cam.get_picture("Color")[..., :3], 0, 1) * 255).astype(np.uint8)
    return device, rgb


def _has_cuda() -> bool:
    try:
        import torch

        return torch.cuda.is_available()
    except Exception:  # a broken torch must not hide the render answer
        return False


def main() -> int:
    try:
        device, rgb = render_probe_frame()
    except Exception as exc:
        print(f"[render_check] SAPIEN could not render: {exc}", file=sys.stderr)
        return 1
    red = (rgb[..., 0] > 150) & (rgb[..., 1] < 80) & (rgb[..., 2] < 80)
    if red.mean() < 0.05:
        print(
            f"[render_check] SAPIEN rendered on {device} but the probe box is missing (red share {red.mean():.3f})",
            file=sys.stderr,
        )
        return 1
    print(
        f"[render_check] SAPIEN renders on '{device}' (probe frame {rgb.shape[1]}x{rgb.shape[0]}, box visible)"
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
