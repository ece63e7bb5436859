"""The labeller on real rollouts (C MuJoCo, small batch), checked by independent replays."""

import numpy as np
import pytest

from prefail_jax.labeling import LabelConfig, Labeler
from prefail_jax.sim import Simulator, SimState


@pytest.fixture(scope="module")
def labelled(native_batch, native_sim):
    scn, rollout = native_batch
    bisect = Labeler(native_sim, LabelConfig(strategy="bisection")).label(scn, rollout)
    sweep = Labeler(native_sim, LabelConfig(strategy="sweep")).label(scn, rollout)
    return scn, rollout, bisect, sweep


def test_batch_has_failures_to_label(labelled):
    _, rollout, labels, _ = labelled
    assert 3 <= labels.failed.sum() <= 20
    np.testing.assert_array_equal(labels.t_fail, np.where(rollout.valid, rollout.fail_frame, -1))


def test_estop_at_t_stop_prevents_the_fall_and_one_frame_later_does_not(labelled, default_cfg):
    scn, rollout, labels, _ = labelled
    idx = np.flatnonzero(labels.failed & (labels.t_stop >= 0))
    assert idx.size >= 3
    # A separate simulator: nothing is shared with the labeller's replays.
    fresh = Simulator(default_cfg, "native", nthread=1)
    horizon = Labeler(fresh).replay_frames
    fps = default_cfg.physics.frame_rate_hz
    for shift, should_fall in ((0, False), (1, True)):
        frames = labels.t_stop[idx] + shift
        state = SimState(rollout.qpos[idx, frames], rollout.qvel[idx, frames])
        rep = fresh.replay(scn.take(idx), state, frames, horizon, stop_time=frames / fps)
        assert rep.valid.all()
        np.testing.assert_array_equal(rep.fail_frame >= 0, np.full(idx.size, should_fall))
        if not should_fall:  # the arm has come to rest by the end of the replay
            assert np.abs(rep.joint_vel[:, -1]).max() < 1e-2


def test_bisection_agrees_with_the_sweep_where_the_outcome_is_monotone(labelled):
    _, _, bisect, sweep = labelled
    mono = sweep.failed & sweep.monotone
    assert mono.sum() >= 3
    np.testing.assert_array_equal(bisect.t_stop[mono], sweep.t_stop[mono])
    assert np.all(bisect.t_stop[sweep.failed] <= sweep.t_stop[sweep.failed])


def test_labels_follow_the_knots(labelled):
    _, rollout, labels, _ = labelled
    t = rollout.time.shape[1]
    for i in np.flatnonzero(labels.failed):
        assert labels.length[i] == labels.t_fail[i] + 1
        assert labels.risk[i, labels.t_fail[i]] == 1.0
        if labels.t_stop[i] >= 0:
            assert labels.risk[i, labels.t_stop[i]] == pytest.approx(0.5, abs=1e-6)
        assert labels.label[i, : labels.t_stop[i] + 1].sum() == 0
        assert labels.label[i, labels.t_stop[i] + 1:].all()
    ok = ~labels.failed & labels.valid
    assert np.all(labels.risk[ok] == 0) and np.all(labels.length[ok] == t)


def test_mismatched_batch_is_rejected(labelled, native_sim):
    scn, rollout, _, _ = labelled
    with pytest.raises(ValueError, match="batch"):
        Labeler(native_sim).label(scn.take(np.arange(3)), rollout)
