"""Closed loops in simulation (issue 15): the e-stop and speed policies, the predictor in the loop, and
the conformal alarm threshold."""

import dataclasses
import shutil
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from conftest import box_config
from prefail_jax.evaluation import closed_loop as cl
from prefail_jax.evaluation import predict_dataset
from prefail_jax.perception.features import extract_features, load_features
from prefail_jax.labeling import DatasetConfig, LabelConfig, Labeler, generate_dataset, load_dataset
from prefail_jax.labeling.dataset import SPLITS
from prefail_jax.evaluation.metrics import conformal_threshold
from prefail_jax.model.config import ModelConfig, RunConfig
from prefail_jax.model.network import init_variables
from prefail_jax.predictor import Checkpoint
from prefail_jax.sim import Simulator, sample_scenarios
from prefail_jax.sim.motion import motion_end_time

TINY = DatasetConfig(num_trajectories=12, box_fraction=0.25, seed=5, shard_size=12)
STATE_INPUTS = ("motion", "rel_pose", "plan", "carrier_plan", "slip_bound", "seen_place", "seen_slide",
                "seen_slide_range", "object_state", "ee_pos", "joint_pos", "joint_vel", "past_risk")


@pytest.fixture(scope="module")
def sim():
    return Simulator(TINY.sim_config(), "native")


@pytest.fixture(scope="module")
def dataset(tmp_path_factory, sim):
    out = tmp_path_factory.mktemp("loop") / "tiny"
    data, _ = generate_dataset(out, TINY, LabelConfig(), sim=sim, progress=False)
    extract_features(out, images=False, progress=False)
    return load_dataset(out)


def _untrained(cfg: ModelConfig, data, features, key) -> Checkpoint:
    """A checkpoint of an untrained network of ``cfg`` for ``data``'s images and motion reference."""
    return Checkpoint(variables=init_variables(cfg, 16, key), config=RunConfig(model=cfg),
                      image_size=int(data.manifest["sim"]["visual"]["image_size"]), icp={}, step=0,
                      path=Path("."), n_points=64, features={"reference": features.manifest["reference"]})


def _scenarios(data, idx):
    return jax.tree.map(lambda x: np.asarray(x)[idx], data.scenario)


def test_speed_override_full_speed_is_the_open_loop_and_half_speed_takes_twice_as_long(sim, dataset):
    idx = np.arange(4)
    scn = _scenarios(dataset, idx)
    nominal = sim.rollout(scn)
    full = cl.speed_loop(sim, scn, cl.LoopConfig(), rate=1.0)
    assert full.qpos.shape == nominal.qpos.shape
    np.testing.assert_array_equal(full.qpos, nominal.qpos)  # bit for bit
    np.testing.assert_array_equal(full.fail_frame, np.asarray(nominal.fail_frame))
    end = np.asarray(jax.vmap(motion_end_time)(jax.tree.map(jnp.asarray, scn)), np.float64)
    ok = ~full.fell
    np.testing.assert_allclose(full.cycle_time[ok], end[ok], atol=1e-6)
    half = cl.speed_loop(sim, scn, cl.LoopConfig(), rate=0.5)
    ok = ~half.fell & ~full.fell
    assert ok.any()
    np.testing.assert_allclose(half.cycle_time[ok], 2 * end[ok], atol=1e-5)
    # Same path: the arm at frame 2f of the slow run is where it was at frame f (tracking lag apart).
    f = np.arange(nominal.qpos.shape[1])
    lag = np.abs(half.qpos[ok][:, 2 * f, :6] - nominal.qpos[ok][:, f, :6]).max()
    assert lag < 0.03, lag
    assert np.abs(half.qpos[ok][:, f, :6] - nominal.qpos[ok][:, f, :6]).max() > 10 * lag  # and it is slower


def test_per_world_rates_and_the_uniform_speed_grid(sim, dataset):
    """A loop with one rate per world is, world by world, the loops at each rate (bit for bit, native);
    the grid search returns the fastest factor it tried whose failure rate meets the target."""
    scn = _scenarios(dataset, np.arange(4))
    cfg = cl.LoopConfig(min_speed=0.5)
    both = cl.speed_loop(sim, scn.take(np.tile(np.arange(4), 2)), cfg, rate=np.repeat([0.5, 1.0], 4))
    for k, rate in enumerate((0.5, 1.0)):
        one = cl.speed_loop(sim, scn, cfg, rate=rate)
        rows = slice(4 * k, 4 * k + 4)
        for name in ("fell", "fail_frame", "cycle_time", "frames"):
            np.testing.assert_array_equal(getattr(both, name)[rows], getattr(one, name))
        np.testing.assert_array_equal(both.qpos[rows, :one.qpos.shape[1]], one.qpos)
    full_rate = float(one.fell.mean())
    assert 0 < full_rate < 1  # the four hold both outcomes at full speed
    k, out, tried = cl.uniform_speed_for(sim, scn, cfg, full_rate, rounds=2, points=3)
    assert k == 1.0 and len(tried) == 3 and out.fell.mean() <= full_rate  # full speed passes: one round
    k, out, tried = cl.uniform_speed_for(sim, scn, cfg, -1.0, rounds=2, points=3)
    assert k == 0.5 and len(tried) == 3  # nothing passes: the slowest, after one round
    target = min(rate for _, rate in tried)
    k, out, tried = cl.uniform_speed_for(sim, scn, cfg, target, rounds=2, points=3)
    assert dict(tried)[k] <= target and out.fell.mean() == dict(tried)[k]
    assert all(rate > target for factor, rate in tried if factor > k)  # the fastest that passed
    with pytest.raises(ValueError, match="points"):
        cl.uniform_speed_for(sim, scn, cfg, 0.5, points=1)


def test_estop_oracle_prevents_confirmed_failures_and_stops_no_success(sim, dataset):
    t_stop = dataset.trajectories["t_stop"]
    failed = dataset.trajectories["failed"].astype(bool)
    idx = np.arange(len(dataset))
    assert (failed & (t_stop >= 3)).sum() >= 2, "the tiny set needs a few preventable failures"
    scn = _scenarios(dataset, idx)
    nominal = sim.rollout(scn)
    # Oracle risk 1 from t_stop - 3 on for failures, 0 for successes.
    alarm = np.where(failed & (t_stop >= 3), t_stop - 3, -1)
    out = cl.estop_loop(sim, scn, alarm, nominal)
    assert not out.pressed[~failed].any() and not out.fell[~failed].any()
    # Each pressed world ends as the labeller's own replay at that frame says.
    fails = Labeler(sim, LabelConfig()).oracle(scn, nominal)
    rows = np.flatnonzero(alarm >= 0)
    np.testing.assert_array_equal(out.fell[rows], fails(rows, alarm[rows]))
    # At t_stop (confirmed safe by the search) every preventable failure is saved; one frame later none.
    pre = failed & (t_stop >= 0)
    at = cl.estop_loop(sim, scn, np.where(pre, t_stop, -1), nominal)
    assert not at.fell[pre].any() and at.fell[failed & ~pre].all()
    late = cl.estop_loop(sim, scn, np.where(pre, t_stop + 1, -1), nominal)
    assert late.fell[pre].all()


def test_predictor_in_the_loop_sees_what_the_dataset_features_see(sim, dataset):
    cfg = ModelConfig(inputs=STATE_INPUTS, motion_features=16, state_features=16, fusion_width=32)
    features = load_features(dataset)
    ckpt = _untrained(cfg, dataset, features, jax.random.key(2))
    idx = np.arange(6)
    offline, lengths = predict_dataset(ckpt.variables, cfg, dataset, features, idx)
    scn = _scenarios(dataset, idx)
    loop = cl.speed_loop(sim, scn, cl.LoopConfig(min_speed=1.0), cl.PredictorWatcher(ckpt, sim))
    for i, n in enumerate(lengths):
        n = min(n, loop.risk.shape[1])
        err = np.abs(loop.risk[i, :n] - offline[i, :n])  # a stick-slip flip of the seen forecast on the place's
        assert np.mean(err < 2e-3) > 0.95 and err.max() < 1e-2, (i, np.mean(err < 2e-3), err.max())  # last digits
        # moves a frame's risk: 1 of 57 frames 0.0033 off with MuJoCo 4.2.0 (tests/test_label_dataset.py)
    assert np.ptp(offline) > 0.05  # the comparison is not between two constants


def test_closed_loop_table_hands_over_each_row_as_it_is_measured(dataset):
    """The whole table on four training scenarios with an untrained predictor: every row reaches
    ``on_row`` in the order measured and equals the result's; the counts add up."""
    cfg = ModelConfig(inputs=("motion", "plan", "joint_vel"), motion_features=8, state_features=8, fusion_width=16)
    features = load_features(dataset)
    ckpt = _untrained(cfg, dataset, features, jax.random.key(3))
    split, train = dataset.trajectories["split"].copy(), dataset.split("train")
    split[train[4:][~dataset.trajectories["failed"][train[4:]].astype(bool)]] = SPLITS["val"]  # this tiny set's
    dataset = dataclasses.replace(dataset, trajectories={**dataset.trajectories, "split": split})  # val: 1 fall
    seen = []
    result = cl.evaluate_closed_loop(ckpt, dataset, features, "train", limit=4, uniform_rounds=1, uniform_points=2,
                                     on_row=lambda name, row: seen.append((name, row)))
    names = [name for name, _ in seen]
    assert names[:3] == ["estop", "speed", "full speed, no monitor"] and names[3].startswith("uniform speed ")
    assert names[4].startswith("e-stop at the conformal threshold") and len(seen) == 5
    assert {name: row for name, row in seen[:4]} == result["rows"]
    assert seen[4][1] == result["conformal"]["closed_loop"]
    failures = int(dataset.trajectories["failed"][train[:4]].sum())  # the four stay in train
    assert 1 <= failures < 4  # both kinds among the four
    for row in (result["rows"]["estop"], result["rows"]["speed"]):
        assert row["n"] == 4 and row["unattended_failures"] == failures
        assert 0 <= row["prevented"] <= failures and row["in_time_not_prevented"] <= failures - row["prevented"]
    assert result["resimulated_fail_frame_mismatch"] == 0  # native: the dataset's own outcomes again
    assert result["rows"]["full speed, no monitor"]["fail_rate"] * 4 == failures


def test_carrier_plan_under_a_speed_override(sim, dataset):
    """At full speed the loop's ``carrier_plan`` is the dataset's; under an override the acceleration
    scales by rate**2 and the spin by rate (f(r) = f(0) + r**2 (f(1) - f(0)) at the same path time)."""
    from prefail_jax.sim.world import carrier_kinematics

    features = load_features(dataset)
    scn = _scenarios(dataset, np.arange(3))
    frame = np.array([10, 25, 40])
    time = np.asarray(dataset.frames["time"])[dataset.offsets[:3] + frame]
    full = np.asarray(cl.carrier_plan_at(sim.cfg, scn, jnp.asarray(time), jnp.ones(3)))
    np.testing.assert_allclose(full, features["carrier_plan"][dataset.offsets[:3] + frame], atol=2e-5)
    one = jax.tree.map(lambda x: x[0], scn)
    t = jnp.asarray([0.4, 0.9])
    (f0, _), (f1, w1), (fr, wr) = (carrier_kinematics(sim.cfg, one, t, rate=r) for r in (0.0, 1.0, 0.6))
    np.testing.assert_allclose(fr, f0 + 0.36 * (f1 - f0), atol=1e-5)
    np.testing.assert_allclose(wr, 0.6 * w1, atol=1e-5)
    assert float(jnp.abs(f1 - f0).max()) > 0.1  # the path accelerates there


def test_closed_loop_without_validation_successes_says_so_before_simulating(dataset):
    all_failed = dataclasses.replace(dataset, trajectories={**dataset.trajectories,
                                                            "failed": np.ones(len(dataset), bool)})
    with pytest.raises(ValueError, match="no successful trajectory to calibrate"):
        cl.evaluate_closed_loop(None, all_failed, None)


def test_speed_policy_with_an_oracle_slows_down_and_saves(sim, dataset):
    failed = dataset.trajectories["failed"].astype(bool)
    idx = np.flatnonzero(failed)[:4]
    scn = _scenarios(dataset, idx)
    # Risk 1 from the start: the whole motion at the minimum speed, slow enough to hold every object.
    cfg = cl.LoopConfig(min_speed=0.25, rate_slew=2.0)
    slow = cl.speed_loop(sim, scn, cfg, cl.CurveWatcher(np.ones((idx.size, 1))))
    # The override slews down at 2 per second (1 -> 0.25 in 12 frames at 30 Hz), then stays at the minimum.
    steps = np.diff(np.concatenate([np.ones((idx.size, 1)), slow.rate], 1), axis=1)
    assert np.all(steps <= 1e-12) and np.all(steps >= -2.0 / 30 - 1e-9)
    assert np.all(slow.rate[:, 12:] == 0.25) and np.all(slow.rate[:, 10] > 0.25)
    assert slow.fell.sum() < idx.size
    never = cl.speed_loop(sim, scn, cl.LoopConfig(), cl.CurveWatcher(np.zeros((idx.size, 1))))
    np.testing.assert_array_equal(never.fail_frame, dataset.trajectories["t_fail"][idx])
    with pytest.raises(ValueError, match="not both"):
        cl.speed_loop(sim, scn, cl.LoopConfig(), cl.CurveWatcher(np.zeros((idx.size, 1))), rate=0.5)
    with pytest.raises(ValueError, match="min_speed"):
        cl.LoopConfig(min_speed=0.0)


def test_conformal_threshold_keeps_its_false_alarm_rate():
    rng = np.random.default_rng(0)
    alpha, n = 0.1, 199
    realised = []
    for _ in range(200):  # the guarantee is over the draw of the calibration set
        cal = rng.beta(2, 5, n)
        th = conformal_threshold(cal, alpha)
        assert th["bound"] <= alpha
        realised.append(np.mean(rng.beta(2, 5, 2000) >= th["threshold"]))
    assert np.mean(realised) <= alpha + 0.005
    assert np.mean(realised) >= alpha - 1 / (n + 1) - 0.005
    assert conformal_threshold(np.array([0.2, 0.3]), 0.1)["threshold"] == np.inf  # too few to guarantee
    tied = conformal_threshold(np.full(50, 0.4), 0.2)
    assert tied["threshold"] > 0.4  # the alarm needs a risk above every calibration score it covers
    with pytest.raises(ValueError, match="alpha"):
        conformal_threshold(np.ones(5), 1.5)


def test_mjx_loop_gives_the_native_numbers():
    """The speed policy with the predictor in the loop as one jitted MJX loop against the native frame-by-
    frame loop: 4 box worlds over 0.5 s (MJX on CPU runs about 5 batched steps per second)."""
    sim_cfg = box_config(**{"physics.horizon_s": 0.5})
    scn = sample_scenarios(jax.random.key(3), sim_cfg, 4)
    cfg = ModelConfig(inputs=STATE_INPUTS, motion_features=16, state_features=16, fusion_width=32)
    ckpt = Checkpoint(variables=init_variables(cfg, 16, jax.random.key(2)), config=RunConfig(model=cfg),
                      image_size=64, icp={}, step=0, path=Path("."), n_points=64)
    loop_cfg = cl.LoopConfig(min_speed=0.5)
    outs = {}
    for backend in ("native", "mjx"):
        sim = Simulator(sim_cfg, backend)
        outs[backend] = cl.speed_loop(sim, scn, loop_cfg, cl.PredictorWatcher(ckpt, sim))
    nat, mjx = outs["native"], outs["mjx"]
    assert mjx.risk.shape == nat.risk.shape and mjx.qpos.shape == nat.qpos.shape
    # The untrained model's risk (about 0.5-0.7) slows every world: the override is in play.
    assert nat.rate.min() < 0.6 and np.ptp(nat.risk[:, 1:]) > 0.02
    # Measured: risk 7e-4, override 3e-8 and arm angles 1e-5 rad apart (float32 against float64 physics).
    np.testing.assert_allclose(mjx.risk, nat.risk, atol=5e-3)
    np.testing.assert_allclose(mjx.rate, nat.rate, atol=5e-3)
    np.testing.assert_allclose(mjx.qpos[..., :6], nat.qpos[..., :6], atol=1e-3)
    np.testing.assert_array_equal(mjx.frames, nat.frames)
    np.testing.assert_array_equal(mjx.fail_frame, nat.fail_frame)
    # The uniform-speed grid's loop: one rate per world (two worlds at 0.5 and at 1), no watcher.
    tiled, rates = scn.take(np.array([0, 1, 0, 1])), np.repeat([0.5, 1.0], 2)
    grid = {b: cl.speed_loop(Simulator(sim_cfg, b), tiled, loop_cfg, rate=rates) for b in ("native", "mjx")}
    np.testing.assert_array_equal(grid["mjx"].frames, grid["native"].frames)
    np.testing.assert_array_equal(grid["mjx"].rate[:, 0], rates)
    np.testing.assert_allclose(grid["mjx"].qpos[..., :6], grid["native"].qpos[..., :6], atol=1e-3)  # measured 1.5e-5
    assert grid["native"].frames[0] > grid["native"].frames[2]  # half speed takes longer
