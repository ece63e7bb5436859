"""A simulated robot's view of its rollouts, for scoring the twin where no robot is: the object's pose as two
calibrated cameras see it (each frame its own place and tilt error) and the constants as its sensors read them.

A real robot hands ``filter.seen_rollout`` its own joint states and seen poses, and ``filter.forecast`` its own
readings; these make the same inputs from the simulator's rollouts.
"""

from __future__ import annotations

import jax
import numpy as np

from prefail_jax.sim.config import SimConfig
from prefail_jax.sim.types import Rollout, Scenario
from prefail_jax.sim.world import compile_scene
from prefail_jax.twin.constants import read_constants, true_params
from prefail_jax.twin.filter import TwinConfig, seen_rollout
from prefail_jax.twin.poses import turned

PLACE_NOISE_MM = 1.4
"""A seen place's error per horizontal axis (mm; two calibrated cameras' triangulation, README log row 84)."""
TILT_NOISE_DEG = 2.0
"""A seen orientation's error about each horizontal axis (deg)."""


def sighted(rollout: Rollout, place_mm: float, tilt_deg: float, key: jax.Array) -> np.ndarray:
    """(N, T, 7) the object's world pose at every frame of N rollouts as seen: its position moved by a Gaussian of
    ``place_mm`` per horizontal world axis, its orientation turned by one of ``tilt_deg`` about each, every frame
    its own draw from ``key``."""
    pos, quat = np.asarray(rollout.object_pos, np.float64), np.asarray(rollout.object_quat, np.float64)
    k_place, k_tilt = jax.random.split(key)
    place = np.zeros_like(pos)
    place[..., :2] = np.asarray(jax.random.normal(k_place, pos.shape[:2] + (2,))) * place_mm * 1e-3
    tilt = np.zeros_like(pos)
    tilt[..., :2] = np.asarray(jax.random.normal(k_tilt, pos.shape[:2] + (2,))) * np.radians(tilt_deg)
    seen = turned(quat.reshape(-1, 4), tilt.reshape(-1, 3)).reshape(quat.shape) if tilt_deg else quat
    return np.concatenate([pos + place, seen], -1)


def simulated_robot(cfg: SimConfig, scn: Scenario, rollout: Rollout, twin: TwinConfig, key: jax.Array,
                    place_mm: float = PLACE_NOISE_MM, tilt_deg: float = TILT_NOISE_DEG) -> tuple[Rollout, np.ndarray]:
    """What a robot with two calibrated cameras and a payload and friction reading knows of N rollouts: the seen
    rollout (``seen_rollout`` of the arm's states and ``sighted`` poses) and its readings (N, 8) of the constants
    (``read_constants`` with ``twin``'s errors). ``key`` draws both (the world's: one robot, one set)."""
    info = compile_scene(cfg, cfg.object.families[0])
    k_sights, k_readings = jax.random.split(key)
    qpos, qvel = np.asarray(rollout.qpos), np.asarray(rollout.qvel)
    seen = seen_rollout(cfg, scn, qpos[..., info.arm_qpos_adr], qvel[..., info.arm_dof_adr],
                        sighted(rollout, place_mm, tilt_deg, k_sights))
    readings = read_constants(true_params(cfg, scn), twin.known_error, k_readings, twin.weight_error,
                              twin.friction_error)
    return seen, readings
