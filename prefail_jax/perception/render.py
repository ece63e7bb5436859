"""A jitted ray-casting renderer of the scene's two cameras: RGB images and segmentation masks.

Every body that matters is convex (box carrier, box or hull object). The carrier is ray-cast: a ray
meets it where it is inside all six face half-spaces ``n . x <= c``, and the slab test gives the entry
depth and face (for shading) exactly. The object's silhouette is the convex hull of its projected
vertices (exact for a convex body under a pinhole camera), filled by edge tests: at most 32 edges
per pixel instead of up to 60 faces, which is what makes CPU rendering of whole datasets affordable.
Occlusion between two disjoint convex bodies is the same for every pixel: the carrier face plane that
best separates the object's vertices from the carrier says which side the camera sees first. Object
pixels get one shade per frame (light on its body z axis). The floor is the plane z = 0
with the scenario's texture (checker, gradient or flat from the scene's pool, repeated
``floor_texrepeat`` times per metre), colour noise and reflectance (approximated as a blend towards the
sky colour). Lighting is the scene's directional light from above plus a headlight. The arm is not
drawn (PREFAIL's cameras watch the carrier and the object); MuJoCo's renderer agrees with these masks
once the arm's geom group is hidden (``tests/test_render.py``).

``render_image`` draws one camera at one frame; it is pure, so ``jax.vmap`` takes it over frames,
cameras and scenarios (``render_rollout`` does that). Mask values: 0 background or floor, 1 carrier,
2 object (the classes ``MASK_CARRIER`` and ``MASK_OBJECT``).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from prefail_jax.perception.camera import Cameras, body_vertices, project
from prefail_jax.perception.contour import hull_polygon
from prefail_jax.sim.config import SimConfig
from prefail_jax.sim.scene import FLOOR_TEXTURES
from prefail_jax.sim.types import Scenario
from prefail_jax.sim.world import rotate

MASK_CARRIER, MASK_OBJECT = 1, 2
SKY_RGB = (0.12, 0.14, 0.18)
_TEXTURE_KIND = {"flat": 0, "checker": 1, "gradient": 2}


def _floor_table(cfg: SimConfig) -> tuple[np.ndarray, np.ndarray]:
    kinds, colours = [], []
    for builtin, rgb1, rgb2 in FLOOR_TEXTURES[: cfg.visual.num_floor_textures]:
        kinds.append(_TEXTURE_KIND[builtin])
        colours.append([[float(x) for x in rgb1.split()], [float(x) for x in rgb2.split()]])
    return np.asarray(kinds, np.int32), np.asarray(colours, np.float32)


@struct.dataclass
class RenderScene:
    """What the renderer needs of B scenarios (leading axis B), besides cameras and poses."""

    object_vertices: jax.Array  # (B, 32, 3) body frame (padded by repetition)
    carrier_planes: jax.Array  # (B, 6, 4) body frame
    object_rgb: jax.Array  # (B, 3)
    carrier_rgb: jax.Array  # (B, 3)
    floor_kind: jax.Array  # (B,) int32: 0 flat, 1 checker, 2 gradient
    floor_rgb: jax.Array  # (B, 2, 3) the texture's two colours, noise added
    floor_texrepeat: jax.Array  # (B,) texture repeats per metre
    floor_reflectance: jax.Array  # (B,)

    def take(self, index) -> "RenderScene":
        return jax.tree.map(lambda x: x[index], self)


def render_scene(cfg: SimConfig, scn: Scenario) -> RenderScene:
    """The renderer's view of a batch of scenarios (jittable; ``cfg`` static)."""
    obj, _ = body_vertices(cfg, scn)
    half = jnp.concatenate([jnp.asarray(scn.panel_half_size, jnp.float32),
                            jnp.full((scn.bucket.shape[0], 1), cfg.panel.thickness / 2, jnp.float32)], 1)
    eye = jnp.eye(3, dtype=jnp.float32)
    normals = jnp.concatenate([eye, -eye])  # (6, 3)
    carrier = jnp.concatenate([jnp.broadcast_to(normals, (half.shape[0], 6, 3)),
                               jnp.concatenate([half, half], 1)[..., None]], -1)
    kinds, colours = (jnp.asarray(a) for a in _floor_table(cfg))
    tex = jnp.asarray(scn.floor_texture)
    floor_rgb = jnp.clip(colours[tex] + jnp.asarray(scn.floor_rgb_noise, jnp.float32)[:, None, :], 0, 1)
    return RenderScene(object_vertices=obj, carrier_planes=carrier,
                       object_rgb=jnp.asarray(scn.object_rgb, jnp.float32),
                       carrier_rgb=jnp.asarray(scn.panel_rgb, jnp.float32), floor_kind=kinds[tex],
                       floor_rgb=floor_rgb, floor_texrepeat=jnp.asarray(scn.floor_texrepeat, jnp.float32),
                       floor_reflectance=jnp.asarray(scn.floor_reflectance, jnp.float32))


def _pixel_rays(rotation: jax.Array, focal: float, width: int, height: int) -> jax.Array:
    """(H, W, 3) world-frame ray directions through the pixel centres (unnormalized)."""
    u = (jnp.arange(width, dtype=jnp.float32) + 0.5 - 0.5 * width) / focal
    v = -(jnp.arange(height, dtype=jnp.float32) + 0.5 - 0.5 * height) / focal
    uu, vv = jnp.meshgrid(u, v)
    local = jnp.stack([uu, vv, -jnp.ones_like(uu)], -1)
    return local @ rotation.T


def _convex_hit(origin, rays, planes, pos, quat):
    """Entry depth (H, W) (inf on a miss) and shading factor (H, W) of rays against a convex body.

    The planes are moved to the world once (P normals) rather than every ray to the body frame, and
    everything per (pixel, plane) is elementwise followed by reductions, which XLA fuses into one loop
    (no (H, W, P) temporaries, no gathers)."""
    n = rotate(quat, planes[:, :3])  # (P, 3) world normals
    num = planes[:, 3] - n @ (origin - pos)  # (P,) inside where t * den <= num
    r = rays[..., None, :]
    den = r[..., 0] * n[:, 0] + r[..., 1] * n[:, 1] + r[..., 2] * n[:, 2]  # (H, W, P)
    ratio = num / jnp.where(den == 0, 1.0, den)
    entry = jnp.where(den < 0, ratio, -jnp.inf)
    t_in = jnp.max(entry, -1)
    t_out = jnp.min(jnp.where(den > 0, ratio, jnp.inf), -1)
    blocked = jnp.any((den == 0) & (num < 0), -1)  # parallel to a face and outside it
    hit = (t_in <= t_out) & (t_out > 0) & ~blocked
    # Directional light straight down plus a headlight: Lambert terms of the entry face (the face
    # whose entry depth is the maximum).
    inv_len = 1.0 / jnp.linalg.norm(rays, axis=-1)
    lambert = 0.45 * jnp.clip(n[:, 2], 0, 1) + 0.3 * jnp.clip(-den * inv_len[..., None], 0, 1)
    shade = 0.25 + jnp.max(jnp.where(entry == t_in[..., None], lambert, 0.0), -1)
    return jnp.where(hit, jnp.maximum(t_in, 0.0), jnp.inf), shade


def _object_silhouette(scene: RenderScene, camera_pos, camera_rot, focal, width, height, object_pos,
                       object_quat):
    """(H, W) bool pixels inside the convex hull of the object's projected vertices."""
    world = object_pos + rotate(object_quat, scene.object_vertices)
    pixels, depth = project(world, camera_pos, camera_rot, focal, width, height)
    polygon, _ = hull_polygon(pixels)
    a, b = polygon, jnp.roll(polygon, -1, axis=0)
    u = jnp.arange(width, dtype=jnp.float32) + 0.5
    v = jnp.arange(height, dtype=jnp.float32) + 0.5
    # cross((b - a), (p - a)) per pixel and edge; inside: no edge has the point on its outer side
    # (zero-length padding edges give 0 and never decide).
    cu = (b[:, 0] - a[:, 0])[None, None, :] * (v[:, None, None] - a[:, 1])
    cv = (b[:, 1] - a[:, 1])[None, None, :] * (u[None, :, None] - a[:, 0])
    cross = cu - cv
    inside = jnp.all(cross <= 1e-6, -1) | jnp.all(cross >= -1e-6, -1)
    return inside & jnp.all(depth > 1e-3)


def render_image(scene: RenderScene, camera_pos: jax.Array, camera_rot: jax.Array, focal: float, width: int,
                 height: int, object_pos, object_quat, carrier_pos, carrier_quat):
    """One camera's image of one scenario (``scene`` without batch axis) at one frame.

    Returns (rgb (H, W, 3) uint8, mask (H, W) int8). ``focal``, ``width`` and ``height`` are static.
    """
    rays = _pixel_rays(camera_rot, focal, width, height)
    obj = _object_silhouette(scene, camera_pos, camera_rot, focal, width, height, object_pos, object_quat)
    t_car, shade_car = _convex_hit(camera_pos, rays, scene.carrier_planes, carrier_pos, carrier_quat)
    car = jnp.isfinite(t_car)
    # Which body is in front where both cover a pixel: the carrier face that best separates the
    # object's vertices decides (the camera on its outer side sees the object first).
    normals = rotate(carrier_quat, scene.carrier_planes[:, :3])
    offsets = scene.carrier_planes[:, 3] + normals @ carrier_pos
    world = object_pos + rotate(object_quat, scene.object_vertices)
    separation = jnp.min(world @ normals.T - offsets, axis=0)  # (6,) > 0: object outside that face
    face = jnp.argmax(separation)
    object_first = normals[face] @ camera_pos - offsets[face] > 0
    obj_front = obj & (object_first | ~car)
    car_front = car & ~obj_front
    t_floor = jnp.where(rays[..., 2] < 0, -camera_pos[2] / jnp.where(rays[..., 2] < 0, rays[..., 2], -1.0),
                        jnp.inf)
    point = camera_pos + t_floor[..., None] * rays
    rep = scene.floor_texrepeat
    checker = (jnp.floor(point[..., 0] * rep) + jnp.floor(point[..., 1] * rep)) % 2
    ramp = point[..., 0] * rep - jnp.floor(point[..., 0] * rep)
    mix = jnp.select([scene.floor_kind == 1, scene.floor_kind == 2], [checker, ramp], jnp.zeros_like(ramp))
    floor = scene.floor_rgb[0] * (1 - mix[..., None]) + scene.floor_rgb[1] * mix[..., None]
    refl = scene.floor_reflectance
    floor = (floor * (1 - 0.5 * refl) + 0.5 * refl * jnp.asarray(SKY_RGB)) * 0.95
    sky = jnp.broadcast_to(jnp.asarray(SKY_RGB, jnp.float32), floor.shape)
    up = rotate(object_quat, jnp.array([0.0, 0.0, 1.0]))
    shade_obj = 0.25 + 0.45 * jnp.abs(up[2]) + 0.3 * jnp.abs(up @ camera_rot[:, 2])
    rgb = jnp.where(obj_front[..., None], scene.object_rgb * shade_obj,
                    jnp.where(car_front[..., None], scene.carrier_rgb * shade_car[..., None],
                              jnp.where(jnp.isfinite(t_floor)[..., None], floor, sky)))
    mask = jnp.where(obj_front, MASK_OBJECT, jnp.where(car_front, MASK_CARRIER, 0)).astype(jnp.int8)
    return jnp.round(jnp.clip(rgb, 0, 1) * 255).astype(jnp.uint8), mask


def render_rollout(scene: RenderScene, cams: Cameras, object_pos, object_quat, carrier_pos, carrier_quat):
    """Images of B scenarios over T frames in both cameras.

    Poses are (B, T, 3) and (B, T, 4). Returns rgb (B, T, 2, H, W, 3) uint8 and masks (B, T, 2, H, W)
    int8, cameras in the order ``top``, ``side``.
    """
    def one(scene_b, cam_pos_b, pos_o, quat_o, pos_c, quat_c):
        def frame(po, qo, pc, qc):
            per_cam = [render_image(scene_b, cam_pos_b[k], cams.rotation[k], cams.focal, cams.width,
                                    cams.height, po, qo, pc, qc) for k in range(2)]
            return (jnp.stack([p[0] for p in per_cam]), jnp.stack([p[1] for p in per_cam]))
        return jax.vmap(frame)(pos_o, quat_o, pos_c, quat_c)

    as32 = lambda x: jnp.asarray(x, jnp.float32)
    return jax.vmap(one)(scene, cams.position, as32(object_pos), as32(object_quat), as32(carrier_pos),
                         as32(carrier_quat))
