"""The jitted device labeller (MJX): its labels against the definitions, checked with host replays.

MJX on CPU is slow, so one tiny batch of box scenarios (one bucket, 1 s rollouts, short settle) is
labelled once and shared; the replays that check it run in one batched call."""

import jax
import numpy as np
import pytest

from conftest import box_config
from prefail_jax.labeling import LabelConfig, Labeler
from prefail_jax.labeling.config import ConfigError
from prefail_jax.labeling.device import DeviceLabeler
from prefail_jax.sim import Simulator, sample_scenarios
from prefail_jax.sim.types import SimState


@pytest.fixture(scope="module")
def labelled():
    cfg = box_config(**{"physics.horizon_s": 1.0, "estop.settle_s": 0.2})
    scn = sample_scenarios(jax.random.key(21), cfg, 6)
    sim = Simulator(cfg, "mjx")
    labeler = Labeler(sim, LabelConfig(lanes=4))  # fewer lanes than scenarios: lanes take new jobs
    rollout, labels = labeler.label_scenarios(scn)
    return cfg, scn, sim, labeler, rollout, labels


def test_device_labels_meet_the_t_stop_definition(labelled):
    cfg, scn, sim, labeler, rollout, labels = labelled
    assert labeler.on_device and labeler.stats["fail_frame_mismatch"] == 0
    np.testing.assert_array_equal(labels.t_fail, rollout.fail_frame)  # the saved states' own t_fail
    failed = np.flatnonzero(labels.failed & (labels.t_stop >= 0))
    assert failed.size >= 1 and labeler.stats["replays"] >= 3
    # An e-stop at t_stop is safe and one frame later it is not: host replays of the kept states.
    rows = np.concatenate([failed, failed])
    frames = np.concatenate([labels.t_stop[failed], labels.t_stop[failed] + 1])
    state = SimState(np.asarray(rollout.qpos)[rows, frames], np.asarray(rollout.qvel)[rows, frames])
    rep = sim.replay(scn.take(rows), state, frames, labeler.replay_frames,
                     stop_time=frames / cfg.physics.frame_rate_hz)
    fell = (np.asarray(rep.fail_frame) >= 0) | ~np.asarray(rep.valid)
    np.testing.assert_array_equal(fell, np.r_[np.zeros(failed.size, bool), np.ones(failed.size, bool)])
    assert np.all(labels.t_stop[~labels.failed] == -1)


def test_device_labeller_rejects_what_it_cannot_run(labelled):
    cfg, scn, *_ = labelled
    with pytest.raises(ValueError, match="sweep"):
        DeviceLabeler(cfg, LabelConfig(strategy="sweep"))
    with pytest.raises(ConfigError, match="device"):
        LabelConfig(strategy="sweep", device="on")
    with pytest.raises(ValueError, match="lanes"):
        DeviceLabeler(cfg, LabelConfig(), worlds=4, lanes=8)
    with pytest.raises(ValueError, match="bucket"):
        DeviceLabeler(cfg, LabelConfig(), worlds=8).label_bucket("box", scn.replace(bucket=scn.bucket + 1))
