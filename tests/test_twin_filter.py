"""benchmarks/twin_filter.py (experiment log row 82): the prior's hypotheses lie in the task's ranges, a
scenario's own constants round-trip, the true hypothesis restarted repeats the rollout and keeps the
highest weight, resampling keeps the weighted cloud."""

import dataclasses
import importlib.util
import sys
from pathlib import Path
from types import SimpleNamespace

import jax
import numpy as np
import pytest

from prefail_jax.perception.camera import body_vertices
from prefail_jax.sim.world import compile_scene, rotate
from prefail_jax.twin import constants, poses, state
from prefail_jax.twin import filter as twin_core

BENCH = Path(__file__).resolve().parents[1] / "benchmarks"
sys.path.insert(0, str(BENCH))  # twin_filter imports twin_ceiling beside it
SPEC = importlib.util.spec_from_file_location("twin_filter", BENCH / "twin_filter.py")
twin_filter = importlib.util.module_from_spec(SPEC)
SPEC.loader.exec_module(twin_filter)


def test_prior_params_lie_in_the_task_ranges(default_cfg):
    params = constants.prior_params(jax.random.key(0), default_cfg, 50, 40)
    bounds = constants.param_bounds(default_cfg)
    assert params.shape == (50, 40, len(constants.PARAMS))
    assert (params >= bounds[0]).all() and (params <= bounds[1]).all()
    mid = bounds.mean(0)
    np.testing.assert_allclose(params.reshape(-1, 8)[:, 1:].mean(0), mid[1:], atol=0.02 * (bounds[1] - bounds[0])[1:]
                               .max())
    again = constants.prior_params(jax.random.key(0), default_cfg, 50, 40)
    np.testing.assert_array_equal(params, again)


def test_true_params_round_trip_to_the_scenario(default_cfg, native_batch):
    scn, _ = native_batch
    truth = constants.true_params(default_cfg, scn)
    back = constants.particle_scenarios(default_cfg, scn, truth, np.arange(scn.batch_size))
    np.testing.assert_allclose(back.contact_friction, scn.contact_friction, rtol=1e-6)
    for name in ("object_mass", "object_inertia", "object_com"):
        np.testing.assert_allclose(getattr(back, name), getattr(scn, name), rtol=1e-6, atol=1e-12)
    np.testing.assert_array_equal(back.object_xy, scn.object_xy)  # what is seen stays


def filter_case(rollout, n: int, stride: int):
    """The first ``n`` rollouts as a filter's inputs, restarted every ``stride`` frames: their rows, labels
    (``t_fail``, -1: none), lengths, the grid, the rollouts themselves and the poses seen a stride on."""
    rows = np.arange(n)
    t = np.asarray(rollout.time).shape[1]
    t_fail = np.asarray(rollout.fail_frame)[rows]
    length = np.where(t_fail >= 0, t_fail + 1, t)
    grid = np.arange(0, t - 3, stride)
    sub = rollout_rows(rollout, rows)
    seen = poses.seen_poses(sub, np.broadcast_to(np.minimum(grid + stride, t - 1), (rows.size, grid.size)))
    return rows, t_fail, length, grid, sub, seen


def test_true_hypothesis_repeats_the_rollout_and_keeps_the_top_weight(default_cfg, native_sim, native_batch):
    scn, rollout = native_batch
    stride, look = 10, 20
    rows, t_fail, length, grid, sub, seen = filter_case(rollout, 8, stride)
    prior = constants.prior_params(jax.random.key(1), default_cfg, rows.size, 3)
    params = np.concatenate([constants.true_params(default_cfg, scn.take(rows))[:, None], prior], axis=1)
    twin = twin_core.TwinConfig(look=look, stride=stride, sigma_mm=2.0, sigma_deg=2.0, resample_below=0.0,
                                velocity="true", gains=state.StateGains())
    noise = np.zeros((rows.size, grid.size, 6))  # a perfect seen state
    out = twin_core.run_filter(native_sim, scn.take(rows), sub, grid, length, seen, noise, params, jax.random.key(2),
                               twin)
    inside = grid[None] < length[:, None]
    expect = frames_to_fall(t_fail, grid, look)
    np.testing.assert_array_equal(out["fall_in"][:, 0][inside], expect[inside])
    w = out["weight"]
    np.testing.assert_allclose(w.sum(1)[inside], 1.0)
    # the truth repeats the seen places to about 0.1 mm (its constants round-trip through float32 and a square
    # root, and a contact amplifies the last bit): near the best almost everywhere, where a hypothesis as close
    # can edge it
    assert (w[:, 0][inside] >= 0.5 * w.max(1)[inside]).mean() > 0.9
    assert (w[:, 0][inside] > 0.5).mean() > 0.3, "and wins outright where the object moves"
    assert (out["resampled"] == 0).all()


def frames_to_fall(t_fail: np.ndarray, grid: np.ndarray, look: int) -> np.ndarray:
    """(N, G) what a restart at each grid frame must foresee of rollouts failing at ``t_fail`` (N,) (-1: never):
    the frames to the fall, ``look`` + 1 where it lies beyond the look-ahead or never comes."""
    ahead = t_fail[:, None] - grid[None]
    return np.where((t_fail[:, None] >= 0) & (ahead < look), ahead, look + 1)


def turn(angle: np.ndarray, axis) -> np.ndarray:
    """(..., 4) the unit quaternions (wxyz) of turns by ``angle`` (...,) (rad) about the unit ``axis`` (3,)."""
    return np.concatenate([np.cos(angle / 2)[..., None], np.sin(angle / 2)[..., None] * np.asarray(axis)], -1)


def rollout_rows(rollout, rows):
    return jax.tree.map(lambda x: np.asarray(x)[rows], rollout)


def test_resample_copies_the_heavy_hypothesis_and_keeps_the_cloud():
    params = np.tile(np.linspace(0.0, 1.0, 8)[None, :, None], (5, 1, 8))  # 5 trajectories, 8 hypotheses
    bounds = np.array([[0.0] * 8, [1.0] * 8])
    heavy = np.full((5, 8), -1e9)
    heavy[:, 3] = 0.0
    out, logw, idx = constants.resample(jax.random.key(0), heavy, params, bounds, shrink=0.0)
    assert (idx == 3).all(), "every copy is of the heavy one"
    np.testing.assert_allclose(out, params[:, 3:4].repeat(8, axis=1))
    assert (logw == 0).all()
    even = np.zeros((5, 8))
    out, _, idx = constants.resample(jax.random.key(1), even, params, bounds, shrink=0.3)
    np.testing.assert_array_equal(np.sort(idx, 1), np.arange(8)[None].repeat(5, 0))  # even weights: one copy each
    np.testing.assert_allclose(out.mean(1), 0.5, atol=0.15)  # the jitter keeps the mean, within the draw's noise
    assert (out >= 0).all() and (out <= 1).all()


def test_posterior_risk_is_the_weighted_share():
    fall_in = np.array([[[5, 50], [50, 50], [10, 2]]])  # 1 trajectory, 3 hypotheses, 2 grid frames
    weight = np.array([[[0.5, 0.2], [0.3, 0.3], [0.2, 0.5]]])
    np.testing.assert_allclose(twin_core.posterior_risk(fall_in, weight, 30), [[0.7, 0.5]])


def test_pose_loglik_known_answers():
    seen = np.concatenate([[0.1, 0.0, 0.02], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
    off = seen.copy()
    off[0] += 1e-3  # 1 mm along x
    np.testing.assert_allclose(poses.pose_loglik(off, seen, 1e-3, np.inf), -0.5)
    tilted = seen.copy()
    a = np.radians(2.0)  # tipped 2 degrees about y: both axes move by about the angle
    tilted[3:6], tilted[6:9] = [np.cos(a), 0.0, -np.sin(a)], [np.sin(a), 0.0, np.cos(a)]
    np.testing.assert_allclose(poses.pose_loglik(tilted, seen, 1e-3, np.radians(2.0)), -1.0, rtol=1e-3)
    assert poses.pose_loglik(tilted, seen, 1e-3, np.inf) == 0.0


def test_turned_rotates_in_the_world_frame():
    ident = np.array([[1.0, 0.0, 0.0, 0.0]])
    quarter = poses.turned(ident, np.array([[0.0, 0.0, np.pi / 2]]))
    np.testing.assert_allclose(quarter, [[np.cos(np.pi / 4), 0.0, 0.0, np.sin(np.pi / 4)]], atol=1e-12)
    # a tilt of 5 degrees about x after that yaw: the body's z axis leans towards -y by 5 degrees
    tilted = poses.turned(quarter, np.array([[np.radians(5.0), 0.0, 0.0]]))
    w, x, y, z = tilted[0]
    up = np.array([2 * (x * z + w * y), 2 * (y * z - w * x), 1 - 2 * (x * x + y * y)])
    np.testing.assert_allclose(up, [0.0, -np.sin(np.radians(5.0)), np.cos(np.radians(5.0))], atol=1e-12)
    np.testing.assert_array_equal(poses.turned(quarter, np.zeros((1, 3))), quarter)


def test_measured_params_set_the_known_groups_only():
    params = np.zeros((3, 4, 8))
    truth = np.tile(np.array([0.7, 0.5, 1.0, 1.0, 1.0, 0.1, -0.1, 0.0]), (3, 1))
    exact = constants.measured_params(params, truth, ["mass", "com"], 0.0, jax.random.key(0))
    np.testing.assert_array_equal(exact[:, :, 1], 0.5)
    np.testing.assert_array_equal(exact[:, :, 5:], np.broadcast_to(truth[:, None, 5:], (3, 4, 3)))
    assert (exact[:, :, [0, 2, 3, 4]] == 0).all()  # friction and inertia stay the hypotheses'
    off = constants.measured_params(params, truth, ["mass"], 0.0, jax.random.key(0), weight_error_n=0.49)
    assert np.ptp(off[0, :, 1]) == 0.0, "one measurement, the same for every hypothesis"
    assert 0.0 < np.abs(off[:, 0, 1] - 0.5).max() < 0.25  # 0.05 kg standard deviation


def test_spread_measurements_scatter_the_hypotheses_around_the_one_reading():
    params = np.zeros((3, 4000, 8))
    truth = np.tile(np.array([0.7, 0.5, 1.0, 1.0, 1.0, 0.1, -0.1, 0.0]), (3, 1))
    key = jax.random.key(4)
    one = constants.measured_params(params, truth, ["mass", "com"], 0.05, key)
    cloud = constants.measured_params(params, truth, ["mass", "com"], 0.05, key, spread=True)
    reading = one[:, 0]
    assert np.abs(reading[:, 1] / 0.5 - 1).max() > 1e-3, "the reading itself is off"
    np.testing.assert_allclose(cloud[..., 1].mean(1), reading[:, 1], rtol=0.005)  # around the same reading
    np.testing.assert_allclose(cloud[..., 1].std(1) / reading[:, 1], 0.05, rtol=0.05)  # by the error
    np.testing.assert_allclose(cloud[..., 5:].mean(1), reading[:, 5:], atol=0.005)
    np.testing.assert_allclose(cloud[..., 5:].std(1), 0.05, rtol=0.05)
    assert (cloud[..., [0, 2, 3, 4]] == 0).all()  # the groups not measured stay the hypotheses'


def test_a_filter_seed_redraws_the_hypotheses_around_the_same_readings():
    """--filter-seed: the hypotheses' draws around the readings come from ``spread_key``, the readings from
    ``key``: two spread keys give other clouds about the same reading (one robot's), the default is ``key``."""
    params = np.zeros((3, 4000, 8))
    truth = np.tile(np.array([0.7, 0.5, 1.0, 1.0, 1.0, 0.1, -0.1, 0.0]), (3, 1))
    key, known = jax.random.key(4), ["friction", "mass", "com"]
    cloud = lambda spread_key: constants.measured_params(params, truth, known, 0.05, key, spread=True,
                                                           friction_error=0.05, spread_key=spread_key)
    a, b = cloud(jax.random.key(11)), cloud(jax.random.key(12))
    reading = constants.measured_params(params, truth, known, 0.05, key, friction_error=0.05)[:, 0]
    assert not np.array_equal(a, b)
    for c in (a, b):
        np.testing.assert_allclose(c[..., :2].mean(1), reading[:, :2], rtol=0.005)  # friction, mass: one reading
        np.testing.assert_allclose(c[..., 5:].mean(1), reading[:, 5:], atol=0.005)
    np.testing.assert_array_equal(cloud(None), cloud(key))


def test_measured_friction_is_one_tilt_test_off_by_its_error_and_leaves_the_payload_as_it_was():
    params = np.zeros((2000, 3, 8))
    truth = np.tile(np.array([0.7, 0.5, 1.0, 1.0, 1.0, 0.1, -0.1, 0.0]), (2000, 1))
    key = jax.random.key(5)
    payload = constants.measured_params(params, truth, ["mass", "com"], 0.05, key, spread=True)
    both = constants.measured_params(params, truth, ["friction", "mass", "com"], 0.05, key, spread=True,
                                       friction_error=0.1)
    np.testing.assert_array_equal(both[..., 1:], payload[..., 1:])  # the payload's draws unchanged
    one = constants.measured_params(params, truth, ["friction"], 0.0, key, friction_error=0.1)
    assert np.ptp(one[..., 0], axis=1).max() == 0.0, "one tilt test, the same reading for every hypothesis"
    np.testing.assert_allclose(one[:, 0, 0].std() / 0.7, 0.1, rtol=0.05)  # relative error 0.1 across scenarios
    np.testing.assert_allclose(one[:, 0, 0].mean(), 0.7, rtol=0.01)
    exact = constants.measured_params(params, truth, ["friction"], 0.05, key)
    np.testing.assert_array_equal(exact[..., 0], 0.7)  # no friction error: the truth, whatever the payload's
    spread = both[..., 0] / one[:, :1, 0] - 1.0  # the hypotheses around their scenario's one reading
    np.testing.assert_allclose(spread.std(), 0.1, rtol=0.05)
    with pytest.raises(SystemExit):
        twin_filter.main(["--friction-error", "0.1"])  # without --known friction: refused


def test_restart_noise_moves_and_tilts_the_object(default_cfg, native_sim, native_batch):
    scn, rollout = native_batch
    rows, frame = np.arange(4), 30
    sub = rollout_rows(rollout, rows)
    truth = constants.true_params(default_cfg, scn.take(rows))[:, None]

    def pose(noise, stride):  # the restart's pose ``stride`` frames on (0: the restarted state itself)
        _, out, _ = twin_core.restart_step(native_sim, scn.take(rows), truth, sub, rows, frame, 10, stride, noise)
        return out[:, 0, -1]

    later = poses.seen_poses(sub, np.full((4, 1), frame + 5))[:, 0]
    np.testing.assert_allclose(pose(np.zeros((4, 6)), 5), later, atol=1e-4)  # the true state: the rollout again
    now = poses.seen_poses(sub, np.full((4, 1), frame))[:, 0]
    noise = np.zeros((4, 6))
    noise[:, 0], noise[:, 3] = 0.01, np.radians(10.0)  # 1 cm along the world's x, tilted 10 degrees about it
    start = pose(noise, 0)
    np.testing.assert_allclose(np.linalg.norm(start[:, :3] - now[:, :3], axis=1), 0.01, rtol=1e-3)
    lean = np.arccos(np.clip(np.sum(start[:, 6:9] * now[:, 6:9], axis=1), -1.0, 1.0))
    # 10 degrees where the up axis is square to the world's x (an object that already leans turns a little less)
    assert np.all(np.degrees(lean) <= 10.0 + 1e-3) and np.all(np.degrees(lean) > 9.5), np.degrees(lean)


def test_restart_poses_at_every_sight_of_the_stride_repeat_the_rollout(default_cfg, native_sim, native_batch):
    """With ``sights`` S a restart returns its poses at the last S frames of the stride: from the true state and
    constants, the rollout's own poses at those frames (oracle), the last the one ``sights`` 1 returns."""
    scn, rollout = native_batch
    rows, frame, stride = np.arange(4), 30, 3
    sub = rollout_rows(rollout, rows)
    truth = constants.true_params(default_cfg, scn.take(rows))[:, None]
    step = lambda s: twin_core.restart_step(native_sim, scn.take(rows), truth, sub, rows, frame, 10, stride,
                                            np.zeros((4, 6)), sights=s)[1]
    every, last = step(3), step(1)
    assert every.shape == (4, 1, 3, 9) and last.shape == (4, 1, 1, 9)
    np.testing.assert_array_equal(every[:, :, -1], last[:, :, 0])
    seen = poses.seen_poses(sub, np.broadcast_to(frame + np.arange(1, 4), (4, 3)))
    np.testing.assert_allclose(every[:, 0], seen, atol=1e-4)


def test_sight_loglik_sums_the_sights_within_the_recording():
    """The log-likelihood of S sights is the sum of ``pose_loglik`` over those inside the trajectory (known
    answer: 1 mm off along x at every sight, sigma 1 mm: -0.5 each)."""
    cfg = twin_core.TwinConfig(stride=3, sights=3, sigma_mm=1.0)
    offsets = twin_core.sight_offsets(cfg.stride, cfg.sights)
    np.testing.assert_array_equal(offsets, [1, 2, 3])
    np.testing.assert_array_equal(twin_core.sight_offsets(3, 1), [3])
    pose = np.zeros((2, 1, 3, 9))
    seen = np.zeros((2, 3, 9))
    seen[..., 0] = 1e-3
    ll = twin_core.sight_loglik(pose, seen, 10, offsets, np.array([20, 12]), cfg)  # the second ends at frame 11
    np.testing.assert_allclose(ll, [[-1.5], [-0.5]])


def test_lowest_point_on_the_carrier_known_answers():
    """A cube of 50 mm half-size centred 50 mm above the carrier rests on it (height 0); turned by theta about
    an edge-parallel axis its lowest corner sinks to 0.05 - 0.05 (sin theta + cos theta); the same when carrier and
    object are moved and turned together."""
    cube = 0.05 * np.array([[x, y, z] for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)], float)[None]
    flat = np.array([[0.0, 0.0, 0.05, 1.0, 0.0, 0.0, 0.0]])
    at_rest = (np.zeros((1, 3)), np.array([[1.0, 0, 0, 0]]))
    np.testing.assert_allclose(state.lowest_on_carrier(cube, *at_rest, flat), 0.0, atol=1e-8)
    theta = np.radians(2.0)
    tilted = np.concatenate([flat[:, :3], turn(np.array([theta]), [1.0, 0, 0])], -1)
    np.testing.assert_allclose(state.lowest_on_carrier(cube, *at_rest, tilted),
                               0.05 - 0.05 * (np.sin(theta) + np.cos(theta)), atol=1e-7)  # -1.7 mm
    carrier_quat = turn(np.array([0.6]), np.array([1.0, 2.0, 2.0]) / 3)
    carrier_pos = np.array([[0.3, -0.2, 0.9]])
    moved = np.concatenate([carrier_pos + np.asarray(rotate(np.float32(carrier_quat),
                                                                        np.float32(tilted[:, :3]))),
                            poses.quat_product(carrier_quat, tilted[:, 3:])], -1)
    np.testing.assert_allclose(state.lowest_on_carrier(cube, carrier_pos, carrier_quat, moved),
                               0.05 - 0.05 * (np.sin(theta) + np.cos(theta)), atol=1e-6)


def test_seated_lifts_a_sunken_object_to_the_depth_of_the_true_one(default_cfg, native_batch):
    scn, rollout = native_batch
    rows, frame = np.arange(8), 20
    adr = compile_scene(default_cfg, default_cfg.object.families[0]).object_qpos_adr
    truth = np.asarray(rollout.qpos)[rows, frame, adr:adr + 7]
    np.testing.assert_array_equal(state.seated(default_cfg, scn, rollout, rows, frame, truth), truth)
    seen = truth.copy()
    seen[:, 3:] = poses.turned(truth[:, 3:], np.tile([np.radians(3.0), np.radians(-2.0), 0.0], (8, 1)))
    out = state.seated(default_cfg, scn, rollout, rows, frame, seen)
    np.testing.assert_array_equal(out[:, 3:], seen[:, 3:])  # the seen orientation stays
    vertices = np.asarray(body_vertices(default_cfg, scn.take(rows))[0])
    carrier = [np.asarray(x)[rows, frame] for x in (rollout.carrier_pos, rollout.carrier_quat)]
    low = {name: state.lowest_on_carrier(vertices, *carrier, pose)
           for name, pose in (("truth", truth), ("seen", seen), ("out", out))}
    sunk = low["seen"] < low["truth"] - 1e-5
    assert sunk.sum() >= 6, low  # a turn of 3.6 degrees sinks nearly every resting object by millimetres
    np.testing.assert_allclose(low["out"][sunk], low["truth"][sunk], atol=2e-6)  # float32 frame changes
    np.testing.assert_array_equal(out[~sunk], seen[~sunk])
    lift = out[:, :3] - seen[:, :3]  # along the carrier's normal
    normal = np.asarray(rotate(np.float32(carrier[1]), np.float32([0.0, 0.0, 1.0])))
    np.testing.assert_allclose(np.cross(lift, normal), 0.0, atol=1e-9)
    assert (np.sum(lift * normal, axis=1)[sunk] > 1e-3).all()


def test_relabelled_inputs_take_this_machines_labels(default_cfg, native_sim, native_batch):
    scn = native_batch[0].take(np.arange(6))
    _, labels = twin_filter.Labeler(native_sim).label_scenarios(scn)
    failed, t_stop = np.asarray(labels.failed), np.asarray(labels.t_stop)
    assert failed.any() and not failed.all(), failed
    given = {"failed": failed.copy(), "t_stop": t_stop.copy(), "length": np.asarray(labels.length).copy()}
    flip = int(np.argmax(failed))  # the export says the first failure succeeded (another machine's build)
    given["failed"][flip], given["t_stop"][flip] = False, -1
    rollout, out = twin_filter.relabelled(native_sim, scn, given, "test")
    np.testing.assert_array_equal(out["failed"], failed)
    np.testing.assert_array_equal(out["t_stop"], t_stop)
    np.testing.assert_array_equal(out["length"], np.asarray(labels.length))
    np.testing.assert_array_equal(out["relabelled"], np.arange(6) == flip)
    np.testing.assert_array_equal(out["flipped"], np.arange(6) == flip)
    np.testing.assert_array_equal(np.asarray(rollout.fail_frame) >= 0, failed)


def test_seen_motion_known_answers():
    """A rollout whose object moves 2 mm a frame along the carrier's x and turns 0.05 rad a frame about its
    normal: the backward differences give 60 mm/s and 1.5 rad/s in the carrier's frame at any span, 0 at
    frame 0, whatever the carrier's own pose; a seen place's error enters as its difference."""
    n, frames, dt = 2, 12, 1 / 30
    t = np.arange(frames)
    qc = np.broadcast_to(turn(np.array([0.3, -1.2]), [1.0, 0.0, 0.0])[:, None], (n, frames, 4))  # carriers tilted
    pc = np.broadcast_to(np.array([0.1, 0.2, 0.5]), (n, frames, 3))
    rel_place = np.stack([0.002 * t, np.zeros(frames), np.full(frames, 0.03)], -1)
    rel_quat = turn(0.05 * t, [0.0, 0.0, 1.0])
    po = pc + np.stack([np.asarray(rotate(np.float32(qc[i]), np.float32(rel_place))) for i in range(n)])
    qo = poses.quat_product(qc, rel_quat)
    rollout = SimpleNamespace(carrier_quat=qc, carrier_pos=pc, object_pos=po, object_quat=qo)
    grid, zero = np.array([0, 3, 6, 9]), np.zeros((n, 4, 6))
    for span in (1, 3):
        motion = poses.seen_motion(rollout, grid, span, zero, zero, dt)
        np.testing.assert_allclose(motion[:, 0], 0.0)
        np.testing.assert_allclose(motion[:, 1:], np.broadcast_to([0.06, 0, 0, 0, 0, 1.5], (n, 3, 6)), atol=2e-4)
    off = zero.copy()
    off[:, :, 1] = 1e-3  # the later sight 1 mm off along the world's y: the carrier's tilt about x turns it
    tilt = np.array([0.3, -1.2])[:, None]
    np.testing.assert_allclose(poses.seen_motion(rollout, grid, 1, off, zero, dt)[:, 1:, :3],
                               np.stack(np.broadcast_arrays(0.06, 0.03 * np.cos(tilt), -0.03 * np.sin(tilt)), -1)
                               .repeat(3, axis=1),
                               atol=2e-4)
    np.testing.assert_allclose(poses.quat_rotvec(turn(np.array([0.4, 5.0]), [0.0, 1.0, 0.0])),
                               [[0.0, 0.4, 0.0], [0.0, 5.0 - 2 * np.pi, 0.0]], atol=1e-12)


def test_known_velocity_is_the_carriers_plus_the_seen_motion(default_cfg, native_batch):
    """An object held by friction moves with the carrier: the velocity the arm's joints give is the
    simulator's to centimetres a second where the object moves at decimetres a second; its motion on the
    carrier seen a frame earlier halves the worst errors of the objects that slide and tip."""
    scn, rollout = native_batch
    n, frame = scn.batch_size, 45
    grid, zero = np.array([frame]), np.zeros((n, 1, 6))
    slip = poses.seen_motion(rollout, grid, 1, zero, zero, 1 / default_cfg.physics.frame_rate_hz)
    info = compile_scene(default_cfg, default_cfg.object.families[0])
    adr, dof = info.object_qpos_adr, info.object_dof_adr
    fail = np.asarray(rollout.fail_frame)
    rows = np.nonzero((fail < 0) | (fail > frame + 3))[0]
    pose = np.asarray(rollout.qpos)[rows, frame, adr:adr + 7]
    truth = np.asarray(rollout.qvel)[rows, frame, dof:dof + 6]
    err = {}
    for name, s in (("carried", None), ("seen", slip[rows, 0])):
        vel = state.known_velocity(default_cfg, rollout, rows, frame, pose, s)
        err[name] = np.abs(vel - truth).reshape(-1, 2, 3).max(-1)  # (rows, linear / angular)
    assert rows.size > 12 and np.median(np.linalg.norm(truth[:, :3], axis=1)) > 0.2
    assert (np.median(err["carried"], 0) < [0.03, 0.1]).all() and (np.median(err["seen"], 0) < [0.03, 0.1]).all(), err
    assert (err["seen"].max(0) < 0.5 * err["carried"].max(0)).all(), err


def test_own_slip_inverts_known_velocity_and_repeats_the_seen_motion(default_cfg, native_batch):
    """An object's motion on the carrier taken out of its velocity (``own_slip``) and added back by
    ``known_velocity`` gives the simulator's velocity again (float32); on objects that slide it is what two
    sights a frame apart tell, to the change of a frame."""
    scn, rollout = native_batch
    n, frame = scn.batch_size, 45
    info = compile_scene(default_cfg, default_cfg.object.families[0])
    adr, dof = info.object_qpos_adr, info.object_dof_adr
    rows = np.arange(n)
    slip = state.own_slip(default_cfg, rollout, frame)
    back = state.known_velocity(default_cfg, rollout, rows, frame, np.asarray(rollout.qpos)[:, frame, adr:adr + 7],
                                      slip)
    truth = np.asarray(rollout.qvel)[:, frame, dof:dof + 6]
    np.testing.assert_allclose(back, truth, atol=2e-5 + 2e-5 * np.abs(truth).max())
    zero = np.zeros((n, 1, 6))
    seen = poses.seen_motion(rollout, np.array([frame]), 1, zero, zero, 1 / default_cfg.physics.frame_rate_hz)[:, 0]
    fail = np.asarray(rollout.fail_frame)
    held = (fail < 0) | (fail > frame + 3)
    sliding = held & (np.linalg.norm(slip[:, :2], axis=1) > 0.02)
    assert sliding.sum() >= 3 and np.median(np.linalg.norm(slip[:, :2], axis=1)[held]) < 0.5
    np.testing.assert_allclose(seen[sliding, :2], slip[sliding, :2], atol=0.3 * np.abs(slip[sliding, :2]).max())


@pytest.mark.parametrize("pose_gain, velocity_gain", [(1.0, 0.0), (0.5, 0.0), (1.0, 0.5)])
def test_own_state_filter_of_the_true_hypothesis_repeats_the_rollout(default_cfg, native_sim, native_batch,
                                                                    pose_gain, velocity_gain):
    """The state filter (``--velocity own``): the true hypothesis restarted with the motion (and, nudged, the
    pose) its own last restart simulated foresees the rollout's falls as the true state does (up to a float32
    round trip; its prediction is the seen pose, so a velocity gain corrects nothing); a wrong hypothesis
    resampled into the truth takes the truth's state with it, and the carried velocity alone foresees less."""
    scn, rollout = native_batch
    stride, look = 5, 20  # own: each restart continues the last one's, so one a stride
    rows, t_fail, length, grid, sub, seen = filter_case(rollout, 8, stride)
    wrong = constants.prior_params(jax.random.key(3), default_cfg, rows.size, 1)
    params = np.concatenate([constants.true_params(default_cfg, scn.take(rows))[:, None], wrong], axis=1)
    noise = np.zeros((rows.size, grid.size, 6))
    twin = twin_core.TwinConfig(look=look, stride=stride, resample_below=1.0, shrink=0.0, velocity="own",
                                gains=state.StateGains(pose_gain=pose_gain, velocity_gain=velocity_gain))
    # resampled at every unequal weighing, into exact copies
    run = lambda a: twin_core.run_filter(native_sim, scn.take(rows), sub, grid, length, seen, noise, params,
                                         jax.random.key(2), a)["fall_in"]
    out = run(twin)
    inside = grid[None] < length[:, None]
    expect = frames_to_fall(t_fail, grid, look)
    assert (out[:, 0][inside] == expect[inside]).mean() > 0.9
    ahead = (expect <= look) & inside
    assert ahead.any() and (np.abs(out[:, 0] - expect)[ahead] <= 2).mean() > 0.9, "falls foreseen"
    late = inside & (grid[None] >= 4 * stride)  # by then the wrong hypothesis is a copy of the truth, state and all
    assert (out[:, 1][late] == expect[late]).mean() > 0.85
    blind = run(dataclasses.replace(twin, velocity="carried", gains=state.StateGains()))
    moving = inside & (np.abs(expect - blind[:, 0]) > 1)
    near = lambda fall: (np.abs(fall[:, 0] - expect)[moving] <= 1).mean()  # foreseen to a frame
    assert moving.sum() >= 5 and near(out) > near(blind) + 0.3, (near(out), near(blind))


def test_members_side_by_side_are_the_ensemble_of_their_separate_runs(default_cfg, native_sim, native_batch):
    """Two members of 2 hypotheses in one ``run_filter`` (resampled at every unequal weighing, each among its own
    with its own key) give, bit for bit, the ``ensemble`` of the two members run apart: one robot's ensemble in
    one run; each member's weights sum to 1 / 2."""
    scn, rollout = native_batch
    stride, look = 5, 15
    rows, t_fail, length, grid, sub, seen = filter_case(rollout, 6, stride)
    noise = np.zeros((rows.size, grid.size, 6))
    twin = twin_core.TwinConfig(look=look, stride=stride, resample_below=1.0, shrink=0.2, velocity="own",
                                gains=state.StateGains(pose_gain=0.5, velocity_gain=0.3))
    params = [constants.prior_params(jax.random.key(10 + m), default_cfg, rows.size, 2) for m in range(2)]
    keys = [jax.random.key(20 + m) for m in range(2)]
    run = lambda p, key: twin_core.run_filter(native_sim, scn.take(rows), sub, grid, length, seen, noise, p, key,
                                              twin)
    apart = [run(p, key) for p, key in zip(params, keys)]
    both = run(np.concatenate(params, axis=1), keys)
    merged = twin_filter.ensemble([{**a, "grid": grid, "pick": rows, "failed": t_fail >= 0, "t_stop": t_fail}
                                   for a in apart])
    np.testing.assert_array_equal(both["fall_in"], merged["fall_in"])
    np.testing.assert_array_equal(both["weight"], merged["weight"])
    np.testing.assert_array_equal(both["resampled"], np.stack([a["resampled"] for a in apart], 1))
    assert both["resampled"].max() > 0, "the members resampled"
    inside = grid[None] < length[:, None]
    np.testing.assert_allclose(both["weight"][:, :2].sum(1)[inside], 0.5)


def test_pose_innovation_known_answers():
    """The seen pose's difference from a hypothesis's own prediction, in the carrier's frame: the place's
    difference and the rotation about the carrier's axis between them, whatever the carrier's pose; 0 where the
    hypothesis has no prediction yet."""
    qc, pc = turn(np.array([0.7]), [1.0, 0.0, 0.0]), np.array([[0.3, 0.4, 0.5]])
    rollout = SimpleNamespace(carrier_pos=np.repeat(pc[:, None], 3, 1), carrier_quat=np.repeat(qc[:, None], 3, 1))
    own = np.concatenate([np.array([[0.1, 0.0, 0.02]]), turn(np.array([0.2]), [0.0, 0.0, 1.0])], -1)
    rel = np.concatenate([np.array([[0.13, -0.01, 0.02]]), turn(np.array([0.5]), [0.0, 0.0, 1.0])], -1)
    world = np.concatenate([pc + poses.quat_product(poses.quat_product(qc, np.r_[0.0, rel[0, :3]][None]),
                                                          poses.quat_conj(qc))[:, 1:],
                            poses.quat_product(qc, rel[:, 3:])], -1)
    rows = np.zeros(2, np.int64)
    out = state.pose_innovation(rollout, rows, 2, np.repeat(world, 2, 0),
                                      np.concatenate([own, np.full((1, 7), np.nan)]))
    np.testing.assert_allclose(out[0], [0.03, -0.01, 0.0, 0.0, 0.0, 0.3], atol=1e-6)
    np.testing.assert_array_equal(out[1], np.zeros(6))


def test_state_gains_split_the_place_the_heading_and_the_contact():
    """The shares per axis of the carrier's frame (place x, y, z, rotation about x, y, z): the motion's
    correction (velocity gain on the place, spin gain about the normal, tipping gain about the horizontal axes)
    and the pose's nudge (pose gain on the place, turn gain on the heading, lift gain on the height and tilt),
    each defaulting to the one before; the defaults are the CLI's, whose options are named as the fields."""
    gains = lambda **kw: state.StateGains(**kw)
    np.testing.assert_array_equal(gains(velocity_gain=0.3).innovation_shares(), [0.3] * 6)
    np.testing.assert_array_equal(gains(velocity_gain=0.3, spin_gain=0.5).innovation_shares(), [0.3] * 3 + [0.5] * 3)
    np.testing.assert_array_equal(gains(velocity_gain=0.3, tip_gain=0.0).innovation_shares(),
                                  [0.3] * 3 + [0.0, 0.0, 0.3])
    np.testing.assert_array_equal(gains(velocity_gain=0.3, spin_gain=0.2, tip_gain=0.1).innovation_shares(),
                                  [0.3] * 3 + [0.1, 0.1, 0.2])
    np.testing.assert_array_equal(gains().nudge_shares(), [1.0] * 6)
    np.testing.assert_array_equal(gains().innovation_shares(), [0.0] * 6)
    np.testing.assert_array_equal(gains(pose_gain=0.4, turn_gain=0.2).nudge_shares(), [0.4] * 3 + [0.2] * 3)
    np.testing.assert_array_equal(gains(pose_gain=0.4, turn_gain=0.2, lift_gain=0.0).nudge_shares(),
                                  [0.4, 0.4, 0.0, 0.0, 0.0, 0.2])
    assert state.StateGains._fields == tuple(g.name for g in twin_filter.GAINS)
    assert tuple(state.StateGains._field_defaults.values()) == tuple(g.unused for g in twin_filter.GAINS)
    args = twin_filter.parser().parse_args(["--velocity", "own", "--pose-gain", "0.1", "--lift-gain", "0"])
    assert twin_filter.state_gains(args) == gains(pose_gain=0.1, lift_gain=0.0)
    assert twin_filter.state_gains(SimpleNamespace(pose_gain=0.5)) == gains(pose_gain=0.5)  # an old run


def test_nudged_pose_known_answers():
    """A restart's pose moved from a hypothesis's own towards the seen one: the gain's share of the place's
    difference and of the rotation's angle about the same axis; the seen pose where the hypothesis has none;
    on_carrier undoes the carrier's pose."""
    own = np.concatenate([np.array([[0.1, 0.0, 0.02]]), turn(np.array([0.2]), [0.0, 0.0, 1.0])], -1)
    seen = np.concatenate([np.array([[0.2, -0.1, 0.02]]), turn(np.array([1.0]), [0.0, 0.0, 1.0])], -1)
    for gain, place, angle in ((0.0, [0.1, 0.0, 0.02], 0.2), (0.25, [0.125, -0.025, 0.02], 0.4),
                               (1.0, [0.2, -0.1, 0.02], 1.0)):
        out = poses.nudged(own, seen, gain)
        np.testing.assert_allclose(out[0, :3], place, atol=1e-12)
        np.testing.assert_allclose(out[:, 3:], turn(np.array([angle]), [0.0, 0.0, 1.0]), atol=1e-12)
    np.testing.assert_allclose(poses.nudged(np.full((1, 7), np.nan), seen, 0.3), seen)
    apart = poses.nudged(own, seen, [1.0] * 3 + [0.25] * 3)  # the seen place, a quarter of the turn
    np.testing.assert_allclose(apart[0, :3], seen[0, :3], atol=1e-12)
    np.testing.assert_allclose(apart[:, 3:], turn(np.array([0.4]), [0.0, 0.0, 1.0]), atol=1e-12)
    # the lift gain: a tilt about the carrier's x (and a height) the hypothesis's own, the heading and place seen
    tilted = lambda tilt, yaw: poses.quat_product(turn(np.array([yaw]), [0.0, 0.0, 1.0]),
                                                        turn(np.array([tilt]), [1.0, 0.0, 0.0]))
    own_t = np.concatenate([np.array([[0.1, 0.0, 0.02]]), tilted(0.05, 0.2)], -1)
    seen_t = np.concatenate([np.array([[0.2, -0.1, 0.03]]), tilted(0.05, 1.0)], -1)
    kept = poses.nudged(own_t, seen_t, state.StateGains(lift_gain=0.0).nudge_shares())
    np.testing.assert_allclose(kept[0, :3], [0.2, -0.1, 0.02], atol=1e-12)
    np.testing.assert_allclose(kept[:, 3:], seen_t[:, 3:], atol=1e-9)  # the same tilt: only the heading turns
    flat = np.concatenate([np.array([[0.1, 0.0, 0.02]]), turn(np.array([0.3]), [0.0, 0.0, 1.0])], -1)
    seen_f = np.concatenate([np.array([[0.1, 0.0, 0.02]]), tilted(0.04, 0.3)], -1)  # seen tilted 0.04 about x
    half = poses.nudged(flat, seen_f, state.StateGains(lift_gain=0.5).nudge_shares())
    np.testing.assert_allclose(half[:, 3:], tilted(0.02, 0.3), atol=1e-9)
    swing, twist = poses.swing_twist(tilted(0.04, 1.2))
    np.testing.assert_allclose(twist, tilted(0.0, 1.2), atol=1e-12)  # the heading's turn about the normal
    np.testing.assert_allclose(poses.quat_product(swing, twist), tilted(0.04, 1.2), atol=1e-12)
    assert abs(poses.quat_rotvec(swing)[0, 2]) < 1e-12  # the swing's axis is horizontal
    with pytest.raises(ValueError, match="tilt's shares"):
        poses.nudged(own, seen, [1.0, 1.0, 1.0, 0.5, 0.4, 1.0])
    qc, pc = turn(np.array([0.7]), [1.0, 0.0, 0.0]), np.array([[0.3, 0.4, 0.5]])
    world = np.concatenate([pc + poses.quat_product(poses.quat_product(qc, np.r_[0.0, own[0, :3]][None]),
                                                          poses.quat_conj(qc))[:, 1:],
                            poses.quat_product(qc, own[:, 3:])], -1)
    np.testing.assert_allclose(poses.on_carrier(pc, qc, world), own, atol=1e-6)


def test_report_scores_the_picked_rule_also_where_the_resimulation_repeats_the_labels():
    """Where another machine's physics gives a trajectory another outcome than its label, the picked rule is
    scored on all and, in a second row, without those trajectories: a success that falls there and is foreseen
    is an FP-1 of the first row only."""
    look, grid = 45, np.arange(0, 15, 3)
    failed = np.array([True, False, True, False, False])

    def run(agree):  # one hypothesis: a fall 5 frames ahead at every restart of the failures and of row 3
        fall_in = np.full((5, 1, grid.size), look + 1)
        fall_in[[0, 2, 3]] = 5
        return {"fall_in": fall_in, "weight": np.ones((5, 1, grid.size)), "grid": grid, "length": np.full(5, 15),
                "pick": np.arange(5), "t_stop": np.where(failed, 9, -1), "failed": failed, "agree": agree,
                "resampled": np.zeros(5, np.int64), "params": np.zeros((5, 1, 8))}

    args = SimpleNamespace(pick="val", score="test", look=look, particles=1, stride=3, sigma_mm=2.0,
                           sigma_deg=float("inf"), resample_below=0.5, shrink=0.2, place_noise=0.0, known=[])
    disagree = np.array([True, True, True, False, True])
    text = twin_filter.report({"val": run(np.ones(5, bool)), "test": run(disagree)}, args)
    rows = [line for line in text.splitlines() if line.startswith("| picked") or line.startswith("| the same")]
    assert len(rows) == 2, text
    cells = lambda line: [c.strip() for c in line.split("|")[2:-1]]  # precision ... FP-2
    assert cells(rows[0]) == ["0.667", "0.800", "1.000", "2", "2", "0", "1", "0"]
    assert "the 4 whose" in rows[1] and cells(rows[1]) == ["1.000", "1.000", "1.000", "2", "2", "0", "0", "0"]
    single = twin_filter.report({"val": run(np.ones(5, bool)), "test": run(np.ones(5, bool))}, args)
    assert "the same on" not in single
    flipped = {**run(np.ones(5, bool)), "flipped": ~disagree}  # relabelled here: row 3's outcome was the float's
    rows = [line for line in twin_filter.report({"val": run(np.ones(5, bool)), "test": flipped}, args).splitlines()
            if line.startswith("| the same")]
    assert len(rows) == 1 and "the 4 whose outcome both builds share" in rows[0], rows
    assert cells(rows[0]) == ["1.000", "1.000", "1.000", "2", "2", "0", "0", "0"]


def test_pooled_scores_every_rule_on_both_splits_together():
    """Two splits of two trajectories each, one hypothesis: the first split's failure foreseen in time by every
    rule, its success quiet; the second split's success foreseen to fall 40 frames ahead (seen by the rules
    within 45 only) and its failure foreseen after its t_stop (FP-2 under every rule)."""
    look, grid = 45, np.arange(0, 30, 3)

    def run(fall_in, failed, t_stop):
        return {"fall_in": np.asarray(fall_in)[:, None], "weight": np.ones((2, 1, grid.size)), "grid": grid,
                "length": np.full(2, 30), "pick": np.arange(2), "failed": np.asarray(failed),
                "t_stop": np.asarray(t_stop)}

    quiet = np.full(grid.size, look + 1)
    first = run([np.where(grid >= 6, 5, look + 1), quiet], [True, False], [12, -1])
    second = run([np.full(grid.size, 40), np.where(grid >= 21, 2, look + 1)], [False, True], [-1, 15])
    rows = twin_filter.pooled([first, second], look)
    assert len(rows) == 10
    within45, within30 = rows["within 45, share >= 0.5"], rows["within 30, share >= 0.5"]
    assert (within45["TP"], within45["TN"], within45["FP-1"], within45["FP-2"]) == (1, 1, 1, 1), within45
    assert (within30["TP"], within30["TN"], within30["FP-1"], within30["FP-2"]) == (1, 2, 0, 1), within30
    line = twin_filter.pooled_line([first, second], look)
    assert "4 trajectories" in line and "precision 0.417" in line, line  # (1/3 * 5 + 1/2 * 5) / 10


def test_ensemble_risk_is_the_mean_of_the_runs_risks_and_refuses_other_trajectories():
    """Two runs of one trajectory (2 and 3 hypotheses, 2 grid frames): the ensemble's posterior risk is the mean
    of theirs at every frame; a run of another trajectory or with other labels is refused."""
    grid = np.array([0, 3])
    labels = {"grid": grid, "pick": np.array([7]), "failed": np.array([True]), "t_stop": np.array([12])}
    a = {"fall_in": np.array([[[5, 50], [50, 50]]]), "weight": np.array([[[0.5, 0.2], [0.5, 0.8]]]),
         "agree": np.array([True]), **labels}
    b = {"fall_in": np.array([[[50, 2], [1, 50], [50, 50]]]), "weight": np.array([[[0.2, 0.6], [0.3, 0.2], [0.5, 0.2]]]),
         "agree": np.array([False]), **labels}
    merged = twin_filter.ensemble([a, b])
    assert merged["fall_in"].shape == (1, 5, 2)
    risk = lambda run: twin_core.posterior_risk(run["fall_in"], run["weight"], 30)
    np.testing.assert_allclose(risk(merged), [[(0.5 + 0.3) / 2, (0.0 + 0.6) / 2]])
    np.testing.assert_allclose(risk(merged), (risk(a) + risk(b)) / 2)
    assert not merged["agree"][0]  # scored apart where any member's re-simulation differs from the label
    with pytest.raises(ValueError, match="same trajectories"):
        twin_filter.ensemble([a, {**b, "pick": np.array([8])}])
    with pytest.raises(ValueError, match="same labels"):  # relabelled elsewhere: another t_stop
        twin_filter.ensemble([a, {**b, "t_stop": np.array([14])}])


def test_cost_counts_every_restart_within_its_trajectory_against_the_motion(default_cfg):
    """Two trajectories of 6 and 9 frames on the grid 0, 3, 6: 2 + 3 restarts, each 4 hypotheses x 10 frames x
    the config's substeps; 15 frames at the frame rate; 2 threads for 3 s of wall time, 4.5 s of CPU time."""
    cfg = default_cfg
    run = {"grid": np.array([0, 3, 6]), "length": np.array([6, 9])}
    line = twin_filter.cost_line([run], cfg, 4, 10, 3.0, 2, 4.5)
    steps = 5 * 4 * 10 * cfg.physics.substeps
    motion = 15 / cfg.physics.frame_rate_hz
    assert "(5 restarts of 4 hypotheses x 10 frames)" in line, line
    assert f"{4.5 / motion:.2f} CPU-seconds per second of motion" in line, line
    assert f"({steps / 4.5 / 1e3:.0f} k steps per CPU-second; wall x threads {2 * 3.0 / motion:.2f}" in line, line


def test_joined_samples_score_as_their_trajectories_pooled_and_refuse_overlap(tmp_path, capsys):
    """Two disjoint samples' runs of one split (grids of 2 and 3 restarts): joined, every rule scores as the
    two runs' trajectories pooled (the shorter grid's padding alarms nothing), the per-trajectory arrays line
    up; a shared trajectory or another stride is refused; ``--compare a+b`` reads the pair as one run."""
    look = 45

    def run(pick, grid, fall_in, failed, t_stop, length):
        n = len(pick)
        return {"fall_in": np.asarray(fall_in)[:, None], "weight": np.ones((n, 1, len(grid))), "grid": np.asarray(grid),
                "length": np.asarray(length), "pick": np.asarray(pick), "failed": np.asarray(failed),
                "t_stop": np.asarray(t_stop), "agree": np.ones(n, bool), "resampled": np.arange(n)}

    a = run([1, 4], [0, 3], [[50, 5], [50, 50]], [True, False], [9, -1], [6, 6])
    b = run([2, 7], [0, 3, 6], [[50, 50, 50], [50, 50, 2]], [False, True], [-1, 7], [9, 9])
    both = twin_filter.joined([a, b], look)
    assert both["fall_in"].shape == (4, 1, 3) and list(both["pick"]) == [1, 4, 2, 7]
    assert both["fall_in"][0, 0, 2] == look + 1 and both["weight"][0, 0, 2] == 0.0
    assert list(both["resampled"]) == [0, 1, 0, 1]
    rows, pooled = twin_filter.rules(both, look), twin_filter.pooled([a, b], look)
    assert rows == pooled
    assert rows["within 45, share >= 0.5"]["TP"] == 2  # the first falls in 5 frames at 3, the fourth in 2 at 6
    with pytest.raises(ValueError, match="disjoint"):
        twin_filter.joined([a, {**b, "pick": np.array([4, 7])}], look)
    with pytest.raises(ValueError, match="same stride"):
        twin_filter.joined([a, {**b, "grid": np.array([0, 4, 8])}], look)
    for name, part in (("a", a), ("b", b)):
        twin_filter.write_splits(tmp_path / f"{name}.npz", {"val": part, "test": part})
    pair = f"{tmp_path / 'a.npz'}+{tmp_path / 'b.npz'}"
    assert twin_filter.main(["--compare", pair, pair, "--mean"]) == 0
    table = capsys.readouterr().out
    assert table.count(f"| {tmp_path / 'a.npz'} + {tmp_path / 'b.npz'} |") == 2 and "the mean risk of the 2" in table
    assert table.count(twin_filter.compare_row("x", {"val": both, "test": both}, "val", "test", look)[4:]) == 3
    with pytest.raises(SystemExit) as stop:  # a run of one sample beside the pair: not the same trajectories
        twin_filter.main(["--compare", pair, str(tmp_path / "a.npz"), "--mean"])
    assert stop.value.code == 2 and "same trajectories" in capsys.readouterr().err


@pytest.mark.parametrize("argv, says", [
    (["--velocity-gain", "0.5"], "--velocity-gain must lie in [0, 1] and goes with --velocity own"),
    (["--velocity", "own", "--velocity-gain", "1.5"], "--velocity-gain must lie in [0, 1]"),
    (["--velocity", "own", "--spin-gain", "-0.1"], "--spin-gain must lie in [0, 1]"),
    (["--tip-gain", "0"], "--tip-gain must lie in [0, 1] and goes with --velocity own"),
    (["--turn-gain", "0.1"], "--turn-gain must lie in (0, 1] and goes with --velocity own"),
    (["--velocity", "own", "--pose-gain", "0"], "--pose-gain must lie in (0, 1]"),
    (["--velocity", "own", "--seen-gain", "1.2"], "--seen-gain must lie in [0, 1]"),
    (["--inputs", "no/such/export.npz"], "no such file: no/such/export.npz"),
    (["--mean"], "--mean and --labels go with --compare"),
    (["--members", "0"], "--members and --particles must be at least 1"),
    (["--only", "test"], "--only names --pick or --score and goes with --save"),
    (["--only", "train", "--save", "x.npz"], "--only names --pick or --score"),
    (["--merge", "out.npz", "no/such/run.npz"], "no such file: no/such/run.npz"),
    (["--sights", "4"], "--sights must lie in [1, --stride]"),
    (["--same-as", "a.npz"], "--same-as goes with --export from --dataset"),
])
def test_bad_settings_are_refused_with_a_reason(capsys, argv, says):
    """The CLI refuses out-of-range gains, gains without the state filter and missing files before it
    simulates anything, naming the reason."""
    with pytest.raises(SystemExit) as stop:
        twin_filter.main(argv)
    assert stop.value.code == 2 and says in capsys.readouterr().err


def test_one_split_alone_draws_as_in_the_run_of_both_and_merges_back(tmp_path, monkeypatch, capsys):
    """``--only``: ``simulate_splits`` simulates that split alone with the keys the run of both gives it (the
    world's and each member's); ``--merge`` writes two such runs as one ``--save``d run, refusing a split held
    twice and runs of other settings."""
    calls = {}

    def fake(inputs, split, args, key, own):
        calls.setdefault(split, []).append((jax.random.key_data(key), [jax.random.key_data(k) for k in own]))
        return {"x": np.array([len(calls)])}

    monkeypatch.setattr(twin_filter, "simulate_split", fake)
    args = SimpleNamespace(seed=3, filter_seed=None, members=2)
    both = twin_filter.simulate_splits({"val": {}, "test": {}}, ("val", "test"), args)
    alone = twin_filter.simulate_splits({"val": {}, "test": {}}, ("val", "test"), SimpleNamespace(**vars(args),
                                                                                                   only="test"))
    assert set(both) == {"val", "test"} and set(alone) == {"test"}
    (key_both, own_both), (key_alone, own_alone) = calls["test"]
    assert np.array_equal(key_both, key_alone) and len(own_alone) == 2
    assert all(np.array_equal(a, b) for a, b in zip(own_both, own_alone))
    run = lambda split, value, setting: {split: {"x": np.array([value])}, "run": {"args": np.array(setting)}}
    twin_filter.write_splits(tmp_path / "v.npz", run("val", 1, '{"look": 45}'))
    twin_filter.write_splits(tmp_path / "t.npz", run("test", 2, '{"look": 45}'))
    twin_filter.write_splits(tmp_path / "t60.npz", run("test", 2, '{"look": 60}'))
    assert twin_filter.main(["--merge", str(tmp_path / "m.npz"), str(tmp_path / "v.npz"), str(tmp_path / "t.npz")]) == 0
    merged = twin_filter.read_saved(tmp_path / "m.npz")
    assert merged["val"]["x"][0] == 1 and merged["test"]["x"][0] == 2 and "look" in str(merged["run"]["args"])
    for others, says in (([tmp_path / "t.npz", tmp_path / "t.npz"], "different splits"),
                         ([tmp_path / "v.npz", tmp_path / "t60.npz"], "settings; these differ")):
        with pytest.raises(SystemExit) as stop:
            twin_filter.main(["--merge", str(tmp_path / "x.npz"), *map(str, others)])
        assert stop.value.code == 2 and says in capsys.readouterr().err


def test_runs_are_scored_against_another_labelling_of_the_same_trajectories():
    """``--labels``: each split's run takes the dataset's t_stop at its picks (a later t_stop turns a late alarm
    into a timely one), and refuses a dataset whose outcomes are not the run's."""
    run = {"fall_in": np.array([[[50, 5, 1]]]), "weight": np.ones((1, 1, 3)), "grid": np.array([0, 3, 6]),
           "length": np.array([9]), "pick": np.array([2]), "failed": np.array([True]), "t_stop": np.array([2])}
    late = twin_filter.rules(run, 45)["within 45, share >= 0.5"]
    assert late["FP-2"] == 1  # the alarm at frame 3 comes after t_stop 2
    data = SimpleNamespace(trajectories={"failed": np.array([False, False, True]), "t_stop": np.array([-1, -1, 4])})
    sweep = twin_filter.with_labels({"test": run}, data)["test"]
    assert twin_filter.rules(sweep, 45)["within 45, share >= 0.5"]["TP"] == 1 and sweep["fall_in"] is run["fall_in"]
    with pytest.raises(ValueError, match="outcomes differ"):
        twin_filter.with_labels({"test": {**run, "pick": np.array([0])}}, data)


def test_same_as_takes_the_exports_trajectories_and_refuses_other_scenarios():
    """``--same-as``: an export of another labelling takes the other export's indices where the dataset holds the
    same scenarios there, and refuses a split it lacks, indices past the dataset or scenarios that differ."""

    class Data:
        def __init__(self, mass):
            self.scenario = SimpleNamespace(take=lambda i: SimpleNamespace(object_mass=mass[i]))
            self.size = mass.size

        def __len__(self):
            return self.size

    mass = np.array([0.1, 0.2, 0.3, 0.4])
    other = {"pick": np.array([1, 3]), "scenario.object_mass": mass[[1, 3]]}
    assert np.array_equal(twin_filter.same_picks(Data(mass), other), [1, 3])
    with pytest.raises(ValueError, match="differ in object_mass"):
        twin_filter.same_picks(Data(mass + 1e-6), other)
    with pytest.raises(ValueError, match="the dataset has 2"):
        twin_filter.same_picks(Data(mass[:2]), other)
    with pytest.raises(ValueError, match="no such split"):
        twin_filter.same_picks(Data(mass), {})
