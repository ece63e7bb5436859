"""Fail-Detect and FIPER beside PREFAIL on the same dataset, measured by the same metrics (issue 16).

``run_baselines`` trains the behaviour-cloning policy (``bc_policy``) once per head on the training
split's successful trajectories, fits every score (``faildetect.SCORES``) on their embeddings, calibrates
the time-varying conformal band on successes neither model saw (a held-out fifth of the training
successes: the band's mean path and modulation; the validation successes: its quantile), and evaluates on the test split with
``metrics.classify`` / ``summarize``, the code PREFAIL's figures come from. Per (score, head): the
band's causal alarms, and the PREFAIL authors' non-causal rolling rule, labelled as such. Per head:
FIPER (RND on O_t and the entropy of 8 sampled action chunks, both over their conformal thresholds).
"""

from __future__ import annotations

import dataclasses

import jax
import numpy as np

from prefail_jax.evaluation import faildetect as fd
from prefail_jax.configkit import check_scalar
from prefail_jax.evaluation.bc_policy import HEADS, PolicyConfig, embed, policy_frames, sample_chunks, train_policy
from prefail_jax.evaluation.metrics import classify, summarize


@dataclasses.dataclass(frozen=True)
class BaselineConfig:
    policy: PolicyConfig = PolicyConfig()
    """the behaviour-cloning policy whose failures the baselines detect."""
    heads: tuple = ("fm", "dp")
    """policy heads trained and scored: flow matching and the diffusion-style denoiser."""
    scores: tuple = ("logpZO", "RND", "PCA-kmeans")
    """Fail-Detect's uncertainty scores (``faildetect.SCORES``)."""
    alpha: float = 0.05
    """band and FIPER: target false-alarm rate on successes."""
    score_steps: int = 2000
    """training steps of the logpZO and RND networks."""
    score_frames: int = 20000
    """training frames (subsampled) the scores are fitted on."""
    samples: int = 8
    """FIPER: action chunks sampled per frame for the entropy."""
    fiper_window: int = 5
    """FIPER: frames of the causal mean taken of both its scores (RND and action-chunk entropy)."""
    rolling_window: int = 15
    """the NON-CAUSAL rolling p95 rule (the PREFAIL authors' evaluation of Fail-Detect): centred window."""

    def __post_init__(self):
        unknown = [h for h in self.heads if h not in HEADS] + [s for s in self.scores if s not in fd.SCORES]
        if unknown:
            raise ValueError(f"baselines: unknown heads or scores {unknown}; heads {', '.join(HEADS)}; "
                             f"scores {sorted(fd.SCORES)}")
        check_scalar("baselines.alpha", self.alpha, 1e-6, 1 - 1e-6)
        for name in ("score_steps", "score_frames", "samples", "fiper_window", "rolling_window"):
            check_scalar(f"baselines.{name}", getattr(self, name), 2 if name in ("samples", "rolling_window") else 1,
                         integer=True)


def _split_groups(data, split: str, held_out: float = 0.2) -> dict[str, np.ndarray]:
    """Trajectories per role: ``fit`` (training successes: the policy and the scores), ``band_train``
    (a held-out share of the training successes: the band's mean path and modulation), ``band_cal``
    (every validation success: the band's quantile, FIPER's thresholds) and ``test``. None of the
    band's series was seen by the models that score it."""
    failed = data.trajectories["failed"].astype(bool)
    train, val = data.split("train"), data.split("val")
    ok = train[~failed[train]]
    ok = ok[np.random.default_rng(0).permutation(ok.size)]
    cut = max(2, int(round(held_out * ok.size)))
    val_ok = val[~failed[val]]
    if ok.size - cut < 2 or val_ok.size < 2:
        raise ValueError(f"baselines: need at least {cut + 2} training and 2 validation successes, got "
                         f"{ok.size} and {val_ok.size}")
    return {"fit": np.sort(ok[cut:]), "band_train": np.sort(ok[:cut]), "band_cal": val_ok, "test": data.split(split)}


def _per_trajectory(values: np.ndarray, owner: np.ndarray, traj: np.ndarray) -> list:
    """Per-frame values (F,) of frames owned by ``owner`` (F,) as one series per trajectory of ``traj``."""
    return [values[owner == i] for i in traj]


def _summary(alarms: np.ndarray, data, traj: np.ndarray) -> dict:
    failed = data.trajectories["failed"][traj].astype(bool)
    t_stop = data.trajectories["t_stop"][traj]
    return summarize(classify(alarms, failed, t_stop), alarms, t_stop)


def run_baselines(data, features, cfg: BaselineConfig, key: jax.Array, split: str = "test",
                  progress: bool = False) -> dict:
    """Metrics rows (name -> ``summarize`` dict) of every baseline variant on ``split``, with the bands
    and test score series of each (score, head) for plots."""
    groups = _split_groups(data, split)
    frames = {g: policy_frames(data, features, t, cfg.policy.chunk) for g, t in groups.items()}
    rows, curves = {}, {}
    for head in cfg.heads:
        key, kp, ks, kc = jax.random.split(key, 4)
        policy = train_policy(frames["fit"], dataclasses.replace(cfg.policy, head=head), kp, progress=progress)
        emb = {g: embed(policy, f) for g, f in frames.items()}
        sub = np.random.default_rng(0).permutation(len(emb["fit"]))[:cfg.score_frames]
        series = {}
        for name in cfg.scores:
            ks, k = jax.random.split(ks)
            kwargs = {} if name == "PCA-kmeans" else {"steps": cfg.score_steps}
            model = fd.SCORES[name].fit(emb["fit"][sub], k, **kwargs)
            series[name] = {g: _per_trajectory(model.score(emb[g]), frames[g]["traj"], groups[g])
                            for g in ("band_train", "band_cal", "test")}
            band = fd.conformal_band(series[name]["band_train"], series[name]["band_cal"], cfg.alpha)
            alarms = fd.band_alarms(band, series[name]["test"])
            rows[f"Fail-Detect ({name}, {head.upper()}), band"] = _summary(alarms, data, groups["test"])
            rolling = fd.rolling_alarms(series[name]["test"], cfg.rolling_window)
            rows[f"Fail-Detect ({name}, {head.upper()}), rolling p95 [non-causal]"] = _summary(rolling, data, groups["test"])
            curves[(name, head)] = {"band": band, "test": series[name]["test"], "alarms": alarms}
        if "RND" in series:
            ent = {g: _per_trajectory(fd.chunk_entropy(sample_chunks(policy, emb[g], kc, cfg.samples)), frames[g]["traj"],
                                      groups[g]) for g in ("band_cal", "test")}
            alarms, _ = fd.fiper_alarms(series["RND"]["test"], ent["test"], series["RND"]["band_cal"], ent["band_cal"],
                                        cfg.alpha, cfg.fiper_window)
            rows[f"FIPER (RND + chunk entropy, {head.upper()})"] = _summary(alarms, data, groups["test"])
    return {"rows": rows, "curves": curves, "test": groups["test"], "config": dataclasses.asdict(cfg)}


def plot_bands(result: dict, data, path, count: int = 4) -> None:
    """Score, band and alarm of the first (score, head) for ``count`` test trajectories (failures
    first), t_stop marked."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    (name, head), c = next(iter(result["curves"].items()))
    test = result["test"]
    failed = data.trajectories["failed"][test].astype(bool)
    order = np.concatenate([np.flatnonzero(failed)[:count // 2], np.flatnonzero(~failed)])[:count]
    fig, axes = plt.subplots(1, len(order), figsize=(3.2 * len(order), 2.6), squeeze=False)
    tau = c["band"].tau
    for ax, i in zip(axes[0], order):
        s = c["test"][i]
        ax.plot(s, lw=1, label=f"{name} score")
        ax.plot(tau[np.minimum(np.arange(len(s)), len(tau) - 1)], "k--", lw=1, label="band")
        if c["alarms"][i] >= 0:
            ax.axvline(c["alarms"][i], color="tab:red", lw=1, label="alarm")
        ts = data.trajectories["t_stop"][test[i]]
        if failed[i] and ts >= 0:
            ax.axvline(ts, color="tab:green", lw=1, ls=":", label="t_stop")
        band_note = "" if np.isfinite(c["band"].h) else ", no band: too few calibration successes"
        ax.set_title(f"{'failure' if failed[i] else 'success'} #{test[i]} ({head.upper()}{band_note})", fontsize=8)
        ax.set_xlabel("frame")
    axes[0][0].legend(fontsize=6)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
