"""t_stop search against synthetic oracles with known answers."""

import numpy as np
import pytest

from prefail_jax.labeling import STRATEGIES, expected_rounds, search_stop_frames


def threshold_oracle(t_stop):
    """Fails exactly for stop frames after the rollout's t_stop (a monotone outcome)."""
    calls = []

    def oracle(rows, frames):
        calls.append((rows.copy(), frames.copy()))
        return frames > t_stop[rows]

    return oracle, calls


@pytest.mark.parametrize("strategy", STRATEGIES)
def test_known_threshold_including_edges(strategy):
    rng = np.random.default_rng(3)
    t_fail = rng.integers(1, 160, 300)
    t_stop = np.array([rng.integers(-1, f) for f in t_fail])
    # Edges: fails at the very first frame, no safe frame at all, safe until the frame before t_fail.
    t_fail = np.concatenate([t_fail, [0, 1, 5, 5, 1, 150]])
    t_stop = np.concatenate([t_stop, [-1, -1, -1, 4, 0, 149]])
    oracle, calls = threshold_oracle(t_stop)
    res = search_stop_frames(oracle, t_fail, strategy, k=5)
    np.testing.assert_array_equal(res.t_stop, t_stop)
    assert res.monotone.all()
    for rows, frames in calls:  # never asks for a frame outside [0, t_fail)
        assert np.all((frames >= 0) & (frames < t_fail[rows]))
        if strategy != "sweep":  # each round asks each rollout at most K distinct frames
            pairs = set(zip(rows.tolist(), frames.tolist()))
            assert len(pairs) == rows.size
    assert res.rounds == max(expected_rounds(int(f), strategy, 5) for f in t_fail)
    assert res.replays == sum(r.size for r, _ in calls)


def test_round_counts_follow_the_logarithm():
    # Every possible answer for t_fail = 149 at once: the batch needs the worst case of rounds.
    t_stop = np.arange(-1, 149)
    t_fail = np.full(t_stop.size, 149)
    oracle, _ = threshold_oracle(t_stop)
    assert search_stop_frames(oracle, t_fail, "bisection").rounds == 8  # ceil(log2 150)
    assert search_stop_frames(oracle, t_fail, "kary", k=7).rounds == 3  # ceil(log8 150)
    assert search_stop_frames(oracle, t_fail, "kary", k=149).rounds == 1
    sweep = search_stop_frames(oracle, t_fail, "sweep")
    assert (sweep.rounds, sweep.replays) == (1, 149 * t_stop.size)


def test_non_monotone_outcome():
    # Safe at 0-9 and 14-19, failing at 10-13 and from 20 on: the sweep's t_stop is 19 (the latest
    # safe frame before the first frame from which every later stop fails); bisection may end on the
    # earlier boundary but always on a boundary.
    safe = np.zeros(40, bool)
    safe[:10] = safe[14:20] = True

    def oracle(rows, frames):
        return ~safe[frames]

    sweep = search_stop_frames(oracle, np.array([40]), "sweep")
    assert sweep.t_stop[0] == 19 and not sweep.monotone[0]
    for strategy in ("bisection", "kary"):
        t = search_stop_frames(oracle, np.array([40]), strategy, k=3).t_stop[0]
        assert safe[t] and not safe[t + 1], (strategy, t)


def test_bad_input():
    oracle, _ = threshold_oracle(np.array([0]))
    with pytest.raises(ValueError, match="strategy"):
        search_stop_frames(oracle, np.array([3]), "golden")
    with pytest.raises(ValueError, match="t_fail"):
        search_stop_frames(oracle, np.array([-1]), "bisection")
    with pytest.raises(ValueError, match="k"):
        search_stop_frames(oracle, np.array([3]), "kary", k=0)
