"""What both backends share: per-world model fields, the reset state and per-frame outputs.

The physical per-world variation is a handful of model entries (``physics_updates``); both backends write
exactly these, so MJX (batched fields under ``vmap``) and C MuJoCo (one ``MjModel`` copy per world)
simulate the same worlds. Visual fields (colours, floor material, cameras) only matter for rendering.
"""

from __future__ import annotations

import copy
import functools
from typing import Any

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

from prefail_jax.sim import motion
from prefail_jax.sim.config import SimConfig
from prefail_jax.sim.scenario import bucket_tables
from prefail_jax.sim.scene import INITIAL_GAP, MIXED, PAIR_OFF, SceneInfo, compile_scene
from prefail_jax.sim.types import Rollout, Scenario, SimState


def padded_size(n: int) -> int:
    """Batch sizes are rounded up so that few distinct shapes get compiled: multiples of 8 up to 64
    (small CPU batches), powers of two above (labelling rounds shrink from round to round, and an
    MJX compilation costs far more than the padded worlds)."""
    return -(-n // 8) * 8 if n <= 64 else 1 << (n - 1).bit_length()


def physics_updates(info: SceneInfo, scn: Scenario, cfg: SimConfig) -> list[tuple[str, tuple, Any]]:
    """The per-world model entries of scenarios of this bucket, as ``(field, index, values)`` with
    ``values`` of shape (B, ...). NumPy in, NumPy out (C MuJoCo); JAX in, JAX out (MJX under jit)."""
    xp = np if isinstance(scn.object_mass, np.ndarray) else jnp
    b = scn.object_mass.shape[0]
    carrier = xp.concatenate([scn.panel_half_size, xp.full((b, 1), cfg.panel.thickness / 2)], axis=1)
    mu = scn.contact_friction
    updates = [
        ("geom_size", (info.carrier_geom,), carrier),
        ("body_mass", (info.object_body,), scn.object_mass),
        ("body_inertia", (info.object_body,), scn.object_inertia),
        ("body_ipos", (info.object_body,), scn.object_com),
        # Contact softness scales with the body's inverse weight; MuJoCo computes it at compile time
        # from the compiled mass, so it is updated with the mass (free body: 1/m, mean of 1/I).
        ("body_invweight0", (info.object_body,),
         xp.stack([1.0 / scn.object_mass, xp.mean(1.0 / scn.object_inertia, axis=1)], axis=1)),
        ("body_subtreemass", (info.object_body,), scn.object_mass),
        # The diagonal of the mass matrix at qpos0 enters the constraint solver; a stale value makes
        # light objects lose friction. Free joint: m for translation, the inertia about the body
        # origin (parallel-axis shift of the COM offset) for the body-frame rotations.
        ("dof_M0", (slice(info.object_dof_adr, info.object_dof_adr + 6),), xp.concatenate([
            xp.repeat(scn.object_mass[:, None], 3, axis=1),
            scn.object_inertia + scn.object_mass[:, None] * (
                xp.sum(scn.object_com ** 2, axis=1, keepdims=True) - scn.object_com ** 2)], axis=1)),
    ]
    return updates + _object_pair_updates(info, scn, cfg, xp)


def _object_pair_updates(info: SceneInfo, scn: Scenario, cfg: SimConfig, xp) -> list[tuple[str, tuple, Any]]:
    """The object geom's size (box) and its carrier friction; in the ``MIXED`` scene, those of every
    family's geom, with the pairs of the families a world is not switched off (margin ``PAIR_OFF``)."""
    mu = scn.contact_friction
    friction = xp.stack([mu, mu], axis=1)
    if info.family != MIXED:
        updates = [("pair_friction", (info.pair_object_carrier, slice(0, 2)), friction)]
        if info.family == "box":
            updates.append(("geom_size", (info.object_geom,), scn.object_half_size))
        return updates
    updates = []
    for k, (family, geom, pairs) in enumerate(zip(cfg.object.families, info.bucket_geoms, info.bucket_pairs)):
        margin = xp.where(scn.bucket == k, 0.0, PAIR_OFF)
        updates += [("pair_friction", (pairs[0], slice(0, 2)), friction),
                    ("pair_margin", (pairs[0],), margin), ("pair_margin", (pairs[1],), margin)]
        if family == "box":
            updates.append(("geom_size", (geom,), scn.object_half_size))
    return updates


def batched_fields(info: SceneInfo, scn: Scenario, cfg: SimConfig) -> dict[str, jax.Array]:
    """Full per-world copies (B, *shape) of the fields that ``physics_updates`` touches (JAX)."""
    b = scn.object_mass.shape[0]
    fields: dict[str, jax.Array] = {}
    for name, index, values in physics_updates(info, scn, cfg):
        if name not in fields:
            base = jnp.asarray(getattr(info.model, name), jnp.float32)
            fields[name] = jnp.broadcast_to(base, (b,) + base.shape)
        fields[name] = fields[name].at[(slice(None),) + index].set(values)
    return fields


def apply_visuals(model: mujoco.MjModel, info: SceneInfo, scn: Scenario, i: int) -> None:
    """Writes scenario ``i``'s colours, floor material and camera positions into a model copy."""
    model.geom_rgba[info.carrier_geom, :3] = np.asarray(scn.panel_rgb[i])
    model.geom_rgba[info.object_geom, :3] = np.asarray(scn.object_rgb[i])
    mat = int(scn.floor_texture[i])
    model.geom_matid[info.floor_geom] = mat
    model.mat_texrepeat[mat] = float(scn.floor_texrepeat[i])
    model.mat_reflectance[mat] = float(scn.floor_reflectance[i])
    model.mat_rgba[mat, :3] = np.clip(1.0 + np.asarray(scn.floor_rgb_noise[i]), 0.0, 2.0)
    top = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_CAMERA, "top")
    side = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_CAMERA, "side")
    model.cam_pos[top] = np.asarray(scn.top_camera_pos[i])
    model.cam_pos[side] = np.asarray(scn.side_camera_pos[i])


def world_model(info: SceneInfo, scn: Scenario, cfg: SimConfig, i: int,
                updates: list | None = None) -> mujoco.MjModel:
    """A C MuJoCo model of scenario ``i`` (physics and visuals); ``scn`` holds NumPy arrays.
    Pass ``updates = physics_updates(info, scn, cfg)`` when building many worlds of one batch."""
    updates = updates if updates is not None else physics_updates(info, scn, cfg)
    model = copy.copy(info.model)
    for name, index, values in updates:
        getattr(model, name)[index] = values[i]
    apply_visuals(model, info, scn, i)
    return model


def arm_fk(info: SceneInfo):
    """Forward kinematics of the arm chain in plain JAX: arm joint angles (6,) -> carrier position,
    carrier quaternion (wxyz) and flange position. Reads offsets and axes from the compiled model, so
    it is MuJoCo's kinematics restricted to the chain (an oracle test checks it against C MuJoCo)."""
    m = info.model
    chain = []
    body = info.carrier_body
    while body != 0:
        chain.append(body)
        body = int(m.body_parentid[body])
    chain = chain[::-1]
    dof_of_body = {int(m.jnt_bodyid[j]): k for k, j in enumerate(
        [int(np.flatnonzero(m.jnt_qposadr == a)[0]) for a in info.arm_qpos_adr])}
    # A zero offset or an identity rotation is skipped when tracing (6 of the UR5 chain's 9 rotations), so
    # that the program (and its second derivatives in ``carrier_kinematics``) holds only the work there is.
    offsets = [jnp.asarray(m.body_pos[b], jnp.float32) if np.any(m.body_pos[b]) else None for b in chain]
    rotations = [None if np.array_equal(m.body_quat[b], [1, 0, 0, 0]) else jnp.asarray(m.body_quat[b], jnp.float32)
                 for b in chain]
    axes = {b: jnp.asarray(m.jnt_axis[int(np.flatnonzero(m.jnt_bodyid == b)[0])], jnp.float32)
            for b in chain if b in dof_of_body}
    ee_offset = jnp.asarray(m.site_pos[info.ee_site], jnp.float32) if np.any(m.site_pos[info.ee_site]) else None

    def fk(arm_qpos):
        pos = jnp.zeros(3, arm_qpos.dtype)
        quat = jnp.array([1.0, 0.0, 0.0, 0.0], arm_qpos.dtype)
        flange = pos
        for b, offset, rot in zip(chain, offsets, rotations):
            if offset is not None:
                pos = pos + rotate(quat, offset)
            if rot is not None:
                quat = _quat_mul(quat, rot)
            if b in dof_of_body:
                half = 0.5 * arm_qpos[dof_of_body[b]]
                quat = _quat_mul(quat, jnp.concatenate([jnp.cos(half)[None], jnp.sin(half) * axes[b]]))
            if b == info.flange_body:
                flange = pos if ee_offset is None else pos + rotate(quat, ee_offset)
            # Materialise each level: XLA would otherwise fuse the whole chain and recompute every
            # parent product per use (exponential in the chain depth on CPU).
            pos, quat = jax.lax.optimization_barrier((pos, quat))
        return pos, quat, flange

    return fk


def flange_positions(cfg: SimConfig, joint_pos) -> np.ndarray:
    """(..., 3) flange (tool0) position (m, the scene's world frame) of arm joint angles (..., 6): the
    ``ee_pos`` of a simulated frame, for recordings that log no TCP pose."""
    q = np.asarray(joint_pos, np.float32)
    (flange,) = _in_padded_rows(_flange_fk(cfg), q.reshape(-1, 6))
    return flange.reshape(q.shape[:-1] + (3,))


def _in_padded_rows(fn, *rows: np.ndarray) -> tuple[np.ndarray, ...]:
    """``fn`` (jitted, row-wise) of arrays (J, ...) zero-padded to a multiple of 256 rows, so that it
    compiles once per 256 rows rather than per length; its outputs cut back to J rows, as NumPy."""
    n = rows[0].shape[0]
    size = -(-max(n, 1) // 256) * 256
    out = fn(*(np.pad(r, [(0, size - n)] + [(0, 0)] * (r.ndim - 1)) for r in rows))
    return tuple(np.asarray(o)[:n] for o in (out if isinstance(out, tuple) else (out,)))


@functools.lru_cache(maxsize=8)
def _flange_fk(cfg: SimConfig):
    """The jitted flange kinematics of a scene, compiled once per config (``flange_positions``)."""
    fk = jax.vmap(arm_fk(compile_scene(cfg, cfg.object.families[0])))
    return jax.jit(lambda q: fk(q)[2])


GRAVITY = 9.81
"""m/s^2, the scene's (``-z``); specific forces are in units of it."""


def carrier_kinematics(cfg: SimConfig, scn: Scenario, t, stop_time=motion.NEVER, estop=None, rate=1.0):
    """What the reference path does to the carrier, in the carrier's own frame, at times ``t`` (...,):
    the specific force (the carrier's acceleration minus gravity, in g; (0, 0, 1) at rest and level,
    what an object on it must resist by friction) and the angular velocity (rad/s), each (..., 3).

    ``scn`` is ONE scenario (vmap over a batch); the path is ``motion.reference`` with the e-stop pressed
    at ``stop_time`` (``NEVER``: the nominal motion) under ``estop`` (default ``cfg.estop``); derivatives
    are exact (forward-mode through the arm's forward kinematics), not finite differences. ``rate`` (a
    scalar): the path run at a constant speed override, ``t`` then being path time, so that the angular
    velocity scales by ``rate`` and the acceleration by ``rate**2`` (the closed loop's speed policy)."""
    fk = arm_fk(compile_scene(cfg, cfg.object.families[0]))  # the arm is the same in every bucket
    estop = cfg.estop if estop is None else estop

    def pose(tau):
        q, _ = motion.reference(scn, tau, stop_time, estop)
        pos, quat, _ = fk(q)
        return pos, quat

    def velocity(tau):
        return jax.jvp(pose, (tau,), (jnp.ones_like(tau),))

    def one(tau):
        ((_, quat), (_, dquat)), ((_, _), (acc, _)) = jax.jvp(velocity, (tau,), (jnp.ones_like(tau),))
        conj = quat * jnp.array([1.0, -1.0, -1.0, -1.0], quat.dtype)
        omega = 2.0 * rate * _quat_mul(conj, dquat)[1:]
        force = rotate(conj, rate * rate * acc + jnp.array([0.0, 0.0, GRAVITY], acc.dtype)) / GRAVITY
        return force, omega

    t = jnp.asarray(t, jnp.float32)
    flat = t.reshape(-1)
    force, omega = jax.vmap(one)(flat)
    return force.reshape(t.shape + (3,)), omega.reshape(t.shape + (3,))


def carrier_force(cfg: SimConfig, stamps, joint_pos, joint_vel) -> np.ndarray:
    """The carrier's specific force (J, 3) (g, in its own frame; ``carrier_kinematics``'s force) from a
    robot's logged joint states: the angles (J, 6) (rad) and speeds (J, 6) (rad/s, measured or the
    program's ``target_qd``) at increasing ``stamps`` (J,) (s), for recordings, which have no scenario.

    The carrier's velocity is exact at every sample (forward mode through the arm's kinematics along the
    joint speeds); its acceleration is the central difference of that velocity between samples
    (``np.gradient`` on the stamps), so the force smooths a jump of the acceleration over one sample
    interval: log the joints faster than the frames (a UR's RTDE gives 125-500 Hz) and resample the
    force at the frames."""
    t = np.asarray(stamps, np.float64)
    q, qd = np.asarray(joint_pos, np.float32), np.asarray(joint_vel, np.float32)
    if t.ndim != 1 or t.size < 2 or q.shape != (t.size, 6) or qd.shape != (t.size, 6):
        raise ValueError(f"carrier_force: stamps (J,) with J >= 2 and joint states (J, 6), got {t.shape}, "
                         f"{q.shape}, {qd.shape}")
    if not np.all(np.diff(t) > 0):
        raise ValueError("carrier_force: the stamps must increase strictly")
    quat, vel = _in_padded_rows(_carrier_velocity(cfg), q, qd)
    acc = np.gradient(vel.astype(np.float64), t, axis=0)
    conj = quat * np.array([1.0, -1.0, -1.0, -1.0], np.float32)
    world = (acc + np.array([0.0, 0.0, GRAVITY])).astype(np.float32)
    return np.asarray(jax.vmap(rotate)(jnp.asarray(conj), jnp.asarray(world))) / GRAVITY


@functools.lru_cache(maxsize=8)
def _carrier_velocity(cfg: SimConfig):
    """The jitted carrier orientation and linear velocity of joint states, once per config (``carrier_force``)."""
    fk = arm_fk(compile_scene(cfg, cfg.object.families[0]))

    def one(q, qd):
        (_, quat, _), (vel, _, _) = jax.jvp(fk, (q,), (qd,))
        return quat, vel

    return jax.jit(jax.vmap(one))


def carried_velocity(cfg: SimConfig, joint_pos, joint_vel, point, body_quat) -> np.ndarray:
    """(J, 6) the free-joint velocity of a body that moves rigidly with the carrier: an object held by
    friction, neither sliding nor spinning on it, as the arm's joint states tell (no sensor on the object).

    Args:
      joint_pos: (J, 6) arm joint angles (rad); joint_vel: (J, 6) their speeds (rad/s).
      point: (J, 3) the body's frame origin (m, world); body_quat: (J, 4) its orientation (wxyz, world).
    Returns:
      MuJoCo's free-joint ``qvel`` layout: the origin's linear velocity in the world frame (m/s), then the
      angular velocity in the body's own frame (rad/s): the carrier's, from forward mode through
      ``arm_fk`` along the joint speeds."""
    rows = [np.asarray(a, np.float32) for a in (joint_pos, joint_vel, point, body_quat)]
    want = ((6,), (6,), (3,), (4,))
    if len({r.shape[0] if r.ndim else -1 for r in rows}) != 1 or any(r.shape[1:] != w for r, w in zip(rows, want)):
        raise ValueError("carried_velocity: joint_pos (J, 6), joint_vel (J, 6), point (J, 3), body_quat (J, 4), "
                         f"got {[r.shape for r in rows]}")
    lin, ang = _in_padded_rows(_carried_velocity(cfg), *rows)
    return np.concatenate([lin, ang], axis=-1)


@functools.lru_cache(maxsize=8)
def _carried_velocity(cfg: SimConfig):
    """The jitted ``carried_velocity``, once per config."""
    fk = arm_fk(compile_scene(cfg, cfg.object.families[0]))
    flip = jnp.array([1.0, -1.0, -1.0, -1.0], jnp.float32)

    def one(q, qd, point, body_quat):
        (pos, quat, _), (vel, dquat, _) = jax.jvp(fk, (q,), (qd,))
        omega = 2.0 * _quat_mul(dquat, quat * flip)[1:]  # world frame: dq/dt = omega (x) q / 2
        return vel + jnp.cross(omega, point - pos), rotate(body_quat * flip, omega)

    return jax.jit(jax.vmap(one))


def coulomb_slide(force, pos, vel, mu, dt: float):
    """A point mass sliding on the carrier under Coulomb friction: where an object would go along a path.

    Args:
      force: (..., K, 3) the carrier's specific force in its own frame at K steps (g; ``carrier_kinematics``).
      pos: (..., 2) the object's in-plane position in the carrier frame at step 0 (m).
      vel: (..., 2) its in-plane velocity relative to the carrier (m/s).
      mu: (...,) friction coefficient.
      dt: step (s).
    Returns:
      (..., K, 2) positions after each step (m) and (..., K) whether it slides during the step.

    In the carrier frame the object's relative acceleration is -f (in-plane) plus friction, which holds it
    while |f_xy| <= mu f_z and otherwise opposes the sliding (or, from rest, the impending) direction with
    mu f_z; a step in which friction would reverse the sliding ends at rest if the object can stick. No
    rotation of the carrier (its spin terms), no rolling or toppling: a prior, not a simulator."""
    def step(carry, f):
        p, v = carry
        f = f * GRAVITY
        lateral, normal = f[..., :2], jnp.maximum(f[..., 2], 0.0)
        hold = mu * normal
        speed = jnp.linalg.norm(v, axis=-1)
        resting = speed < 1e-6
        push = jnp.linalg.norm(lateral, axis=-1)
        sticks = resting & (push <= hold)
        # Friction opposes the sliding direction, or from rest the direction it is pushed (-f).
        direction = jnp.where(resting[..., None], -lateral / jnp.maximum(push, 1e-9)[..., None],
                              v / jnp.maximum(speed, 1e-9)[..., None])
        v_new = v + dt * (-lateral - hold[..., None] * direction)
        reversed_ = (~resting) & (jnp.sum(v_new * v, -1) < 0) & (push <= hold)
        v_new = jnp.where((sticks | reversed_)[..., None], 0.0, v_new)
        p_new = p + 0.5 * dt * (v + v_new)
        return (p_new, v_new), (p_new, ~sticks)

    force = jnp.moveaxis(jnp.asarray(force, jnp.float32), -2, 0)
    _, (path, sliding) = jax.lax.scan(step, (jnp.asarray(pos, jnp.float32), jnp.asarray(vel, jnp.float32)), force)
    return jnp.moveaxis(path, 0, -2), jnp.moveaxis(sliding, 0, -1)


def _quat_mul(a, b, xp=jnp):
    w1, x1, y1, z1 = a[..., 0], a[..., 1], a[..., 2], a[..., 3]
    w2, x2, y2, z2 = b[..., 0], b[..., 1], b[..., 2], b[..., 3]
    return xp.stack([w1 * w2 - x1 * x2 - y1 * y2 - z1 * z2, w1 * x2 + x1 * w2 + y1 * z2 - z1 * y2,
                     w1 * y2 - x1 * z2 + y1 * w2 + z1 * x2, w1 * z2 + x1 * y2 - y1 * x2 + z1 * w2], -1)


def _host_float32(*arrays):
    """The arrays as float32 NumPy where none is a JAX array or tracer (what eager JAX would compute them in,
    each operation rounded alike, without a dispatch per operation), else None."""
    if any(isinstance(a, jax.Array) for a in arrays):
        return None
    return [np.asarray(a, np.float32) for a in arrays]


def rotate(q, v):
    """Rotates vectors v (..., 3) by unit quaternions q (..., 4), wxyz; shapes broadcast. Host (NumPy) inputs
    are rotated in float32 NumPy, JAX arrays and tracers in JAX."""
    host = _host_float32(q, v)
    xp = np if host else jnp
    q, v = host or (q, v)
    qv = xp.concatenate([xp.zeros(v.shape[:-1] + (1,), v.dtype), v], -1)
    conj = q * xp.array([1.0, -1.0, -1.0, -1.0], q.dtype)
    out = _quat_mul(_quat_mul(q, qv, xp), conj, xp)[..., 1:]
    return jnp.asarray(out) if host else out


def in_frame(q, origin, p):
    """Points p (..., 3) in the frame at ``origin`` (..., 3) rotated by unit quaternions q (..., 4), wxyz:
    the inverse rotation of ``p - origin``; shapes broadcast."""
    host = _host_float32(q, origin, p)
    xp = np if host else jnp
    q, origin, p = host or (q, origin, p)
    return rotate(q * xp.array([1.0, -1.0, -1.0, -1.0], q.dtype), p - origin)


RESET_BLOCK = 64
"""Worlds per call of the compiled reset in ``reset_states``."""


def reset_states(cfg: SimConfig, scn: Scenario) -> SimState:
    """``reset_state`` of any number of worlds, computed in fixed blocks of ``RESET_BLOCK`` (host loop),
    so that a world's reset state does not depend on the batch it comes in: XLA compiles a different
    program per batch size, and their results can differ in the last bit, which a chaotic rollout
    amplifies into a different outcome. With it, re-simulating a dataset's scenario alone reproduces
    its saved rollout (native)."""
    b = scn.batch_size
    rows = np.minimum(np.arange(-(-b // RESET_BLOCK) * RESET_BLOCK), b - 1)
    parts = [reset_state(cfg, scn.take(rows[lo:lo + RESET_BLOCK])) for lo in range(0, rows.size, RESET_BLOCK)]
    return SimState(qpos=np.concatenate([np.asarray(p.qpos) for p in parts])[:b],
                    qvel=np.concatenate([np.asarray(p.qvel) for p in parts])[:b])


@functools.partial(jax.jit, static_argnames=("cfg",))
def reset_state(cfg: SimConfig, scn: Scenario) -> SimState:
    """The initial state: the arm at rest on its first reference pose, the object resting on the
    panel at its sampled position and yaw (jittable; every shape bucket shares the arm)."""
    info = compile_scene(cfg, cfg.object.families[0])
    tables = bucket_tables(cfg)
    arm_q, _ = jax.vmap(lambda s: motion.reference(s, 0.0, estop=cfg.estop))(scn)
    carrier_pos, carrier_quat, _ = jax.vmap(arm_fk(info))(arm_q)
    is_box = jnp.asarray(tables["is_box"])[scn.bucket]
    bottom = jnp.where(is_box, scn.object_half_size[:, 2], jnp.asarray(tables["bottom"])[scn.bucket])
    height = cfg.panel.thickness / 2 + bottom + INITIAL_GAP
    local = jnp.concatenate([scn.object_xy, height[:, None]], axis=1)
    object_pos = carrier_pos + rotate(carrier_quat, local)
    half_yaw = 0.5 * scn.object_yaw
    yaw_quat = jnp.stack([jnp.cos(half_yaw), jnp.zeros_like(half_yaw), jnp.zeros_like(half_yaw),
                          jnp.sin(half_yaw)], axis=1)
    object_quat = _quat_mul(carrier_quat, yaw_quat)
    qpos = jnp.concatenate([arm_q, object_pos, object_quat], axis=1)
    qvel = jnp.zeros((qpos.shape[0], info.nv), qpos.dtype)
    return SimState(qpos=qpos, qvel=qvel)


def fallen_mask(scn: Scenario, object_com: jax.Array, carrier_pos: jax.Array, carrier_quat: jax.Array):
    """(B, T) bool: the object has fallen off the carrier at that frame.

    The paper's test is "object COM below carrier COM". On a panel tilted by up to ~22 deg an object
    resting near the low edge can have its COM below the panel centre while it is still held, so the
    COM must also be off the panel: outside its footprint or below its plane (panel frame).
    """
    local = in_frame(carrier_quat, carrier_pos, object_com)
    half = scn.panel_half_size[:, None, :]
    off_panel = jnp.any(jnp.abs(local[..., :2]) > half, axis=-1) | (local[..., 2] < 0)
    return (object_com[..., 2] < carrier_pos[..., 2]) & off_panel


def first_fail_frame(fallen: jax.Array, valid: jax.Array, start_frame) -> jax.Array:
    """(B,) int32 first fallen frame (counted from t0 via ``start_frame``), -1 if none or invalid."""
    first = jnp.where(jnp.any(fallen, axis=1), start_frame + jnp.argmax(fallen, axis=1), -1)
    return jnp.where(valid, first, -1).astype(jnp.int32)


def _checks(cfg: SimConfig, info: SceneInfo, scn: Scenario, qpos: jax.Array, qvel: jax.Array):
    """Per-frame kinematics and the two per-frame tests of states (B, T, nq) and (B, T, nv): carrier
    pose, flange and object COM, ``fallen`` (B, T) and ``sane`` (B, T): finite, object speed within
    ``physics.max_speed``."""
    b, t = qpos.shape[:2]
    o = info.object_qpos_adr
    carrier_pos, carrier_quat, ee = jax.vmap(jax.vmap(arm_fk(info)))(qpos[..., info.arm_qpos_adr])
    object_quat = qpos[..., o + 3:o + 7]
    com = qpos[..., o:o + 3] + rotate(object_quat, jnp.broadcast_to(scn.object_com[:, None], (b, t, 3)))
    lin_speed = jnp.linalg.norm(qvel[..., info.object_dof_adr:info.object_dof_adr + 3], axis=-1)
    sane = (jnp.all(jnp.isfinite(qpos), axis=-1) & jnp.all(jnp.isfinite(qvel), axis=-1)
            & (lin_speed <= cfg.physics.max_speed))
    return carrier_pos, carrier_quat, ee, com, fallen_mask(scn, com, carrier_pos, carrier_quat), sane


def frame_flags(cfg: SimConfig, scn: Scenario, qpos: jax.Array, qvel: jax.Array):
    """(fallen, sane), each (B,) bool, of B states of one frame, qpos (B, nq) and qvel (B, nv): the
    tests that ``frame_outputs`` applies to every frame (jittable)."""
    info = compile_scene(cfg, cfg.object.families[0])
    *_, fallen, sane = _checks(cfg, info, scn, qpos[:, None], qvel[:, None])
    return fallen[:, 0], sane[:, 0]


def frame_outputs(cfg: SimConfig, scn: Scenario, qpos: jax.Array, qvel: jax.Array,
                  start_frame=0) -> Rollout:
    """Per-frame outputs from the saved states ``qpos`` (B, T, nq) and ``qvel`` (B, T, nv), saved from
    ``start_frame`` on (an int or (B,) ints)."""
    info = compile_scene(cfg, cfg.object.families[0])
    b, t = qpos.shape[:2]
    o = info.object_qpos_adr
    start = jnp.broadcast_to(jnp.asarray(start_frame, jnp.int32), (b,))
    carrier_pos, carrier_quat, ee, com, fallen, sane = _checks(cfg, info, scn, qpos, qvel)
    valid = jnp.all(sane, axis=1)
    frames = start[:, None] + jnp.arange(t)
    return Rollout(
        time=(frames / cfg.physics.frame_rate_hz).astype(jnp.float32),
        joint_pos=qpos[..., info.arm_qpos_adr], joint_vel=qvel[..., info.arm_dof_adr], ee_pos=ee,
        object_pos=qpos[..., o:o + 3], object_quat=qpos[..., o + 3:o + 7], carrier_pos=carrier_pos,
        carrier_quat=carrier_quat, object_com_z=com[..., 2], carrier_com_z=carrier_pos[..., 2],
        qpos=qpos, qvel=qvel, valid=valid, fail_frame=first_fail_frame(fallen, valid, start))
