"""C MuJoCo backend: physics sanity, tracking, determinism and bit-exact replays."""

import copy
import math

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

from prefail_jax.sim import SimConfig, Simulator, compile_scene, motion, sample_scenarios
from prefail_jax.sim import world
from prefail_jax.sim.config import ServoConfig
from prefail_jax.sim.scene import HOME_QPOS

SERVO = ServoConfig()

TRACKING_TOLERANCE = 0.03  # rad: documented worst-case joint tracking error at full speed (README)


def _model_with_box(half, mass=0.5, mu=0.6):
    info = compile_scene(SimConfig(), "box")
    m = copy.copy(info.model)
    m.geom_size[info.object_geom] = half
    inertia = mass / 3.0 * np.array([half[1] ** 2 + half[2] ** 2, half[0] ** 2 + half[2] ** 2,
                                     half[0] ** 2 + half[1] ** 2])
    m.body_mass[info.object_body] = mass
    m.body_inertia[info.object_body] = inertia
    m.body_ipos[info.object_body] = 0.0
    m.pair_friction[info.pair_object_carrier, :2] = mu
    mujoco.mj_setConst(m, mujoco.MjData(m))
    return info, m


def _place_on_panel(info, m, d, q, half):
    d.qpos[:6] = q
    mujoco.mj_kinematics(m, d)
    d.qpos[6:9] = d.xpos[info.carrier_body] + np.array([0, 0, SimConfig().panel.thickness / 2 + half[2] + 1e-4])
    d.qpos[9:13] = d.xquat[info.carrier_body]
    d.qvel[:] = 0


LEVEL_Q = np.array([0.0, -1.2, 1.5, -math.pi / 2 + 1.2 - 1.5, math.pi / 2, 0.0])


def test_home_pose_holds_under_gravity():
    info, m = _model_with_box([0.03] * 3)
    d = mujoco.MjData(m)
    d.qpos[:6] = HOME_QPOS
    d.qpos[6:9] = [1.5, 1.5, 0.05]  # object out of the way, on the floor
    mujoco.mj_kinematics(m, d)
    target = d.site_xpos[info.ee_site].copy()
    worst = 0.0
    for _ in range(int(2.0 / m.opt.timestep)):
        d.ctrl[:] = HOME_QPOS
        mujoco.mj_step(m, d)
        worst = max(worst, np.linalg.norm(d.site_xpos[info.ee_site] - target))
    assert worst < 0.005


def test_object_at_rest_on_a_still_level_carrier_barely_creeps():
    half = [0.04, 0.03, 0.025]
    info, m = _model_with_box(half)
    d = mujoco.MjData(m)
    _place_on_panel(info, m, d, LEVEL_Q, half)
    steps = int(1.0 / m.opt.timestep)
    rel = []
    for k in range(3 * steps):
        d.ctrl[:] = LEVEL_Q
        mujoco.mj_step(m, d)
        if k in (steps, 3 * steps - 1):
            rel.append(d.qpos[6:9] - d.xpos[info.carrier_body])
    creep = np.linalg.norm(rel[1] - rel[0]) / 2.0  # m/s over the last two seconds
    assert creep < 1e-4


@pytest.mark.parametrize("mu", [0.3, 0.6])
def test_sliding_starts_near_mu_g(mu):
    """The pan joint's acceleration ramps up slowly; the object slips once the carrier's horizontal
    acceleration reaches about mu g (within 20%)."""
    half = [0.04, 0.04, 0.015]  # flat: tipping would need about 2.7 g
    info, m = _model_with_box(half, mu=mu)
    d = mujoco.MjData(m)
    _place_on_panel(info, m, d, LEVEL_Q, half)
    dt = m.opt.timestep
    jerk = 12.0  # rad/s^3 on the pan joint
    q, qd, qdd = LEVEL_Q.copy(), np.zeros(6), np.zeros(6)
    positions, slips = [], []
    for k in range(int(1.5 / dt)):
        t = k * dt
        qdd[0] = jerk * max(t - 0.2, 0.0)
        qd = qd + qdd * dt
        q = q + qd * dt
        d.ctrl[:] = q + np.asarray(SERVO.feed_forward) * qd
        mujoco.mj_step(m, d)
        positions.append(d.xpos[info.carrier_body].copy())
        rot = d.xmat[info.carrier_body].reshape(3, 3)
        slips.append(rot.T @ (d.qpos[6:9] - d.xpos[info.carrier_body]))
    positions, slips = np.array(positions), np.array(slips)
    accel = np.linalg.norm(np.diff(positions[:, :2], 2, axis=0), axis=1) / dt**2
    # Regularised friction creeps by a few mm/s under load; sliding is the slip speed passing 5 cm/s.
    slip = np.linalg.norm(slips[:, :2] - slips[int(0.2 / dt), :2], axis=1)
    speed = np.diff(slip) / dt
    onset = int(np.argmax(speed > 0.05))
    assert onset > 0, "the object never slipped"
    a_onset = accel[onset - 5]
    assert a_onset == pytest.approx(mu * 9.81, rel=0.2)


def test_arm_tracks_its_reference(native_batch, default_cfg):
    scn, rollout = native_batch
    q_ref, _ = jax.vmap(lambda s: motion.reference(s, jnp.asarray(rollout.time[0])))(scn)
    err = np.abs(np.asarray(rollout.joint_pos) - np.asarray(q_ref))
    assert err.max() < TRACKING_TOLERANCE
    assert np.median(err) < 0.003


def test_rollout_outputs_are_consistent(native_batch, default_cfg):
    scn, r = native_batch
    b, t = r.time.shape
    assert t == default_cfg.physics.num_frames
    np.testing.assert_allclose(r.time[0, 1] - r.time[0, 0], 1 / 30, rtol=1e-5)
    assert r.qpos.dtype == np.float64 and r.qpos.shape == (b, t, 13)
    assert np.all(r.valid)
    # Objects start on the carrier; failures are the first frames with the object's COM below the
    # carrier's and off the panel (outside its footprint or below its plane, in the panel frame).
    assert np.all(r.object_com_z[:, 0] > r.carrier_com_z[:, 0])
    com = r.object_pos + _rotate(r.object_quat, np.broadcast_to(np.asarray(scn.object_com)[:, None], r.object_pos.shape))
    conj = r.carrier_quat * np.array([1.0, -1.0, -1.0, -1.0])
    local = _rotate(conj, com - r.carrier_pos)
    half = np.asarray(scn.panel_half_size)[:, None]
    off = np.any(np.abs(local[..., :2]) > half, axis=-1) | (local[..., 2] < 0)
    np.testing.assert_allclose(com[..., 2], r.object_com_z, atol=1e-5)
    fallen = (r.object_com_z < r.carrier_com_z) & off
    for i in range(b):
        expected = int(np.argmax(fallen[i])) if fallen[i].any() else -1
        assert r.fail_frame[i] == expected
    assert 0.1 <= r.failed.mean() <= 0.8


def _rotate(q, v):
    """Rotates v (..., 3) by unit quaternions q (..., 4), wxyz (NumPy, independent of the package)."""
    w, u = q[..., :1], q[..., 1:]
    return v * (w**2 - np.sum(u * u, -1, keepdims=True)) + 2 * u * np.sum(u * v, -1, keepdims=True) \
        + 2 * w * np.cross(u, v)


def test_same_key_gives_the_same_rollout(default_cfg, native_batch):
    scn, first = native_batch
    again = Simulator(default_cfg, "native", nthread=1).rollout(
        sample_scenarios(jax.random.key(11), default_cfg, 24))
    np.testing.assert_array_equal(first.qpos, again.qpos)
    np.testing.assert_array_equal(first.fail_frame, again.fail_frame)


def test_a_world_rolls_out_the_same_alone_and_in_its_batch(native_batch, native_sim):
    """Re-simulating one scenario of a dataset must reproduce it: nothing may depend on the batch (the
    reset states once differed in the last bit between batch sizes, and chaotic rollouts then parted)."""
    scn, batch = native_batch
    for rows in (np.array([5]), np.array([2, 17, 9])):
        alone = native_sim.rollout(scn.take(rows))
        np.testing.assert_array_equal(alone.qpos, batch.qpos[rows])
        np.testing.assert_array_equal(alone.fail_frame, batch.fail_frame[rows])
    reset = world.reset_states(native_sim.cfg, scn)
    np.testing.assert_array_equal(world.reset_states(native_sim.cfg, scn.take(np.array([7]))).qpos, reset.qpos[7:8])


@pytest.mark.parametrize("frame", [1, 40, 97])
def test_replay_from_a_saved_frame_is_bit_exact(native_batch, native_sim, frame):
    scn, r = native_batch
    n = r.time.shape[1] - frame
    replay = native_sim.replay(scn, r.state_at(frame), frame, n)
    np.testing.assert_array_equal(replay.qpos, r.qpos[:, frame:])
    np.testing.assert_array_equal(replay.qvel, r.qvel[:, frame:])
    later = (r.fail_frame < 0) | (r.fail_frame >= frame)  # earlier falls are already down at `frame`
    np.testing.assert_array_equal(replay.fail_frame[later], r.fail_frame[later])
    assert np.all(replay.fail_frame[~later] == frame)


def test_estop_replay_stops_the_arm(native_batch, native_sim, default_cfg):
    scn, r = native_batch
    frame = 30
    stop = np.full(scn.batch_size, frame / default_cfg.physics.frame_rate_hz)
    rep = native_sim.replay(scn, r.state_at(frame), frame, 60, stop_time=stop)
    es = default_cfg.estop
    rest = int(np.ceil((es.latency_s + es.ramp_s + 0.3) * default_cfg.physics.frame_rate_hz))
    assert np.abs(rep.joint_vel[:, rest:]).max() < 0.05


def test_nan_rollouts_are_invalid_not_failed(default_cfg):
    scn = sample_scenarios(jax.random.key(0), default_cfg, 3)
    state = world.reset_state(default_cfg, scn)
    qpos = np.repeat(np.asarray(state.qpos)[:, None], 4, axis=1)
    qvel = np.zeros(qpos.shape[:2] + (12,))
    qpos[0, 2:, 8] = np.nan          # NaN
    qvel[1, 1, 6] = 25.0              # object faster than 10 m/s
    qpos[2, 3, 8] = -1.0              # a plain fall
    out = world.frame_outputs(default_cfg, scn, jnp.asarray(qpos), jnp.asarray(qvel))
    assert list(np.asarray(out.valid)) == [False, False, True]
    assert list(np.asarray(out.fail_frame)) == [-1, -1, 3]
