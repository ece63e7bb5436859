"""The object's state at a twin restart as a robot can know it: the carrier's motion from the arm's joints, the
object's own motion on the carrier, and the state filter's blend of each hypothesis's own simulated pose and
motion with what is seen (``StateGains``: a fixed-gain alpha-beta filter per hypothesis).

``rollout`` arguments are anything with the per-frame fields of ``sim.types.Rollout`` that these read (``qpos``,
``qvel``, ``carrier_pos``, ``carrier_quat``, ``object_pos``, ``object_quat``): the simulator's rollout, its
replays, or the seen rollout of a recording (``filter.seen_rollout``).
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from prefail_jax.perception.camera import body_vertices
from prefail_jax.sim.config import SimConfig
from prefail_jax.sim.types import Scenario
from prefail_jax.sim.world import carried_velocity, compile_scene, rotate
from prefail_jax.twin.poses import nudged, on_carrier, quat_conj, quat_product, quat_rotvec


VELOCITIES = ("true", "carried", "seen", "own")
"""What a restart's object velocity is (``restart_step``)."""


class StateGains(NamedTuple):
    """The state filter's gains (velocity ``own``; ``benchmarks/twin_filter.py``'s options of the same names), each a
    share in [0, 1]; None: the one it falls back to. Per axis of the carrier's frame (place x,
    y, z, then rotation about x, y, z: z the carrier's normal, x and y the tilt)."""

    seen_gain: float = 0.0
    """each restart's motion on the carrier blended towards the seen one (``restart_slip``)."""
    pose_gain: float = 1.0
    """each restart's pose moved from the hypothesis's own towards the seen one: the place."""
    turn_gain: float | None = None
    """the orientation (None: ``pose_gain``)."""
    lift_gain: float | None = None
    """what the panel's contact constrains: the height along the normal and the tilt (None: ``pose_gain``'s and
    ``turn_gain``'s); 0: the hypothesis's own simulated contact, the sights moving only the place and heading."""
    velocity_gain: float = 0.0
    """each hypothesis's motion corrected by this share of the seen pose's difference from its prediction."""
    spin_gain: float | None = None
    """its spin about the normal (None: ``velocity_gain``)."""
    tip_gain: float | None = None
    """its spin about the horizontal axes, tipping (None: ``spin_gain``'s)."""

    def nudge_shares(self) -> np.ndarray:
        """(6,) the shares of the way from a hypothesis's own pose to the seen one per axis (``nudged``)."""
        turn = self.pose_gain if self.turn_gain is None else self.turn_gain
        height, tilt = (self.pose_gain, turn) if self.lift_gain is None else (self.lift_gain, self.lift_gain)
        return np.array([self.pose_gain] * 2 + [height, tilt, tilt, turn], np.float64)

    def innovation_shares(self) -> np.ndarray:
        """(6,) the shares of ``pose_innovation``'s axes that correct a hypothesis's motion."""
        spin = self.velocity_gain if self.spin_gain is None else self.spin_gain
        tip = spin if self.tip_gain is None else self.tip_gain
        return np.array([self.velocity_gain] * 3 + [tip, tip, spin], np.float64)


def known_velocity(cfg: SimConfig, rollout, rows: np.ndarray, frame: int, pose: np.ndarray,
                   slip: np.ndarray | None) -> np.ndarray:
    """(M, 6) the object's free-joint velocity at ``frame`` as a robot can know it: carried rigidly by the
    carrier at the restart's ``pose`` (M, 7: position, wxyz), from the arm's joint states of the rollout's
    ``rows`` (M,) (``world.carried_velocity``), plus, where ``slip`` (M, 6) is given, its motion on the
    carrier (``seen_motion``: linear, m/s, then angular, rad/s, in the carrier's frame)."""
    info = compile_scene(cfg, cfg.object.families[0])
    qpos, qvel = np.asarray(rollout.qpos)[rows, frame], np.asarray(rollout.qvel)[rows, frame]
    vel = carried_velocity(cfg, qpos[:, info.arm_qpos_adr], qvel[:, info.arm_dof_adr], pose[:, :3], pose[:, 3:])
    if slip is not None:
        qc, slip = np.asarray(rollout.carrier_quat, np.float32)[rows, frame], np.float32(slip)
        vel[:, :3] += np.asarray(rotate(qc, slip[:, :3]))
        vel[:, 3:] += np.asarray(rotate(quat_conj(np.float32(pose[:, 3:])), rotate(qc, slip[:, 3:])))
    return vel


def own_slip(cfg: SimConfig, rollout, index: int) -> np.ndarray:
    """(B, 6) the object's motion on the carrier at frame ``index`` of B rollouts (or replays): its
    free-joint velocity less the carrier's rigid motion at its place, linear (m/s) then angular (rad/s),
    in the carrier's frame; ``known_velocity`` adds it back (the two are inverses)."""
    info = compile_scene(cfg, cfg.object.families[0])
    adr, dof = info.object_qpos_adr, info.object_dof_adr
    qpos, qvel = np.asarray(rollout.qpos)[:, index], np.asarray(rollout.qvel)[:, index]
    pose = qpos[:, adr:adr + 7]
    vel = qvel[:, dof:dof + 6] - carried_velocity(cfg, qpos[:, info.arm_qpos_adr], qvel[:, info.arm_dof_adr],
                                                  pose[:, :3], pose[:, 3:])
    back = quat_conj(np.asarray(rollout.carrier_quat, np.float32)[:, index])
    vel = np.float32(vel)
    return np.concatenate([np.asarray(rotate(back, vel[:, :3])),
                           np.asarray(rotate(back, rotate(np.float32(pose[:, 3:]), vel[:, 3:])))], -1)


def own_state(cfg: SimConfig, out, index: int) -> tuple[np.ndarray, np.ndarray]:
    """Each replay's object state on the carrier at frame ``index`` of the replays ``out`` (B of them): its
    motion (B, 6) (``own_slip``; 0 where the replay is invalid) and its pose (B, 7) (``on_carrier``; NaN there)."""
    valid = np.asarray(out.valid)[:, None]
    moving = own_slip(cfg, out, index)
    at = [np.asarray(x)[:, index] for x in (out.carrier_pos, out.carrier_quat, out.object_pos, out.object_quat)]
    pose = on_carrier(at[0], at[1], np.concatenate(at[2:], -1))
    return np.where(valid & np.isfinite(moving).all(-1, keepdims=True), moving, 0.0), np.where(valid, pose, np.nan)


def pose_innovation(rollout, rows: np.ndarray, frame: int, seen: np.ndarray, own: np.ndarray) -> np.ndarray:
    """(J, 6) how far the ``seen`` world pose (J, 7) at ``frame`` of the rollout's ``rows`` (J,) lies from each
    hypothesis's ``own`` prediction of it on the carrier (J, 7; ``on_carrier``'s): the place's difference (m), then
    the rotation vector from its orientation to the seen one (rad), both in the carrier's frame (the frame of
    ``own_slip``'s motion); 0 where it has none (NaN)."""
    pos, quat = (np.asarray(x)[rows, frame] for x in (rollout.carrier_pos, rollout.carrier_quat))
    rel = on_carrier(pos, quat, seen)
    diff = np.concatenate([rel[:, :3] - own[:, :3], quat_rotvec(quat_product(rel[:, 3:], quat_conj(own[:, 3:])))], -1)
    return np.where(np.isfinite(own).all(-1, keepdims=True), diff, 0.0)


def own_restart_pose(rollout, rows: np.ndarray, frame: int, seen: np.ndarray, own: np.ndarray,
                     shares: np.ndarray) -> np.ndarray:
    """(J, 7) world poses (position, wxyz) of restarts at ``frame`` of the rollout's ``rows`` (J,): each
    hypothesis's ``own`` pose on the carrier (J, 7; ``on_carrier``'s) moved by ``shares`` (6,) towards the ``seen``
    world pose (J, 7) (``nudged``), put back on the carrier where it is at that frame."""
    pos, quat = (np.asarray(x)[rows, frame] for x in (rollout.carrier_pos, rollout.carrier_quat))
    rel = nudged(own, on_carrier(pos, quat, seen), shares)
    return np.concatenate([pos + np.asarray(rotate(np.float32(quat), np.float32(rel[:, :3]))),
                           quat_product(quat, rel[:, 3:])], -1)


def own_restart(cfg: SimConfig, rollout, rows: np.ndarray, frame: int, stride: int, seen: np.ndarray,
                slip: np.ndarray, own_pose: np.ndarray | None, gains: StateGains) -> tuple[np.ndarray, np.ndarray]:
    """The state filter's restart of J hypotheses of the rollout's ``rows`` (J,) at ``frame``.

    Args:
      seen: (J, 7) the seen world pose (position, wxyz); slip: (J, 6) each hypothesis's own motion on the carrier
        (``own_slip``); own_pose: (J, 7) its own pose on the carrier, predicted by its last restart ``stride``
        frames before (``on_carrier``; NaN or None: none yet).
      gains: the shares of the way from its own pose to the seen one (``StateGains.nudge_shares``, ``nudged``) and
        of the seen pose's difference from its prediction, per stride, that correct its motion
        (``StateGains.innovation_shares``, ``pose_innovation``).
    Returns:
      (J, 7) the restart's world pose and (J, 6) its free-joint velocity (``known_velocity``).
    """
    correct, shares = gains.innovation_shares(), gains.nudge_shares()
    if own_pose is not None and correct.any():
        dt = stride / cfg.physics.frame_rate_hz
        slip = slip + correct / dt * pose_innovation(rollout, rows, frame, seen, own_pose)
    pose = seen
    if own_pose is not None and (shares < 1).any():
        pose = own_restart_pose(rollout, rows, frame, seen, own_pose, shares)
    return pose, known_velocity(cfg, rollout, rows, frame, pose, slip)


def lowest_on_carrier(vertices: np.ndarray, carrier_pos: np.ndarray, carrier_quat: np.ndarray,
                      pose: np.ndarray) -> np.ndarray:
    """(M,) the height (m) of the lowest of each object's body-frame ``vertices`` (M, V, 3) at world ``pose``
    (M, 7: position, wxyz) in the frame of the carrier at ``carrier_pos`` (M, 3), ``carrier_quat`` (M, 4)."""
    rel = on_carrier(carrier_pos, carrier_quat, pose)
    return rel[:, 2] + np.min(np.asarray(rotate(np.float32(rel[:, None, 3:]), np.float32(vertices)))[..., 2], axis=1)


def seated(cfg: SimConfig, scn: Scenario, rollout, rows: np.ndarray, frame: int, pose: np.ndarray) -> np.ndarray:
    """(M, 7) the seen world poses ``pose`` (M, 7) of the rollout's ``rows`` (M,) at ``frame``, each lifted along
    the carrier's normal until its lowest point lies no deeper in the carrier than the object's there: an
    orientation error turns a resting object about its centre and sinks an edge into the panel (2 degrees: about
    1.7 mm for a 50 mm half-size), which the soft contact would throw back out as a kick the object never had. A
    robot's estimate has the same constraint: it sees the object resting on a panel whose pose it knows."""
    info = compile_scene(cfg, cfg.object.families[0])
    adr = info.object_qpos_adr
    vertices = np.asarray(body_vertices(cfg, scn.take(rows))[0])
    pos, quat = (np.asarray(x)[rows, frame] for x in (rollout.carrier_pos, rollout.carrier_quat))
    truth = np.asarray(rollout.qpos)[rows, frame, adr:adr + 7]
    lift = np.maximum(lowest_on_carrier(vertices, pos, quat, truth) - lowest_on_carrier(vertices, pos, quat, pose), 0)
    normal = np.asarray(rotate(np.float32(quat), np.float32([0.0, 0.0, 1.0])), np.float64)
    return np.concatenate([pose[:, :3] + lift[:, None] * normal, pose[:, 3:]], -1)
