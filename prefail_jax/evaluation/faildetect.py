"""The Fail-Detect baseline (Xu et al., RSS 2025) and FIPER's combination (issue 16), as scores and alarms.

Fail-Detect treats failure detection as out-of-distribution detection: a scalar score per time step,
computed from an observation embedding (and action chunk) by a model fitted on SUCCESSFUL rollouts
only, and a time-varying conformal band calibrated on other successful rollouts; the alarm is the
first frame whose score reaches the band. Here:

- scores, each ``fit(x (n, d), key) -> model`` and ``model.score(x (m, d)) -> (m,)`` (higher = more
  out of distribution): ``LogpZO`` (flow matching from data to noise, score |O + v(O, 0)|^2), ``RND``
  (a trained predictor of a frozen random network, score its squared error), ``PCAKMeans`` (scikit-learn
  PCA, mean subtracted, then 64 k-means centroids; score the distance to the nearest);
- ``conformal_band`` / ``band_alarms``: the band exactly as ``FACTS.md`` section 4 gives it, with the
  finite-sample conformal quantile;
- ``rolling_alarms``: the PREFAIL authors' own NON-CAUSAL rule (a centred rolling 95th percentile of
  the trajectory's own scores), labelled as such wherever it is reported;
- ``fiper_alarms``: FIPER (NeurIPS 2025): an alarm only where both an observation score and the
  action-chunk entropy (``chunk_entropy``) exceed their conformal thresholds over a short window.

Variable-length trajectories (a documented choice): every series is padded to the longest length
with its last value (edge padding), so a trajectory that has ended keeps its final score; a test
series longer than the band uses the band's last value.
"""

from __future__ import annotations

import dataclasses
import math

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
import optax


def conformal_rank(n: int, alpha: float) -> int:
    """k = ceil((n + 1)(1 - alpha)): the k-th smallest of n exchangeable scores bounds a new one with
    probability >= 1 - alpha (k > n: no finite bound)."""
    if not 0.0 < alpha < 1.0:
        raise ValueError(f"alpha: expected (0, 1), got {alpha}")
    return math.ceil((n + 1) * (1.0 - alpha))


def pad_edge(series: list, length: int | None = None) -> np.ndarray:
    """(n, T) float64 of n 1-D series, each padded with its last value to ``length`` (default: the longest)."""
    if not series:
        raise ValueError("pad_edge: no series")
    if any(np.ndim(s) != 1 or len(s) == 0 for s in series):
        raise ValueError("pad_edge: every series must be 1-D and non-empty")
    t = length or max(len(s) for s in series)
    return np.stack([np.pad(np.asarray(s, np.float64)[:t], (0, max(0, t - len(s))), mode="edge") for s in series])


@dataclasses.dataclass(frozen=True)
class Band:
    """A time-varying conformal band: the alarm threshold tau_t = mu_t + h sigma_t."""

    mu: np.ndarray  # (T,) mean score path of the train successes
    sigma: np.ndarray  # (T,) modulation: pointwise max residual of the kept train successes
    h: float  # conformal quantile of the calibration successes' normalised maxima (inf: too few)
    alpha: float
    kept: int  # train curves kept for sigma (of n_train)
    n_train: int
    n_cal: int

    @property
    def tau(self) -> np.ndarray:
        return self.mu + self.h * self.sigma


def conformal_band(train: list, cal: list, alpha: float) -> Band:
    """The band of ``FACTS.md`` section 4 from two disjoint sets of successful series (lists of (T_i,)):
    mu_t over ``train``; residuals r_i,t = |s_i,t - mu_t|, M_i = max_t r_i,t; the curves with M_i above
    the k-th smallest (k = ceil((n + 1)(1 - alpha))) dropped; sigma_t = max of the rest + 1e-8; the
    calibration maxima c_j = max_t (s_j,t - mu_t) / sigma_t; h = their k'-th smallest,
    k' = ceil((m + 1)(1 - alpha)). A new exchangeable success then crosses the band with probability
    at most alpha."""
    t = max(max(len(s) for s in train), max(len(s) for s in cal)) if train and cal else 0
    if len(train) < 2 or len(cal) < 1:
        raise ValueError(f"conformal_band: need at least 2 train and 1 calibration series, got {len(train)} and {len(cal)}")
    s_train, s_cal = pad_edge(train, t), pad_edge(cal, t)
    mu = s_train.mean(0)
    resid = np.abs(s_train - mu)
    m_i = resid.max(1)
    k = conformal_rank(len(train), alpha)
    keep = m_i <= np.sort(m_i)[k - 1] if k <= len(train) else np.ones(len(train), bool)
    sigma = resid[keep].max(0) + 1e-8
    c = ((s_cal - mu) / sigma).max(1)
    kc = conformal_rank(len(cal), alpha)
    h = float(np.sort(c)[kc - 1]) if kc <= len(cal) else math.inf
    return Band(mu=mu, sigma=sigma, h=h, alpha=alpha, kept=int(keep.sum()), n_train=len(train), n_cal=len(cal))


def band_alarms(band: Band, series: list) -> np.ndarray:
    """(n,) first frame of each series whose score reaches the band (s_t >= tau_t), -1 for none."""
    tau = band.tau
    out = np.full(len(series), -1)
    for i, s in enumerate(series):
        s = np.asarray(s, np.float64)
        th = tau[np.minimum(np.arange(len(s)), len(tau) - 1)]
        hit = np.flatnonzero(s >= th)
        out[i] = hit[0] if hit.size else -1
    return out


def rolling_alarms(series: list, window: int = 15, q: float = 95.0) -> np.ndarray:
    """NON-CAUSAL (the PREFAIL authors' evaluation of this baseline): the first frame whose score
    exceeds the ``q``-th percentile of the trajectory's own scores in a centred window of ``window``
    frames (the future included). (n,) frames, -1 for none."""
    if window < 2:
        raise ValueError(f"window: expected at least 2 frames, got {window}")
    out = np.full(len(series), -1)
    half = window // 2
    for i, s in enumerate(series):
        s = np.asarray(s, np.float64)
        th = np.array([np.percentile(s[max(0, t - half):t + half + 1], q) for t in range(len(s))])
        hit = np.flatnonzero(s > th)
        out[i] = hit[0] if hit.size else -1
    return out


def windowed(s: np.ndarray, window: int) -> np.ndarray:
    """Causal mean over the last ``window`` frames (fewer at the start)."""
    c = np.cumsum(np.concatenate([[0.0], np.asarray(s, np.float64)]))
    t = np.arange(1, len(s) + 1)
    lo = np.maximum(0, t - window)
    return (c[t] - c[lo]) / (t - lo)


def fiper_alarms(obs: list, entropy: list, cal_obs: list, cal_entropy: list, alpha: float,
                 window: int = 5) -> tuple[np.ndarray, dict]:
    """FIPER's rule: thresholds are the conformal quantiles (``alpha`` each) of the calibration
    successes' maxima of the windowed (causal mean over ``window`` frames) observation score and
    action-chunk entropy; the alarm is the first frame where both windowed scores exceed theirs.
    Returns (n,) frames (-1: none) and the two thresholds."""
    ths = {}
    for name, cal in (("obs", cal_obs), ("entropy", cal_entropy)):
        maxima = np.sort([windowed(s, window).max() for s in cal])
        k = conformal_rank(len(cal), alpha)
        ths[name] = float(maxima[k - 1]) if k <= len(cal) else math.inf
    out = np.full(len(obs), -1)
    for i, (o, e) in enumerate(zip(obs, entropy)):
        both = (windowed(o, window) > ths["obs"]) & (windowed(e, window) > ths["entropy"])
        hit = np.flatnonzero(both)
        out[i] = hit[0] if hit.size else -1
    return out, ths


def chunk_entropy(samples: np.ndarray, eps: float = 1e-6) -> np.ndarray:
    """Action-chunk entropy per frame from S sampled chunks (..., S, H, A) of a stochastic policy: the
    differential entropy of a Gaussian with the samples' per-dimension variance (up to a constant),
    0.5 sum log(var + eps) over the H x A dimensions. (...,)."""
    x = np.asarray(samples, np.float64)
    if x.ndim < 3 or x.shape[-3] < 2:
        raise ValueError(f"chunk_entropy: expected (..., S >= 2, H, A) samples, got shape {x.shape}")
    var = x.var(axis=-3)
    return 0.5 * np.log(var + eps).sum(axis=(-2, -1))


# --- scores -------------------------------------------------------------------------------------------

class _MLP(nn.Module):
    width: int
    out: int
    depth: int = 3

    @nn.compact
    def __call__(self, x):
        for _ in range(self.depth - 1):
            x = nn.gelu(nn.Dense(self.width)(x))
        return nn.Dense(self.out)(x)


@dataclasses.dataclass(frozen=True)
class Standardizer:
    mean: np.ndarray
    std: np.ndarray

    @classmethod
    def fit(cls, x: np.ndarray) -> "Standardizer":
        x = _check_embeddings(x)
        return cls(x.mean(0), x.std(0) + 1e-6)

    def __call__(self, x):
        return (x - self.mean) / self.std


def _check_embeddings(x) -> np.ndarray:
    x = np.asarray(x, np.float32)
    if x.ndim != 2 or x.shape[0] < 2:
        raise ValueError(f"embeddings: expected (n >= 2, d), got shape {x.shape}")
    if not np.isfinite(x).all():
        raise ValueError("embeddings: not finite")
    return x


def _train(loss_fn, params, key, x: np.ndarray, steps: int, batch: int, lr: float):
    """Adam on ``loss_fn(params, batch, key)`` over random minibatches of ``x``."""
    opt = optax.adam(lr)
    state = opt.init(params)

    @jax.jit
    def update(params, state, key):
        k1, k2 = jax.random.split(key)
        idx = jax.random.randint(k1, (batch,), 0, x.shape[0])
        loss, grads = jax.value_and_grad(loss_fn)(params, jnp.asarray(x)[idx], k2)
        updates, state = opt.update(grads, state)
        return optax.apply_updates(params, updates), state, loss

    for key in jax.random.split(key, steps):
        params, state, _ = update(params, state, key)
    return params


@dataclasses.dataclass(frozen=True)
class LogpZO:
    """Fail-Detect's logpZO: a velocity field v(x, t) trained by flow matching from data x0 to noise
    x1 ~ N(0, I) (x_t = x0 + t (x1 - x0), target x1 - x0); z = O + v(O, 0) approximates O's noise and
    the score is |z|^2 (standardised embeddings)."""

    norm: Standardizer
    params: dict
    width: int

    @classmethod
    def fit(cls, x, key, width: int = 256, steps: int = 2000, batch: int = 256, lr: float = 1e-3) -> "LogpZO":
        norm = Standardizer.fit(x)
        z = norm(_check_embeddings(x))
        net = _MLP(width, z.shape[1])
        k0, key = jax.random.split(key)
        params = net.init(k0, jnp.zeros((1, z.shape[1] + 1)))

        def loss(p, x0, k):
            kt, kn = jax.random.split(k)
            t = jax.random.uniform(kt, (x0.shape[0], 1))
            x1 = jax.random.normal(kn, x0.shape)
            v = net.apply(p, jnp.concatenate([x0 + t * (x1 - x0), t], 1))
            return jnp.mean((v - (x1 - x0)) ** 2)

        return cls(norm, _train(loss, params, key, z, steps, batch, lr), width)

    def score(self, x) -> np.ndarray:
        z = jnp.asarray(self.norm(_check_embeddings(x)))
        v = _MLP(self.width, z.shape[1]).apply(self.params, jnp.concatenate([z, jnp.zeros((z.shape[0], 1))], 1))
        return np.asarray(jnp.sum((z + v) ** 2, axis=1))


@dataclasses.dataclass(frozen=True)
class RND:
    """Random network distillation: a frozen randomly initialised target network and a predictor
    trained to match it on the training embeddings; the score is the squared prediction error."""

    norm: Standardizer
    target: dict
    params: dict
    width: int
    out: int

    @classmethod
    def fit(cls, x, key, width: int = 256, out: int = 64, steps: int = 2000, batch: int = 256,
            lr: float = 1e-3) -> "RND":
        norm = Standardizer.fit(x)
        z = norm(_check_embeddings(x))
        kt, kp, key = jax.random.split(key, 3)
        target_net, pred_net = _MLP(width, out), _MLP(width, out)
        target = target_net.init(kt, jnp.zeros((1, z.shape[1])))
        params = pred_net.init(kp, jnp.zeros((1, z.shape[1])))

        def loss(p, xb, _):
            return jnp.mean((pred_net.apply(p, xb) - target_net.apply(target, xb)) ** 2)

        return cls(norm, target, _train(loss, params, key, z, steps, batch, lr), width, out)

    def score(self, x) -> np.ndarray:
        z = jnp.asarray(self.norm(_check_embeddings(x)))
        net = _MLP(self.width, self.out)
        return np.asarray(jnp.sum((net.apply(self.params, z) - net.apply(self.target, z)) ** 2, axis=1))


@dataclasses.dataclass(frozen=True)
class PCAKMeans:
    """PCA on the training embeddings (scikit-learn: the mean is subtracted before projecting), then
    k-means with ``clusters`` centroids in the PCA space; the score is the distance to the nearest."""

    pca: object
    centroids: np.ndarray

    @classmethod
    def fit(cls, x, key, components: int = 32, clusters: int = 64) -> "PCAKMeans":
        from sklearn.cluster import KMeans
        from sklearn.decomposition import PCA

        x = _check_embeddings(x)
        seed = int(jax.random.randint(key, (), 0, 2**31 - 1))
        pca = PCA(n_components=min(components, *x.shape), random_state=seed).fit(x)
        km = KMeans(n_clusters=min(clusters, x.shape[0]), n_init=1, random_state=seed).fit(pca.transform(x))
        return cls(pca, km.cluster_centers_)

    def score(self, x) -> np.ndarray:
        p = self.pca.transform(_check_embeddings(x))
        return np.sqrt(((p[:, None, :] - self.centroids[None]) ** 2).sum(-1)).min(1)


SCORES = {"logpZO": LogpZO, "RND": RND, "PCA-kmeans": PCAKMeans}
