import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

from prefail_jax.sim import ConfigError, SimConfig, compile_scene, sample_scenarios
from prefail_jax.sim import world
from prefail_jax.sim.config import ServoConfig
from prefail_jax.sim.native import NativeRunner
from prefail_jax.sim.scene import JOINT_NAMES, MIXED, PAIR_OFF
from prefail_jax.sim.shapes import MAX_HULL_VERTICES


@pytest.mark.parametrize("family", SimConfig().object.families)
def test_every_bucket_compiles_with_the_mjx_friendly_settings(family):
    info = compile_scene(SimConfig(), family)
    m = info.model
    assert (m.nq, m.nv, m.nu) == (13, 12, 6)
    assert m.opt.cone == mujoco.mjtCone.mjCONE_PYRAMIDAL
    assert m.opt.solver == mujoco.mjtSolver.mjSOL_NEWTON
    assert m.opt.disableflags & mujoco.mjtDisableBit.mjDSBL_WARMSTART
    assert m.npair == 2 and np.all(m.geom_contype == 0) and np.all(m.geom_conaffinity == 0)
    np.testing.assert_allclose(np.abs(m.actuator_forcerange[:, 1]), ServoConfig().torque_limit)
    assert [m.joint(i).name for i in range(6)] == list(JOINT_NAMES)
    if family != "box":
        assert m.mesh_vertnum[0] <= MAX_HULL_VERTICES
    # The contact time constant is at least twice the physics step.
    assert np.all(m.pair_solref[:, 0] >= 2 * m.opt.timestep)


def _dh_flange(q):
    """UR5 forward kinematics from the published DH table (UR5 CB3 DH parameters, Universal Robots)."""
    d = [0.089159, 0.0, 0.0, 0.10915, 0.09465, 0.0823]
    a = [0.0, -0.425, -0.39225, 0.0, 0.0, 0.0]
    alpha = [np.pi / 2, 0.0, 0.0, np.pi / 2, -np.pi / 2, 0.0]
    t = np.eye(4)
    for i in range(6):
        ct, st, ca, sa = np.cos(q[i]), np.sin(q[i]), np.cos(alpha[i]), np.sin(alpha[i])
        t = t @ np.array([[ct, -st * ca, st * sa, a[i] * ct], [st, ct * ca, -ct * sa, a[i] * st],
                          [0.0, sa, ca, d[i]], [0.0, 0.0, 0.0, 1.0]])
    return t[:3, 3]


def test_ur5_kinematics_match_the_dh_table():
    """The chain built from the ROS offsets reproduces the DH flange position (the ROS base_link is
    the DH base turned by pi about z)."""
    info = compile_scene(SimConfig(), "box")
    d = mujoco.MjData(info.model)
    for q in np.random.default_rng(3).uniform(-3.0, 3.0, (8, 6)):
        d.qpos[:6] = q
        mujoco.mj_kinematics(info.model, d)
        expected = _dh_flange(q) * np.array([-1.0, -1.0, 1.0])
        np.testing.assert_allclose(d.site_xpos[info.ee_site], expected, atol=1e-6)


def test_arm_forward_kinematics_match_mujoco():
    info = compile_scene(SimConfig(), "wedge")
    d = mujoco.MjData(info.model)
    fk = jax.jit(jax.vmap(world.arm_fk(info)))
    q = np.random.default_rng(0).uniform(-3.0, 3.0, (16, 6))
    pos, quat, flange = (np.asarray(x) for x in fk(jnp.asarray(q, jnp.float32)))
    for i in range(16):
        d.qpos[:6] = q[i]
        mujoco.mj_kinematics(info.model, d)
        np.testing.assert_allclose(pos[i], d.xpos[info.carrier_body], atol=2e-6)
        np.testing.assert_allclose(np.abs(quat[i] @ d.xquat[info.carrier_body]), 1.0, atol=2e-6)
        np.testing.assert_allclose(flange[i], d.site_xpos[info.ee_site], atol=2e-6)


def test_carrier_kinematics_match_finite_differences_of_mujoco():
    """Specific force and angular velocity of the carrier along the reference path equal central
    differences of C MuJoCo's carrier pose (10 ms steps: the float32 path allows no finer ones; the
    times lie clear of the trapezoids' corners); at rest it feels gravity alone (|f| = 1 g),
    and 0.35 s after an e-stop the arm has stopped (no rotation)."""
    from prefail_jax.sim.motion import reference

    cfg = SimConfig()
    info = compile_scene(cfg, "box")
    d = mujoco.MjData(info.model)
    scn = jax.tree.map(lambda x: np.asarray(x)[0], sample_scenarios(jax.random.key(4), cfg, 1))
    kinematics = jax.jit(lambda t, stop: world.carrier_kinematics(cfg, scn, t, stop_time=stop))  # one compile
    times = np.array([0.9, 1.37, 1.8, 2.61, 3.33, 0.0])
    force, omega = (np.asarray(x) for x in kinematics(times, 1e6))

    def carrier_pose(t):
        q, _ = reference(scn, np.float32(t))
        d.qpos[:6] = np.asarray(q, np.float64)
        mujoco.mj_kinematics(info.model, d)
        return d.xpos[info.carrier_body].copy(), d.xmat[info.carrier_body].reshape(3, 3).copy()

    h = 1e-2
    for i, t in enumerate(times[:-1]):
        (p0, r0), (p1, r1), (pm, rm) = carrier_pose(t), carrier_pose(t + h), carrier_pose(t - h)
        acc = (p1 - 2 * p0 + pm) / h**2
        np.testing.assert_allclose(force[i], r0.T @ (acc + [0, 0, world.GRAVITY]) / world.GRAVITY, atol=2e-3)
        spin = r0.T @ (r1 - rm) / (2 * h)  # skew(omega) in the carrier frame
        np.testing.assert_allclose(omega[i], [spin[2, 1], spin[0, 2], spin[1, 0]], atol=2e-3)
    assert np.abs(force).max() > 0.05 and np.abs(omega).max() > 0.1  # the path moves at these times
    np.testing.assert_allclose(np.linalg.norm(force[-1]), 1.0, atol=1e-5)  # t = 0: at rest
    np.testing.assert_allclose(omega[-1], 0.0, atol=1e-6)
    _, stopped = kinematics(np.full(6, 2.0 + 0.35), 2.0)
    np.testing.assert_allclose(np.asarray(stopped), 0.0, atol=1e-5)


def test_carrier_force_from_logged_joints_matches_the_reference_paths():
    """A recording's carrier force (``carrier_force``, from joint angles and speeds logged at 125 Hz with
    jittered stamps) equals ``carrier_kinematics``'s exact force of the same reference path: within 0.01 g
    at the median, and within 0.1 g everywhere but the samples next to a trapezoid's corner (where the
    acceleration jumps and one sample interval smooths it). Bad stamps are refused."""
    from prefail_jax.sim.motion import reference

    cfg = SimConfig()
    scn = jax.tree.map(lambda x: np.asarray(x)[0], sample_scenarios(jax.random.key(4), cfg, 1))
    stamps = np.arange(0.0, 4.0, 1 / 125) + np.random.default_rng(0).normal(0.0, 4e-4, 500)
    q, qd = (np.asarray(x) for x in reference(scn, np.float32(stamps)))
    force = world.carrier_force(cfg, stamps, q, qd)
    exact = np.asarray(world.carrier_kinematics(cfg, scn, np.float32(stamps))[0])
    err = np.linalg.norm(force - exact, axis=1)
    assert np.abs(exact[:, :2]).max() > 0.3  # the path pushes the carrier sideways
    assert np.median(err) < 0.01 and np.mean(err < 0.1) > 0.95, (np.median(err), np.mean(err < 0.1))
    with pytest.raises(ValueError, match="increase strictly"):
        world.carrier_force(cfg, stamps[::-1], q, qd)
    with pytest.raises(ValueError, match=r"\(J, 6\)"):
        world.carrier_force(cfg, stamps, q[:10], qd)


def test_carried_velocity_is_mujocos_rigid_motion_of_the_carrier():
    """Oracle: for random arm states, the velocity ``carried_velocity`` gives a point fixed to the carrier is
    C MuJoCo's (``mj_jac`` of that point on the carrier body times qvel), and the angular velocity in a
    frame is the carrier's (``mj_objectVelocity``) turned into it; bad shapes are refused."""
    cfg = SimConfig()
    info = compile_scene(cfg, cfg.object.families[0])
    m, d = info.model, mujoco.MjData(info.model)
    rng = np.random.default_rng(3)
    q, qd = rng.uniform(-2.0, 2.0, (5, 6)), rng.uniform(-3.0, 3.0, (5, 6))
    point, quat = rng.uniform(-0.5, 0.5, (5, 3)), rng.normal(size=(5, 4))
    quat /= np.linalg.norm(quat, axis=1, keepdims=True)
    got = world.carried_velocity(cfg, q, qd, point, quat)
    for i in range(5):
        d.qpos[:], d.qvel[:] = 0.0, 0.0
        d.qpos[info.arm_qpos_adr], d.qvel[info.arm_dof_adr] = q[i], qd[i]
        mujoco.mj_forward(m, d)
        jacp, spin = np.zeros((3, m.nv)), np.zeros(6)
        mujoco.mj_jac(m, d, jacp, None, point[i], info.carrier_body)
        mujoco.mj_objectVelocity(m, d, mujoco.mjtObj.mjOBJ_BODY, info.carrier_body, spin, 0)
        body = np.zeros(3)
        mujoco.mju_rotVecQuat(body, spin[:3], quat[i] * [1, -1, -1, -1])
        np.testing.assert_allclose(got[i, :3], jacp @ d.qvel, rtol=1e-4, atol=1e-4)
        np.testing.assert_allclose(got[i, 3:], body, rtol=1e-4, atol=1e-4)
    assert np.abs(got).max() > 1.0  # the states move the carrier
    with pytest.raises(ValueError, match=r"point \(J, 3\)"):
        world.carried_velocity(cfg, q, qd, point[:, :2], quat)


def test_coulomb_slide_known_answers():
    """A point mass on the carrier: pushed harder than friction holds it slides at (|f| - mu f_z) g, held
    it stays, and a slide on a level carrier at rest stops after v^2 / (2 mu g) (within a step)."""
    k, dt = 30, 1 / 30
    push = jnp.tile(jnp.array([0.5, 0.0, 1.0]), (k, 1))  # 0.5 g sideways, 1 g into the panel
    path, sliding = world.coulomb_slide(push, jnp.zeros(2), jnp.zeros(2), jnp.float32(0.3), dt)
    np.testing.assert_allclose(path[-1], [-0.5 * 0.2 * world.GRAVITY * (k * dt) ** 2, 0.0], rtol=1e-4, atol=1e-6)
    assert bool(jnp.all(sliding))
    path, sliding = world.coulomb_slide(push, jnp.array([0.01, 0.02]), jnp.zeros(2), jnp.float32(0.6), dt)
    np.testing.assert_allclose(path, np.tile([0.01, 0.02], (k, 1)), atol=1e-7)
    assert not bool(jnp.any(sliding))
    level = jnp.tile(jnp.array([0.0, 0.0, 1.0]), (k, 1))
    path, sliding = world.coulomb_slide(level, jnp.zeros(2), jnp.array([0.0, -0.5]), jnp.float32(0.5), dt)
    stop = 0.25 / (2 * 0.5 * world.GRAVITY)
    assert abs(float(path[-1, 1]) + stop) < 0.5 * 0.5 * dt and float(path[-1, 0]) == 0.0
    assert int(sliding.sum()) == int(np.ceil(0.5 / (0.5 * world.GRAVITY) / dt))  # then at rest
    np.testing.assert_allclose(path[-1], path[-5], atol=1e-9)


def test_per_world_fields_match_what_mujoco_derives():
    """The derived quantities we write per world equal MuJoCo's own (mj_setConst) for that world."""
    cfg = SimConfig()
    scn = jax.tree.map(np.asarray, sample_scenarios(jax.random.key(1), cfg, 12))
    for i in range(12):
        info = compile_scene(cfg, cfg.object.families[scn.bucket[i]])
        ours = world.world_model(info, scn, cfg, i)
        ref = world.world_model(info, scn, cfg, i)
        mujoco.mj_setConst(ref, mujoco.MjData(ref))
        np.testing.assert_allclose(ours.dof_M0, ref.dof_M0, rtol=1e-5)
        np.testing.assert_allclose(ours.body_subtreemass[1:], ref.body_subtreemass[1:], rtol=1e-6)
        np.testing.assert_allclose(ours.body_invweight0, ref.body_invweight0, rtol=1e-4)
        assert ours.body_mass[info.object_body] == pytest.approx(float(scn.object_mass[i]))
        mu = np.sqrt(scn.object_friction[i] * scn.panel_friction[i])
        assert ours.pair_friction[info.pair_object_carrier, 0] == pytest.approx(mu, rel=1e-6)


def test_reset_rests_the_object_on_the_panel():
    cfg = SimConfig()
    scn = sample_scenarios(jax.random.key(2), cfg, 12)
    state = world.reset_state(cfg, scn)
    host = jax.tree.map(np.asarray, scn)
    for i in range(12):
        info = compile_scene(cfg, cfg.object.families[host.bucket[i]])
        m = world.world_model(info, host, cfg, i)
        d = mujoco.MjData(m)
        d.qpos[:] = np.asarray(state.qpos[i])
        mujoco.mj_forward(m, d)
        # Just above the panel: no contact yet, and within a millimetre of touching it.
        assert d.ncon == 0
        dist = mujoco.mj_geomDistance(m, d, info.object_geom, info.carrier_geom, 0.01, None)
        assert 0.0 < dist < 1e-3


def test_the_unloaded_carrier_lags_its_plan_but_does_not_shake():
    """benchmarks/carrier_truth.py's true force (MuJoCo's own accelerations at every physics step) on a
    carrier without its object: at rest it is gravity alone, as planned; in motion the PD servo (no
    acceleration feed-forward) lags the reference path's specific force (``carrier_kinematics``, what
    carrier_plan and slide read) by a slow error of a few tenths of a g at the trapezoids' corners, while
    its fast part stays small: a shaking carrier is the object's doing (README, experiment log row 35)."""
    from benchmarks.carrier_truth import split_error, true_forces

    cfg = SimConfig()
    scn = jax.tree.map(np.asarray, sample_scenarios(jax.random.key(4), cfg, 1))
    true = true_forces(cfg, "box", scn, 75, remove_object=True)[0]
    t = (np.arange(true.shape[0]) + 1) * cfg.physics.timestep
    ref = np.asarray(world.carrier_kinematics(cfg, jax.tree.map(lambda x: x[0], scn), jnp.asarray(t, jnp.float32))[0])
    rest = slice(60, 150)  # 0.12-0.29 s, before the first move
    np.testing.assert_allclose(np.linalg.norm(true[rest], axis=1), 1.0, atol=5e-3)
    np.testing.assert_allclose(true[rest], ref[rest], atol=5e-3)
    slow, fast = split_error(true, ref)
    assert np.linalg.norm(ref[:, :2], axis=1).max() > 0.3  # the path moves
    assert 0.2 < np.percentile(slow, 99) < 0.8 and np.median(slow) < 0.25
    assert np.percentile(fast, 99) < 0.1


def test_servo_config_reaches_the_compiled_model_and_bad_gains_are_refused():
    kp, kd = (1000.0, 1000.0, 1000.0, 250.0, 250.0, 250.0), (100.0,) * 3 + (20.0,) * 3
    cfg = SimConfig().with_overrides({"servo.kp": list(kp), "servo.kd": list(kd), "servo.armature": [0.3] * 6})
    m = compile_scene(cfg, "box").model
    np.testing.assert_allclose(m.actuator_gainprm[:, 0], kp)
    np.testing.assert_allclose(m.actuator_biasprm[:, 1:3], -np.stack([kp, kd], 1))
    np.testing.assert_allclose(m.dof_armature[:6], 0.3)
    default = compile_scene(SimConfig(), "box").model
    np.testing.assert_allclose(default.actuator_gainprm[:, 0], [2000.0] * 3 + [500.0] * 3)
    np.testing.assert_allclose(default.dof_armature[:6], [0.5] * 3 + [0.2] * 3)
    assert SimConfig.from_dict(cfg.to_dict()) == cfg
    with pytest.raises(ConfigError, match="servo.kp: expected six"):
        SimConfig().with_overrides(["servo.kp=[1, 2, 3]"])
    with pytest.raises(ConfigError, match=r"servo.kd\[2\]"):
        SimConfig().with_overrides(["servo.kd=[1, 1, -1, 1, 1, 1]"])


def test_mixed_scene_holds_each_family_as_its_own_scene_does():
    """One object geom per family, placed as in that family's scene, each with its own two pairs; a
    world's pairs of the other families get the off margin, its own the compiled one (known answers)."""
    cfg = SimConfig().with_families(["box", "cylinder", "wedge"])
    mixed = compile_scene(cfg, MIXED)
    assert (mixed.nq, mixed.nv, mixed.model.npair) == (13, 12, 6) and len(mixed.bucket_geoms) == 3
    for k, family in enumerate(cfg.object.families):
        own, g = compile_scene(cfg, family), mixed.bucket_geoms[k]
        for field in ("geom_type", "geom_pos", "geom_quat", "geom_size", "geom_rbound"):
            np.testing.assert_allclose(getattr(mixed.model, field)[g], getattr(own.model, field)[own.object_geom])
        geoms = {frozenset((int(mixed.model.pair_geom1[p]), int(mixed.model.pair_geom2[p]))) for p in mixed.bucket_pairs[k]}
        assert geoms == {frozenset((g, mixed.carrier_geom)), frozenset((g, mixed.floor_geom))}
    scn = jax.tree.map(np.asarray, sample_scenarios(jax.random.key(4), cfg, 24))
    margins = {}
    for name, index, values in world.physics_updates(mixed, scn, cfg):
        if name == "pair_margin":
            margins[index[0]] = values
    for k, (carrier, floor) in enumerate(mixed.bucket_pairs):
        expected = np.where(scn.bucket == k, 0.0, PAIR_OFF)
        np.testing.assert_array_equal(margins[carrier], expected)
        np.testing.assert_array_equal(margins[floor], expected)
    with pytest.raises(ValueError, match="MIXED"):
        NativeRunner(cfg, nthread=1).run_bucket(MIXED, scn, world.reset_states(cfg, scn), np.zeros(24, int), 2,
                                                np.full(24, np.inf))


def test_mixed_scene_forces_equal_each_buckets_own_on_mjx():
    """Oracle: on MJX the mixed scene's contact forces on the object are its bucket's own scene's, in
    worlds pressed into the panel where the other families' geoms overlap it too (their contacts are off)."""
    from mujoco import mjx

    from prefail_jax.sim import Simulator
    from prefail_jax.sim.mjx_backend import batched_model, put_model

    cfg = SimConfig().with_families(["box", "cylinder"]).with_overrides({"physics.horizon_s": 0.5})
    scn = sample_scenarios(jax.random.key(6), cfg, 8)
    cyl = scn.take(np.flatnonzero(np.asarray(scn.bucket) == 1))
    roll = Simulator(cfg, "native").rollout(cyl)  # frame 5: resting on the panel, in contact
    qpos, qvel = jnp.asarray(roll.qpos[:, 5], jnp.float32), jnp.asarray(roll.qvel[:, 5], jnp.float32)

    def forces(family):
        model = put_model(cfg, family)
        batched, in_axes = batched_model(cfg, family, model, cyl)
        d0 = mjx.make_data(model)
        fwd = jax.vmap(lambda m, q, v: mjx.forward(m, d0.replace(qpos=q, qvel=v)).qfrc_constraint,
                       in_axes=(in_axes, 0, 0))
        return np.asarray(jax.jit(fwd)(batched, qpos, qvel))[:, 6:]

    own, mixed = forces("cylinder"), forces(MIXED)
    assert np.abs(own).max() > 0.1  # the panel holds the object up
    np.testing.assert_allclose(mixed, own, rtol=1e-4, atol=1e-4)


def test_rotate_on_host_arrays_repeats_jax_bit_for_bit():
    """``world.rotate`` / ``in_frame`` take NumPy inputs through float32 NumPy (no dispatch per operation) and give
    what the JAX path gives to the bit, float64 inputs computed in float32 as JAX does; a quarter turn about z
    takes x to y (known answer); inside ``jit`` the JAX path runs."""
    rng = np.random.default_rng(0)
    q = rng.normal(size=(64, 4))
    q /= np.linalg.norm(q, axis=-1, keepdims=True)
    v, origin = rng.normal(size=(64, 3)), rng.normal(size=(64, 3))
    on_host = np.asarray(world.rotate(q, v))
    assert on_host.dtype == np.float32
    as_jax = lambda *arrays: [jnp.asarray(a, jnp.float32) for a in arrays]
    np.testing.assert_array_equal(on_host, np.asarray(world.rotate(*as_jax(q, v))))
    np.testing.assert_array_equal(np.asarray(world.in_frame(q, origin, v)),
                                  np.asarray(world.in_frame(*as_jax(q, origin, v))))
    quarter = np.array([np.cos(np.pi / 4), 0.0, 0.0, np.sin(np.pi / 4)])
    np.testing.assert_allclose(np.asarray(world.rotate(quarter, np.array([1.0, 0.0, 0.0]))), [0.0, 1.0, 0.0], atol=1e-7)
    jitted = jax.jit(world.rotate)(*as_jax(q, v))
    np.testing.assert_allclose(np.asarray(jitted), on_host, atol=1e-6)
