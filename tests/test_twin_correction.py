"""benchmarks/twin_correction.py (log row 94): the restart features' and the rule families' known answers, which
restarts train the correction, and a forecast whose risk tells the outcome apart corrected to a perfect score on the
other split."""

import importlib.util
import sys
from pathlib import Path

import numpy as np

BENCH = Path(__file__).resolve().parents[1] / "benchmarks"
sys.path.insert(0, str(BENCH))
SPEC = importlib.util.spec_from_file_location("twin_correction", BENCH / "twin_correction.py")
twin_correction = importlib.util.module_from_spec(SPEC)
SPEC.loader.exec_module(twin_correction)
import twin_filter  # noqa: E402  (beside it)


def member(fall_in, weight, grid=(0, 3, 6), **labels):
    n = len(fall_in)
    run = {"fall_in": np.asarray(fall_in), "weight": np.asarray(weight, float), "grid": np.asarray(grid),
           "length": np.full(n, 9), "pick": np.arange(n), "failed": np.zeros(n, bool), "t_stop": np.full(n, -1),
           "agree": np.ones(n, bool)}
    return {**run, **{k: np.asarray(v) for k, v in labels.items()}}


def test_restart_features_known_answers():
    """Member one: half its weight falls in 5 frames; member two: none falls. Mean risk 0.25 from horizon 6 on,
    spread 0.25, lowest 0, highest 0.5, effective share 1, mean frames to a fall (25.5 + 46) / 2 of 46."""
    one = member([[[5] * 3, [50] * 3]], [[[0.5] * 3, [0.5] * 3]])
    two = member([[[50] * 3, [50] * 3]], [[[0.5] * 3, [0.5] * 3]])
    x = twin_correction.restart_features([one, two])
    assert x.shape == (1, 3, len(twin_correction.FEATURES))
    f = dict(zip(twin_correction.FEATURES, np.moveaxis(x[0], -1, 0)))
    np.testing.assert_allclose(f["risk 6"], 0.25)
    np.testing.assert_allclose(f["risk 45"], 0.25)
    np.testing.assert_allclose(f["spread 45"], 0.25)
    np.testing.assert_allclose(f["lowest 45"], 0.0)
    np.testing.assert_allclose(f["highest 45"], 0.5)
    np.testing.assert_allclose(f["effective share"], 1.0)
    np.testing.assert_allclose(f["last 45"], [0.0, 0.25, 0.25])  # the restart before's (none before the first)
    np.testing.assert_allclose(f["frame"], [0.0, 0.02, 0.04])
    np.testing.assert_allclose(f["frames to a fall"], (25.5 + 46) / 2 / 46)


def test_training_rows_are_a_failures_last_frames_before_t_stop_and_every_success_restart():
    run = member(np.zeros((2, 1, 4)), np.ones((2, 1, 4)), grid=(0, 3, 6, 9), failed=[True, False], t_stop=[7, -1],
                 length=[9, 9])
    x = np.arange(8, dtype=float).reshape(2, 4, 1)  # restart i of trajectory j: 4 j + i
    rows, target = twin_correction.training_rows(x, run, np.arange(2), window=4)
    # the failure's restarts at 3 and 6 (within 4 frames before t_stop 7), the success's at 0, 3, 6 (9: past it)
    assert list(rows[:, 0]) == [1, 2, 4, 5, 6] and list(target) == [1, 1, 0, 0, 0]
    rows, _ = twin_correction.training_rows(x, run, np.array([1]), window=4)
    assert list(rows[:, 0]) == [4, 5, 6]  # only the trajectories kept


def test_a_telling_forecast_is_corrected_to_a_perfect_score(tmp_path, capsys):
    """Forty trajectories a split, half failing at t_stop 6 with every hypothesis falling from restart 3 on: the
    correction trained on val alarms at restart 3 on test, every failure in time, no success."""
    rng = np.random.default_rng(0)

    def split():
        failed = np.arange(40) % 2 == 0
        fall_in = np.full((40, 2, 4), 50)
        fall_in[failed, :, 1:] = 10
        fall_in[~failed, 0, :] = rng.integers(60, 80, size=(20, 4))
        return member(fall_in, np.full((40, 2, 4), 0.5), grid=(0, 3, 6, 9), failed=failed,
                      t_stop=np.where(failed, 6, -1), length=np.full(40, 12))

    run = {"val": split(), "test": split()}
    twin_filter.write_splits(tmp_path / "m.npz", run)
    assert twin_correction.main([str(tmp_path / "m.npz"), "--windows", "3", "--kinds", "logistic"]) == 0
    out = capsys.readouterr().out
    assert "| logistic, positives 3 frames before t_stop |" in out
    row = next(line for line in out.splitlines() if line.startswith("| logistic"))
    assert "| 1.000 / 1.000 / 1.000 | 0 / 0 / 0 |" in row, row


def test_rule_families_known_answers():
    """One hypothesis a member: member one's object falls within 45 frames at the first two restarts, member
    two's at the last two. Mean risk (0.5, 1, 0.5): at share 0.8 it alarms at the middle restart, never twice in
    a row, both members at the middle; at 0.5 at every restart, twice from the second, both at the middle."""
    one = member([[[5, 5, 50]]], [[[1.0, 1.0, 1.0]]])
    two = member([[[50, 5, 5]]], [[[1.0, 1.0, 1.0]]])
    high, half = (twin_correction.family_flags([one, two], 45, s) for s in (0.8, 0.5))
    assert set(high) == {"mean", "twice", "2 of 2"}
    np.testing.assert_array_equal(high["mean"][0], [False, True, False])
    np.testing.assert_array_equal(high["twice"][0], [False, False, False])
    np.testing.assert_array_equal(high["2 of 2"][0], [False, True, False])
    np.testing.assert_array_equal(half["mean"][0], [True, True, True])
    np.testing.assert_array_equal(half["twice"][0], [False, True, True])
    np.testing.assert_array_equal(half["2 of 2"][0], [False, True, False])
