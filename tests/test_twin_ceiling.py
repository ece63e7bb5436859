"""benchmarks/twin_ceiling.py (experiment log row 79): a twin with the true constants restarted from a rollout's
own states repeats that rollout, and the hypotheses change exactly the constants they name."""

import importlib.util
from pathlib import Path

import numpy as np
import pytest


SPEC = importlib.util.spec_from_file_location("twin_ceiling", Path(__file__).resolve().parents[1] / "benchmarks" /
                                              "twin_ceiling.py")
twin_ceiling = importlib.util.module_from_spec(SPEC)
SPEC.loader.exec_module(twin_ceiling)


def test_true_twin_repeats_the_rollout(native_sim, native_batch):
    scn, rollout = native_batch
    t_fail = np.asarray(rollout.fail_frame)
    assert (t_fail >= 0).sum() >= 3, "the fixture should hold a few failures"
    t = np.asarray(rollout.time).shape[1]
    length = np.where(t_fail >= 0, t_fail + 1, t)
    grid, look = np.arange(0, t, 25), 12
    fall_in, stop_fails = twin_ceiling.run_hypothesis(native_sim, scn, rollout, grid, length, [3], look)
    inside = grid[None] < length[:, None]
    expect = np.where((t_fail[:, None] >= 0) & (t_fail[:, None] - grid[None] <= look), t_fail[:, None] - grid[None],
                      look + 1)
    np.testing.assert_array_equal(fall_in[inside], expect[inside])
    assert (fall_in[~inside] == look + 1).all() and not stop_fails[~inside].any()
    # a restart whose object falls before the stop counts the stop as failed
    assert stop_fails[..., 0][inside & (fall_in <= 3)].all()


def test_hypotheses_change_the_named_constants(native_batch):
    scn, _ = native_batch
    prior = twin_ceiling.hypothesis(scn, "prior", 0.65)
    np.testing.assert_allclose(prior.contact_friction, 0.7)
    np.testing.assert_allclose(prior.object_mass, 0.65)
    np.testing.assert_array_equal(prior.object_com, 0.0)
    np.testing.assert_allclose(prior.object_inertia, np.asarray(scn.object_inertia) * (0.65 / np.asarray(
        scn.object_mass))[:, None], rtol=1e-6)
    low = twin_ceiling.hypothesis(scn, "friction=0.45+mass_com", 0.65)
    np.testing.assert_allclose(low.contact_friction, 0.45)
    scaled = twin_ceiling.hypothesis(scn, "friction*0.9", 0.65)
    np.testing.assert_allclose(scaled.contact_friction, 0.9 * np.asarray(scn.contact_friction), rtol=1e-6)
    np.testing.assert_array_equal(scaled.object_mass, scn.object_mass)
    assert twin_ceiling.hypothesis(scn, "true", 0.65) is scn
    with pytest.raises(ValueError, match="unknown part 'mass'"):
        twin_ceiling.hypothesis(scn, "friction+mass", 0.65)


def test_twin_feature_counts_down_from_the_latest_restart():
    # restarts at 0, 3, 6 (look 4): no fall seen, a fall 2 frames on, none again; then a second trajectory
    fall_in = np.array([[5, 2, 5], [0, 5, 5]])
    out = twin_ceiling.twin_feature(fall_in, np.array([0, 3, 6]), 3, 4, np.array([0, 7, 10]))
    np.testing.assert_allclose(out[:7, 0] * 5, [5, 5, 5, 2, 1, 0, 5])
    np.testing.assert_array_equal(out[:7, 1], [0, 0, 0, 1, 1, 1, 0])
    np.testing.assert_allclose(out[7:, 0] * 5, [0, 0, 0])
    assert out.dtype == np.float32 and out.shape == (10, 2)


def test_agree_rows_alarm_only_where_every_twin_foresees_the_fall():
    grid, length = np.array([0, 3, 6]), np.array([8, 10])
    a = np.array([[40, 10, 2], [50, 50, 50]])  # twin A: the first trajectory's fall within 30 from frame 3
    b = np.array([[50, 50, 5], [50, 20, 50]])  # twin B: from frame 6 only; the second's never both
    rows = twin_ceiling.agree_rows({"a": a, "b": b}, grid, length, np.array([True, False]), np.array([6, -1]), 45)
    within30 = rows["a & b: all fall within 30 frames"]
    assert (within30["TP"], within30["TN"], within30["FP-1"]) == (1, 1, 0)
    within45 = rows["a & b: all fall within 45 frames"]  # frames 0 and 3: B sees none; frame 6 <= t_stop 6: in time
    assert (within45["TP"], within45["TN"], within45["FP-2"]) == (1, 1, 0)
    late = twin_ceiling.agree_rows({"a": a, "b": b}, grid, length, np.array([True, False]), np.array([5, -1]), 45)
    assert late["a & b: all fall within 45 frames"]["FP-2"] == 1  # the same alarm after an earlier t_stop


def test_pooled_rows_alarm_where_k_of_the_saved_runs_foresee_the_fall(tmp_path):
    grid, length, failed, t_stop = np.array([0, 3, 6]), np.array([8, 10]), np.array([True, False]), np.array([3, -1])
    runs = [np.array([[40, 10, 2], [50, 50, 50]]),  # the failure's fall foreseen within 30 from frame 3 (in time)
            np.array([[50, 50, 5], [50, 20, 50]]),  # ... from frame 6 only (late); the success's fall at frame 3
            np.array([[50, 50, 50], [50, 50, 50]])]  # foresees none
    paths = []
    for i, fall_in in enumerate(runs):
        paths.append(tmp_path / f"run{i}.npz")
        np.savez(paths[-1], grid=grid, length=length, failed=failed, t_stop=t_stop, pick=np.array([4, 9]),
                 **{"fall_in/true": fall_in})
    rows = twin_ceiling.pooled_rows(paths, "true", 45)
    one = rows["true, 1 of 3 fall within 30 frames"]
    assert (one["TP"], one["FP-1"], one["TN"]) == (1, 1, 0)  # any run's alarm: the success's too
    two = rows["true, 2 of 3 fall within 30 frames"]  # both at frame 6 only: after t_stop 3
    assert (two["TP"], two["FP-2"], two["FP-1"], two["TN"]) == (0, 1, 0, 1)
    assert rows["true, 3 of 3 fall within 45 frames"]["FN"] == 1  # the third run never foresees it
    np.savez(tmp_path / "other.npz", grid=grid, length=length, failed=failed, t_stop=t_stop, pick=np.array([4, 8]),
             **{"fall_in/true": runs[0]})
    with pytest.raises(SystemExit, match="different samples"):
        twin_ceiling.pooled_rows([paths[0], tmp_path / "other.npz"], "true", 45)
    with pytest.raises(SystemExit, match="no twin 'prior'"):
        twin_ceiling.pooled_rows(paths, "prior", 45)


def test_place_noise_moves_the_restarted_object(native_sim, native_batch):
    scn, rollout = native_batch
    t = np.asarray(rollout.time).shape[1]
    length, grid = np.full(scn.batch_size, t), np.array([10, 60])
    exact, _ = twin_ceiling.run_hypothesis(native_sim, scn, rollout, grid, length, [], 5)
    far, _ = twin_ceiling.run_hypothesis(native_sim, scn, rollout, grid, length, [], 5, place_noise=5.0)
    assert (exact == 6).mean() > 0.5 and (far <= 5).all()  # metres off the panel: it drops within 5 frames
    again, _ = twin_ceiling.run_hypothesis(native_sim, scn, rollout, grid, length, [], 5, place_noise=1e-3, seed=3)
    same, _ = twin_ceiling.run_hypothesis(native_sim, scn, rollout, grid, length, [], 5, place_noise=1e-3, seed=3)
    np.testing.assert_array_equal(again, same)  # the seed fixes the error
