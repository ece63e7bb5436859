"""Risk curves: SciPy oracle for the Hermite spline, knots, monotonicity, class labels."""

import jax
import numpy as np
import pytest
from scipy.interpolate import PchipInterpolator

from prefail_jax.labeling import CURVES, class_labels, risk_curve, risk_curves

CASES = [(30, 50), (5, 80), (70, 75), (1, 10), (0, 10), (-1, 10), (148, 149)]


@pytest.mark.parametrize("t_stop,t_fail", [c for c in CASES if c[0] > 0])
def test_hermite_matches_scipy_pchip(t_stop, t_fail):
    r = np.asarray(risk_curve(t_stop, t_fail, 150))
    ref = PchipInterpolator([0, t_stop, t_fail], [0.0, 0.5, 1.0])(np.arange(t_fail + 1))
    np.testing.assert_allclose(r[:t_fail + 1], ref, atol=1e-6)


@pytest.mark.parametrize("kind", CURVES)
@pytest.mark.parametrize("t_stop,t_fail", CASES)
def test_knots_and_monotone(kind, t_stop, t_fail):
    r = np.asarray(risk_curve(t_stop, t_fail, 150, kind))
    if t_stop > 0:
        assert r[0] == 0.0
    if t_stop >= 0:
        assert r[t_stop] == pytest.approx(0.5, abs=1e-6)
    assert r[t_fail] == 1.0 and np.all(r[t_fail:] == 1.0)
    assert np.all(np.diff(r) >= -1e-7) and r.min() >= 0 and r.max() <= 1
    if t_stop > 0:  # below 0.5 up to t_stop, above after: the class boundary is at t_stop
        assert np.all(r[:t_stop] < 0.5) and np.all(r[t_stop + 1:] > 0.5)


def test_success_is_zero_and_batched_matches_single():
    t_stop = np.array([30, -1, 0, -1])
    t_fail = np.array([50, 10, 10, -1])
    batch = np.asarray(risk_curves(t_stop, t_fail, 60, "hermite"))
    assert np.all(batch[3] == 0)
    for i in range(4):
        single = jax.jit(risk_curve, static_argnums=(2, 3))(t_stop[i], t_fail[i], 60, "hermite")
        np.testing.assert_allclose(batch[i], np.asarray(single), atol=1e-6)


def test_class_labels():
    lab = np.asarray(class_labels(np.array([3, -1, -1]), np.array([6, 4, -1]), 8))
    np.testing.assert_array_equal(lab, [[0, 0, 0, 0, 1, 1, 1, 1], [1] * 8, [0] * 8])


def test_unknown_curve():
    with pytest.raises(ValueError, match="curve"):
        risk_curve(3, 6, 10, "cosine")
