"""Drawing a task scene in viser: one batched mesh per body, one instance per episode in a grid."""

from __future__ import annotations

import math

import numpy as np
import viser

from hifvla_ms.viewer.scene import TaskScene

FLOOR_Z_M = -0.92  # the ManiSkill table's legs stand here
GRID_MARGIN_M = 0.25
WORKSPACE_CENTRE_M = (-0.2, 0.0, 0.1)  # between the robot base and the objects, table top z = 0


def grid_offsets(count: int, spacing: tuple[float, float]) -> np.ndarray:
    """float32 [count, 3]: instance origins on a near-square grid (rows along -x, columns along y)."""
    cols = max(1, math.ceil(math.sqrt(count)))
    idx = np.arange(count)
    out = np.zeros((count, 3), dtype=np.float32)
    out[:, 0] = -(idx // cols) * spacing[0]
    out[:, 1] = (idx % cols) * spacing[1]
    return out


class SceneView:
    """The bodies of one `TaskScene` as batched meshes with `count` instances laid out in a grid."""

    def __init__(
        self,
        server: viser.ViserServer,
        scene: TaskScene,
        count: int,
        rest_poses: np.ndarray,
        root: str = "/scene",
    ):
        self.server = server
        self.scene = scene
        self.root = root
        self.count = count
        lo, hi = self._bounds(rest_poses)
        self.bounds = (lo, hi)
        size = hi - lo
        self.spacing = (float(size[0]) + GRID_MARGIN_M, float(size[1]) + GRID_MARGIN_M)
        self.offsets = grid_offsets(count, self.spacing)
        self.handles: dict[str, viser.BatchedGlbHandle] = {}
        poses = np.broadcast_to(rest_poses, (count, *rest_poses.shape))
        for b, body in enumerate(scene.bodies):
            self.handles[body.name] = server.scene.add_batched_meshes_trimesh(
                f"{root}/{body.name}",
                body.mesh,
                batched_wxyzs=poses[:, b, 3:],
                batched_positions=poses[:, b, :3] + self.offsets,
                lod="off",
            )
        span_lo = lo + self.offsets.min(0)
        span_hi = hi + self.offsets.max(0)
        centre = (span_lo + span_hi) / 2
        server.scene.add_grid(
            f"{root}/floor",
            width=float(span_hi[0] - span_lo[0]) + 2.0,
            height=float(span_hi[1] - span_lo[1]) + 2.0,
            position=(float(centre[0]), float(centre[1]), FLOOR_Z_M),
            cell_size=0.25,
        )
        self.labels: list[viser.LabelHandle] = []

    def _bounds(self, poses: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Axis-aligned bounds (x, y of the workspace above the floor) of the scene at `poses` [B, 7]."""
        import trimesh.transformations as tf

        pts = []
        for b, body in enumerate(self.scene.bodies):
            mat = tf.quaternion_matrix(poses[b, 3:])
            mat[:3, 3] = poses[b, :3]
            corners = np.asarray(body.mesh.bounding_box.vertices)
            pts.append(corners @ mat[:3, :3].T + mat[:3, 3])
        pts = np.concatenate(pts)
        return pts.min(0), pts.max(0)

    def camera_pose(self) -> tuple[np.ndarray, np.ndarray]:
        """(position, look_at) of a camera that frames the workspaces of the grid from the front-right."""
        lo, hi = self.offsets.min(0), self.offsets.max(0)
        target = np.array(
            [(lo[0] + hi[0]) / 2 + WORKSPACE_CENTRE_M[0], (lo[1] + hi[1]) / 2, WORKSPACE_CENTRE_M[2]]
        )
        extent = max(float(hi[0] - lo[0]), float(hi[1] - lo[1]))
        direction = np.array([1.0, 0.75, 0.85])
        direction /= np.linalg.norm(direction)
        return target + (1.4 + 0.9 * extent) * direction, target

    def set_labels(self, texts: list[str]) -> None:
        """One text label floating above each instance."""
        for h in self.labels:
            h.remove()
        self.labels = []
        lo, hi = self.bounds
        for i, text in enumerate(texts[: self.count]):
            pos = self.offsets[i] + np.array([(lo[0] + hi[0]) / 2, (lo[1] + hi[1]) / 2, 0.75])
            self.labels.append(self.server.scene.add_label(f"{self.root}/label_{i}", text, position=pos))

    def show(self, poses: np.ndarray) -> None:
        """Place every instance: `poses` float32 [count, B, 7] (p, wxyz). Call inside `server.atomic()`."""
        for b, body in enumerate(self.scene.bodies):
            h = self.handles[body.name]
            h.batched_positions = poses[:, b, :3] + self.offsets
            h.batched_wxyzs = poses[:, b, 3:]

    def node_poses(self) -> dict[str, np.ndarray]:
        """Server-side poses of every body node: name -> float32 [count, 7] (world p incl. offset, wxyz)."""
        return {
            name: np.concatenate([np.asarray(h.batched_positions), np.asarray(h.batched_wxyzs)], axis=1)
            for name, h in self.handles.items()
        }

    def remove(self) -> None:
        for h in self.handles.values():
            h.remove()
        for h in self.labels:
            h.remove()
        self.server.scene.remove_by_name(f"{self.root}/floor")
        self.handles, self.labels = {}, []
