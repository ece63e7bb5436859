"""Can the hidden constants be read off the motion seen so far? A particle-filter twin (issue 12, log row 82).

``twin_ceiling.py`` found that a twin restarted from the true state foresees nearly every fall with the true
constants (0.987 precision) and only 0.742 under their prior; mass and centre of mass matter most, then
friction to 10-20%. Here the twin learns them as a robot could, from what it sees: every trajectory carries
``--particles`` hypotheses of the hidden constants drawn from the task's own prior (contact friction, mass,
inertia, centre of mass: ``sim.scenario``'s ranges), each restarted from the state at every ``--stride``-th
frame for ``--look`` frames of plan. Where the object is ``stride`` frames later (in the carrier's frame;
with ``--sigma-deg`` its orientation too) is compared with where it is seen then; each hypothesis is
weighted by the likelihood of all it has predicted so far (Gaussian, ``--sigma-mm`` per axis; resampled
with Liu-West jitter when the weights concentrate, so the cloud moves towards the constants the motion
tells), and the risk at a frame is the
weighted share of hypotheses whose object falls within the horizon: a Bayesian forecast that uses only
motion seen before that frame (causal). ``--place-noise`` moves every restart's object and every seen place
by a seen place's error (the same draw for both, shared by the hypotheses); ``--tilt-noise`` tilts every
restart's object by an orientation estimate's error.

The alarm rule (horizon, threshold) is chosen on the ``--pick`` split's sample and scored on the
``--score`` split's: honest where ``twin_ceiling.py``'s best rules were picked on the trajectories they
score. The restarts are the costly part; ``--save`` keeps them, and ``--load`` rescores them (the rules)
without simulating.

    python benchmarks/twin_filter.py --dataset data/paper --n 96 --particles 16 --save runs/filter.npz
    python benchmarks/twin_filter.py --load runs/filter.npz                   # rescore, no simulation

By default restarts start from the true state of the frame (object tilt and spin included): what is measured
is the identification of the constants, with perfect state estimation. ``--velocity carried`` replaces the
object's velocity by what the arm's joint states give (the carrier's rigid motion at the object's place: no
slip, no spin of its own), ``--velocity seen`` adds its motion on the carrier as the cameras see it (the
difference of its place and orientation over ``--slip-frames``, each sight with the noise options' errors);
with ``--place-noise`` and ``--tilt-noise`` that is a restart from what a robot can know, the constants aside.
``--seat`` lifts a seen pose whose tilt error sinks the object into the carrier back to the true depth (a
robot's estimate knows the object rests on a panel whose pose the arm gives). ``--relabel`` labels the samples
again on the machine the twin runs on, where another MuJoCo build does not repeat the exported labels.
``--velocity own`` is a state filter: each hypothesis restarts with the motion on the carrier its own last restart
simulated, its pose moved from its own prediction towards the seen one by ``--pose-gain`` (``--turn-gain`` for the
orientation apart, ``--lift-gain`` for what the panel's contact constrains: the height and the tilt) and its
motion corrected by ``--velocity-gain`` times the seen pose's difference from that prediction per stride
(``--spin-gain`` for the spin apart, ``--tip-gain`` for its tipping share): a fixed-gain alpha-beta filter per
hypothesis.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path
from typing import NamedTuple

import jax
import numpy as np
from tqdm import tqdm

from prefail_jax.configkit import build_section
from prefail_jax.labeling.config import LabelConfig
from prefail_jax.labeling.dataset import load_dataset
from prefail_jax.labeling.labeler import Labeler
from prefail_jax.perception.camera import body_vertices
from prefail_jax.sim.config import SimConfig
from prefail_jax.sim.native import default_threads
from prefail_jax.sim.scenario import bucket_tables, solid_inertia
from prefail_jax.sim.simulator import Simulator
from prefail_jax.sim.types import Scenario, SimState
from prefail_jax.sim.world import GRAVITY, carried_velocity, compile_scene, in_frame, rotate

from twin_ceiling import first_alarm, sample_split, score, table  # beside this script


PARAMS = ("friction", "mass", "inertia_x", "inertia_y", "inertia_z", "com_x", "com_y", "com_z")
"""The columns of a hypothesis (..., 8): contact friction, mass (kg), the inertia's factors on the solid
body's and the centre of mass as a fraction of the half-extent, per axis."""


def param_bounds(cfg: SimConfig) -> np.ndarray:
    """(2, 8) the prior's ends of every column of ``PARAMS`` (the task's ranges; the contact friction's
    from both surfaces' ends)."""
    oc, pc = cfg.object, cfg.panel
    lo_hi = [tuple(np.sqrt(np.multiply(oc.friction, pc.friction))), oc.mass] + [oc.inertia_scale] * 3 + \
        [oc.com_offset_frac] * 3
    return np.array(lo_hi, np.float64).T


def prior_params(key: jax.Array, cfg: SimConfig, n: int, k: int) -> np.ndarray:
    """(N, K, 8) hypotheses drawn from the task's prior: each surface's friction, the mass, the inertia
    factors and the centre of mass uniform in their ranges (``sim.scenario``), the contact friction the
    geometric mean of the two surfaces."""
    oc, pc = cfg.object, cfg.panel
    keys = jax.random.split(key, 5)
    u = lambda i, rng, shape: np.asarray(jax.random.uniform(keys[i], shape, minval=rng[0], maxval=rng[1]))
    mu = np.sqrt(u(0, oc.friction, (n, k)) * u(1, pc.friction, (n, k)))
    return np.concatenate([mu[..., None], u(2, oc.mass, (n, k))[..., None], u(3, oc.inertia_scale, (n, k, 3)),
                           u(4, oc.com_offset_frac, (n, k, 3))], axis=-1)


def particle_scenarios(cfg: SimConfig, scn: Scenario, params: np.ndarray, rows: np.ndarray) -> Scenario:
    """The scenarios ``rows`` (M,) under the hypotheses ``params`` (M, 8): everything seen kept (shape, size,
    placement, motion), the hidden constants replaced (both surfaces at the contact friction)."""
    out = scn.take(rows)
    half, mass = np.asarray(out.object_half_size, np.float64), params[:, 1]
    inertia = solid_inertia(bucket_tables(cfg), np.asarray(out.bucket), half, mass) * params[:, 2:5]
    return out.replace(object_friction=params[:, 0], panel_friction=params[:, 0], object_mass=mass,
                       object_inertia=inertia, object_com=half * params[:, 5:8])


def resample(key: jax.Array, logw: np.ndarray, params: np.ndarray, bounds: np.ndarray, shrink: float
             ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Systematic resampling with Liu-West jitter, per trajectory.

    Args:
      key: ``jax.random`` key of this step.
      logw: (M, K) log-weights of M trajectories' hypotheses.
      params: (M, K, 8) the hypotheses.
      bounds: (2, 8) the prior's ends (the jittered hypotheses are clipped into them).
      shrink: h in (0, 1): each copy moves towards the weighted mean by 1 - sqrt(1 - h^2) and gets a
        Gaussian kick of h times the weighted spread, so the cloud keeps its mean and variance.
    Returns:
      (M, K, 8) the new hypotheses, (M, K) log-weights 0 and (M, K) the hypothesis each was copied from (the
      index into K: what else a hypothesis carries goes along).
    """
    m, k = logw.shape
    k1, k2 = jax.random.split(key)
    w = np.exp(logw - logw.max(1, keepdims=True))
    w /= w.sum(1, keepdims=True)
    u = (np.arange(k) + np.asarray(jax.random.uniform(k1, (m, 1)))) / k
    idx = np.minimum(np.sum(np.cumsum(w, 1)[:, None, :] < u[..., None], axis=-1), k - 1)  # searchsorted per row
    mean = np.einsum("mk,mkp->mp", w, params)[:, None]
    spread = np.sqrt(np.einsum("mk,mkp->mp", w, (params - mean) ** 2))[:, None]
    chosen = np.take_along_axis(params, idx[..., None], axis=1)
    a = np.sqrt(1.0 - shrink ** 2)
    kick = shrink * spread * np.asarray(jax.random.normal(k2, chosen.shape))
    return np.clip(a * chosen + (1 - a) * mean + kick, bounds[0], bounds[1]), np.zeros((m, k)), idx


def seen_poses(rollout, frames: np.ndarray) -> np.ndarray:
    """(..., 9) the object in the carrier's frame at ``frames`` (rows, frame) of a rollout: its position (m),
    then its body x and z axes (unit vectors: its yaw and tilt)."""
    rows = np.arange(frames.shape[0])[:, None]
    pick = lambda x: np.asarray(x)[rows, frames]
    qc, qo = pick(rollout.carrier_quat), pick(rollout.object_quat)
    axes = [in_frame(qc, 0.0, rotate(qo, np.broadcast_to(np.eye(3, dtype=qo.dtype)[i], qo.shape[:-1] + (3,))))
            for i in (0, 2)]
    return np.concatenate([np.asarray(in_frame(qc, pick(rollout.carrier_pos), pick(rollout.object_pos)))]
                          + [np.asarray(a) for a in axes], axis=-1)


def pose_loglik(pred: np.ndarray, seen: np.ndarray, sigma_m: float, sigma_rad: float) -> np.ndarray:
    """(...,) Gaussian log-likelihood of predicted poses (..., 9) against seen ones (broadcast; ``seen_poses``):
    the position per axis with ``sigma_m``, the axes' differences (about the angle, small) with ``sigma_rad``
    (``inf``: the orientation unused)."""
    ll = -0.5 * np.sum((pred[..., :3] - seen[..., :3]) ** 2, -1) / sigma_m ** 2
    return ll - 0.5 * np.sum((pred[..., 3:] - seen[..., 3:]) ** 2, -1) / sigma_rad ** 2


def quat_product(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """(..., 4) the Hamilton products of quaternions ``a`` and ``b`` (..., 4), wxyz; shapes broadcast."""
    aw, av, bw, bv = a[..., :1], a[..., 1:], b[..., :1], b[..., 1:]
    return np.concatenate([aw * bw - np.sum(av * bv, -1, keepdims=True), aw * bv + bw * av + np.cross(av, bv)], -1)


def quat_conj(q: np.ndarray) -> np.ndarray:
    """(..., 4) the conjugates of quaternions (..., 4), wxyz, in their dtype: the inverse rotations of unit ones."""
    return q * np.array([1.0, -1.0, -1.0, -1.0], q.dtype)


def quat_rotvec(q: np.ndarray) -> np.ndarray:
    """(..., 3) the rotation vectors (rad) of unit quaternions (..., 4), wxyz: the shorter way round."""
    q = np.where(q[..., :1] < 0, -q, q)
    norm = np.linalg.norm(q[..., 1:], axis=-1, keepdims=True)
    return 2.0 * np.arctan2(norm, q[..., :1]) * q[..., 1:] / np.maximum(norm, 1e-12)


def turned(quat: np.ndarray, rotvec: np.ndarray) -> np.ndarray:
    """(M, 4) the unit quaternions ``quat`` (M, 4), wxyz, turned by the world-frame rotation vectors
    ``rotvec`` (M, 3) (rad): an orientation seen with that error."""
    angle = np.linalg.norm(rotvec, axis=-1, keepdims=True)
    turn = np.concatenate([np.cos(angle / 2), rotvec / np.maximum(angle, 1e-12) * np.sin(angle / 2)], -1)
    out = quat_product(turn, quat)
    return out / np.linalg.norm(out, axis=-1, keepdims=True)


def seen_start(cfg: SimConfig, scn: Scenario, rollout, rows: np.ndarray, frame: int, noise: np.ndarray, seat: bool,
               velocity: str, slip: np.ndarray | None) -> tuple[np.ndarray, np.ndarray]:
    """The restart's state of the trajectories ``rows`` (M,) at ``frame`` as seen, before any hypothesis's own.

    Returns:
      qpos: (M, nq) the saved positions with the object's pose off by ``noise`` (``restart_step``'s) and
        ``seated`` if ``seat``.
      qvel: (M, nv) the saved velocities, the object's replaced by ``known_velocity`` for ``carried`` and ``seen``.
    """
    info = compile_scene(cfg, cfg.object.families[0])
    adr, dof = info.object_qpos_adr, info.object_dof_adr
    start, qvel = np.asarray(rollout.qpos)[rows, frame].copy(), np.asarray(rollout.qvel)[rows, frame].copy()
    start[:, adr:adr + 3] += noise[:, :3]
    if np.any(noise[:, 3:]):  # else the saved orientation as it is (a renormalised one may differ in the last bit)
        start[:, adr + 3:adr + 7] = turned(start[:, adr + 3:adr + 7], noise[:, 3:])
    if seat:
        start[:, adr:adr + 7] = seated(cfg, scn, rollout, rows, frame, start[:, adr:adr + 7])
    if velocity in ("carried", "seen"):
        qvel[:, dof:dof + 6] = known_velocity(cfg, rollout, rows, frame, start[:, adr:adr + 7],
                                              slip if velocity == "seen" else None)
    return start, qvel


def restart_step(sim: Simulator, scn: Scenario, params: np.ndarray, rollout, rows: np.ndarray, frame: int,
                 look: int, stride: int, noise: np.ndarray, velocity: str = "true", slip: np.ndarray | None = None,
                 own_pose: np.ndarray | None = None, gains: StateGains | None = None, seat: bool = False,
                 chunk: int = 2048) -> tuple[np.ndarray, np.ndarray, dict[str, np.ndarray] | None]:
    """Every hypothesis of the trajectories ``rows`` (M,) restarted from their state at ``frame``.

    Args:
      params: (M, K, 8) their hypotheses.
      noise: (M, 6) the seen state's error, the same for every hypothesis: m added to the object's position,
        then a rotation vector (rad) that turns its orientation (``turned``).
      velocity: the object's velocity at the restart: ``true`` the simulator's, ``carried`` the carrier's rigid
        motion at the restart's place (the arm's joint states: what a robot knows), ``seen`` that plus
        ``slip`` (M, 6), its motion on the carrier seen from the last frames (``seen_motion``), ``own`` that
        plus each hypothesis's own ``slip`` (M, K, 6) (``own_slip`` of its last restart: a state filter).
      own_pose: (M, K, 7) for ``own``: each hypothesis's own place and orientation on the carrier (``on_carrier``
        of its last restart; NaN: none yet), the restart's moved from it towards the seen one by ``gains``'s
        shares (``StateGains.nudge_shares``; by default the seen one, as for the other velocities; ``nudged``) and
        its motion on the carrier corrected by their share of the seen pose's difference from it over the stride
        (``StateGains.innovation_shares``, ``pose_innovation``: an alpha-beta filter's second gain).
      seat: the seen pose lifted where its error sinks the object into the carrier (``seated``).
    Returns:
      fall_in: (M, K) frames until the hypothesis's object falls on the plan (``look`` + 1: not within
        ``look``; an invalid continuation: 0).
      pose: (M, K, 9) where it puts the object ``stride`` frames later (``seen_poses``).
      own: for ``own`` only (else None): ``slip`` (M, K, 6) its motion on the carrier then (``own_slip``; 0
        where the continuation is invalid) and ``pose`` (M, K, 7) its place and orientation there (NaN where
        invalid).
    """
    m, k = params.shape[:2]
    r = np.repeat(rows, k)
    flat = params.reshape(m * k, -1)
    info = compile_scene(sim.cfg, sim.cfg.object.families[0])
    adr, dof = info.object_qpos_adr, info.object_dof_adr
    start, qvel = seen_start(sim.cfg, scn, rollout, rows, frame, noise, seat, velocity, slip)
    start, qvel = np.repeat(start, k, axis=0), np.repeat(qvel, k, axis=0)
    if velocity == "own":  # each hypothesis carries its own motion on the carrier, and its own pose if nudged
        start[:, adr:adr + 7], qvel[:, dof:dof + 6] = own_restart(
            sim.cfg, rollout, r, frame, stride, start[:, adr:adr + 7], slip.reshape(-1, 6),
            None if own_pose is None else own_pose.reshape(-1, 7), gains or StateGains())
    fall_in, pose = np.empty(m * k, np.int64), np.empty((m * k, 9))
    own = {"slip": np.zeros((m * k, 6)), "pose": np.full((m * k, 7), np.nan)} if velocity == "own" else None
    for lo in range(0, m * k, chunk):
        sl = slice(lo, lo + chunk)
        out = sim.replay(particle_scenarios(sim.cfg, scn, flat[sl], r[sl]), SimState(start[sl], qvel[sl]), frame,
                         look)
        fail_at, valid = np.asarray(out.fail_frame), np.asarray(out.valid)
        fall_in[sl] = np.where(valid, np.where(fail_at >= 0, fail_at - frame, look + 1), 0)
        pose[sl] = seen_poses(out, np.full((fall_in[sl].size, 1), stride))[:, 0]
        if own is not None:
            own["slip"][sl], own["pose"][sl] = own_state(sim.cfg, out, stride)
    if own is not None:
        own = {name: a.reshape(m, k, -1) for name, a in own.items()}
    return fall_in.reshape(m, k), pose.reshape(m, k, 9), own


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


class StateGains(NamedTuple):
    """The state filter's gains (``--velocity own``), fields named as ``GAINS``'s rows (their options, whose defaults
    these are), each a share in [0, 1]; None: the one it falls back to. Per axis of the carrier's frame (place x,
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

    @classmethod
    def from_args(cls, args) -> StateGains:
        """The gains of the CLI's ``args`` (a ``--load``ed run saved before a gain existed: its default)."""
        return cls(**{name: vars(args).get(name, default) for name, default in cls._field_defaults.items()})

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


def pose_innovation(rollout, rows: np.ndarray, frame: int, seen: np.ndarray, own: np.ndarray) -> np.ndarray:
    """(J, 6) how far the ``seen`` world pose (J, 7) at ``frame`` of the rollout's ``rows`` (J,) lies from each
    hypothesis's ``own`` prediction of it on the carrier (J, 7; ``on_carrier``'s): the place's difference (m), then
    the rotation vector from its orientation to the seen one (rad), both in the carrier's frame (the frame of
    ``own_slip``'s motion); 0 where it has none (NaN)."""
    pos, quat = (np.asarray(x)[rows, frame] for x in (rollout.carrier_pos, rollout.carrier_quat))
    rel = on_carrier(pos, quat, seen)
    diff = np.concatenate([rel[:, :3] - own[:, :3], quat_rotvec(quat_product(rel[:, 3:], quat_conj(own[:, 3:])))], -1)
    return np.where(np.isfinite(own).all(-1, keepdims=True), diff, 0.0)


def own_state(cfg: SimConfig, out, index: int) -> tuple[np.ndarray, np.ndarray]:
    """Each replay's object state on the carrier at frame ``index`` of the replays ``out`` (B of them): its
    motion (B, 6) (``own_slip``; 0 where the replay is invalid) and its pose (B, 7) (``on_carrier``; NaN there)."""
    valid = np.asarray(out.valid)[:, None]
    moving = own_slip(cfg, out, index)
    at = [np.asarray(x)[:, index] for x in (out.carrier_pos, out.carrier_quat, out.object_pos, out.object_quat)]
    pose = on_carrier(at[0], at[1], np.concatenate(at[2:], -1))
    return np.where(valid & np.isfinite(moving).all(-1, keepdims=True), moving, 0.0), np.where(valid, pose, np.nan)


VELOCITIES = ("true", "carried", "seen", "own")
"""What a restart's object velocity is (``restart_step``)."""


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


def on_carrier(carrier_pos: np.ndarray, carrier_quat: np.ndarray, pose: np.ndarray) -> np.ndarray:
    """(..., 7) world poses ``pose`` (..., 7: position (m), wxyz) in the frame of the carrier at ``carrier_pos``
    (..., 3), ``carrier_quat`` (..., 4): place, then orientation."""
    place = np.asarray(in_frame(np.float32(carrier_quat), np.float32(carrier_pos), np.float32(pose[..., :3])),
                       np.float64)
    return np.concatenate([place, quat_product(quat_conj(np.float64(carrier_quat)), pose[..., 3:])], -1)


def nudged(own: np.ndarray, seen: np.ndarray, shares) -> np.ndarray:
    """(M, 7) poses (place, wxyz; ``on_carrier``'s) moved from each hypothesis's ``own`` (M, 7) towards the ``seen``
    (M, 7) by ``shares`` (a number or (6,): per axis of the carrier's frame, ``StateGains.nudge_shares``; 0: its
    own, 1: the seen one); the seen one where it has none (NaN). The place moves linearly; the orientation along
    that share of the rotation from its own to the seen one where the tilt's and the heading's shares agree, else
    by the tilt's share of that rotation's swing (about a horizontal axis) after the heading's share of its twist
    (about the carrier's normal): with the tilt's share 0 it only turns about the normal, keeping its contact."""
    shares = np.broadcast_to(np.asarray(shares, np.float64), (6,))
    if shares[3] != shares[4]:
        raise ValueError(f"nudged: the tilt's shares about x and y must agree (got {shares[3]}, {shares[4]})")
    own = np.where(np.isfinite(own).all(-1, keepdims=True), own, seen)
    place = own[:, :3] + shares[:3] * (seen[:, :3] - own[:, :3])
    rotation = quat_product(seen[:, 3:], quat_conj(own[:, 3:]))  # from its own orientation to the seen one
    if shares[3] == shares[5]:
        return np.concatenate([place, turned(own[:, 3:], shares[3] * quat_rotvec(rotation))], -1)
    swing, twist = swing_twist(rotation)
    turn = turned(turned(own[:, 3:], shares[5] * quat_rotvec(twist)), shares[3] * quat_rotvec(swing))
    return np.concatenate([place, turn], -1)


def swing_twist(rotation: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Unit quaternions ``rotation`` (M, 4), wxyz, split into a swing about a horizontal axis after a twist about
    z (the carrier's normal): ``rotation`` = swing * twist, both (M, 4); the twist is the identity where the
    rotation turns z upside down (no twist defined)."""
    twist = rotation * np.array([1.0, 0.0, 0.0, 1.0])
    norm = np.linalg.norm(twist, axis=-1, keepdims=True)
    twist = np.where(norm > 1e-9, twist / np.maximum(norm, 1e-12), np.array([1.0, 0.0, 0.0, 0.0]))
    return quat_product(rotation, quat_conj(twist)), twist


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


def seen_relative(rollout, frames: np.ndarray, noise: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The object as seen in the carrier's frame at ``frames`` (N, G) of a rollout, with the seen state's
    error ``noise`` (N, G, 6; ``restart_step``'s): its place (N, G, 3) (m) and orientation (N, G, 4) (wxyz)."""
    rows = np.arange(frames.shape[0])[:, None]
    pick = lambda x: np.asarray(x, np.float64)[rows, frames]
    qo = pick(rollout.object_quat)
    qo = turned(qo.reshape(-1, 4), noise[..., 3:].reshape(-1, 3)).reshape(qo.shape)
    rel = on_carrier(pick(rollout.carrier_pos), pick(rollout.carrier_quat),
                     np.concatenate([pick(rollout.object_pos) + noise[..., :3], qo], -1))
    return rel[..., :3], rel[..., 3:]


def seen_motion(rollout, grid: np.ndarray, span: int, noise: np.ndarray, before: np.ndarray,
                dt: float) -> np.ndarray:
    """(N, G, 6) the object's motion on the carrier at each grid frame as the cameras see it: the backward
    difference over ``span`` frames of its seen place (m/s), then the rotation between its seen orientations
    (rad/s), both in the carrier's frame; 0 at frame 0 (it starts at rest).

    Args:
      grid: (G,) the frames; noise: (N, G, 6) the seen state's error at each (``restart_step``); before:
        (N, G, 6) the error of the sight ``span`` frames earlier (an independent draw).
    """
    now = np.broadcast_to(grid, (noise.shape[0], grid.size))
    then = np.maximum(now - span, 0)
    (p1, q1), (p0, q0) = seen_relative(rollout, now, noise), seen_relative(rollout, then, before)
    steps = np.maximum(now - then, 1)[..., None] * dt
    motion = np.concatenate([p1 - p0, quat_rotvec(quat_product(q1, quat_conj(q0)))], -1) / steps
    return np.where((now > then)[..., None], motion, 0.0)


GROUPS = {"friction": slice(0, 1), "mass": slice(1, 2), "inertia": slice(2, 5), "com": slice(5, 8)}
"""The constants ``--known`` may name and their columns of ``PARAMS``."""


def measured_params(params: np.ndarray, truth: np.ndarray, known: list[str], error: float, key: jax.Array,
                    weight_error_n: float = 0.0, spread: bool = False, friction_error: float = 0.0,
                    spread_key: jax.Array | None = None) -> np.ndarray:
    """The hypotheses (N, K, 8) with the ``known`` groups of ``GROUPS`` set to each scenario's measured value:
    its truth (N, 8) with a relative Gaussian error of ``error`` on the mass (and one of ``weight_error_n``
    newtons on its weight), an error of ``error`` times the half-extent on the centre of mass, the same for
    every hypothesis (one measurement, a wrist force-torque sensor's); the jitter of a resampling keeps
    them (their spread is 0) but clips them into the prior's range (its support). ``spread``: the measurement
    is a prior, not a fact: each hypothesis draws its own value around the same reading with the
    measurement's error (the reading itself as without it), which the motion seen then weighs.
    ``friction_error``: a measured friction's relative error (a tilt test's: the slope at which the object
    starts to slide on the carrier); 0 reads the truth. ``key`` draws the readings (the world's: one robot has
    one), ``spread_key`` (default ``key``) the hypotheses' draws around them (the filter's own)."""
    measured = truth.copy()
    noise = np.asarray(jax.random.normal(key, truth.shape)) * error
    mass, com = GROUPS["mass"], GROUPS["com"]
    weighing = np.asarray(jax.random.normal(jax.random.fold_in(key, 1), truth.shape[:1]))[:, None] * weight_error_n
    measured[:, mass] = np.maximum(measured[:, mass] * (1.0 + noise[:, mass]) + weighing / GRAVITY,
                                   0.01)  # a weighing never reads a massless object
    measured[:, com] += noise[:, com]
    friction = GROUPS["friction"]  # its own draw: the payload's readings stay those of a run without it
    tilt_test = np.asarray(jax.random.normal(jax.random.fold_in(key, 4), truth.shape[:1]))[:, None]
    measured[:, friction] = np.maximum(measured[:, friction] * (1.0 + friction_error * tilt_test), 0.01)
    # (N, K, 8) one reading for every hypothesis, in the hypotheses' dtype (the spread's draws are made in it)
    reading = np.repeat(measured[:, None], params.shape[1], axis=1).astype(params.dtype)
    if spread:  # each hypothesis a draw of the truth given the reading (the error's distribution around it)
        own = key if spread_key is None else spread_key
        draw = np.asarray(jax.random.normal(jax.random.fold_in(own, 2), params.shape))
        weigh = np.asarray(jax.random.normal(jax.random.fold_in(own, 3), params.shape[:2])) * weight_error_n
        reading[..., mass] = np.maximum(reading[..., mass] * (1.0 + error * draw[..., mass])
                                        + weigh[..., None] / GRAVITY, 0.01)
        reading[..., com] += error * draw[..., com]
        reading[..., friction] = np.maximum(reading[..., friction] * (1.0 + friction_error * draw[..., friction]),
                                            0.01)
    out = params.copy()
    for name in known:
        out[:, :, GROUPS[name]] = reading[:, :, GROUPS[name]]
    return out


def true_params(cfg: SimConfig, scn: Scenario) -> np.ndarray:
    """(N, 8) the hypothesis of ``PARAMS`` that is each scenario's own constants (a known answer)."""
    half, mass = np.asarray(scn.object_half_size, np.float64), np.asarray(scn.object_mass, np.float64)
    solid = solid_inertia(bucket_tables(cfg), np.asarray(scn.bucket), half, mass)
    return np.concatenate([np.asarray(scn.contact_friction, np.float64)[:, None], mass[:, None],
                           np.asarray(scn.object_inertia) / solid, np.asarray(scn.object_com) / half], axis=1)


def run_filter(sim: Simulator, scn: Scenario, rollout, grid, length, seen: np.ndarray, noise: np.ndarray,
               params: np.ndarray, key: jax.Array | list[jax.Array], args, desc: str | None = None,
               slip: np.ndarray | None = None) -> dict[str, np.ndarray]:
    """The particle filter over every trajectory, one grid frame at a time (all trajectories in one batch).

    Args:
      seen: (N, G, 9) the pose seen a stride after each grid frame (``seen_poses``).
      noise: (N, G, 6) the seen state's error at each grid frame (``restart_step``), the place's also in ``seen``.
      params: (N, M K, 8) the initial hypotheses (``prior_params``) of M members of K each, side by side.
      key: the resamplings' ``jax.random`` key, or one per member (M of them): M independent filters of the same
        sights, weighed and resampled each among its own K, their risks averaged (an ensemble; one key: M = 1).
      args: ``look``, ``stride``, ``sigma_mm``, ``sigma_deg``, ``resample_below``, ``shrink``, ``velocity``,
        ``seat`` and for ``own`` the gains (the CLI's; ``GAINS``, ``StateGains.from_args``).
      slip: (N, G, 6) the object's motion on the carrier seen at each grid frame (``seen_motion``; for the
        ``seen`` velocity, and blended into each hypothesis's own by ``seen_gain`` for ``own``).
    Returns:
      ``fall_in`` (N, M K, G) each hypothesis's frames to a fall, ``weight`` (N, M K, G) the weights it had
      when it was restarted (from the places seen before; each member's sum to 1 / M), ``params`` (N, M K, 8)
      the final hypotheses, ``resampled`` (N,) how often (M = 1; else (N, M), per member).
    """
    keys = list(key) if isinstance(key, (list, tuple)) else [key]
    (n, mk), g_all = params.shape[:2], grid.size
    members, k = len(keys), mk // len(keys)
    params = params.copy()
    bounds = param_bounds(sim.cfg)
    logw = np.zeros((n, mk))
    fall_in, weight = np.full((n, mk, g_all), args.look + 1), np.zeros((n, mk, g_all))
    resampled = np.zeros((n, members), np.int64)
    gains = StateGains.from_args(args)
    own = {"slip": np.zeros((n, mk, 6)), "pose": np.full((n, mk, 7), np.nan)}  # each hypothesis's state on the
    # carrier (--velocity own): at rest at frame 0, where it is seen
    for g in tqdm(range(g_all), desc=f"{desc}: frames", unit="frame", disable=desc is None):
        rows = np.nonzero(grid[g] < length)[0]
        weight[rows, :, g] = member_weights(logw[rows], members)
        start_slip = restart_slip(args.velocity, gains.seen_gain, slip, own["slip"], rows, g)
        fall_in[rows, :, g], pose, moved = restart_step(sim, scn, params[rows], rollout, rows, int(grid[g]),
                                                         args.look, args.stride, noise[rows, g], args.velocity,
                                                         start_slip, own["pose"][rows], gains,
                                                         vars(args).get("seat", False))
        for name, a in (moved or {}).items():
            own[name][rows] = a
        later = grid[g] + args.stride < length[rows]
        ll = pose_loglik(pose, seen[rows, g][:, None], args.sigma_mm * 1e-3, np.radians(args.sigma_deg))
        logw[rows] += np.where(later[:, None], ll, 0.0)
        for m in range(members if args.resample_below > 0 else 0):  # each member among its own, with its own key
            keys[m], low = resample_member(keys[m], np.arange(m * k, (m + 1) * k), rows, logw, params, own, bounds,
                                           args.resample_below, args.shrink)
            resampled[low, m] += 1
    return {"fall_in": fall_in, "weight": weight, "params": params,
            "resampled": resampled[:, 0] if members == 1 else resampled}


def resample_member(key: jax.Array, cols: np.ndarray, rows: np.ndarray, logw: np.ndarray, params: np.ndarray,
                    own: dict[str, np.ndarray], bounds: np.ndarray, below: float, shrink: float
                    ) -> tuple[jax.Array, np.ndarray]:
    """One member's resampling, in place: of the trajectories ``rows`` (M,), those whose member hypotheses
    ``cols`` (K,) have an effective share below ``below`` get them ``resample``d (``params``, ``logw`` and each
    array of ``own`` (N, M K, ...), the state each hypothesis carries, along).

    Returns:
      The member's next key (split only where it resampled, as a run of its own does) and the rows resampled.
    """
    at = np.ix_(rows, cols)
    w = np.exp(logw[at] - logw[at].max(1, keepdims=True))
    low = rows[(w.sum(1) ** 2 / np.sum(w ** 2, 1)) < below * cols.size]
    if not low.size:
        return key, low
    key, sub = jax.random.split(key)
    at = np.ix_(low, cols)
    params[at], logw[at], idx = resample(sub, logw[at], params[at], bounds, shrink)
    for a in own.values():
        a[at] = np.take_along_axis(a[at], idx[..., None], axis=1)
    return key, low


def member_weights(logw: np.ndarray, members: int) -> np.ndarray:
    """(M', M K) the normalised weights of log-weights ``logw`` (M', M K) of ``members`` side by side: each
    member's K sum to 1 / M (one member: to 1, as ``ensemble`` of M runs scales theirs)."""
    parts = []
    for part in np.split(logw, members, axis=1):
        w = np.exp(part - part.max(1, keepdims=True))
        parts.append(w / w.sum(1, keepdims=True))
    return parts[0] if members == 1 else np.concatenate(parts, axis=1) / members


def restart_slip(velocity: str, gain: float, slip: np.ndarray | None, own: np.ndarray, rows: np.ndarray, g: int
                 ) -> np.ndarray | None:
    """The motion on the carrier the restarts of ``rows`` at grid frame ``g`` start with: the seen one (M, 6)
    for ``--velocity seen``, each hypothesis's own (M, K, 6) for ``own``, moved towards the seen one by the
    seen gain ``gain`` (0: its own physics only; 1: the sights only); None for the others."""
    if velocity == "seen":
        return slip[rows, g]
    if velocity != "own":
        return None
    return own[rows] if gain == 0 else (1 - gain) * own[rows] + gain * slip[rows, g][:, None]


def posterior_risk(fall_in: np.ndarray, weight: np.ndarray, horizon: int) -> np.ndarray:
    """(N, G) the weighted share of hypotheses that foresee a fall within ``horizon`` frames at each grid
    frame (weights from the places seen before it: causal)."""
    return np.sum(weight * (fall_in <= horizon), axis=1)


def split_inputs(data, split: str, n: int, seed: int, skip: np.ndarray | None = None) -> dict:
    """What the filter needs of a seeded sample of ``n`` trajectories of ``split`` (none of the indices
    ``skip``): the task's config (JSON), their scenarios (one array per ``Scenario`` field), their indices and
    labels."""
    pick = sample_split(data, split, n, seed, skip)
    tr = data.trajectories
    return {"sim": np.array(json.dumps(data.manifest["sim"])), "label": np.array(json.dumps(data.manifest["label"])),
            "pick": pick,
            **{f"scenario.{k}": np.asarray(v) for k, v in vars(data.scenario.take(pick)).items()},
            **{k: np.asarray(tr[k])[pick] for k in ("length", "failed", "t_stop")}}


def write_splits(path: Path, groups: dict[str, dict]) -> None:
    """Arrays grouped by name (a split's inputs or run, ``run`` for the settings) into one .npz, as
    ``group/array``; ``read_splits`` reads them back."""
    np.savez_compressed(path, **{f"{g}/{k}": v for g, arrays in groups.items() for k, v in arrays.items()})


def read_splits(path: Path, groups) -> dict[str, dict]:
    """The ``groups`` a ``write_splits`` file holds (an ``--export``'s samples: runs where the dataset is not;
    a ``--save``'d run); a group it lacks comes back empty."""
    with np.load(path) as z:
        return {g: {k.partition("/")[2]: z[k] for k in z.files if k.startswith(g + "/")} for g in groups}


def simulate_split(inputs: dict, split: str, args, key: jax.Array,
                   filter_keys: list[jax.Array] | None = None) -> dict[str, np.ndarray]:
    """The filter on one split's ``split_inputs``, with what the scoring needs: the grid, each
    trajectory's length and labels. ``key`` draws the world's errors (the readings; the sights' come from
    ``args.seed``), ``filter_keys`` (default ``[key]``) the filter's own randomness, one key a member of one
    ensemble (``--filter-seed``, ``--members``, ``run_filter``): the prior's draw, the resamplings and the
    hypotheses' draws around the readings; the sights and readings are the same for all."""
    cfg = SimConfig.from_dict(json.loads(str(inputs["sim"])))
    scn = Scenario(**{k.partition(".")[2]: v for k, v in inputs.items() if k.startswith("scenario.")})
    length, pick = inputs["length"], inputs["pick"]
    sim = Simulator(cfg, backend="native")
    if vars(args).get("relabel"):
        rollout, inputs = relabelled(sim, scn, inputs, split)
    else:
        rollout = sim.rollout(scn)
    agree = (np.asarray(rollout.fail_frame) >= 0) == inputs["failed"].astype(bool)
    if not agree.all():  # another machine's MuJoCo build may not repeat the labelled rollouts bit for bit
        print(f"warning: {split}: {int(np.sum(~agree))} re-simulated outcomes differ from the labels (scored also "
              "without them)", file=sys.stderr)
    grid = np.arange(0, int(length.max()), args.stride)
    rng = np.random.default_rng(args.seed + 1)
    noise = np.zeros((pick.size, grid.size + 1, 6))
    noise[..., :2] = rng.normal(0.0, args.place_noise * 1e-3, (pick.size, grid.size + 1, 3))[..., :2]  # horizontal
    if args.tilt_noise:  # a tilt error: about the world's horizontal axes
        noise[..., 3:5] = rng.normal(0.0, np.radians(args.tilt_noise), noise.shape[:2] + (2,))
    later = np.minimum(grid + args.stride, np.asarray(rollout.time).shape[1] - 1)
    seen = seen_poses(rollout, np.broadcast_to(later, (pick.size, grid.size)))
    seen[..., :3] += noise[:, 1:, :3]
    slip = None
    if args.velocity == "seen" or vars(args).get("seen_gain", 0.0) > 0:  # the sight args.slip_frames earlier
        # has its own error, drawn as the others
        before = np.zeros((pick.size, grid.size, 6))
        before[..., :2] = rng.normal(0.0, args.place_noise * 1e-3, before.shape[:2] + (2,))
        if args.tilt_noise:
            before[..., 3:5] = rng.normal(0.0, np.radians(args.tilt_noise), before.shape[:2] + (2,))
        slip = seen_motion(rollout, grid, args.slip_frames, noise[:, :-1], before, 1.0 / cfg.physics.frame_rate_hz)
    owns = filter_keys or [key]
    k3 = jax.random.fold_in(key, 1)  # the measurement's: one robot's readings, every member's
    parts, resampling = [], []
    for own in owns:
        k2, k1 = jax.random.split(own)  # k1 the prior's draw, k2 the resamplings'
        parts.append(measured_params(prior_params(k1, cfg, pick.size, args.particles), true_params(cfg, scn),
                                     args.known, args.known_error, k3, args.weight_error,
                                     vars(args).get("spread_known", False), vars(args).get("friction_error", 0.0),
                                     jax.random.fold_in(own, 1)))
        resampling.append(k2)
    out = run_filter(sim, scn, rollout, grid, length, seen, noise[:, :-1], np.concatenate(parts, axis=1),
                     resampling, args, desc=split, slip=slip)
    return {**out, "grid": grid, "length": length, "pick": pick, "t_stop": inputs["t_stop"],
            "failed": inputs["failed"].astype(bool), "agree": agree,
            **{k: inputs[k] for k in ("relabelled", "flipped") if k in inputs}}


def relabelled(sim: Simulator, scn: Scenario, inputs: dict, split: str) -> tuple:
    """The rollouts of a split's ``split_inputs`` simulated and labelled again on this machine (the project's
    labeller, host-driven search, the export's label settings; ``LabelConfig()`` for an export without them),
    and those inputs with its labels: where this machine's MuJoCo build does not repeat the labelled rollouts
    bit for bit, the twin is then scored against the physics it simulates. ``relabelled`` (N,) marks the
    trajectories whose outcome or t_stop changed, ``flipped`` (N,) those whose outcome did (decided by the float
    arithmetic: no predictor can know which way such a one goes)."""
    cfg = build_section("label", LabelConfig, json.loads(str(inputs["label"]))) if "label" in inputs else LabelConfig()
    rollout, labels = Labeler(sim, cfg).label_scenarios(scn)
    failed, t_stop = np.asarray(labels.failed), np.asarray(labels.t_stop)
    flipped = failed != inputs["failed"].astype(bool)
    changed = flipped | (t_stop != inputs["t_stop"])
    print(f"{split}: labelled again here: {int(np.sum(flipped))} outcomes and "
          f"{int(np.sum(changed))} labels in all differ from the export's; {int(np.sum(~labels.valid))} invalid",
          file=sys.stderr)
    return rollout, {**inputs, "failed": failed, "t_stop": t_stop, "length": np.asarray(labels.length),
                     "relabelled": changed, "flipped": flipped}


THRESHOLDS = (0.2, 0.35, 0.5, 0.65, 0.8)
"""The posterior shares an alarm rule may require."""


def best_rule(rows: dict[str, dict]) -> str:
    """The name of the rule of the highest precision, then accuracy, among scored ``rows``."""
    return max(rows, key=lambda name: (rows[name]["precision"], rows[name]["accuracy"]))


def rule_alarms(run: dict[str, np.ndarray], look: int) -> dict[str, np.ndarray]:
    """(N,) first alarm frame (-1: none) of every rule "the posterior share that falls within H frames reaches
    the threshold", for H of two thirds of ``look`` and ``look``, every threshold of ``THRESHOLDS``."""
    alarms = {}
    for horizon in (2 * look // 3, look):
        risk = posterior_risk(run["fall_in"], run["weight"], horizon)
        for th in THRESHOLDS:
            alarms[f"within {horizon}, share >= {th:g}"] = first_alarm(risk >= th, run["grid"], run["length"])
    return alarms


def rules(run: dict[str, np.ndarray], look: int) -> dict[str, dict]:
    """Paper-rule scores of every rule of ``rule_alarms``."""
    return {name: score(first, run["failed"], run["t_stop"]) for name, first in rule_alarms(run, look).items()}


def pooled(runs: list[dict[str, np.ndarray]], look: int) -> dict[str, dict]:
    """Paper-rule scores of every rule of ``rule_alarms`` on the trajectories of all ``runs`` together (both
    splits): with the mean over the rules, a figure that picks no rule, for comparing two settings on the
    same samples with less draw noise than one split's picked rule."""
    alarms = [rule_alarms(run, look) for run in runs]
    cat = lambda name: np.concatenate([run[name] for run in runs])
    return {name: score(np.concatenate([a[name] for a in alarms]), cat("failed"), cat("t_stop")) for name in alarms[0]}


def pooled_figures(runs: list[dict[str, np.ndarray]], look: int) -> dict:
    """``pooled``'s summary: the mean precision and accuracy over the rules, the best rule (precision, then
    accuracy) and its scores."""
    rows = pooled(runs, look)
    top = best_rule(rows)
    return {"rules": len(rows), "precision": float(np.mean([r["precision"] for r in rows.values()])),
            "accuracy": float(np.mean([r["accuracy"] for r in rows.values()])), "best": top, "top": rows[top]}


def pooled_line(runs: list[dict[str, np.ndarray]], look: int) -> str:
    """One sentence of ``pooled_figures``."""
    f = pooled_figures(runs, look)
    return (f"both splits pooled ({sum(run['pick'].size for run in runs)} trajectories): mean over the "
            f"{f['rules']} rules precision {f['precision']:.3f}, accuracy {f['accuracy']:.3f}; best rule "
            f"({f['best']}) {f['top']['precision']:.3f} / {f['top']['accuracy']:.3f}")


def agreeing(run: dict[str, np.ndarray], keep: np.ndarray | None = None) -> dict[str, np.ndarray]:
    """A split's run restricted to the trajectories ``keep`` (N,) marks (default: those whose re-simulated
    outcome is the label's, ``agree``)."""
    keep = run["agree"] if keep is None else keep
    return {name: a if name == "grid" else a[keep] for name, a in run.items()}


def report(runs: dict[str, dict], args) -> str:
    """Every rule on the score split, and the rule of the best precision (then accuracy) on the pick split
    scored on the score split."""
    on_pick, on_score = rules(runs[args.pick], args.look), rules(runs[args.score], args.look)
    chosen = best_rule(on_pick)
    sc = runs[args.score]
    head = (members_text(args) + f"{args.particles} hypotheses per trajectory from the prior, restarted every "
            f"{args.stride} frames for {args.look} frames, likelihood sigma {args.sigma_mm:g} mm and "
            f"{args.sigma_deg:g} deg, resampled below an effective share of {args.resample_below:g} (jitter h = "
            f"{args.shrink:g}); place noise {args.place_noise} mm, tilt noise "
            f"{vars(args).get('tilt_noise', 0.0)} deg" + (", seated" if vars(args).get("seat") else "")
            + f", velocity {vars(args).get('velocity', 'true')}"
            + (f" (slip over {args.slip_frames} frames)" if vars(args).get("velocity") == "seen" else "")
            + (f" ({gains_text(args)})" if vars(args).get("velocity") == "own" else "") + "; "
            + (f"measured: {', '.join(args.known)} (error {args.known_error:g}, weight "
               f"{vars(args).get('weight_error', 0.0):g} N"
               + (f", friction {vars(args).get('friction_error', 0.0):g}" if "friction" in args.known else "")
               + (", each hypothesis its own draw around the reading" if vars(args).get("spread_known") else "")
               + "); " if args.known else "") + "rule picked "
            f"on {args.pick} ({runs[args.pick]['pick'].size}), scored on {args.score} ({sc['pick'].size}, "
            f"{int(sc['failed'].sum())} failures"
            + (f"; labelled again where the twin ran: {int(sc['relabelled'].sum())} of its labels differ from the "
               "export's" if "relabelled" in sc else "")
            + f"); resampled a median {np.median(sc['resampled']):.0f} times a trajectory\n\n")
    picked = {f"picked on {args.pick}: {chosen}": on_score[chosen]}
    agree = sc.get("agree", np.ones(sc["pick"].size, bool))
    if not agree.all():  # the twin simulates another physics than the labels' there: score it without them too
        kept = rules(agreeing(sc), args.look)[chosen]
        picked[f"the same on the {int(agree.sum())} whose re-simulated outcome is the label's"] = kept
    if sc.get("flipped", np.zeros(0, bool)).any():  # outcomes the two machines' builds decide otherwise
        robust = ~sc["flipped"]
        picked[f"the same on the {int(robust.sum())} whose outcome both builds share"] = rules(
            agreeing(sc, robust), args.look)[chosen]
    return (head + table(picked) + "\n\n" + pooled_line([runs[args.pick], sc], args.look)
            + f"\n\n### Every rule, {args.pick}\n\n" + table(on_pick)
            + f"\n\n### Every rule, {args.score}\n\n" + table(on_score))


def cost_line(runs: list[dict[str, np.ndarray]], cfg: SimConfig, particles: int, look: int, seconds: float,
              threads: int, cpu_seconds: float) -> str:
    """What the filter cost against the motion it followed: every restart (a grid frame within its trajectory)
    replays ``particles`` hypotheses for ``look`` frames of ``cfg.physics.substeps`` steps; ``seconds`` of wall
    time on ``threads`` threads and ``cpu_seconds`` of the process's CPU time (all its threads) for the runs'
    frames at ``cfg.physics.frame_rate_hz``: CPU-seconds per second of motion, what one trajectory's filter
    needs to keep up with the robot (this implementation; wall x threads counts idle and shared cores too)."""
    restarts = sum(int(np.sum(run["grid"][None] < run["length"][:, None])) for run in runs)
    steps = restarts * particles * look * cfg.physics.substeps
    motion = sum(int(run["length"].sum()) for run in runs) / cfg.physics.frame_rate_hz
    return (f"cost: {steps / 1e6:.1f} M physics steps ({restarts} restarts of {particles} hypotheses x {look} frames) "
            f"for {motion:.0f} s of motion, {seconds:.0f} s on {threads} threads, {cpu_seconds:.0f} s of CPU time: "
            f"{cpu_seconds / motion:.2f} CPU-seconds per second of motion ({steps / cpu_seconds / 1e3:.0f} k steps "
            f"per CPU-second; wall x threads {threads * seconds / motion:.2f} per second of motion)")


def members_text(args) -> str:
    """How ``report`` names an ensemble run (``--members`` above 1; else nothing)."""
    members, first = vars(args).get("members", 1), vars(args).get("filter_seed")
    if members == 1:
        return ""
    return f"{members} filters (one ensemble, filter seeds {args.seed if first is None else first} on) of "


def ensemble(runs: list[dict[str, np.ndarray]]) -> dict[str, np.ndarray]:
    """One split's runs of the same trajectories as one run whose risk is their mean: the hypotheses side by side
    (``fall_in``, ``weight``: (N, K P, G) from K runs of (N, P, G)), each run's weights scaled by 1 / K.

    Raises:
      ValueError: the runs do not hold the same trajectories, labels and grid.
    """
    first = runs[0]
    for run in runs[1:]:
        if not all(np.array_equal(run[k], first[k]) for k in ("pick", "grid", "failed", "t_stop")):
            raise ValueError("an ensemble needs runs of the same trajectories (pick) with the same labels (a run "
                             "--relabel'led on another machine has its own) on the same restart grid")
    merged = dict(first)
    merged["fall_in"] = np.concatenate([run["fall_in"] for run in runs], axis=1)
    merged["weight"] = np.concatenate([run["weight"] for run in runs], axis=1) / len(runs)
    if "agree" in first:
        merged["agree"] = np.logical_and.reduce([run["agree"] for run in runs])
    return merged


def joined(runs: list[dict[str, np.ndarray]], look: int) -> dict[str, np.ndarray]:
    """One split's runs of disjoint samples (another ``--export --skip``'s) as one run of all their trajectories:
    every per-trajectory array concatenated, the restarts on the longest grid (a shorter run's frames past its
    grid padded as no restart: ``fall_in`` ``look`` + 1, weight 0; a trajectory's frames past its own length are
    never scored).

    Raises:
      ValueError: two runs share a trajectory, or their grids are not one stride's prefixes of each other.
    """
    picks = np.concatenate([run["pick"] for run in runs])
    if np.unique(picks).size != picks.size:
        raise ValueError("runs joined with + must be of disjoint samples (an --export with --skip of the others): "
                         "some trajectories are in two of them")
    grid = max((run["grid"] for run in runs), key=len)
    if any(not np.array_equal(run["grid"], grid[:run["grid"].size]) for run in runs):
        raise ValueError("runs joined with + must restart on the same stride (their grids differ)")

    def padded(run, name, fill):
        a = run[name]
        return np.pad(a, [(0, 0)] * (a.ndim - 1) + [(0, grid.size - a.shape[-1])], constant_values=fill)

    out = {"grid": grid, "fall_in": np.concatenate([padded(r, "fall_in", look + 1) for r in runs]),
           "weight": np.concatenate([padded(r, "weight", 0.0) for r in runs])}
    for name in set(runs[0]) - set(out):
        if all(name in run for run in runs):
            out[name] = np.concatenate([run[name] for run in runs])
    return out


def read_runs(group: list[Path], splits, look: int) -> tuple[dict[str, dict], set]:
    """The ``splits`` of one ``--compare`` argument: one ``--save``d run, or several of disjoint samples
    joined (``joined``); and the ``--seed``s they drew their sights and readings with (None: saved without
    their settings)."""
    saved = [read_splits(path, tuple(splits) + ("run",)) for path in group]
    seeds = {json.loads(str(runs["run"]["args"])).get("seed") if "args" in runs["run"] else None for runs in saved}
    return {s: saved[0][s] if len(saved) == 1 else joined([runs[s] for runs in saved], look) for s in splits}, seeds


def compare_row(name: str, runs: dict[str, dict], pick: str, score_on: str, look: int) -> str:
    """``compare``'s row of one run (``runs``: split -> run)."""
    on_pick = rules(runs[pick], look)
    chosen = best_rule(on_pick)
    f = pooled_figures([runs[pick], runs[score_on]], look)
    scored = rules(runs[score_on], look)[chosen]
    figures = " / ".join(f"{scored[k]:.3f}" for k in ("precision", "accuracy", "recall"))
    return (f"| {name} | {chosen} | {on_pick[chosen]['precision']:.3f} | {figures} | {f['precision']:.3f} / "
            f"{f['accuracy']:.3f} | {f['top']['precision']:.3f} / {f['top']['accuracy']:.3f} |")


def compare(paths: list[list[Path]], pick: str, score_on: str, look: int, mean: bool = False) -> str:
    """A markdown table of ``--save``d runs of the same samples, a row each: the rule picked on ``pick``, its
    precision there and on ``score_on``, and ``pooled``'s rule-free mean over both splits; ``mean``: a last row
    of their ``ensemble`` (the mean risk of the runs). Each row's runs: one, or several of disjoint samples
    joined (``read_runs``)."""
    lines = ["| run | rule picked on " + pick + " | " + pick + " | " + score_on + " (precision / accuracy / recall) | "
             "pooled: mean over the rules "
             "(precision / accuracy) | pooled: best rule |", "|---|---|---:|---:|---:|---:|"]
    saved, seeds = zip(*(read_runs(group, (pick, score_on), look) for group in paths))
    lines += [compare_row(" + ".join(map(str, group)), runs, pick, score_on, look)
              for group, runs in zip(paths, saved)]
    if mean:
        merged = {s: ensemble([runs[s] for runs in saved]) for s in (pick, score_on)}
        lines.append(compare_row(f"the mean risk of the {len(paths)}", merged, pick, score_on, look))
        worlds = set().union(*seeds)
        if len(worlds) > 1:
            lines.append(f"\nnote: the members saw different sights and readings (--seed {sorted(worlds, key=str)}): "
                         "an ensemble no robot has; one robot's: one --seed, several --filter-seed")
    return "\n".join(lines)


SIMULATION_ARGS = ("particles", "stride", "look", "sigma_mm", "sigma_deg", "resample_below", "shrink", "place_noise",
                   "tilt_noise", "velocity", "slip_frames", "seen_gain", "pose_gain", "turn_gain", "lift_gain",
                   "velocity_gain", "spin_gain", "tip_gain", "known", "known_error", "weight_error", "spread_known",
                   "friction_error", "seat", "relabel", "seed", "filter_seed", "members")
"""The settings a ``--save``d run keeps (``--load`` reports them)."""


class Gain(NamedTuple):
    """A gain of the state filter (``--velocity own``): its option, what it does, and its checks."""

    name: str
    """The option's name, ``--name-with-dashes`` on the command line."""
    metavar: str
    closed: bool
    """Whether 0 is allowed (the range is [0, 1], else (0, 1])."""
    what: str
    """What it is, for the refusal's reason."""
    help: str
    label: str
    """How the report names it."""
    always: bool = False
    """Whether the report names it at its default too."""

    @property
    def unused(self) -> float | None:
        """The default, ``StateGains``'s: the value that leaves it unused (None: the gain it falls back to)."""
        return StateGains._field_defaults[self.name]


GAINS = (
    Gain("seen_gain", "G", True, "a blend of its motion and the seen",
         "each hypothesis's motion on the carrier moved this share of the way to the seen one at every restart "
         "(0: its own physics only)", "seen gain", always=True),
    Gain("pose_gain", "A", False, "a blend of its pose and the seen",
         "each restart's place and orientation on the carrier moved this share of the way from the hypothesis's "
         "own (simulated from its last restart) to the seen one (1: the seen one)", "pose gain", always=True),
    Gain("turn_gain", "A", False, "a blend of its orientation and the seen",
         "the same share for the orientation alone (default: --pose-gain's): the seen places and orientations "
         "have errors of their own", "orientation gain"),
    Gain("lift_gain", "A", True, "a blend of its contact and the seen",
         "the same share for what the panel's contact constrains, the height along its normal and the tilt "
         "(default: --pose-gain's and --turn-gain's; 0: the hypothesis's own simulated contact, the sights moving "
         "only the place on the panel and the heading): a seen pose's error sinks or lifts an edge", "lift gain"),
    Gain("velocity_gain", "B", True, "a correction of its own motion",
         "each hypothesis's motion on the carrier corrected by this share of the seen pose's difference from its "
         "prediction, per stride (0: none; an alpha-beta filter's beta)", "velocity gain"),
    Gain("spin_gain", "B", True, "a correction of its own spin",
         "the same share for the spin alone, from the orientation's difference (default: --velocity-gain's)",
         "spin gain"),
    Gain("tip_gain", "B", True, "a correction of its own tipping spin",
         "the same share for the spin about the carrier's horizontal axes alone (tipping; default: "
         "--spin-gain's): a seen tilt's error is larger than its heading's", "tipping spin gain"))
"""The state filter's gains: ``parser``'s options, ``main``'s checks and ``report``'s words."""


def gains_text(args) -> str:
    """The state filter's gains as ``report`` names them: those marked ``always``, the others where set (a
    ``--load``ed run saved before a gain existed has it at its default)."""
    values = StateGains.from_args(args)._asdict()
    return ", ".join(f"{gain.label} {values[gain.name]:g}" for gain in GAINS
                     if gain.always or values[gain.name] not in (None, gain.unused))


def add_sample_args(g) -> None:
    """Which trajectories are sampled, which split picks the rule and which scores it, whose labels."""
    g.add_argument("--dataset", default="data/paper")
    g.add_argument("--n", type=int, default=96, help="trajectories of each split (a seeded sample)")
    g.add_argument("--seed", type=int, default=0,
                   help="the sample's (without --inputs) and the world's draws: the sights' errors and the readings")
    g.add_argument("--filter-seed", type=int, default=None, metavar="S",
                   help="the filter's own draws (prior, resamplings, hypotheses around the readings; default "
                   "--seed's): runs of one --seed and several filter seeds are one robot's ensemble (one set of "
                   "sights and readings), of several --seeds are not")
    g.add_argument("--pick", default="val", choices=("train", "val", "test"), help="split the rule is chosen on")
    g.add_argument("--score", default="test", choices=("train", "val", "test"), help="split it is scored on")
    g.add_argument("--relabel", action="store_true",
                   help="label the samples again on this machine and score against those labels (where its "
                   "MuJoCo build does not repeat the labelled rollouts)")


def add_filter_args(g) -> None:
    """The particle filter: hypotheses, restarts, likelihood, resampling."""
    g.add_argument("--particles", type=int, default=16, help="hypotheses of the hidden constants per trajectory")
    g.add_argument("--members", type=int, default=1, metavar="M",
                   help="M filters of --particles each on the same sights and readings, filter seeds --filter-seed "
                   "(default --seed) + 0 .. M - 1, their risks averaged: one robot's ensemble in one run (the mean "
                   "of M runs of those filter seeds, bit for bit)")
    g.add_argument("--stride", type=int, default=3)
    g.add_argument("--look", type=int, default=45)
    g.add_argument("--sigma-mm", type=float, default=2.0,
                   help="the likelihood's standard deviation per axis (mm); inf: no update (the prior's ensemble)")
    g.add_argument("--sigma-deg", type=float, default=float("inf"),
                   help="the same for the object's orientation seen in the carrier's frame (deg); inf: unused")
    g.add_argument("--resample-below", type=float, default=0.5,
                   help="resample a trajectory's hypotheses when their effective share falls below this (0: never)")
    g.add_argument("--shrink", type=float, default=0.2, help="Liu-West jitter h of a resampling")


def add_sight_args(g) -> None:
    """The sights' errors and how each restart's pose and motion are made from them (``--velocity``, gains)."""
    g.add_argument("--place-noise", type=float, default=0.0, metavar="MM")
    g.add_argument("--tilt-noise", type=float, default=0.0, metavar="DEG",
                   help="each restart's object tilted by a Gaussian of this standard deviation about both horizontal "
                   "axes (an orientation estimate's error)")
    g.add_argument("--seat", action="store_true",
                   help="lift each seen pose whose error sinks the object into the carrier until its lowest point "
                   "lies no deeper than the object's (a resting object seen turned by --tilt-noise)")
    g.add_argument("--velocity", default="true", choices=VELOCITIES,
                   help="each restart's object velocity: the simulator's (true), the carrier's rigid motion at the "
                   "restart's place from the arm's joints (carried), or that plus its motion on the carrier seen "
                   "(seen: place and orientation --slip-frames apart, each with the noise options' errors), or the "
                   "carrier's plus each hypothesis's own motion on it, simulated from its last restart (own: a "
                   "state filter, see --seen-gain)")
    g.add_argument("--slip-frames", type=int, default=1, metavar="D",
                   help="--velocity seen: the motion on the carrier from the sights D frames apart")
    for gain in GAINS:
        g.add_argument(f"--{gain.name.replace('_', '-')}", type=float, default=gain.unused, metavar=gain.metavar,
                       help=f"--velocity own: {gain.help}")


def add_payload_args(g) -> None:
    """The constants measured, not identified, and the measurement's error."""
    g.add_argument("--known", nargs="*", default=[], choices=tuple(GROUPS),
                   help="constants measured, not identified (mass and com: a wrist force-torque sensor's payload)")
    g.add_argument("--known-error", type=float, default=0.0,
                   help="their measurement error: relative on the mass, a fraction of the half-extent on the com")
    g.add_argument("--weight-error", type=float, default=0.0, metavar="N",
                   help="and an absolute error on the measured weight (newtons, standard deviation)")
    g.add_argument("--friction-error", type=float, default=0.0, metavar="E",
                   help="with --known friction: the measured friction's relative error (a tilt test before the "
                   "motion: the slope at which the object starts to slide; standard deviation)")
    g.add_argument("--spread-known", action="store_true",
                   help="each hypothesis draws its own measured constants around the reading with the measurement's "
                   "error (--known-error, --weight-error): a prior the motion weighs, not one value for all")


def add_file_args(g) -> None:
    """The files read and written: exports, saved runs, reports."""
    g.add_argument("--save", type=Path, default=None, help="keep the restarts (.npz) to rescore with --load")
    g.add_argument("--load", type=Path, default=None, help="rescore a --save'd run instead of simulating")
    g.add_argument("--compare", type=lambda text: [Path(part) for part in text.split("+")], nargs="+",
                   default=None, metavar="RUN[+RUN]",
                   help="instead: one table of --save'd runs of the same samples (picked rule, pooled figures); "
                   "runs of disjoint samples joined with + count as one (a.npz+b.npz: both samples' trajectories)")
    g.add_argument("--mean", action="store_true",
                   help="with --compare: a last row of the runs' mean risk (an ensemble of their hypotheses)")
    g.add_argument("--out", type=Path, default=None, help="write the report there too (markdown)")
    g.add_argument("--export", type=Path, default=None,
                   help="instead: write both splits' samples (scenarios and labels, a small .npz) for --inputs")
    g.add_argument("--skip", type=Path, default=None, help="sample none of the trajectories of this --export'ed file")
    g.add_argument("--inputs", type=Path, default=None, help="read the samples --export wrote, not the dataset")
    g.add_argument("--only", default=None, choices=("train", "val", "test"),
                   help="simulate and --save only this one of --pick and --score (the same draws as the run of both: "
                   "one process a split, the files joined with --merge)")
    g.add_argument("--merge", type=Path, nargs="+", default=None, metavar="F",
                   help="instead: write the splits of the --only runs F ... (one run's settings) into the first "
                   "path, one --save'd run of them all")


def parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    for add, title in ((add_sample_args, "the samples and their labels"), (add_filter_args, "the filter"),
                       (add_sight_args, "what is seen and how the restarts use it"),
                       (add_payload_args, "the constants measured"), (add_file_args, "files")):
        add(p.add_argument_group(title))
    return p


def simulate_splits(inputs: dict[str, dict], splits, args) -> dict[str, dict]:
    """``simulate_split`` of each of ``splits``: the world's key from ``--seed``, the filter's from
    ``--filter-seed`` (default ``--seed``), member m's from that seed + m (``--members``)."""
    keys = jax.random.split(jax.random.key(args.seed))
    first = args.seed if args.filter_seed is None else args.filter_seed
    own = [jax.random.split(jax.random.key(first + m)) for m in range(args.members)]
    only = vars(args).get("only")  # one split: its keys as in the run of both
    return {s: simulate_split(inputs[s], s, args, keys[i], [o[i] for o in own]) for i, s in enumerate(splits)
            if only in (None, s)}


def read_saved(path: Path) -> dict[str, dict]:
    """Every group of a ``write_splits`` file (its splits and ``run``, the settings)."""
    with np.load(path) as z:
        names = {k.partition("/")[0] for k in z.files}
    return read_splits(path, sorted(names))


def merged_runs(paths: list[Path]) -> dict[str, dict]:
    """The ``--only`` runs at ``paths`` as one ``--save``d run: the union of their splits.

    Raises:
      ValueError: two of them hold the same split, or they were run with other settings.
    """
    saved = [read_saved(path) for path in paths]
    splits = [s for run in saved for s in run if s != "run"]
    if len(set(splits)) != len(splits):
        raise ValueError(f"--merge joins runs of different splits (--only); these hold {', '.join(splits)}")
    settings = {str(run["run"].get("args", "")) for run in saved}
    if len(settings) != 1:
        raise ValueError("--merge joins the --only runs of one run's settings; these differ")
    return {s: a for run in saved for s, a in run.items()}


def check_args(p: argparse.ArgumentParser, args) -> None:
    """Refuse (``p.error``: exit 2 with the reason) settings out of range, options without the ones they go
    with and files that are not there, before anything is simulated."""
    if args.pick == args.score:
        p.error("--pick and --score must differ (the rule is chosen on one, scored on the other)")
    if not 0 < args.stride < args.look:
        p.error("--stride must be positive and below --look (a restart is checked a stride later)")
    if args.members < 1 or args.particles < 1:
        p.error("--members and --particles must be at least 1 (filters, and hypotheses a filter)")
    if args.slip_frames < 1:
        p.error("--slip-frames must be at least 1 (the sights it differences lie that many frames apart)")
    if args.friction_error and "friction" not in args.known or not 0 <= args.friction_error < 1:
        p.error("--friction-error must lie in [0, 1) and goes with --known friction (the measured friction's error)")
    for gain in GAINS:
        value = getattr(args, gain.name)
        if value is None:
            continue
        in_range = (0 <= value if gain.closed else 0 < value) and value <= 1
        if not in_range or (value != gain.unused and args.velocity != "own"):
            p.error(f"--{gain.name.replace('_', '-')} must lie in {'[' if gain.closed else '('}0, 1] and goes with "
                    f"--velocity own ({gain.what})")
    compared = [f for group in args.compare or [] for f in group] + (args.merge or [])[1:]
    missing = [str(f) for f in [args.inputs, args.load, args.skip, *compared] if f and not f.is_file()]
    if missing:
        p.error(f"no such file: {', '.join(missing)} (--inputs and --skip read an --export, --load and --compare a "
                "--save)")
    if args.mean and not args.compare:
        p.error("--mean goes with --compare (the mean risk of the runs it compares)")
    if args.only and (args.only not in (args.pick, args.score) or not args.save or args.load or args.export):
        p.error("--only names --pick or --score and goes with --save (one split simulated and kept, for --merge)")
    if args.merge and len(args.merge) < 3:
        p.error("--merge OUT F F ...: the file to write, then at least two --only runs")


def main(argv=None) -> int:
    p = parser()
    args = p.parse_args(argv)
    check_args(p, args)
    if args.merge:
        try:
            write_splits(args.merge[0], merged_runs(args.merge[1:]))
        except ValueError as e:
            p.error(str(e))
        return 0
    if args.compare:
        try:
            print(compare(args.compare, args.pick, args.score, args.look, args.mean))
        except ValueError as e:
            p.error(str(e))
        return 0
    t0, cpu0 = time.perf_counter(), time.process_time()
    splits = (args.pick, args.score)
    if args.load:
        runs = read_splits(args.load, splits + ("run",))
        settings = runs.pop("run")
        if "args" in settings:  # the header tells the saved run's settings
            vars(args).update(json.loads(str(settings["args"])))
    else:
        if args.inputs:
            inputs = read_splits(args.inputs, splits)
        else:
            data = load_dataset(args.dataset)
            skip = read_splits(args.skip, splits) if args.skip else {}
            inputs = {s: split_inputs(data, s, args.n, args.seed, skip.get(s, {}).get("pick")) for s in splits}
        if args.export:
            write_splits(args.export, inputs)
            return 0
        runs = simulate_splits(inputs, splits, args)
        if args.save:
            settings = {"args": np.array(json.dumps({k: getattr(args, k) for k in SIMULATION_ARGS}))}
            write_splits(args.save, {**runs, "run": settings})
        if args.only:  # half a run: nothing to score until --merge joins the other split
            cfg = SimConfig.from_dict(json.loads(str(inputs[args.only]["sim"])))
            print(cost_line(list(runs.values()), cfg, args.particles * args.members, args.look,
                            time.perf_counter() - t0, default_threads(), time.process_time() - cpu0))
            return 0
    text = report(runs, args) + f"\n\n{time.perf_counter() - t0:.0f} s in all\n"
    if not args.load:  # the simulation's cost, the labelling included where --relabel
        cfg = SimConfig.from_dict(json.loads(str(inputs[args.score]["sim"])))
        text += "\n" + cost_line(list(runs.values()), cfg, args.particles * args.members, args.look,
                                 time.perf_counter() - t0, default_threads(), time.process_time() - cpu0) + "\n"
    print(text)
    if args.out:
        command = " ".join(argv or sys.argv[1:])
        args.out.write_text(f"# Particle-filter twin\n\n`python benchmarks/twin_filter.py {command}`\n\n" + text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
