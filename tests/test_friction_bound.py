"""benchmarks/friction_bound.py (experiment log row 40): the causal friction bounds on known slip series."""

import importlib.util
from pathlib import Path

import numpy as np

SPEC = importlib.util.spec_from_file_location("friction_bound", Path(__file__).resolve().parents[1] / "benchmarks" /
                                              "friction_bound.py")
friction_bound = importlib.util.module_from_spec(SPEC)
SPEC.loader.exec_module(friction_bound)


def test_bounds_follow_the_still_and_the_onset_frames_causally():
    ratio = np.array([0.1, 0.3, 0.2, 0.5, 0.6, 0.1, 0.1, 0.4, 0.9], np.float32)
    slip = np.array([0, 0, 0, 0, 1, 1, 0, 0, 0], bool)
    out = friction_bound.bounds(ratio, slip, np.array([0, 7, 9]))
    np.testing.assert_allclose(out[:7, 0], [0.1, 0.3, 0.3, 0.5, 0.5, 0.5, 0.5])  # held at 0.5: mu >= 0.5
    np.testing.assert_allclose(out[:7, 1], [3, 3, 3, 3, 0.6, 0.6, 0.6])  # slid at a peak of 0.6
    np.testing.assert_allclose(out[:7, 2], [0, 0, 0, 0, 1, 1, 1])
    np.testing.assert_allclose(out[6, 3], 2 / 7)
    np.testing.assert_allclose(out[7:], [[0.4, 3, 0, 0], [0.9, 3, 0, 0]])  # a new trajectory starts afresh


def test_observed_slip_is_a_change_between_frames_of_one_trajectory():
    motion = np.zeros((7, 6), np.float32)
    motion[3:, 1] = 5.0 + 0.5 * np.arange(4)  # the second trajectory starts 5 px off (no step at its frame 0)
    motion[1, 5] = 1.0  # a side-camera jump in the first
    seen = friction_bound.observed_slip(motion, np.array([0, 3, 7]), 0.3)
    np.testing.assert_array_equal(seen, [False, True, True, False, True, True, True])
