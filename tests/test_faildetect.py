"""The Fail-Detect baseline's band and scores, and FIPER's rule (issue 16), on synthetic data."""

import jax
import numpy as np
import pytest

from prefail_jax.evaluation import faildetect as fd


def _successes(rng, n, length=60):
    """Score series of successes: a rising mean path, noise that grows with time."""
    t = np.arange(length)
    return [0.02 * t + (0.2 + 0.01 * t) * rng.standard_normal(length) for _ in range(n)]


def test_band_keeps_its_false_alarm_rate_on_fresh_successes():
    rng = np.random.default_rng(0)
    alpha, rates = 0.1, []
    for _ in range(100):  # the guarantee is over the draw of train and calibration sets
        band = fd.conformal_band(_successes(rng, 60), _successes(rng, 99), alpha)
        assert band.kept <= 60 and np.all(band.sigma > 0)
        rates.append(np.mean(fd.band_alarms(band, _successes(rng, 200)) >= 0))
    assert np.mean(rates) <= alpha + 0.01, np.mean(rates)
    assert np.mean(rates) >= alpha - 0.04  # and it is not vacuous


def test_band_alarm_comes_at_a_step_above_it():
    rng = np.random.default_rng(1)
    band = fd.conformal_band(_successes(rng, 40), _successes(rng, 40), 0.05)
    s = band.mu.copy()
    s[37:] += 10 * band.sigma[37:] + band.h * band.sigma[37:]
    assert fd.band_alarms(band, [s, band.mu[:20]]).tolist() == [37, -1]
    # A series longer than the band meets the band's last value.
    longer = np.concatenate([band.mu, [band.tau[-1] + 1.0]])
    assert fd.band_alarms(band, [longer])[0] == band.mu.size
    assert fd.conformal_band(_successes(rng, 5), _successes(rng, 3), 0.05).h == np.inf  # too few to bound


def test_variable_lengths_pad_with_the_last_value():
    padded = fd.pad_edge([np.array([1.0, 2.0]), np.array([5.0, 6.0, 7.0])])
    np.testing.assert_array_equal(padded, [[1, 2, 2], [5, 6, 7]])
    with pytest.raises(ValueError, match="1-D"):
        fd.pad_edge([np.zeros((2, 2))])


def test_rolling_rule_is_non_causal_and_alarms_on_its_own_noise():
    rng = np.random.default_rng(2)
    flat = [rng.standard_normal(50) for _ in range(20)]
    # Any noisy series exceeds its own rolling 95th percentile somewhere: the rule flags successes too.
    assert np.mean(fd.rolling_alarms(flat) >= 0) > 0.9
    s = np.zeros(30)
    s[20] = 1.0  # the centred window sees frame 20 from frame 13 on, but only frame 20 exceeds it
    assert fd.rolling_alarms([s])[0] == 20


def test_fiper_alarms_only_where_both_scores_exceed():
    rng = np.random.default_rng(3)
    cal = [rng.standard_normal(40) for _ in range(99)]
    cal_e = [rng.standard_normal(40) for _ in range(99)]
    high, low = np.full(40, 5.0), np.zeros(40)
    step = np.concatenate([np.zeros(20), np.full(20, 5.0)])
    alarms, th = fd.fiper_alarms([high, high, low, step], [low, high, high, high], cal, cal_e, 0.05, window=4)
    assert alarms[0] == -1 and alarms[1] == 0 and alarms[2] == -1
    assert 20 <= alarms[3] <= 23  # the windowed mean crosses within the window
    assert 1.0 < th["obs"] < 3.0 and 1.0 < th["entropy"] < 3.0


def test_chunk_entropy_grows_with_the_spread_of_sampled_chunks():
    rng = np.random.default_rng(4)
    tight, wide = 0.01 * rng.standard_normal((8, 16, 6)), 1.0 * rng.standard_normal((8, 16, 6))
    assert fd.chunk_entropy(wide) > fd.chunk_entropy(tight) + 16 * 6 * 0.5 * np.log(100) * 0.8
    with pytest.raises(ValueError, match="S >= 2"):
        fd.chunk_entropy(np.zeros((1, 16, 6)))


@pytest.mark.parametrize("name", sorted(fd.SCORES))
def test_each_score_is_higher_on_shifted_inputs(name):
    rng = np.random.default_rng(5)
    # Training-like embeddings on a 3-D subspace of 16 dimensions; shifted ones leave it.
    basis = rng.standard_normal((3, 16))
    train = rng.standard_normal((2000, 3)) @ basis
    fresh = rng.standard_normal((300, 3)) @ basis
    shifted = fresh + 2.0 * rng.standard_normal((300, 16))
    kwargs = {} if name == "PCA-kmeans" else {"steps": 600, "width": 64}
    model = fd.SCORES[name].fit(train, jax.random.key(0), **kwargs)
    s_in, s_out = model.score(fresh), model.score(shifted)
    assert s_in.shape == (300,) and np.all(np.isfinite(s_in))
    # Nearly every shifted embedding scores above the in-distribution 90th percentile.
    assert np.mean(s_out > np.percentile(s_in, 90)) > 0.9, (name, np.median(s_in), np.median(s_out))
    with pytest.raises(ValueError, match="embeddings"):
        model.score(np.zeros(16))


def test_baselines_end_to_end_on_a_synthetic_dataset(tmp_path):
    """BC policy (both heads), scores, band and FIPER through the PREFAIL metrics: the synthetic
    failures light a patch in the top camera a few frames before t_stop, which the embedding shows."""
    from conftest import make_synthetic_dataset
    from prefail_jax.evaluation.baselines import BaselineConfig, plot_bands, run_baselines
    from prefail_jax.evaluation.bc_policy import PolicyConfig
    from prefail_jax.perception.features import load_features
    from prefail_jax.labeling import load_dataset

    data = load_dataset(make_synthetic_dataset(tmp_path / "syn", n=200, length=24, image_size=16))
    policy = PolicyConfig(backbone="small", steps=60, batch=32, width=64, image_features=32, state_features=16)
    # One head here (both are trained in test_bc_policy_learns_chunks_that_follow_the_state).
    cfg = BaselineConfig(policy=policy, heads=("fm",), score_steps=150, score_frames=2000, alpha=0.2)
    res = run_baselines(data, load_features(data), cfg, jax.random.key(0))
    assert len(res["rows"]) == 2 * 3 + 1  # 3 scores x (band, rolling) + FIPER
    n = res["test"].size
    for name, row in res["rows"].items():
        assert row["TP"] + row["TN"] + row["FN"] + row["FP-1"] + row["FP-2"] == n, name
    band = res["rows"]["Fail-Detect (logpZO, FM), band"]
    assert np.isfinite(res["curves"][("logpZO", "fm")]["band"].h)
    assert band["recall"] >= 0.5, band  # the band catches the lit patch in time
    rolling = res["rows"]["Fail-Detect (RND, FM), rolling p95 [non-causal]"]
    assert rolling["FP-1"] >= 0.5 * (rolling["TN"] + rolling["FP-1"])  # the non-causal rule flags successes
    plot_bands(res, data, tmp_path / "bands.png")
    assert (tmp_path / "bands.png").stat().st_size > 10_000
    with pytest.raises(ValueError, match="unknown heads"):
        BaselineConfig(heads=("gp",))


@pytest.mark.parametrize("head", ["fm", "dp"])
def test_bc_policy_learns_chunks_that_follow_the_state(head):
    from prefail_jax.evaluation.bc_policy import PolicyConfig, embed, sample_chunks, train_policy

    rng = np.random.default_rng(6)
    n = 2000
    state = rng.standard_normal((n, 12)).astype(np.float32)
    w = rng.standard_normal((12, 4 * 6)).astype(np.float32) / 3
    frames = {"images": rng.integers(0, 255, (n, 2, 8, 8, 3), dtype=np.uint8), "state": state,
              "actions": (state @ w).reshape(n, 4, 6)}
    cfg = PolicyConfig(head=head, backbone="small", chunk=4, steps=400, batch=64, width=128, image_features=16,
                       state_features=32, lr=1e-3)
    policy = train_policy(frames, cfg, jax.random.key(1))
    test = {k: v[:200] for k, v in frames.items()}
    chunks = sample_chunks(policy, embed(policy, test), jax.random.key(2), samples=4)
    assert chunks.shape == (200, 4, 4, 6)
    err = np.mean((chunks.mean(1) - test["actions"]) ** 2)
    base = np.mean((test["actions"] - test["actions"].mean(0)) ** 2)
    assert err < 0.3 * base, (err, base)  # the chunks follow the observation, not the average action
