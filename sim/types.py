"""Batched data types of the simulator: one module, as in MJX.

Every array has a leading batch axis B (one entry per world or scenario); rollout arrays add a frame
axis T at 30 Hz. Both are ``flax.struct`` dataclasses, so they are PyTrees that ``jit``, ``vmap`` and
``jax.tree`` handle, and their fields hold NumPy or JAX arrays alike.
"""

from __future__ import annotations

import jax
import numpy as np
from flax import struct


@struct.dataclass
class Scenario:
    """Everything randomized in one lift-and-place rollout (paper appendix "Simulation").

    Units are SI (metres, kilograms, radians, seconds); colours are RGB in [0, 1].
    """

    bucket: jax.Array
    """(B,) int32 index into ``cfg.object.families``: which compiled shape the world uses."""
    object_half_size: jax.Array
    """(B, 3) half-extents of the object (boxes: sampled; meshes: the fixed bucket geometry)."""
    object_mass: jax.Array  # (B,)
    object_inertia: jax.Array  # (B, 3) diagonal inertia about the COM, body axes
    object_com: jax.Array  # (B, 3) COM offset from the body origin, body frame
    object_friction: jax.Array  # (B,)
    object_rgb: jax.Array  # (B, 3) the inverse of the panel colour
    object_xy: jax.Array  # (B, 2) initial position on the panel, panel frame
    object_yaw: jax.Array  # (B,) initial rotation about the panel normal
    panel_half_size: jax.Array  # (B, 2)
    panel_friction: jax.Array  # (B,)
    panel_rgb: jax.Array  # (B, 3)
    tilt_angle: jax.Array
    """(B,) signed target tilt of the panel (rad) through wrist_1."""
    tilt_speed: jax.Array  # (B,) mean tilt rate (rad/s)
    tilt_reverse: jax.Array  # (B,) bool: tilt back after reaching the target, else hold
    tilt_start: jax.Array  # (B,) time at which the tilt begins (s)
    waypoints: jax.Array
    """(B, W, 6) joint-space waypoints visited in order (already shuffled and perturbed)."""
    speed: jax.Array  # (B,) peak joint speed (rad/s), at most pi
    accel: jax.Array  # (B,) joint acceleration of the trapezoidal profile (rad/s^2)
    pauses: jax.Array  # (B, W - 1) pause before each move (s)
    floor_texture: jax.Array  # (B,) int32 index into the floor material pool
    floor_texrepeat: jax.Array  # (B,)
    floor_reflectance: jax.Array  # (B,)
    floor_rgb_noise: jax.Array  # (B, 3)
    top_camera_pos: jax.Array  # (B, 3) perturbed position; orientation as in the scene
    side_camera_pos: jax.Array  # (B, 3)

    @property
    def contact_friction(self) -> jax.Array:
        """Object-panel friction: the geometric mean of both surfaces, set on the contact pair."""
        return (self.object_friction * self.panel_friction) ** 0.5

    @property
    def batch_size(self) -> int:
        return int(self.bucket.shape[0])

    def take(self, index) -> "Scenario":
        """The scenarios at ``index`` (an integer array or slice) along the batch axis."""
        return jax.tree.map(lambda x: x[index], self)


@struct.dataclass
class SimState:
    """The full simulator state of B worlds at one frame: with warm start disabled this is all that a
    replay needs to continue bit for bit (C MuJoCo)."""

    qpos: jax.Array  # (B, nq)
    qvel: jax.Array  # (B, nv)


@struct.dataclass
class Rollout:
    """Per-frame outputs of B rollouts of T frames; frame i is the state at time ``i / frame_rate``."""

    time: jax.Array  # (B, T) seconds
    joint_pos: jax.Array  # (B, T, 6)
    joint_vel: jax.Array  # (B, T, 6)
    ee_pos: jax.Array  # (B, T, 3) flange (tool0) position
    object_pos: jax.Array  # (B, T, 3) object body origin
    object_quat: jax.Array  # (B, T, 4) wxyz
    carrier_pos: jax.Array  # (B, T, 3)
    carrier_quat: jax.Array  # (B, T, 4)
    object_com_z: jax.Array  # (B, T) height of the object's centre of mass
    carrier_com_z: jax.Array  # (B, T)
    qpos: jax.Array  # (B, T, nq) full simulator state at every frame
    qvel: jax.Array  # (B, T, nv)
    valid: jax.Array
    """(B,) bool: False where the rollout went NaN or the object exceeded ``physics.max_speed``."""
    fail_frame: jax.Array
    """(B,) int32 first frame with the object's COM below the carrier's COM, -1 if none or invalid."""

    @property
    def failed(self) -> jax.Array:
        return self.fail_frame >= 0

    def state_at(self, frame) -> SimState:
        """The saved state at ``frame`` (an int, or a (B,) array of per-rollout frames)."""
        frame = np.asarray(frame)
        if frame.ndim == 0:
            return SimState(self.qpos[:, int(frame)], self.qvel[:, int(frame)])
        rows = np.arange(self.qpos.shape[0])
        return SimState(self.qpos[rows, frame], self.qvel[rows, frame])
