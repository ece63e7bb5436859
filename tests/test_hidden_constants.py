"""benchmarks/hidden_constants.py (experiment log rows 40-42): the inputs it writes into a dataset equal the
library's per-trajectory computation."""

import importlib.util
from pathlib import Path

import numpy as np
from conftest import make_synthetic_dataset

from prefail_jax.labeling.dataset import load_dataset
from prefail_jax.perception.features import OBJECT_STATE, add_features, load_features
from prefail_jax.perception.slip import bounds_from_slip, force_ratio, slip_bounds

SPEC = importlib.util.spec_from_file_location("hidden_constants", Path(__file__).resolve().parents[1] / "benchmarks" /
                                              "hidden_constants.py")
hidden_constants = importlib.util.module_from_spec(SPEC)
SPEC.loader.exec_module(hidden_constants)


def test_written_bounds_equal_each_trajectory_alone(tmp_path):
    data = load_dataset(make_synthetic_dataset(tmp_path / "syn", n=12, length=20), check_finite=False)
    rng = np.random.default_rng(1)
    plan = (rng.normal(0, 0.4, (data.num_frames, 66)) + np.eye(66)[2]).astype(np.float32)
    features = load_features(data)
    state = np.asarray(features["object_state"]).copy()
    state[:, OBJECT_STATE["velocity"]] = rng.normal(0, 0.03, (data.num_frames, 3))  # slips now and then
    features = add_features(data, {"carrier_plan": plan, "object_state": state}, overwrite=True)
    features, stats = hidden_constants.write_inputs(data, features, speed=0.02, pixels=0.1)
    assert 0 < stats["privileged slip share"] < 1 and 0 < stats["observed slip share"] < 1
    for i in (0, 7, 11):
        rows = slice(data.offsets[i], data.offsets[i + 1])
        own = np.asarray(slip_bounds(features["motion"][rows][None], plan[rows, :3][None], 0.1))[0]
        np.testing.assert_array_equal(features["slip_bound"][rows], own)
        slip = np.linalg.norm(state[rows, 3:5], axis=1) > 0.02
        true = np.asarray(bounds_from_slip(force_ratio(plan[rows, :3])[None], slip[None]))[0]
        np.testing.assert_array_equal(features["friction_bound"][rows], true)
        assert features["slip_bound"][rows][0, 2] == 0  # a trajectory starts without slip
    np.testing.assert_array_equal(features["margins"], state[:, 6:8])
    # rel_size from the re-projected contours: the object smaller than the carrier in both cameras.
    assert features["rel_size"].shape == (data.num_frames, 6)
    assert np.all((features["rel_size"] > 0) & (features["rel_size"] < 1))
    assert np.all(features["rel_size"][:, [0, 3]] >= features["rel_size"][:, [1, 4]])  # major >= minor
