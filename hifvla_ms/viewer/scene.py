"""The SAPIEN scene of a task as coloured trimesh bodies, and per-step body poses from env states.

`TaskScene(env_id, env_kwargs)` builds the task's env once (``num_envs=1``, ``physx_cpu``,
``obs_mode="none"``, CPU render backend so visual meshes exist) and exposes:

- ``bodies``: one `Body` per rigid body that has a visual (actors and articulation links), with its
  visual mesh merged into one `trimesh.Trimesh` in the body frame, vertex colours kept from the
  render materials (textured parts get the texture's mean colour);
- ``replay(env_states) -> float32 [T, B, 7]``: global poses (p xyz, q wxyz) of every body at every
  recorded state, obtained by ``set_state_dict`` on each state and reading ``.pose`` of the bodies.

Poses are computed once per episode and cached by the caller, so scrubbing a timeline is a table
lookup.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
import trimesh

SKIPPED_ACTORS = ("ground",)  # the viewer draws its own floor grid
MAX_FACES_PER_BODY = 6000  # decimation target: keeps 16 robots and exported pages light


@dataclass
class Body:
    """One rigid body with a visual: ``name`` is ``<actor>`` or ``<articulation>/<link>``."""

    name: str
    mesh: trimesh.Trimesh


def _texture_mean_rgba(texture: Any) -> np.ndarray | None:
    try:
        img = np.asarray(texture.download(), dtype=np.float64)
    except Exception:  # noqa: BLE001 - textures that cannot be read fall back to the base colour
        return None
    if img.ndim != 3 or img.size == 0:
        return None
    rgb = img[..., :3].reshape(-1, 3).mean(0)
    if img.dtype == np.uint8 or rgb.max() > 1.0:
        rgb = rgb / 255.0
    return np.array([*rgb, 1.0])


def _material_rgba(material: Any) -> np.ndarray:
    rgba = np.asarray(material.base_color, dtype=np.float64)
    texture = material.base_color_texture
    if texture is not None:
        mean = _texture_mean_rgba(texture)
        if mean is not None:
            rgba = rgba * mean
    return rgba


def _coloured(mesh: trimesh.Trimesh, rgba: np.ndarray) -> trimesh.Trimesh:
    colour = (np.clip(rgba, 0, 1) * 255).astype(np.uint8)
    mesh.visual = trimesh.visual.ColorVisuals(mesh, vertex_colors=np.tile(colour, (len(mesh.vertices), 1)))
    return mesh


def _shape_meshes(shape: Any) -> list[trimesh.Trimesh]:
    """Coloured trimesh parts of one SAPIEN render shape, in the body frame."""
    import sapien.render as sr
    from mani_skill.utils.geometry.trimesh_utils import get_render_shape_meshes

    if isinstance(shape, sr.RenderShapePlane):
        return []
    if not isinstance(shape, sr.RenderShapeTriangleMesh):
        # primitives (box, cylinder, sphere, capsule): ManiSkill's builders, one material each
        return [_coloured(m, _material_rgba(shape.material)) for m in get_render_shape_meshes(shape)]
    local = shape.local_pose.to_transformation_matrix()
    out = []
    for part in shape.parts:
        vertices = np.asarray(part.vertices, dtype=np.float64) * np.asarray(shape.scale)
        faces = np.asarray(part.triangles, dtype=np.int64)
        if len(vertices) == 0 or len(faces) == 0:
            continue
        mesh = trimesh.Trimesh(vertices=vertices, faces=faces, process=False)
        mesh.apply_transform(local)
        out.append(_coloured(mesh, _material_rgba(part.material)))
    return out


def _cluster(vertices: np.ndarray, cell: float) -> np.ndarray:
    """Cluster id per vertex for a grid of `cell` metres (ids are dense, 0..n-1)."""
    keys = np.floor((vertices - vertices.min(0)) / cell).astype(np.int64)
    span = keys.max(0) + 1
    flat = (keys[:, 0] * span[1] + keys[:, 1]) * span[2] + keys[:, 2]
    return np.unique(flat, return_inverse=True)[1].reshape(-1)


def _live_faces(inverse: np.ndarray, faces: np.ndarray) -> np.ndarray:
    tri = inverse[faces]
    keep = (tri[:, 0] != tri[:, 1]) & (tri[:, 1] != tri[:, 2]) & (tri[:, 0] != tri[:, 2])
    tri = tri[keep]
    srt = np.sort(tri, axis=1)
    span = int(inverse.max()) + 1
    _, first = np.unique((srt[:, 0] * span + srt[:, 1]) * span + srt[:, 2], return_index=True)
    return tri[np.sort(first)]


def decimate(mesh: trimesh.Trimesh, max_faces: int = MAX_FACES_PER_BODY) -> trimesh.Trimesh:
    """Vertex-clustering decimation (numpy only): merge vertices on a grid until <= `max_faces`."""
    if len(mesh.faces) <= max_faces:
        return mesh
    cell = (float(np.max(mesh.extents)) or 1.0) / 128
    while True:
        inverse = _cluster(mesh.vertices, cell)
        tri = _live_faces(inverse, mesh.faces)
        if len(tri) <= max_faces:
            break
        cell *= 1.3
    count = int(inverse.max()) + 1
    n = np.bincount(inverse, minlength=count)[:, None].astype(np.float64)
    vertices = np.stack([np.bincount(inverse, mesh.vertices[:, i], count) for i in range(3)], 1) / n
    colours = np.asarray(mesh.visual.vertex_colors, dtype=np.float64)
    vcol = np.stack([np.bincount(inverse, colours[:, i], count) for i in range(4)], 1) / n
    out = trimesh.Trimesh(vertices=vertices, faces=tri, process=False)
    out.visual = trimesh.visual.ColorVisuals(out, vertex_colors=vcol.round().astype(np.uint8))
    return out


def entity_meshes(entity: Any) -> trimesh.Trimesh | None:
    """The merged, coloured visual mesh of a SAPIEN entity in its own frame (None if it has none)."""
    import sapien.render as sr

    comp = entity.find_component_by_type(sr.RenderBodyComponent)
    if comp is None:
        return None
    parts = [m for shape in comp.render_shapes for m in _shape_meshes(shape)]
    if not parts:
        return None
    return decimate(trimesh.util.concatenate(parts))


class TaskScene:
    """A task's env built once for mesh extraction and state replay (see the module docstring)."""

    def __init__(self, env_id: str, env_kwargs: dict | None = None):
        import gymnasium as gym

        import hifvla_ms.envs.tasks  # noqa: F401  (registers our task ids)

        kwargs = dict(env_kwargs or {})
        for key in ("obs_mode", "render_mode", "sensor_configs", "sim_backend", "num_envs", "render_backend"):
            kwargs.pop(key, None)
        self.env_id = env_id
        self.env = gym.make(
            env_id, num_envs=1, sim_backend="physx_cpu", obs_mode="none", render_backend="cpu", **kwargs
        )
        self.env.reset(seed=0)
        self.unwrapped = self.env.unwrapped
        self.subgoal_names: tuple[str, ...] = tuple(getattr(self.unwrapped, "SUBGOAL_NAMES", ()))
        self._handles: list[Any] = []
        self.bodies: list[Body] = []
        scene = self.unwrapped.scene
        for name, actor in scene.actors.items():
            if name in SKIPPED_ACTORS:
                continue
            mesh = entity_meshes(actor._objs[0])
            if mesh is not None:
                self.bodies.append(Body(name, mesh))
                self._handles.append(actor)
        for art_name, art in scene.articulations.items():
            for link in art.links:
                mesh = entity_meshes(link._objs[0].entity)
                if mesh is not None:
                    self.bodies.append(Body(f"{art_name}/{link.name}", mesh))
                    self._handles.append(link)

    @property
    def body_names(self) -> list[str]:
        return [b.name for b in self.bodies]

    def current_poses(self) -> np.ndarray:
        """float32 [B, 7] (p, wxyz) of every body in the env's current state."""
        out = np.empty((len(self._handles), 7), dtype=np.float32)
        for i, h in enumerate(self._handles):
            pose = h.pose
            out[i, :3] = pose.p.reshape(-1, 3)[0].cpu().numpy()
            out[i, 3:] = pose.q.reshape(-1, 4)[0].cpu().numpy()
        return out

    def set_state(self, state: dict, batched: bool = False) -> None:
        """Restore one state into the env: a nested dict of arrays without the env dim
        (`batched=False`, as rows of a dataset) or with it (`batched=True`, as `get_state_dict`)."""
        import torch

        def batch(tree: dict) -> dict:
            return {
                k: batch(v)
                if isinstance(v, dict)
                else torch.as_tensor(np.asarray(v) if not batched else v)
                if batched
                else torch.as_tensor(np.asarray(v))[None]
                for k, v in tree.items()
            }

        self.unwrapped.set_state_dict(batch(state))

    def replay(self, env_states: dict) -> np.ndarray:
        """float32 [T, B, 7]: body poses for each of the T recorded states (nested dict, leaves [T, ...])."""
        length = _first_leaf(env_states).shape[0]
        out = np.empty((length, len(self._handles), 7), dtype=np.float32)
        for t in range(length):
            self.set_state(_index_tree(env_states, t))
            out[t] = self.current_poses()
        return out

    def close(self) -> None:
        self.env.close()


def _first_leaf(tree: dict) -> np.ndarray:
    for v in tree.values():
        return _first_leaf(v) if isinstance(v, dict) else v
    raise ValueError("empty env_states")


def _index_tree(tree: dict, t: int) -> dict:
    return {k: _index_tree(v, t) if isinstance(v, dict) else v[t] for k, v in tree.items()}
