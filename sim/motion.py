"""Reference joint motion and the emergency-stop model, as pure functions of time.

Everything here is closed-form in ``t``, so a replay can ask for the controls of any step without
integrating from the start, and the e-stop variant differs from the nominal motion only after the stop.
All functions take one scenario (no batch axis); ``jax.vmap`` them over a batch.
"""

from __future__ import annotations

import jax.numpy as jnp
from jax import lax

from prefail_jax.sim.config import JOINT_SPEED_LIMIT, EStopConfig, ServoConfig
from prefail_jax.sim.types import Scenario

NEVER = 1e6  # a stop time that never comes (finite, so every expression stays finite)


def _where(cond, x, y):
    """``jnp.where(cond, x, y)`` as one ``lax.select``: the same values without ``jnp.where``'s nested jit (one
    inner program per use, under every caller's ``vmap`` and the second derivatives that
    ``world.carrier_kinematics`` takes of this module); with ``_clip`` and the arm's kinematics trimmed
    (``world.arm_fk``) a chunk's ``carrier_path`` traces and compiles in 0.8x the time."""
    dtype = jnp.result_type(x, y)
    cond, x, y = jnp.broadcast_arrays(cond, jnp.asarray(x, dtype), jnp.asarray(y, dtype))
    return lax.select(cond, x, y)


def _clip(x, low, high):
    """``jnp.clip`` (max, then min) without its nested jit, as ``_where``."""
    return jnp.minimum(jnp.maximum(x, low), high)


def _trapezoid(tau, length, vmax, amax):
    """Distance and speed along a rest-to-rest trapezoidal (or triangular) profile at time ``tau``."""
    t_acc = jnp.minimum(vmax / amax, jnp.sqrt(length / amax))
    v_peak = amax * t_acc
    duration = _where(t_acc * vmax < length, length / jnp.maximum(v_peak, 1e-12) + t_acc, 2 * t_acc)
    tau = _clip(tau, 0.0, duration)
    cruise_end = duration - t_acc
    pos = _where(
        tau < t_acc, 0.5 * amax * tau**2,
        _where(tau < cruise_end, 0.5 * amax * t_acc**2 + v_peak * (tau - t_acc),
               length - 0.5 * amax * (duration - tau) ** 2))
    vel = _where(tau < t_acc, amax * tau,
                 _where(tau < cruise_end, v_peak, amax * (duration - tau)))
    return _clip(pos, 0.0, length), jnp.maximum(vel, 0.0), duration


def segment_times(scn: Scenario):
    """Start time and duration of every move (after its pause), shape (W - 1,)."""
    delta = scn.waypoints[1:] - scn.waypoints[:-1]
    length = jnp.max(jnp.abs(delta), axis=-1)
    _, _, duration = _trapezoid(0.0, length, scn.speed, scn.accel)
    ends = jnp.cumsum(scn.pauses + duration)
    starts = ends - duration
    return starts, duration


def nominal_reference(scn: Scenario, t):
    """Joint targets (q, qdot), each (..., 6), of the nominal motion at times ``t`` (any shape)."""
    t = jnp.asarray(t)[..., None]  # (..., 1) broadcast against moves
    delta = scn.waypoints[1:] - scn.waypoints[:-1]  # (M, 6)
    length = jnp.max(jnp.abs(delta), axis=-1)  # (M,)
    starts, _ = segment_times(scn)
    pos, vel, _ = _trapezoid(t - starts, length, scn.speed, scn.accel)  # (..., M)
    scale = 1.0 / jnp.maximum(length, 1e-9)
    q = scn.waypoints[0] + jnp.einsum("...m,mj->...j", pos * scale, delta)
    qd = jnp.einsum("...m,mj->...j", vel * scale, delta)
    tilt, tilt_rate = _tilt(scn, t[..., 0])
    q = q.at[..., 3].add(tilt)
    qd = qd.at[..., 3].add(tilt_rate)
    return q, qd


def _tilt(scn: Scenario, t):
    """Panel tilt through wrist_1: a trapezoidal move to the target angle at the tilt speed (with the
    scenario's joint acceleration), then either held or moved back the same way."""
    amplitude = jnp.abs(scn.tilt_angle)
    sign = jnp.sign(scn.tilt_angle)
    tau = t - scn.tilt_start
    up, up_rate, duration = _trapezoid(tau, amplitude, scn.tilt_speed, scn.accel)
    down, down_rate, _ = _trapezoid(tau - duration, amplitude, scn.tilt_speed, scn.accel)
    back = scn.tilt_reverse.astype(up.dtype)
    return sign * (up - back * down), sign * (up_rate - back * down_rate)


def tilt_duration(scn: Scenario):
    """Duration of one tilt move (up, or back down)."""
    return _trapezoid(0.0, jnp.abs(scn.tilt_angle), scn.tilt_speed, scn.accel)[2]


def reference(scn: Scenario, t, stop_time=NEVER, estop: EStopConfig = EStopConfig(), rate=1.0):
    """Joint targets at ``t`` with an e-stop pressed at ``stop_time`` (``NEVER`` for the nominal run).

    ``rate`` is a speed override (the pendant's speed slider; broadcasts against ``t``): the nominal
    path traversed at ``rate`` path seconds per second, ``t`` then being the path time (the phase)
    and the reference velocity scaled by the rate. Closed loops vary it between frames and press no
    e-stop; at rate 1 the targets are the nominal ones exactly.

    E-stop model (UR CB3 manual: a Category 1 stop starts braking within 24 ms): the nominal motion continues for ``estop.latency_s``; then every
    joint's velocity ramps linearly from its value at that instant to zero over ``estop.ramp_s``
    (all joints together, so the flange stops on its path) and the arm holds still; with
    ``estop.ramp_from="max"`` the ramp is the UR's limit from the maximum speed (``EStopConfig``).
    """
    q_nom, qd_nom = nominal_reference(scn, t)
    qd_nom = qd_nom * jnp.asarray(rate, qd_nom.dtype)[..., None]
    brake = jnp.minimum(stop_time + estop.latency_s, NEVER)
    q_b, qd_b = nominal_reference(scn, brake)
    ramp = estop.ramp_s  # "max": a fixed deceleration, the ramp as long as the fastest joint needs
    if estop.ramp_from == "max":
        ramp = ramp * _clip(jnp.max(jnp.abs(qd_b), -1, keepdims=True) / JOINT_SPEED_LIMIT, 1e-3, 1.0)
    tau = _clip(jnp.asarray(t)[..., None] - brake[..., None], 0.0, ramp)
    q_stop = q_b + qd_b * (tau - tau**2 / (2 * ramp))
    qd_stop = qd_b * (1.0 - tau / ramp)
    braking = (jnp.asarray(t) >= brake)[..., None]
    return _where(braking, q_stop, q_nom), _where(braking, qd_stop, qd_nom)


def controls(scn: Scenario, t, stop_time=NEVER, estop: EStopConfig = EStopConfig(), rate=1.0,
             servo: ServoConfig = ServoConfig()):
    """Actuator set-points at ``t``: the affine PD actuators give tau = kp (u - q) - kd qdot, so the
    set-point ``u = q_ref + (kd / kp) qdot_ref`` turns the damping into velocity tracking (gains of
    ``servo``). ``rate``: the speed override of ``reference``."""
    q, qd = reference(scn, t, stop_time, estop, rate)
    return q + jnp.asarray(servo.feed_forward, q.dtype) * qd


def motion_end_time(scn: Scenario):
    """When the last move (and any tilt) has finished."""
    starts, duration = segment_times(scn)
    tilt_end = scn.tilt_start + _where(scn.tilt_reverse, 2.0, 1.0) * tilt_duration(scn)
    return jnp.maximum(starts[-1] + duration[-1], tilt_end)


def stop_end_time(stop_time, estop: EStopConfig = EStopConfig()):
    """When an arm stopped at ``stop_time`` is at rest."""
    return stop_time + estop.latency_s + estop.ramp_s


