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


@pytest.mark.parametrize("depth", [2, 3, 5])
def test_bisection_tree_gives_bisections_t_stop_for_any_outcome(depth):
    """Speculative bisection (``depth`` levels a round) walks the tree as plain bisection would: the same
    t_stop on random, mostly non-monotone outcomes, in ceil(rounds / depth) rounds, never more than
    2^depth - 1 distinct frames a rollout a round, and for the paper's t_fail of 149 at most 8 levels."""
    rng = np.random.default_rng(depth)
    t_fail = np.concatenate([rng.integers(0, 150, 400), [0, 1, 2, 149]])
    fails_at = [rng.random(int(t)) < rng.random() for t in t_fail]
    calls = []

    def oracle(rows, frames):
        calls.append((rows.copy(), frames.copy()))
        return np.array([fails_at[r][f] for r, f in zip(rows, frames)], bool)

    plain = search_stop_frames(oracle, t_fail, "bisection")
    calls.clear()
    tree = search_stop_frames(oracle, t_fail, "bisection", depth=depth)
    np.testing.assert_array_equal(tree.t_stop, plain.t_stop)
    assert tree.rounds == -(-plain.rounds // depth) == max(expected_rounds(int(f), "bisection", depth=depth)
                                                            for f in t_fail)
    assert plain.replays < tree.replays <= plain.replays * (2 ** depth - 1)
    for rows, frames in calls:
        assert np.all((frames >= 0) & (frames < t_fail[rows]))
        assert len(set(zip(rows.tolist(), frames.tolist()))) == rows.size
        assert np.bincount(rows).max() <= 2 ** depth - 1


def test_bisection_tree_known_nodes():
    """The depth-2 tree inside (-1, 149): the midpoint 74, then 36 below it and 111 above; inside (3, 5)
    only 4 runs."""
    from prefail_jax.labeling.search import tree_candidates, tree_narrow

    cand, ok = tree_candidates(np.array([-1, 3]), np.array([149, 5]), 2)
    np.testing.assert_array_equal(cand[0], [74, 36, 111])
    np.testing.assert_array_equal(ok, [[True, True, True], [True, False, False]])
    # 74 fails, 36 is safe: (36, 74), as two rounds of bisection would leave it.
    lo, hi = tree_narrow(np.array([-1]), np.array([149]), cand[:1], np.array([[2, 1, 0]]))
    assert (lo[0], hi[0]) == (36, 74)


def test_bisection_tree_is_the_same_in_jax():
    """The device labeller runs the same rule on JAX arrays (inside its jitted loop)."""
    import jax.numpy as jnp
    from prefail_jax.labeling.search import Round

    rng = np.random.default_rng(7)
    lo = rng.integers(-1, 100, 64)
    hi = lo + rng.integers(1, 60, 64)
    rule = Round("bisection", depth=3)
    cand, ok = rule.candidates(lo, hi)
    jcand, jok = rule.candidates(jnp.asarray(lo), jnp.asarray(hi))
    np.testing.assert_array_equal(np.asarray(jcand), cand)
    np.testing.assert_array_equal(np.asarray(jok), ok)
    outcome = np.where(ok, rng.integers(1, 3, cand.shape), 0)
    for a, b in zip(rule.narrow(lo, hi, cand, outcome),
                    rule.narrow(jnp.asarray(lo), jnp.asarray(hi), jnp.asarray(cand), jnp.asarray(outcome))):
        np.testing.assert_array_equal(np.asarray(b), a)


def test_bad_input():
    oracle, _ = threshold_oracle(np.array([0]))
    with pytest.raises(ValueError, match="strategy"):
        search_stop_frames(oracle, np.array([3]), "golden")
    with pytest.raises(ValueError, match="t_fail"):
        search_stop_frames(oracle, np.array([-1]), "bisection")
    with pytest.raises(ValueError, match="k"):
        search_stop_frames(oracle, np.array([3]), "kary", k=0)
    with pytest.raises(ValueError, match="depth"):
        search_stop_frames(oracle, np.array([3]), "bisection", depth=0)
