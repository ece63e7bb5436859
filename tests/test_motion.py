import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from prefail_jax.sim import EStopConfig, SimConfig, sample_scenarios
from prefail_jax.sim.config import ServoConfig
from prefail_jax.sim import motion

CFG = SimConfig()
T = jnp.arange(0.0, CFG.physics.horizon_s, CFG.physics.timestep)


@pytest.fixture(scope="module")
def scenarios():
    return sample_scenarios(jax.random.key(5), CFG, 32)


def test_reference_starts_at_the_first_waypoint_and_ends_at_the_last(scenarios):
    q, qd = jax.vmap(lambda s: motion.reference(s, jnp.array([0.0, 1e3])))(scenarios)
    wp = np.asarray(scenarios.waypoints)
    np.testing.assert_allclose(q[:, 0], wp[:, 0], atol=1e-5)
    end = wp[:, -1].copy()
    end[:, 3] += np.where(np.asarray(scenarios.tilt_reverse), 0.0, np.asarray(scenarios.tilt_angle))
    np.testing.assert_allclose(q[:, 1], end, atol=1e-4)
    np.testing.assert_allclose(qd, 0.0, atol=1e-6)


def test_velocity_is_the_derivative_and_respects_the_limits(scenarios):
    q, qd = jax.vmap(lambda s: motion.reference(s, T))(scenarios)
    q, qd = np.asarray(q, np.float64), np.asarray(qd, np.float64)
    dt = CFG.physics.timestep
    numeric = np.diff(q, axis=1) / dt
    mean = 0.5 * (qd[:, 1:] + qd[:, :-1])
    # The profile's acceleration bounds the mismatch of the trapezoid rule per step.
    accel = np.asarray(scenarios.accel)[:, None, None]
    assert np.all(np.abs(numeric - mean) <= 2 * accel * dt + 1e-3)
    speed = np.asarray(scenarios.speed)[:, None]
    # Joints other than wrist_1 (which also carries the tilt) stay within the scenario's speed.
    others = [0, 1, 2, 4, 5]
    assert np.all(np.abs(qd[..., others]).max(axis=-1) <= speed + 1e-4)
    assert np.abs(qd).max() <= 2 * math.pi


def test_estop_follows_nominal_then_ramps_to_rest(scenarios):
    es = EStopConfig(latency_s=0.024, ramp_s=0.3)
    stop = 1.2
    q0, qd0 = jax.vmap(lambda s: motion.reference(s, T, motion.NEVER, es))(scenarios)
    q1, qd1 = jax.vmap(lambda s: motion.reference(s, T, stop, es))(scenarios)
    t = np.asarray(T)
    before = t < stop + es.latency_s
    np.testing.assert_array_equal(np.asarray(q0)[:, before], np.asarray(q1)[:, before])
    after = t >= stop + es.latency_s + es.ramp_s
    np.testing.assert_allclose(np.asarray(qd1)[:, after], 0.0, atol=1e-6)
    assert np.ptp(np.asarray(q1)[:, after], axis=1).max() < 1e-6
    # Linear ramp: halfway through, every joint runs at half its speed at the brake instant.
    brake = stop + es.latency_s
    _, qd_brake = jax.vmap(lambda s: motion.nominal_reference(s, brake))(scenarios)
    _, qd_half = jax.vmap(lambda s: motion.reference(s, brake + es.ramp_s / 2, stop, es))(scenarios)
    np.testing.assert_allclose(np.asarray(qd_half), 0.5 * np.asarray(qd_brake), atol=1e-5)


def test_estop_from_the_maximum_speed_is_a_fixed_deceleration(scenarios):
    """``ramp_from="max"`` (the UR's monitored limit): every joint decelerates at most pi / ramp_s and the
    fastest exactly so; the arm is at rest after ramp_s * max |qd| / pi; a slower arm stops sooner than
    under the ramp from the current speed, on the same path."""
    es = EStopConfig(latency_s=0.024, ramp_s=0.5, ramp_from="max")
    stop = 1.2
    brake = stop + es.latency_s
    _, qd_brake = jax.vmap(lambda s: motion.nominal_reference(s, brake))(scenarios)
    peak = np.abs(np.asarray(qd_brake)).max(-1)
    duration = es.ramp_s * peak / math.pi
    moving = peak > 0.3
    dt = 1e-3
    _, qd_a = jax.vmap(lambda s: motion.reference(s, brake + dt, stop, es))(scenarios)
    decel = np.abs(np.asarray(qd_brake) - np.asarray(qd_a)).max(-1) / dt
    np.testing.assert_allclose(decel[moving], math.pi / es.ramp_s, rtol=2e-3)
    _, qd_end = jax.vmap(lambda s, d: motion.reference(s, brake + d + 1e-3, stop, es))(scenarios, duration)
    np.testing.assert_allclose(np.asarray(qd_end), 0.0, atol=1e-5)
    _, qd_cur = jax.vmap(lambda s, d: motion.reference(s, brake + 0.9 * d, stop, EStopConfig(ramp_s=0.5)))(
        scenarios, duration)
    assert np.all(np.abs(np.asarray(qd_cur)).max(-1)[moving] > 1e-3)  # the current-speed ramp still moves
    q_cur, _ = jax.vmap(lambda s: motion.reference(s, 4.0, stop, EStopConfig(ramp_s=0.5)))(scenarios)
    q_max, _ = jax.vmap(lambda s: motion.reference(s, 4.0, stop, es))(scenarios)
    travel = lambda q: np.abs(np.asarray(q) - np.asarray(jax.vmap(lambda s: motion.nominal_reference(s, brake))(
        scenarios)[0])).max(-1)
    np.testing.assert_allclose(travel(q_max)[moving], (peak * duration / 2)[moving], rtol=1e-3)
    assert np.all(travel(q_max)[moving] < travel(q_cur)[moving])


def test_controls_add_velocity_feed_forward(scenarios):
    s = jax.tree.map(lambda x: x[0], scenarios)
    q, qd = motion.reference(s, 1.0)
    kd_over_kp = np.array([0.1, 0.1, 0.1, 0.08, 0.08, 0.08])  # 200 / 2000 and 40 / 500
    np.testing.assert_allclose(motion.controls(s, 1.0), q + kd_over_kp * qd, rtol=1e-6)
    servo = ServoConfig(kd=(400.0,) * 6)
    np.testing.assert_allclose(motion.controls(s, 1.0, servo=servo),
                               q + np.array([0.2, 0.2, 0.2, 0.8, 0.8, 0.8]) * qd, rtol=1e-6)
