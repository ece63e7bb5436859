"""perception.slip (the ``slip_bound`` input): known slip series, the observed slip, and the streaming step
equal to the batched scan."""

import jax
import jax.numpy as jnp
import numpy as np

from prefail_jax.perception.slip import (CAP, bounds_from_slip, force_ratio, init_slip, observed_step, slip_bounds,
                                         threshold_px)


def test_bounds_follow_the_still_and_the_onset_frames_causally():
    ratio = np.array([[0.1, 0.3, 0.2, 0.5, 0.6, 0.1, 0.1], [0.4, 0.9, 0, 0, 0, 0, 0]], np.float32)
    slip = np.array([[0, 0, 0, 0, 1, 1, 0], [1, 0, 0, 0, 0, 0, 0]], bool)  # frame 0 is never a slip
    out = np.asarray(bounds_from_slip(ratio, slip))
    np.testing.assert_allclose(out[0, :, 0], [0.1, 0.3, 0.3, 0.5, 0.5, 0.5, 0.5])  # held at 0.5: mu >= 0.5
    np.testing.assert_allclose(out[0, :, 1], [CAP, CAP, CAP, CAP, 0.6, 0.6, 0.6])  # slid at a peak of 0.6
    np.testing.assert_allclose(out[0, :, 2], [0, 0, 0, 0, 1, 1, 1])
    np.testing.assert_allclose(out[0, :, 3], [0, 0, 0, 0, 1 / 5, 2 / 6, 2 / 7], rtol=1e-6)
    np.testing.assert_allclose(out[1, :2], [[0.4, CAP, 0, 0], [0.9, CAP, 0, 0]])  # a new trajectory starts afresh
    # The onset's bound is the largest ratio of its frame and the three before (the ICP sees a slip late).
    late = np.asarray(bounds_from_slip(np.array([[0.2, 0.9, 0.1, 0.1, 0.1, 0.3]]), np.array([[0, 0, 0, 0, 1, 1]], bool)))
    np.testing.assert_allclose(late[0, -1, :2], [0.9, 0.9])


def test_observed_slip_is_a_change_of_the_relative_motion_in_either_camera():
    motion = np.zeros((1, 6, 6), np.float32)
    motion[0, 2:, 1] = 0.4 * np.arange(4)  # the top camera drifts 0.4 px per frame from frame 3 on
    motion[0, 5, 5] = 3.0  # and the side camera jumps at frame 5
    force = np.tile(np.array([0.3, 0.4, 1.0], np.float32), (1, 6, 1))  # ratio 0.5
    out = np.asarray(slip_bounds(motion, force, 0.5))
    np.testing.assert_allclose(out[0, :, 2], [0, 0, 0, 0, 0, 1])  # 0.4 px steps are no slip; the 3 px jump is
    np.testing.assert_allclose(out[0, :, 0], [0.5] * 6, rtol=1e-6)
    np.testing.assert_allclose(out[0, :, 1], [CAP] * 5 + [0.5], rtol=1e-6)
    assert np.all(np.asarray(slip_bounds(motion, force, 0.3))[0, 3:, 2] == 1)  # a lower threshold sees the drift
    np.testing.assert_allclose(float(force_ratio(jnp.array([0.0, 0.0, -1.0]))), 0.0)  # falling: no lateral push
    assert threshold_px(64, "origin") == (0.5, 0.5) and threshold_px(128, "origin") == (1.0, 1.0)
    assert threshold_px(64) == threshold_px(64, "centroid") == (0.1, np.inf)  # the default: the top camera decides
    top_only = np.asarray(slip_bounds(motion, force, (0.5, np.inf)))
    np.testing.assert_allclose(top_only[0, :, 2], 0)  # the side camera's jump is not looked at
    np.testing.assert_allclose(np.asarray(slip_bounds(motion, force, (0.3, np.inf)))[0, 3:, 2], 1)  # the drift is


def test_streaming_step_equals_the_batched_scan_and_padding_changes_nothing():
    rng = np.random.default_rng(3)
    t = 30
    motion = np.cumsum(rng.normal(0, 0.5, (2, t, 6)), axis=1).astype(np.float32)
    force = np.concatenate([rng.normal(0, 0.4, (2, t, 2)), 1 + rng.normal(0, 0.1, (2, t, 1))], -1).astype(np.float32)
    batched = np.asarray(slip_bounds(motion, force, 0.5))
    step = jax.jit(lambda s, m, f: observed_step(s, m, f, 0.5))
    state, own = init_slip(), []
    for i in range(t):
        state, b = step(state, motion[1, i], force[1, i])
        own.append(np.asarray(b))
    np.testing.assert_allclose(np.stack(own), batched[1], rtol=1e-6)
    assert 0 < batched[..., 2].mean() < 1  # the series has still and slipping frames
    assert np.all(batched[..., 0] <= np.maximum.accumulate(np.asarray(force_ratio(force)), axis=1) + 1e-6)
    padded = np.concatenate([motion, np.repeat(motion[:, -1:], 7, 1)], 1)
    np.testing.assert_array_equal(np.asarray(slip_bounds(padded, np.concatenate(
        [force, np.repeat(force[:, -1:], 7, 1)], 1), 0.5))[:, :t], batched)


def test_the_centroid_detector_ignores_a_spin_that_the_motion_change_sees():
    """benchmarks/slip_detectors.py's two signals on drawn outlines (a 3 px square object on a 20 px
    square carrier, 30 px from the image origin): the object spinning 0.02 rad a frame about its own
    centre moves it nowhere against the carrier (centroid step 0), while the motion change reads the
    spin times the lever arm (about 0.02 x 42 px = 0.85 px); a slide of 0.3 px a frame reads 0.3 in both."""
    import importlib.util
    import sys
    from pathlib import Path

    from prefail_jax.perception.relative_motion import relative_motion

    spec = importlib.util.spec_from_file_location("slip_detectors", Path(__file__).resolve().parents[1] /
                                                  "benchmarks" / "slip_detectors.py")
    mod = importlib.util.module_from_spec(spec)
    sys.modules["slip_detectors"] = mod
    spec.loader.exec_module(mod)

    def square(half, centre, angle, n=64):
        s = np.linspace(0, 4, n, endpoint=False)
        side, f = np.floor(s).astype(int), s % 1 * 2 - 1
        corners = np.array([[1, -1], [1, 1], [-1, 1], [-1, -1], [1, -1]], np.float32)
        pts = half * (corners[side] + (corners[side + 1] - corners[side]) * ((f[:, None] + 1) / 2))
        c, s_ = np.cos(angle), np.sin(angle)
        return (pts @ np.array([[c, s_], [-s_, c]], np.float32)) + centre

    t = np.arange(6)
    car = np.stack([square(10.0, (30.0, 30.0), 0.0)] * 6)
    spin = np.stack([square(3.0, (30.0, 30.0), 0.02 * k) for k in t])
    slide = np.stack([square(3.0, (30.0 + 0.3 * k, 30.0), 0.0) for k in t])
    twin = lambda c: jnp.stack([jnp.asarray(c, jnp.float32)] * 2)
    for obj, centroid, change in ((spin, 0.0, 0.02 * np.hypot(30.0, 30.0)), (slide, 0.3, 0.3)):
        np.testing.assert_allclose(mod.centroid_step(obj, car)[1:], centroid, atol=0.02)
        motion = np.asarray(relative_motion(twin(obj), twin(car), iterations=20, reference="origin"))
        np.testing.assert_allclose(mod.motion_change(motion)[1:], change, atol=0.05)
        # the accumulated motion taken at the object's centroid (the default) reads what the centroid step does
        at_centroid = np.asarray(relative_motion(twin(obj), twin(car), iterations=20, reference="centroid"))
        np.testing.assert_allclose(mod.motion_change(at_centroid)[1:], centroid, atol=0.02)
