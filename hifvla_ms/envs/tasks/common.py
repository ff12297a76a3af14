"""Helpers shared by the task modules: batched samplers, builders and the colour palette.

Everything here is batched over envs and draws only from a ``BatchedRNG`` (one row per env), so a
task built from these keeps "seed s gives the same episode whatever num_envs is, on CPU and GPU".
Task modules import from here, never from a sibling task module.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import sapien
import torch
from mani_skill.envs.scene import ManiSkillScene
from mani_skill.utils.building.actor_builder import ActorBuilder
from transforms3d.quaternions import axangle2quat, qmult

# Distinct, nameable colours: instructions name them, so a person must agree with the name.
PALETTE_NAMES: tuple[str, ...] = ("red", "green", "blue", "yellow", "purple", "cyan")
PALETTE_RGBA: tuple[tuple[float, float, float, float], ...] = (
    (0.85, 0.08, 0.08, 1.0),
    (0.10, 0.70, 0.15, 1.0),
    (0.10, 0.25, 0.90, 1.0),
    (0.95, 0.85, 0.10, 1.0),
    (0.55, 0.15, 0.75, 1.0),
    (0.10, 0.80, 0.85, 1.0),
)
# A sapien cylinder's axis is its local x: rotate x onto world z for discs, plates and knobs.
X_TO_Z = axangle2quat([0.0, 1.0, 0.0], np.pi / 2)


class RecolourableActorBuilder(ActorBuilder):
    """Actor builder that gives every sub-scene's entity its own render material.

    ManiSkill shares one ``RenderMaterial`` between the copies of an actor in all parallel envs, so
    a colour change would hit every env. With one material per entity (all visual shapes of the
    entity share it) each env's colour can be set at reset from that env's episode RNG, which keeps
    "seed s gives the same episode whatever num_envs is" true for colours too.
    """

    def __init__(self) -> None:
        super().__init__()
        self.materials: list[sapien.render.RenderMaterial] = []  # index = position in scene_idxs

    def build_entity(self) -> sapien.Entity:
        material = sapien.render.RenderMaterial(base_color=[1.0, 1.0, 1.0, 1.0], roughness=0.6)
        for record in self.visual_records:
            record.material = material
        self.materials.append(material)
        return super().build_entity()


def recolourable_builder(scene: ManiSkillScene) -> RecolourableActorBuilder:
    """A ``RecolourableActorBuilder`` bound to ``scene`` (what ``scene.create_actor_builder`` does)."""
    builder = RecolourableActorBuilder()
    builder.set_scene(scene)
    return builder


def apply_colours(
    materials: Sequence[sapien.render.RenderMaterial], env_idx: torch.Tensor, colour_ids: torch.Tensor
) -> None:
    """Set palette colour ``colour_ids[i]`` on env ``env_idx[i]``'s material (reset-time only)."""
    for i, c in zip(env_idx.tolist(), colour_ids.tolist(), strict=True):
        materials[i].set_base_color(list(PALETTE_RGBA[c]))


def sample_separated_xy(
    rng: np.random.RandomState,
    radii_m: Sequence[float],
    low_m: Sequence[float],
    high_m: Sequence[float],
    margin_m: float,
    tries: int = 64,
) -> np.ndarray:
    """[b, M, 2] xy positions, one set per env, keeping footprints ``radii_m`` ``margin_m`` apart.

    Batched rejection sampling: every env draws ``tries`` candidate sets from its own RNG (so the
    result does not depend on the batch) and keeps the first that satisfies every pairwise
    separation, or the least-violating one if none does.
    """
    m = len(radii_m)
    cand = np.asarray(rng.uniform(low_m, high_m, size=(tries, m, 2))).reshape(-1, tries, m, 2)
    i, j = np.triu_indices(m, k=1)
    radii = np.asarray(radii_m)
    slack = np.linalg.norm(cand[:, :, i] - cand[:, :, j], axis=-1) - (radii[i] + radii[j] + margin_m)
    worst = slack.min(axis=-1)  # [b, tries]
    valid = worst >= 0
    choice = np.where(valid.any(axis=1), valid.argmax(axis=1), worst.argmax(axis=1))
    return cand[np.arange(cand.shape[0]), choice]


def is_upright(q: torch.Tensor, cos_tol: float) -> torch.Tensor:
    """bool[N]: whether the local z axis of wxyz quaternions ``q`` points within acos(cos_tol) of +z."""
    return 1.0 - 2.0 * (q[:, 1] ** 2 + q[:, 2] ** 2) > cos_tol


def rest_reward(dist_m: torch.Tensor) -> torch.Tensor:
    """Shaping in [0, 1] that grows as a distance (m) shrinks."""
    return 1.0 - torch.tanh(5.0 * dist_m)


def sample_uniform(rng: np.random.RandomState, low: Any, high: Any, size: tuple[int, ...]) -> np.ndarray:
    """Batched uniform draw: one row per env from a BatchedRNG, shape [b, *size]."""
    return np.asarray(rng.uniform(low, high, size)).reshape(-1, *size)


def sample_ranges(rng: np.random.RandomState, *ranges: tuple[float, float]) -> np.ndarray:
    """One uniform draw per (low, high) range per env from a BatchedRNG, shape [b, len(ranges)]."""
    low, high = zip(*ranges, strict=True)
    return sample_uniform(rng, list(low), list(high), (len(ranges),))


def sample_permutations(rng: np.random.RandomState, n: int) -> np.ndarray:
    """One random permutation of range(n) per env from a BatchedRNG, int64 [b, n]."""
    return np.asarray(rng.permutation(n)).reshape(-1, n).astype(np.int64)


def yaw_quat(yaw: torch.Tensor) -> torch.Tensor:
    """wxyz quaternions [b, 4] for rotations by ``yaw`` (rad, [b]) about world z."""
    half = yaw / 2
    zeros = torch.zeros_like(half)
    return torch.stack([torch.cos(half), zeros, zeros, torch.sin(half)], dim=-1)


def add_box(
    builder: Any,
    half_size: tuple[float, float, float],
    color: tuple[float, ...],
    pos: tuple[float, float, float] = (0.0, 0.0, 0.0),
    collision: bool = True,
    material: sapien.physx.PhysxMaterial | None = None,
) -> None:
    """Add a coloured box visual (and the matching collision) to an actor or link builder."""
    pose = sapien.Pose(p=list(pos))
    if collision:
        builder.add_box_collision(pose=pose, half_size=list(half_size), material=material)
    render_material = sapien.render.RenderMaterial(
        base_color=[*color[:3], 1.0] if len(color) == 3 else list(color)
    )
    builder.add_box_visual(pose=pose, half_size=list(half_size), material=render_material)


@dataclass(frozen=True)
class UpturnedBowl:
    """An upturned bowl (a cup, rim down) made of convex pieces, the same pieces as collision and visual.

    Frame: origin at the centre of the rim plane, +z through the base (rim down = identity). A flat
    base disc (``base_radius_m``, overhanging the wall so a bowl placed on another rests on that
    lip with the lower bowl's knob inside), a ring of ``num_wall_segments`` thin box walls that
    flare from ``top_radius_m`` under the base to ``rim_radius_m`` at the rim (wall mid-lines), and
    a cylindrical knob on the base to grasp. Defaults: CoverAndStack's bowls (ShellGame's cups).
    """

    wall_height_m: float = 0.055  # rim to the underside of the base disc
    wall_thickness_m: float = 0.006
    rim_radius_m: float = 0.058  # inner ~0.055 m = 2.75 half-sizes of a 4 cm cube
    top_radius_m: float = 0.052  # the flare
    num_wall_segments: int = 16
    base_radius_m: float = 0.063  # > rim outer radius: a stacked bowl's rim rests on it
    base_thickness_m: float = 0.006
    knob_radius_m: float = 0.012  # 2.4 cm: well inside the Panda's 8 cm opening
    knob_height_m: float = 0.035  # < wall height, so it fits inside a bowl stacked on it
    density_kg_per_m3: float = 500.0
    spawn_z_m: float = 0.001  # origin height at rest: tilted wall boxes dip ~0.3 mm below the rim plane

    @property
    def stack_offset_m(self) -> float:
        """Height of a bowl resting on another above the lower bowl's origin."""
        return self.wall_height_m + self.base_thickness_m

    @property
    def knob_top_z_m(self) -> float:
        """Height of the knob's top face above the bowl origin."""
        return self.stack_offset_m + self.knob_height_m

    def add_shapes(self, builder: Any) -> None:
        """Add base disc, flared ring of wall boxes and knob to an actor builder."""
        h, t = self.wall_height_m, self.wall_thickness_m
        flare = self.rim_radius_m - self.top_radius_m
        tilt = np.arctan2(flare, h)  # top of each wall leans in by this angle
        mid_radius = (self.rim_radius_m + self.top_radius_m) / 2
        n_seg = self.num_wall_segments
        # Wide enough that neighbouring boxes overlap on the outer face too: no seam to see through.
        width = 2 * (self.rim_radius_m + t / 2) * np.tan(np.pi / n_seg) * 1.08
        half_size = [t / 2, width / 2, np.hypot(h, flare) / 2]  # x radial, y tangential, z along wall
        density = self.density_kg_per_m3
        for k in range(n_seg):
            phi = 2 * np.pi * k / n_seg
            q = qmult(axangle2quat([0, 0, 1], phi), axangle2quat([0, 1, 0], -tilt))
            pose = sapien.Pose([mid_radius * np.cos(phi), mid_radius * np.sin(phi), h / 2], q)
            builder.add_box_collision(pose=pose, half_size=half_size, density=density)
            builder.add_box_visual(pose=pose, half_size=half_size)
        base_t = self.base_thickness_m
        base_pose = sapien.Pose([0.0, 0.0, h + base_t / 2], X_TO_Z)
        builder.add_cylinder_collision(base_pose, self.base_radius_m, base_t / 2, density=density)
        builder.add_cylinder_visual(base_pose, self.base_radius_m, base_t / 2)
        knob_h = self.knob_height_m
        knob_pose = sapien.Pose([0.0, 0.0, h + base_t + knob_h / 2], X_TO_Z)
        builder.add_cylinder_collision(knob_pose, self.knob_radius_m, knob_h / 2, density=density)
        builder.add_cylinder_visual(knob_pose, self.knob_radius_m, knob_h / 2)


def check_choice(name: str, value: str, choices: Sequence[str]) -> str:
    """``value`` if it is one of ``choices``, else a ValueError naming them (env kwargs such as ``cue``)."""
    if value not in choices:
        raise ValueError(f"{name} must be one of {tuple(choices)}, got {value!r}")
    return value
