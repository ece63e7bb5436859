"""Object shape families: a primitive box and convex meshes of at most 32 hull vertices.

MJX keeps mesh vertices as static model data, so every mesh family is one shape *bucket* (one compiled
model); per-world variety comes from mass, inertia, centre of mass, friction, colour and pose. Cylinder
and ellipsoid primitives do not collide with boxes or meshes in MJX, so their look-alikes are hulls.
"""

from __future__ import annotations

import dataclasses

import numpy as np

MAX_HULL_VERTICES = 32


@dataclasses.dataclass(frozen=True)
class MeshShape:
    """A convex mesh in its own frame (metres), centred near the origin, resting face down (-z)."""

    name: str
    vertices: np.ndarray  # (V, 3) float64

    @property
    def half_extent(self) -> np.ndarray:
        return 0.5 * (self.vertices.max(0) - self.vertices.min(0))


def _prism(n_sides: int, radius: float, half_height: float, phase: float = 0.0) -> np.ndarray:
    angles = phase + 2.0 * np.pi * np.arange(n_sides) / n_sides
    ring = np.stack([radius * np.cos(angles), radius * np.sin(angles)], axis=1)
    bottom = np.concatenate([ring, np.full((n_sides, 1), -half_height)], axis=1)
    top = np.concatenate([ring, np.full((n_sides, 1), half_height)], axis=1)
    return np.concatenate([bottom, top])


def _wedge(length: float, width: float, height: float) -> np.ndarray:
    # Triangular prism lying on a rectangular face: a ramp along x.
    lx, wy = length / 2, width / 2
    tri = np.array([[-lx, 0.0], [lx, 0.0], [-lx, height]])
    verts = [[x, y, z] for y in (-wy, wy) for x, z in tri]
    v = np.array(verts)
    v[:, 2] -= height / 3.0  # centroid of the triangle at z = 0
    return v


def _ellipsoid(axes: tuple[float, float, float], rings: int = 3, per_ring: int = 10) -> np.ndarray:
    pts = [[0.0, 0.0, -1.0], [0.0, 0.0, 1.0]]
    for i in range(rings):
        polar = np.pi * (i + 1) / (rings + 1)
        for j in range(per_ring):
            az = 2.0 * np.pi * (j + 0.5 * (i % 2)) / per_ring
            pts.append([np.sin(polar) * np.cos(az), np.sin(polar) * np.sin(az), np.cos(polar)])
    return np.array(pts) * np.array(axes)


def _random_hull(seed: int, count: int = 24) -> np.ndarray:
    rng = np.random.default_rng(seed)
    directions = rng.normal(size=(count, 3))
    directions /= np.linalg.norm(directions, axis=1, keepdims=True)
    radii = rng.uniform(0.8, 1.0, size=(count, 1))
    scale = np.array([0.05, 0.038, 0.03]) * rng.uniform(0.85, 1.15, size=3)
    pts = directions * radii * scale
    return pts - pts.mean(0)


def mesh_shape(family: str, hull_seed: int = 7) -> MeshShape:
    """The mesh of a non-box family, as vertices (MuJoCo takes their convex hull)."""
    if family == "cylinder":
        v = _prism(12, 0.035, 0.045)
    elif family == "hex_prism":
        v = _prism(6, 0.045, 0.025, phase=np.pi / 6)
    elif family == "wedge":
        v = _wedge(0.10, 0.07, 0.06)
    elif family == "ellipsoid":
        v = _ellipsoid((0.055, 0.04, 0.03))
    elif family == "random_hull":
        v = _random_hull(hull_seed)
    else:
        raise ValueError(f"no mesh for family {family!r}")
    if len(v) > MAX_HULL_VERTICES:
        raise ValueError(f"{family}: {len(v)} vertices exceed {MAX_HULL_VERTICES}")
    return MeshShape(family, np.asarray(v, np.float64))
