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
    seen_slide_range (16)  the same forecast at the two ends of the task's friction range
                     (``FRICTION_RANGE``): how far the object would go if it held worse or better than the prior

The streaming predictor computes them per frame (``predictor.step``) from the same outlines, given the
cell's calibration once (``Cell``: the cameras and the panel's size) and per frame the carrier's pose and
the forces the plan and an e-stop now put on it (``carrier_path``: ``SLIDE_STEPS`` rows of the carrier's
specific force, as ``perception.features.carrier_path`` computes them from a scenario).

A friction estimate from the slip seen so far (the prior clipped into ``slip_bound``'s bounds) made the
forecast worse, not better (experiment log row 54): the onset bound is noisy.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from flax import struct

from prefail_jax.perception.camera import Cameras, pixel_rays, scenario_cameras, triangulate
from prefail_jax.sim.config import SimConfig
from prefail_jax.sim.types import Scenario
from prefail_jax.sim.world import coulomb_slide, in_frame

PRIOR_FRICTION = 0.7
"""The friction coefficient ``seen_slide``'s forecast assumes: about the middle of the task's object-panel
range (``SimConfig``'s 0.45-1.0; the large set's median 0.71); on a robot, the nominal value for its parts."""
FRICTION_RANGE = (0.45, 1.0)
"""The ends of the task's object-panel friction range (``SimConfig``): the frictions of ``seen_slide_range``."""
SEEN_FRICTIONS = {"seen_slide": (PRIOR_FRICTION,), "seen_slide_range": FRICTION_RANGE}
"""The seen forecast inputs and the frictions each is the forecast at (8 columns per friction)."""
PLACE = {"position": slice(0, 3), "velocity": slice(3, 5), "margin": slice(5, 7)}
"""The columns of ``seen_place`` (..., 7)."""
SLIDE_PLAN_S, SLIDE_STOP_S, SLIDE_DT_S = 1.5, 0.6, 1.0 / 30.0
"""The sliding forecasts (``slide``, ``seen_slide``): along the plan for 1.5 s, along an e-stop pressed now for
0.6 s (ramp and settling), in steps of one frame."""
SLIDE_STEPS = (round(SLIDE_PLAN_S / SLIDE_DT_S), round(SLIDE_STOP_S / SLIDE_DT_S))
"""Rows of a ``carrier_path`` (45 + 18): the carrier's specific force after each step along the plan, then
after each step of an e-stop pressed now."""


@struct.dataclass
class Cell:
    """What a calibrated cell knows of one trajectory's scene (add leading axes with ``jax.vmap``): both
    cameras (``Cameras`` with ``position`` (2, 3) and ``rotation`` (2, 3, 3)) and the carrier panel's half
    size (2,) (m). ``frame_rate_hz`` turns frame differences into velocities."""

    cameras: Cameras
    panel_half: jax.Array
    frame_rate_hz: float = struct.field(pytree_node=False, default=30.0)


def scenario_cells(cfg: SimConfig, scn: Scenario, image_size: int) -> Cell:
    """The ``Cell`` of each of B simulated scenarios (leading axis B), for contours at ``image_size``."""
    cams = scenario_cameras(cfg, scn, image_size)
    b = cams.position.shape[0]
    cams = cams.replace(rotation=jnp.broadcast_to(cams.rotation, (b,) + cams.rotation.shape))
    return Cell(cameras=cams, panel_half=jnp.asarray(scn.panel_half_size, jnp.float32),
                frame_rate_hz=float(cfg.physics.frame_rate_hz))


def seen_position(cams: Cameras, centres: jax.Array, carrier_pos: jax.Array, carrier_quat: jax.Array) -> jax.Array:
    """The object's centre in the carrier's frame (..., 3) (m), triangulated from its outlines' centres.

    Args:
      cams: calibrated cameras (top and side), ``position`` (..., 2, 3) and ``rotation`` (..., 2, 3, 3)
        broadcastable against the centres' leading axes.
      centres: (..., 2 cameras, 2) the object outlines' centres (``relative_motion.outline_centres``; pixels
        of ``cams``).
      carrier_pos, carrier_quat: (..., 3) and (..., 4) the carrier's pose in the world (wxyz).
    """
    rays = [pixel_rays(centres[..., k, :], cams.position[..., k, :], cams.rotation[..., k, :, :], cams.focal,
                       cams.width, cams.height) for k in range(2)]
    return in_frame(carrier_quat, carrier_pos, triangulate(*rays[0], *rays[1]))


def place_row(position: jax.Array, velocity: jax.Array, panel_half: jax.Array) -> jax.Array:
    """``seen_place`` (..., 7) of positions (..., 3) (m) and in-plane velocities (..., 2) (m/s) in the carrier's
    frame on a panel of half size ``panel_half`` (..., 2) (m)."""
    margin = (panel_half - jnp.abs(position[..., :2])) / panel_half
    return jnp.concatenate([position, velocity, margin], -1)


def place_features(position: jax.Array, first: jax.Array, fps: float, panel_half: jax.Array) -> jax.Array:
    """``seen_place`` (B, T, 7) from positions (B, T, 3) in the carrier frame (m); ``first`` (B, T) marks
    frame 0 (velocity 0 there), ``panel_half`` (B, 2) the panel's half size (m)."""
    vel = jnp.concatenate([jnp.zeros_like(position[:, :1, :2]), jnp.diff(position[..., :2], axis=1)], 1) * fps
    return place_row(position, jnp.where(first[..., None], 0.0, vel), panel_half[:, None, :])


def slide_forecast(path: jax.Array, pos: jax.Array, vel: jax.Array, mu: jax.Array,
                   panel_half: jax.Array) -> jax.Array:
    """Where a point mass would slide (``sim.world.coulomb_slide``) along a ``carrier_path``: (..., 8).

    Args:
      path: (..., 63, 3) the carrier's specific force (g, its frame) along the plan, then along an e-stop
        pressed now (``SLIDE_STEPS``).
      pos, vel: (..., 2) the object's in-plane place (m) and velocity (m/s) in the carrier's frame.
      mu: (...,) friction coefficient.
      panel_half: (..., 2) the panel's half size (m).
    Returns:
      per branch (plan, stop): the least margin to the panel's edges on the way (fraction of the half
      size, min over x and y; < 0 off the panel), the displacement at the end over the half size (x, y)
      and the share of steps sliding.
    """
    out = []
    for force in (path[..., :SLIDE_STEPS[0], :], path[..., SLIDE_STEPS[0]:, :]):
        way, sliding = coulomb_slide(force, pos, vel, mu, SLIDE_DT_S)  # (..., K, 2), (..., K)
        half = panel_half[..., None, :]
        margin = jnp.min((half - jnp.abs(way)) / half, axis=(-2, -1))
        out += [margin[..., None], (way[..., -1, :] - pos) / panel_half, jnp.mean(sliding, -1, keepdims=True)]
    return jnp.concatenate(out, -1)


def seen_forecasts(path: jax.Array, pos: jax.Array, vel: jax.Array, panel_half: jax.Array,
                   names: tuple[str, ...] = tuple(SEEN_FRICTIONS)) -> dict[str, jax.Array]:
    """The seen forecast inputs ``names`` (``SEEN_FRICTIONS``): name -> (..., 8 k), ``slide_forecast`` along
    ``path`` (..., 63, 3) from the seen place ``pos`` and velocity ``vel`` (..., 2) at each of its k frictions."""
    def at(mu):
        return slide_forecast(path, pos, vel, jnp.full(pos.shape[:-1], mu, jnp.float32), panel_half)
    return {n: jnp.concatenate([at(mu) for mu in SEEN_FRICTIONS[n]], -1) for n in names}
