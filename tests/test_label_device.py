"""The jitted device labeller (MJX): its labels against the definitions, checked with host replays.

MJX on CPU is slow, so one tiny batch of box scenarios (one bucket, 1 s rollouts, short settle) is
labelled once and shared; the replays that check it run in one batched call."""

import jax
import numpy as np
import pytest

from conftest import box_config
from prefail_jax.labeling import LabelConfig, Labeler
from prefail_jax.labeling.labeler import bucket_lanes
from prefail_jax.labeling.config import ConfigError
from prefail_jax.labeling.device import DeviceLabeler
from prefail_jax.sim import SimConfig, Simulator, sample_scenarios
from prefail_jax.sim.motion import motion_end_time
from prefail_jax.sim.types import SimState


@pytest.fixture(scope="module")
def labelled():
    # settle 0.4 s: 23-frame replays, long enough for safe ones to end at rest (natively 5 of the 6 the
    # search runs, at frames 15-19)
    cfg = box_config(**{"physics.horizon_s": 1.0, "estop.settle_s": 0.4})
    scn = sample_scenarios(jax.random.key(21), cfg, 6)
    sim = Simulator(cfg, "mjx")
    labeler = Labeler(sim, LabelConfig(lanes=4))  # fewer lanes than scenarios: lanes take new jobs
    rollout, labels = labeler.label_scenarios(scn)
    return cfg, scn, sim, labeler, rollout, labels


def assert_boundaries(cfg, scn, sim, labeler, rollout, labels):
    """An e-stop at t_stop is safe and one frame later it is not: host replays (full length) of the kept
    states; successes have no t_stop."""
    failed = np.flatnonzero(labels.failed & (labels.t_stop >= 0))
    assert failed.size >= 1
    rows = np.concatenate([failed, failed])
    frames = np.concatenate([labels.t_stop[failed], labels.t_stop[failed] + 1])
    state = SimState(np.asarray(rollout.qpos)[rows, frames], np.asarray(rollout.qvel)[rows, frames])
    rep = sim.replay(scn.take(rows), state, frames, labeler.replay_frames,
                     stop_time=frames / cfg.physics.frame_rate_hz)
    fell = (np.asarray(rep.fail_frame) >= 0) | ~np.asarray(rep.valid)
    np.testing.assert_array_equal(fell, np.r_[np.zeros(failed.size, bool), np.ones(failed.size, bool)])
    assert np.all(labels.t_stop[~labels.failed] == -1)


def test_device_labels_meet_the_t_stop_definition(labelled):
    cfg, scn, sim, labeler, rollout, labels = labelled
    assert labeler.on_device and labeler.stats["fail_frame_mismatch"] == 0
    np.testing.assert_array_equal(labels.t_fail, rollout.fail_frame)  # the saved states' own t_fail
    assert labeler.stats["replays"] >= 3
    assert_boundaries(*labelled)
    # Safe replays ended at rest (23 frames, the arm still from frame 10, 3 frames held), and the host's
    # full-length replays above still find t_stop safe: the exit called nothing safe that falls later.
    assert labeler.stats["rest_exits"] >= 1
    assert 0 < labeler.stats["replay_steps"] < labeler.stats["replays"] * (labeler.replay_frames - 1) * 17
    # Rollouts end at their fall (LabelConfig.rollout_exit; these motions end after the 1 s horizon, so
    # none at rest): a failure's frames from t_fail on hold the fall's state, and the rollouts stepped
    # t_fail frames each for failures, all 29 for successes.
    t = cfg.physics.num_frames
    assert labeler.stats["rollout_rest_exits"] == 0
    assert labeler.stats["rollout_frames"] == np.sum(np.where(labels.failed, labels.t_fail, t - 1))
    for i in np.flatnonzero(labels.failed):
        np.testing.assert_array_equal(rollout.qpos[i, labels.t_fail[i]:], np.broadcast_to(
            rollout.qpos[i, labels.t_fail[i]], rollout.qpos[i, labels.t_fail[i]:].shape))


def test_device_rollouts_end_at_rest_after_their_motion(labelled):
    """Short motions (one small move, done by frame 22 of 30): the labeller ends the rollouts once the
    object has been at rest for 3 frames after the motion's end, and holds that state; in C MuJoCo's
    full-length rollouts of the same scenarios the object moves less than a millimetre after those
    frames and never falls (so the labels are those of full rollouts)."""
    cfg, scn, sim, *_ = labelled
    w = np.asarray(scn.waypoints)
    short = w.copy()
    short[:, 1] = w[:, 0] + 0.2 * (w[:, 1] - w[:, 0])
    short[:, 2:] = short[:, 1:2]
    pauses = np.zeros_like(np.asarray(scn.pauses))
    pauses[:, 0] = 0.2
    scn = scn.replace(waypoints=short, tilt_angle=np.zeros_like(np.asarray(scn.tilt_angle)), pauses=pauses)
    labeler = Labeler(sim, LabelConfig(lanes=4))  # the fixture's program (the persistent cache has it)
    rollout, labels = labeler.label_scenarios(scn)
    native = Simulator(cfg, "native").rollout(scn)
    assert not np.any(np.asarray(native.failed)) and not np.any(labels.failed)
    # each rollout stepped until the first frame of the state it holds (29 = the horizon: not at rest);
    # in MJX 5 of the 6 come to rest within the second (natively all settle below 2 mm/s by frame 24)
    pos = np.asarray(rollout.object_pos)
    held = np.array([np.argmax(np.all(p == p[-1], axis=-1)) for p in pos])
    assert labeler.stats["rollout_rest_exits"] == np.sum(held < cfg.physics.num_frames - 1) >= 4
    assert labeler.stats["rollout_frames"] == held.sum()
    # at rest on 3 frames from the first frame at or after the motion's end
    assert np.all(held >= np.ceil(np.asarray(jax.vmap(motion_end_time)(scn)) * 30) + 2)
    # and natively the object moves less than a millimetre after the frame the rollout stopped at
    nat = np.asarray(native.object_pos)
    drift = [np.abs(nat[i, held[i]:] - nat[i, held[i]]).max() for i in range(len(held))]
    assert max(drift) < 1e-3


def test_rest_exit_counts_frames_at_rest_after_the_arm_stops():
    """Known answers of the rest test (defaults: the arm still 10 frames after the stop frame; or from a
    start frame per row)."""
    from prefail_jax.labeling.device import arm_stop_frames, rest_exit_frames
    from prefail_jax.sim import SimConfig

    cfg = SimConfig()
    assert arm_stop_frames(cfg) == 10  # ceil((0.024 + 0.3) * 30)
    still = np.ones((4, 41), bool)
    still[1, 11] = False  # moving at frame 11: the count starts again
    still[2, 10:] = False  # never at rest after the stop
    ang = np.ones((4, 41), bool)
    ang[3, :13] = False  # spinning until frame 12
    np.testing.assert_array_equal(rest_exit_frames(cfg, still, ang, 3), [12, 14, -1, 15])
    np.testing.assert_array_equal(rest_exit_frames(cfg, still, ang, 1), [10, 10, -1, 13])
    # a rollout's count starts at its own frame (its motion's end), not at the arm's stop
    np.testing.assert_array_equal(rest_exit_frames(cfg, still, ang, 3, start=[0, 12, 0, 0]), [2, 14, 2, 15])


def test_device_labeller_rejects_what_it_cannot_run(labelled):
    cfg, scn, *_ = labelled
    with pytest.raises(ValueError, match="sweep"):
        DeviceLabeler(cfg, LabelConfig(strategy="sweep"))
    with pytest.raises(ConfigError, match="device"):
        LabelConfig(strategy="sweep", device="on")
    with pytest.raises(ValueError, match="lanes"):
        DeviceLabeler(cfg, LabelConfig(), worlds=4, lanes=4 * (1 + 3) + 1)  # 3 replays a round at depth 2
    with pytest.raises(ValueError, match="bucket"):
        DeviceLabeler(cfg, LabelConfig(), worlds=8).label_bucket("box", scn.replace(bucket=scn.bucket + 1))
    with pytest.raises(ValueError, match="bucket_lanes"):
        DeviceLabeler(cfg, LabelConfig(), worlds=8, lanes=8, bucket_lanes={"box": 9})


def test_buckets_step_the_lanes_their_scenarios_fill():
    """Each bucket's labeller gets its scenarios' count and a tenth, in multiples of 64, at most the cap:
    the paper preset's 540 boxes and 1,067 cylinders on 640 and 1,216 lanes, not the 2,048 of the largest."""
    lanes = bucket_lanes(["box", "cylinder", "wedge"], np.array([540, 1067, 0]), 2048)
    assert lanes == {"box": 640, "cylinder": 1216}  # no labeller for an empty bucket
    assert bucket_lanes(["box"], np.array([6]), 4) == {"box": 4}  # the cap (LabelConfig.lanes) holds
    assert bucket_lanes(["box"], np.array([3000]), 4096) == {"box": 3328}


def test_device_labels_equal_the_native_labeller_where_the_backends_agree(labelled):
    """Issue 14: the same definitions and the same answers as the host-driven native search. MJX
    (float32) and C MuJoCo (float64) rollouts part near the slipping threshold: measured here, the
    outcomes agree on all 6 worlds, t_fail differs by 1-2 frames on both failures (25 / 23, 22 / 23),
    and t_stop is the same (15, 15): the e-stop decision is less sensitive than the fall's frame."""
    cfg, scn, _, _, _, labels = labelled
    _, native = Labeler(Simulator(cfg, "native"), LabelConfig()).label_scenarios(scn)
    np.testing.assert_array_equal(native.failed, labels.failed)
    both = native.failed & labels.failed
    assert both.sum() >= 2
    assert np.all(np.abs(native.t_fail[both] - labels.t_fail[both]) <= 3)  # as tests/test_mjx.py allows
    np.testing.assert_array_equal(labels.t_stop[both], native.t_stop[both])


@pytest.fixture(scope="module")
def plain(labelled):
    """The fixture's scenarios by plain bisection on the device (one level a round): (labeller, labels)."""
    _, scn, sim, *_ = labelled
    labeler = Labeler(sim, LabelConfig(lanes=4, depth=1))
    return labeler, labeler.label_scenarios(scn)[1]


def test_device_bisection_tree_gives_plain_bisections_labels(labelled, plain):
    """The device labeller's default, two levels of the bisection tree a round: the same labels as one
    level, in fewer rounds and more replays (the same compiled rollouts, so the same t_fail too)."""
    _, _, _, labeler, _, labels = labelled
    one, out = plain
    assert labeler.device_labeler.rule.depth == 2 and one.device_labeler.rule.depth == 1
    np.testing.assert_array_equal(out.t_fail, labels.t_fail)
    np.testing.assert_array_equal(out.t_stop, labels.t_stop)
    assert labeler.stats["rounds"] < one.stats["rounds"] and labeler.stats["replays"] > one.stats["replays"]


def test_device_kary_search_ends_on_boundaries(labelled, plain):
    """K-ary rounds on the device (K = 3 slots a failure a round): every t_stop a boundary by full-length
    host replays, in fewer rounds than plain bisection."""
    cfg, scn, sim, labeler, rollout, labels = labelled
    kary = Labeler(sim, LabelConfig(lanes=4, strategy="kary", k=3))
    _, out = kary.label_scenarios(scn)
    np.testing.assert_array_equal(out.t_fail, labels.t_fail)
    assert_boundaries(cfg, scn, sim, kary, rollout, out)
    assert kary.stats["rounds"] < plain[0].stats["rounds"]


class _TimedDevice:
    """A stand-in for ``DeviceLabeler``: a bucket's labels are a known function of its scenarios and its
    nominal states C MuJoCo's, after a delay that makes the first bucket finish last."""

    def __init__(self, scn, rollout, delays):
        self.scn, self.rollout, self.delays, self.spans = scn, rollout, delays, {}

    def compile(self, families, example):
        return {}

    def label_bucket(self, family, scn):
        import time

        from prefail_jax.labeling.device import BucketLabels

        t0 = time.perf_counter()
        time.sleep(self.delays[family])
        rows = np.array([int(np.flatnonzero(np.asarray(self.scn.object_friction) == f)[0])
                         for f in np.asarray(scn.object_friction)])
        self.spans[family] = (t0, time.perf_counter())
        n = rows.size
        return BucketLabels(qpos=np.asarray(self.rollout.qpos)[rows], qvel=np.asarray(self.rollout.qvel)[rows],
                            t_fail=(rows * 3).astype(np.int32), t_stop=(rows * 3 - 1).astype(np.int32),
                            valid=np.ones(n, bool), stats=dict.fromkeys(
                                ("rounds", "replays", "rest_exits", "rollout_frames", "rollout_rest_exits", "ticks",
                                 "replay_frames"), n) | {"lane_use": 0.5})


def test_concurrent_buckets_land_in_their_rows():
    """``label.concurrent``: the buckets' loops overlap in time, the slower first bucket finishes last, and
    every scenario's labels and states land in its own row, as one after another."""
    cfg = SimConfig().with_families(["box", "cylinder"]).with_overrides({"physics.horizon_s": 0.5, "object.box_fraction": 0.5})
    scn = sample_scenarios(jax.random.key(3), cfg, 8)
    assert len(set(np.asarray(scn.bucket).tolist())) == 2
    rollout = Simulator(cfg, "native").rollout(scn)
    results = {}
    for concurrent in (False, True):
        labeler = Labeler(Simulator(cfg, "mjx"), LabelConfig(concurrent=concurrent))
        device = _TimedDevice(scn, rollout, {"box": 0.4, "cylinder": 0.05})
        labeler._device = device  # the stand-in in place of the compiled labeller
        _, labels = labeler.label_scenarios(scn)
        (b0, b1), (c0, c1) = device.spans["box"], device.spans["cylinder"]
        assert (c0 < b1 and b0 < c1) == concurrent  # the two loops' spans overlap only when concurrent
        np.testing.assert_array_equal(labels.t_fail, np.arange(8) * 3)
        np.testing.assert_array_equal(labels.t_stop, np.arange(8) * 3 - 1)
        assert labeler.stats["replays"] == 8 and labeler.stats["last_ticks"] == 8
        results[concurrent] = labels
    np.testing.assert_array_equal(results[True].risk, results[False].risk)
    other = labeler.sharing_programs(LabelConfig(concurrent=False))  # the same programs, launched in turn
    assert other.device_labeler is device and other.stats["replays"] == 0
    with pytest.raises(ValueError, match="concurrent only"):
        labeler.sharing_programs(LabelConfig(concurrent=True, lanes=8))
