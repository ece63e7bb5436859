"""Where the object is on the carrier, seen by both calibrated cameras, and where it would slide: the
``seen_place`` and ``seen_slide`` inputs (beyond the paper; experiment log rows 54-55).

A robot with calibrated cameras (intrinsics and poses: ``camera.Cameras``) and joint encoders (the
carrier's pose by the arm's kinematics, ``sim.world.arm_fk``) can place the object in the carrier's frame
without any privileged state: the outline's centroid in each image is a ray from its camera, the two rays
meet near the object's centre (``camera.triangulate``), and that point goes into the carrier's frame.
From the place per frame:

    seen_place (7)   position x, y, z (m) and velocity x, y (m/s, a difference of frames) in the carrier's
                     frame, margins to the panel's edges along x and y (fraction of the half size)
    seen_slide (8)   the sliding-block forecast of ``perception.features.slide_features`` (along the plan
                     and along an e-stop pressed now) from the seen place and velocity at ``PRIOR_FRICTION``,
                     in place of the true place, velocity and friction of the privileged ``slide``

A friction estimate from the slip seen so far (the prior clipped into ``slip_bound``'s bounds) made the
forecast worse, not better (experiment log row 54): the onset bound is noisy.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from prefail_jax.perception.camera import Cameras, pixel_rays, triangulate
from prefail_jax.sim.world import in_frame

PRIOR_FRICTION = 0.7
"""The friction coefficient ``seen_slide``'s forecast assumes: about the middle of the task's object-panel
range (``SimConfig``'s 0.45-1.0; the large set's median 0.71); on a robot, the nominal value for its parts."""
PLACE = {"position": slice(0, 3), "velocity": slice(3, 5), "margin": slice(5, 7)}
"""The columns of ``seen_place`` (..., 7)."""


def seen_position(cams: Cameras, centres: jax.Array, carrier_pos: jax.Array, carrier_quat: jax.Array) -> jax.Array:
    """The object's centre in the carrier's frame (B, T, 3) (m), triangulated from its outlines' centres.

    Args:
      cams: the B scenarios' calibrated cameras (top and side).
      centres: (B, 2 cameras, T, 2) the object outlines' centres (``relative_motion.outline_centres``; pixels of ``cams``).
      carrier_pos, carrier_quat: (B, T, 3) and (B, T, 4) the carrier's pose in the world (wxyz).
    """
    rays = [pixel_rays(centres[:, k], cams.position[:, k, None, :], cams.rotation[k], cams.focal, cams.width,
                       cams.height) for k in range(2)]
    return in_frame(carrier_quat, carrier_pos, triangulate(*rays[0], *rays[1]))


def place_features(position: jax.Array, first: jax.Array, fps: float, panel_half: jax.Array) -> jax.Array:
    """``seen_place`` (B, T, 7) from positions (B, T, 3) in the carrier frame (m); ``first`` (B, T) marks
    frame 0 (velocity 0 there), ``panel_half`` (B, 2) the panel's half size (m)."""
    vel = jnp.concatenate([jnp.zeros_like(position[:, :1, :2]), jnp.diff(position[..., :2], axis=1)], 1) * fps
    vel = jnp.where(first[..., None], 0.0, vel)
    half = panel_half[:, None, :]
    margin = (half - jnp.abs(position[..., :2])) / half
    return jnp.concatenate([position, vel, margin], -1)
