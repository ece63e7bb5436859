"""Pinhole cameras of the scene and the geometry they see, in MuJoCo's conventions.

A MuJoCo camera looks along its frame's -z axis with +y up; its vertical field of view is ``fovy``.
Image coordinates here are pixels ``(u, v)`` with u to the right and v downwards from the top-left
corner, pixel centres at half-integers, as in the images ``mujoco.Renderer`` returns:

    u = W / 2 + f * x_c / (-z_c),   v = H / 2 - f * y_c / (-z_c),   f = (H / 2) / tan(fovy / 2)

where ``(x_c, y_c, z_c)`` is the point in the camera frame. Cameras are ``top`` and ``side`` (in that
order everywhere); their orientation is fixed by the scene and their positions are per scenario.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from flax import struct

from prefail_jax.sim.config import SimConfig
from prefail_jax.sim.scenario import bucket_tables
from prefail_jax.sim.scene import compile_scene
from prefail_jax.sim.types import Scenario
from prefail_jax.sim.world import rotate

CAMERAS = ("top", "side")
MAX_VERTICES = 32  # object vertices per body, padded by repetition (hulls have at most 32)


@struct.dataclass
class Cameras:
    """The two cameras of B scenarios."""

    position: jax.Array  # (B, 2, 3) world position of top and side camera
    rotation: jax.Array  # (2, 3, 3) world-from-camera rotation (columns: camera x, y, z axes)
    focal: float = struct.field(pytree_node=False)  # pixels
    width: int = struct.field(pytree_node=False)
    height: int = struct.field(pytree_node=False)


def camera_rotations(cfg: SimConfig) -> np.ndarray:
    """(2, 3, 3) world-from-camera rotations of ``top`` and ``side`` from the compiled scene."""
    model = compile_scene(cfg, cfg.object.families[0]).model
    out = np.zeros((2, 3, 3))
    for k, name in enumerate(CAMERAS):
        cam = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_CAMERA, name)
        mat = np.zeros(9)
        mujoco.mju_quat2Mat(mat, model.cam_quat[cam])
        out[k] = mat.reshape(3, 3)
    return out


def scenario_cameras(cfg: SimConfig, scn: Scenario, image_size: int | None = None) -> Cameras:
    """The cameras of each scenario (perturbed positions), for square images of ``image_size``."""
    size = int(image_size or cfg.visual.image_size)
    focal = 0.5 * size / np.tan(np.radians(cfg.visual.camera_fovy_deg) / 2)
    pos = jnp.stack([jnp.asarray(scn.top_camera_pos), jnp.asarray(scn.side_camera_pos)], axis=1)
    return Cameras(position=pos.astype(jnp.float32), rotation=jnp.asarray(camera_rotations(cfg), jnp.float32),
                   focal=float(focal), width=size, height=size)


def project(points: jax.Array, position: jax.Array, rotation: jax.Array, focal: float, width: int,
            height: int) -> tuple[jax.Array, jax.Array]:
    """Pixels (..., 2) and depth along the view axis (...,) of world points (..., 3) in one camera."""
    local = (points - position) @ rotation  # camera-frame coordinates: R^T (p - c)
    depth = -local[..., 2]
    safe = jnp.where(jnp.abs(depth) < 1e-9, 1e-9, depth)
    u = 0.5 * width + focal * local[..., 0] / safe
    v = 0.5 * height - focal * local[..., 1] / safe
    return jnp.stack([u, v], axis=-1), depth


def pixel_rays(pixels: jax.Array, position: jax.Array, rotation: jax.Array, focal: float, width: int,
               height: int) -> tuple[jax.Array, jax.Array]:
    """The inverse of ``project`` up to depth: the world rays through pixels (..., 2) of one camera.

    Returns:
      origins (..., 3), the camera's position broadcast, and unit directions (..., 3) in the world."""
    x = (pixels[..., 0] - 0.5 * width) / focal
    y = -(pixels[..., 1] - 0.5 * height) / focal
    local = jnp.stack([x, y, -jnp.ones_like(x)], -1)  # camera frame: looks along -z, y up
    direction = jnp.einsum("...ij,...j->...i", rotation, local)  # R local; leading axes broadcast
    direction = direction / jnp.linalg.norm(direction, axis=-1, keepdims=True)
    return jnp.broadcast_to(position, direction.shape), direction


def triangulate(origin_a: jax.Array, dir_a: jax.Array, origin_b: jax.Array, dir_b: jax.Array) -> jax.Array:
    """The world point (..., 3) nearest to two rays (origins and unit directions (..., 3)): the midpoint of
    their common perpendicular (for cameras that look at the point from different directions; parallel
    rays have no single nearest point). Shapes broadcast."""
    w = origin_a - origin_b
    b = jnp.sum(dir_a * dir_b, -1)
    d, e = jnp.sum(dir_a * w, -1), jnp.sum(dir_b * w, -1)
    den = jnp.maximum(1.0 - b * b, 1e-9)  # |dir| = 1
    s, t = (b * e - d) / den, (e - b * d) / den
    return 0.5 * (origin_a + s[..., None] * dir_a + origin_b + t[..., None] * dir_b)


@functools.lru_cache(maxsize=16)
def _family_vertices(cfg: SimConfig) -> np.ndarray:
    rows = []
    for family in cfg.object.families:
        v = compile_scene(cfg, family).object_vertices
        if v.shape[0] > MAX_VERTICES:
            raise ValueError(f"family {family}: {v.shape[0]} vertices, at most {MAX_VERTICES}")
        rows.append(v[np.arange(MAX_VERTICES) % v.shape[0]])
    return np.stack(rows)


def body_vertices(cfg: SimConfig, scn: Scenario) -> tuple[jax.Array, jax.Array]:
    """Vertices in the body frame: object (B, 32, 3) (boxes scaled by their half sizes, meshes padded
    by repeating vertices) and carrier (B, 8, 3) (the panel's corners)."""
    table = jnp.asarray(_family_vertices(cfg), jnp.float32)  # (F, 32, 3)
    is_box = jnp.asarray(bucket_tables(cfg)["is_box"])[scn.bucket]
    verts = table[scn.bucket]
    verts = jnp.where(is_box[:, None, None], verts * scn.object_half_size[:, None, :], verts)
    corners = jnp.asarray([[x, y, z] for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)], jnp.float32)
    half = jnp.concatenate([scn.panel_half_size,
                            jnp.full((scn.panel_half_size.shape[0], 1), cfg.panel.thickness / 2)], axis=1)
    return verts, corners[None] * half[:, None, :]


def world_vertices(local: jax.Array, pos: jax.Array, quat: jax.Array) -> jax.Array:
    """Body-frame vertices (B, V, 3) at poses pos (B, T, 3), quat (B, T, 4) -> (B, T, V, 3)."""
    return pos[:, :, None, :] + rotate(quat[:, :, None, :], local[:, None, :, :])
