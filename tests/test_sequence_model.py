"""benchmarks/sequence_model.py (experiment log row 44): both models are causal, and trained on a
dataset whose failures announce themselves they predict them."""

import argparse
import importlib.util
import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import make_synthetic_dataset

from prefail_jax.labeling.dataset import load_dataset
from prefail_jax.perception.features import load_features

SPEC = importlib.util.spec_from_file_location("sequence_model", Path(__file__).resolve().parents[1] / "benchmarks" /
                                              "sequence_model.py")
sequence_model = importlib.util.module_from_spec(SPEC)
sys.modules["sequence_model"] = sequence_model  # flax's dataclasses look their module up
SPEC.loader.exec_module(sequence_model)


@pytest.mark.parametrize("mode", ["window", "gru"])
def test_risk_at_a_frame_reads_no_later_frame(mode):
    net = sequence_model.SequenceRisk(mode, hidden=16)
    x = jax.random.normal(jax.random.key(0), (2, 12, 5))
    params = net.init(jax.random.key(1), x)
    later = x.at[:, 7:].add(3.0)  # frames 7.. changed
    a, b = net.apply(params, x), net.apply(params, later)
    np.testing.assert_array_equal(np.asarray(a[:, :7]), np.asarray(b[:, :7]))
    assert float(jnp.max(jnp.abs(a[:, 7:] - b[:, 7:]))) > 1e-4  # and the changed frames do count


def test_window_model_predicts_announced_failures(tmp_path):
    data = load_dataset(make_synthetic_dataset(tmp_path / "syn", n=160, length=24), check_finite=False)
    src = sequence_model.Trajectories(data, load_features(data), ["motion", "joint_vel"], anticipation=2, window=5)
    args = argparse.Namespace(seed=0, lr=3e-3, steps=120, batch=16, high=0.3, evals=2, window=5, traj_temp=1.0)
    result = sequence_model.train(src, "window", args)
    constant = 1.0 - data.trajectories["failed"][data.split("test")].mean()  # never alarm
    assert constant == 0.5 and result["accuracy"] >= 0.9 and result["recall"] == 1.0, result  # seed 0: all 16 right


def test_trajectory_loss_is_the_outcome_of_its_highest_in_time_frame():
    """The soft maximum at a low temperature is the highest logit of the in-time frames, so the term is
    the BCE of that frame against the outcome; a frame outside them (after t_stop) does not count, and a
    failure without in-time frames is left out of the mean."""
    logit = jnp.array([[-4.0, 2.0, -1.0, 9.0], [-3.0, -2.0, -5.0, -6.0], [1.0, 1.0, 1.0, 1.0]])
    in_time = jnp.array([[True, True, True, False], [True, True, True, True], [False] * 4])
    failed = jnp.array([1.0, 0.0, 1.0])
    got = float(sequence_model.trajectory_loss(logit, in_time, failed, temp=0.01))
    want = (np.log1p(np.exp(-2.0)) + np.log1p(np.exp(-2.0))) / 2  # failure's best 2 (not 9); success's 2 -> -2
    assert got == pytest.approx(want, rel=1e-4)
    src_mask = sequence_model.trajectory_loss(logit, in_time.at[0, 3].set(True), failed, temp=0.01)
    assert float(src_mask) < got  # frame 3 (logit 9) in time: the failure is caught
