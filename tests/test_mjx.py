"""MJX backend against C MuJoCo. MJX on CPU is slow (a minute to compile), so every
test here shares one compiled simulator and one batch of box scenarios (one shape bucket)."""

import jax
import numpy as np
import pytest

from conftest import box_config
from prefail_jax.sim import Simulator, sample_scenarios

N_WORLDS = 32


@pytest.fixture(scope="module")
def cfg():
    # 2 s rollouts: MJX on this CPU runs some hundreds of batched steps per second, and 8 of these 32 worlds fail
    # within 2 s (native). A settle time that makes the runner's chunk 30 frames: the 59 steps of a
    # rollout run as 2 chunks, the 29 of the replay from frame 30 as one.
    return box_config(**{"physics.horizon_s": 2.0, "estop.settle_s": 0.676})


@pytest.fixture(scope="module")
def both(cfg):
    scn = sample_scenarios(jax.random.key(21), cfg, N_WORLDS)
    mjx_sim = Simulator(cfg, "mjx")
    return scn, mjx_sim, mjx_sim.rollout(scn), Simulator(cfg, "native").rollout(scn)


def test_backends_agree_on_outcomes(both):
    scn, _, mjx_r, native_r = both
    assert np.all(mjx_r.valid) and np.all(native_r.valid)
    agree = np.mean(mjx_r.failed == native_r.failed)
    assert agree >= 0.9
    both_failed = mjx_r.failed & native_r.failed
    assert both_failed.sum() >= 5
    gap = np.abs(mjx_r.fail_frame - native_r.fail_frame)[both_failed]
    assert np.median(gap) <= 3


def test_outputs_have_the_same_layout(both):
    _, _, mjx_r, native_r = both
    for name in ("time", "joint_pos", "object_quat", "qpos", "qvel", "fail_frame"):
        assert getattr(mjx_r, name).shape == getattr(native_r, name).shape, name
    np.testing.assert_allclose(mjx_r.time, native_r.time)
    # Before anything can differ much (the first second), the arm follows the same path. float32
    # against float64 physics: measured at most 2.8 mrad (one world whose object's contact pushes back
    # on the arm early; the chunked MJX program rounds differently from the earlier one-scan program).
    np.testing.assert_allclose(mjx_r.joint_pos[:, :30], native_r.joint_pos[:, :30], atol=3.5e-3)


def test_replay_reproduces_t_fail(both, cfg):
    """From the saved state of frame 30 the nominal rollout continues as before. The replay keeps the
    original batch: a different batch size compiles differently, and float32 rounding differences grow
    chaotically near the slipping threshold."""
    scn, mjx_sim, mjx_r, _ = both
    frame = 30
    rep = mjx_sim.replay(scn, mjx_r.state_at(frame), frame, cfg.physics.num_frames - frame)
    later = (mjx_r.fail_frame < 0) | (mjx_r.fail_frame > frame)
    assert (mjx_r.failed & later).sum() >= 3
    np.testing.assert_array_equal(rep.failed[later], mjx_r.failed[later])
    fell = later & mjx_r.failed
    assert np.all(np.abs(rep.fail_frame[fell] - mjx_r.fail_frame[fell]) <= 1)


def test_cpu_compiler_options_keep_mjx_kinematics_exact(cfg):
    """On a CPU every MJX program is compiled with ``mjx_backend.compiler_options()`` (XLA's legacy loop
    emitter; the fusion emitters recompute the arm's chain of rotations per element: 5 ms a world of
    kinematics on the 2-core CPU, 99% of a step). Known answer: the same positions of every body as the
    default emitter gives, and as C MuJoCo's kinematics."""
    import mujoco
    from mujoco import mjx

    from prefail_jax.sim import mjx_backend, world

    opts = mjx_backend.compiler_options()
    # the suite's CPU machines have an XLA with the legacy emitter; a GPU compiles as XLA chooses
    assert opts == (mjx_backend.CPU_OPTIONS if jax.default_backend() == "cpu" else {})
    info = world.compile_scene(cfg, "box")
    model = mjx_backend.put_model(cfg, "box")
    qpos = np.asarray(info.model.qpos0, np.float32).copy()
    qpos[list(info.arm_qpos_adr)] = [0.3, -1.2, 1.1, -0.5, 0.7, 0.2]  # the arm bent at every joint
    data = mjx.make_data(info.model, impl="jax").replace(qpos=qpos)
    kin = lambda d: mjx.kinematics(model, d).xpos
    legacy = np.asarray(jax.jit(kin, compiler_options=opts)(data))
    np.testing.assert_allclose(legacy, np.asarray(jax.jit(kin)(data)), atol=1e-6)
    d = mujoco.MjData(info.model)
    d.qpos[:] = qpos
    mujoco.mj_kinematics(info.model, d)
    np.testing.assert_allclose(legacy, d.xpos, atol=1e-5)


def test_graph_schedule_picks_xla_command_buffer_scheduling():
    """``physics.graph_schedule`` reaches XLA as its command-buffer scheduling option (a GPU's CUDA graphs;
    nothing on a CPU): a value XLA takes, checked by compiling with it, and a bad name refused when the
    config is built."""
    from prefail_jax.sim import SimConfig, mjx_backend
    from prefail_jax.sim.config import ConfigError

    assert mjx_backend.graph_options("lhs") == {}
    concurrent = mjx_backend.graph_options("concurrent")
    assert concurrent == {mjx_backend.GRAPH_OPTION: "CONCURRENT"}
    assert jax.jit(lambda x: x + 1).lower(1.0).compile(compiler_options=concurrent)(1.0) == 2.0
    with pytest.raises(jax.errors.JaxRuntimeError, match="not a valid enum"):  # XLA checks the value
        jax.jit(lambda x: x + 1).lower(1.0).compile(compiler_options={mjx_backend.GRAPH_OPTION: "SIDEWAYS"})
    with pytest.raises(ValueError, match="graph_schedule"):
        mjx_backend.graph_options("sideways")
    with pytest.raises(ConfigError, match=r"physics\.graph_schedule"):
        SimConfig().with_overrides({"physics.graph_schedule": "serial"})
    if jax.default_backend() == "cpu":  # CPU programs take the CPU options whatever the schedule
        assert mjx_backend.compiler_options("concurrent") == mjx_backend.compiler_options("lhs")
    else:
        assert mjx_backend.compiler_options("concurrent") == concurrent
