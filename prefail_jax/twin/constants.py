"""The hidden constants a twin hypothesis carries: their columns, the task's prior over them, the readings a
robot measures, and the scenarios a hypothesis simulates.

A hypothesis is (..., 8) in the columns of ``PARAMS``; ``GROUPS`` names the measurable groups of columns.
"""

from __future__ import annotations

import jax
import numpy as np

from prefail_jax.sim.config import SimConfig
from prefail_jax.sim.scenario import bucket_tables, solid_inertia
from prefail_jax.sim.types import Scenario
from prefail_jax.sim.world import GRAVITY


PARAMS = ("friction", "mass", "inertia_x", "inertia_y", "inertia_z", "com_x", "com_y", "com_z")
"""The columns of a hypothesis (..., 8): contact friction, mass (kg), the inertia's factors on the solid
body's and the centre of mass as a fraction of the half-extent, per axis."""


GROUPS = {"friction": slice(0, 1), "mass": slice(1, 2), "inertia": slice(2, 5), "com": slice(5, 8)}
"""The constants ``--known`` may name and their columns of ``PARAMS``."""


def param_bounds(cfg: SimConfig) -> np.ndarray:
    """(2, 8) the prior's ends of every column of ``PARAMS`` (the task's ranges; the contact friction's
    from both surfaces' ends)."""
    oc, pc = cfg.object, cfg.panel
    lo_hi = [tuple(np.sqrt(np.multiply(oc.friction, pc.friction))), oc.mass] + [oc.inertia_scale] * 3 + \
        [oc.com_offset_frac] * 3
    return np.array(lo_hi, np.float64).T


def prior_params(key: jax.Array, cfg: SimConfig, n: int, k: int) -> np.ndarray:
    """(N, K, 8) hypotheses drawn from the task's prior: each surface's friction, the mass, the inertia
    factors and the centre of mass uniform in their ranges (``sim.scenario``), the contact friction the
    geometric mean of the two surfaces."""
    oc, pc = cfg.object, cfg.panel
    keys = jax.random.split(key, 5)
    u = lambda i, rng, shape: np.asarray(jax.random.uniform(keys[i], shape, minval=rng[0], maxval=rng[1]))
    mu = np.sqrt(u(0, oc.friction, (n, k)) * u(1, pc.friction, (n, k)))
    return np.concatenate([mu[..., None], u(2, oc.mass, (n, k))[..., None], u(3, oc.inertia_scale, (n, k, 3)),
                           u(4, oc.com_offset_frac, (n, k, 3))], axis=-1)


def particle_scenarios(cfg: SimConfig, scn: Scenario, params: np.ndarray, rows: np.ndarray) -> Scenario:
    """The scenarios ``rows`` (M,) under the hypotheses ``params`` (M, 8): everything seen kept (shape, size,
    placement, motion), the hidden constants replaced (both surfaces at the contact friction)."""
    out = scn.take(rows)
    half, mass = np.asarray(out.object_half_size, np.float64), params[:, 1]
    inertia = solid_inertia(bucket_tables(cfg), np.asarray(out.bucket), half, mass) * params[:, 2:5]
    return out.replace(object_friction=params[:, 0], panel_friction=params[:, 0], object_mass=mass,
                       object_inertia=inertia, object_com=half * params[:, 5:8])


def true_params(cfg: SimConfig, scn: Scenario) -> np.ndarray:
    """(N, 8) the hypothesis of ``PARAMS`` that is each scenario's own constants (a known answer)."""
    half, mass = np.asarray(scn.object_half_size, np.float64), np.asarray(scn.object_mass, np.float64)
    solid = solid_inertia(bucket_tables(cfg), np.asarray(scn.bucket), half, mass)
    return np.concatenate([np.asarray(scn.contact_friction, np.float64)[:, None], mass[:, None],
                           np.asarray(scn.object_inertia) / solid, np.asarray(scn.object_com) / half], axis=1)


def resample(key: jax.Array, logw: np.ndarray, params: np.ndarray, bounds: np.ndarray, shrink: float
             ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Systematic resampling with Liu-West jitter, per trajectory.

    Args:
      key: ``jax.random`` key of this step.
      logw: (M, K) log-weights of M trajectories' hypotheses.
      params: (M, K, 8) the hypotheses.
      bounds: (2, 8) the prior's ends (the jittered hypotheses are clipped into them).
      shrink: h in (0, 1): each copy moves towards the weighted mean by 1 - sqrt(1 - h^2) and gets a
        Gaussian kick of h times the weighted spread, so the cloud keeps its mean and variance.
    Returns:
      (M, K, 8) the new hypotheses, (M, K) log-weights 0 and (M, K) the hypothesis each was copied from (the
      index into K: what else a hypothesis carries goes along).
    """
    m, k = logw.shape
    k1, k2 = jax.random.split(key)
    w = np.exp(logw - logw.max(1, keepdims=True))
    w /= w.sum(1, keepdims=True)
    u = (np.arange(k) + np.asarray(jax.random.uniform(k1, (m, 1)))) / k
    idx = np.minimum(np.sum(np.cumsum(w, 1)[:, None, :] < u[..., None], axis=-1), k - 1)  # searchsorted per row
    mean = np.einsum("mk,mkp->mp", w, params)[:, None]
    spread = np.sqrt(np.einsum("mk,mkp->mp", w, (params - mean) ** 2))[:, None]
    chosen = np.take_along_axis(params, idx[..., None], axis=1)
    a = np.sqrt(1.0 - shrink ** 2)
    kick = shrink * spread * np.asarray(jax.random.normal(k2, chosen.shape))
    return np.clip(a * chosen + (1 - a) * mean + kick, bounds[0], bounds[1]), np.zeros((m, k)), idx


def read_constants(truth: np.ndarray, error: float, key: jax.Array, weight_error_n: float = 0.0,
                   friction_error: float = 0.0) -> np.ndarray:
    """(N, 8) what a robot measures of each scenario's constants ``truth`` (N, 8; ``true_params``), one reading
    a scenario: the mass with a relative Gaussian error of ``error`` (and one of ``weight_error_n`` newtons on its
    weight; never below 10 g), the centre of mass off by ``error`` times the half-extent (a wrist force-torque
    sensor's payload estimate), the friction with a relative error of ``friction_error`` (a tilt test's: the slope
    at which the object starts to slide on the carrier; 0 reads the truth); the inertia as it is (not measured).
    ``key`` draws the errors (the world's: one robot has one set of readings)."""
    measured = truth.copy()
    noise = np.asarray(jax.random.normal(key, truth.shape)) * error
    mass, com = GROUPS["mass"], GROUPS["com"]
    weighing = np.asarray(jax.random.normal(jax.random.fold_in(key, 1), truth.shape[:1]))[:, None] * weight_error_n
    measured[:, mass] = np.maximum(measured[:, mass] * (1.0 + noise[:, mass]) + weighing / GRAVITY,
                                   0.01)  # a weighing never reads a massless object
    measured[:, com] += noise[:, com]
    friction = GROUPS["friction"]  # its own draw: the payload's readings stay those of a run without it
    tilt_test = np.asarray(jax.random.normal(jax.random.fold_in(key, 4), truth.shape[:1]))[:, None]
    measured[:, friction] = np.maximum(measured[:, friction] * (1.0 + friction_error * tilt_test), 0.01)
    return measured


def reading_params(params: np.ndarray, measured: np.ndarray, known, error: float = 0.0, weight_error_n: float = 0.0,
                   friction_error: float = 0.0, spread: bool = False, key: jax.Array | None = None) -> np.ndarray:
    """The hypotheses (N, K, 8) with the ``known`` groups of ``GROUPS`` set to the readings ``measured`` (N, 8;
    ``read_constants``'s or a robot's own), the same for every hypothesis; the jitter of a resampling keeps them
    (their spread is 0) but clips them into the prior's range (its support). ``spread``: the reading is a prior,
    not a fact: each hypothesis draws its own value around it with the measurement's errors (``error``,
    ``weight_error_n``, ``friction_error``, as ``read_constants`` takes them), which the motion seen then weighs;
    ``key`` draws them (the filter's own).

    Raises:
      ValueError: an unknown group, or ``spread`` without a key.
    """
    unknown = sorted(set(known) - set(GROUPS))
    if unknown:
        raise ValueError(f"reading_params: unknown constants {unknown}; known groups: {sorted(GROUPS)}")
    if spread and key is None:
        raise ValueError("reading_params: spread draws each hypothesis's own reading and needs a key")
    mass, com, friction = GROUPS["mass"], GROUPS["com"], GROUPS["friction"]
    # (N, K, 8) one reading for every hypothesis, in the hypotheses' dtype (the spread's draws are made in it)
    reading = np.repeat(measured[:, None], params.shape[1], axis=1).astype(params.dtype)
    if spread:  # each hypothesis a draw of the truth given the reading (the error's distribution around it)
        draw = np.asarray(jax.random.normal(jax.random.fold_in(key, 2), params.shape))
        weigh = np.asarray(jax.random.normal(jax.random.fold_in(key, 3), params.shape[:2])) * weight_error_n
        reading[..., mass] = np.maximum(reading[..., mass] * (1.0 + error * draw[..., mass])
                                        + weigh[..., None] / GRAVITY, 0.01)
        reading[..., com] += error * draw[..., com]
        reading[..., friction] = np.maximum(reading[..., friction] * (1.0 + friction_error * draw[..., friction]),
                                            0.01)
    out = params.copy()
    for name in known:
        out[:, :, GROUPS[name]] = reading[:, :, GROUPS[name]]
    return out


def measured_params(params: np.ndarray, truth: np.ndarray, known: list[str], error: float, key: jax.Array,
                    weight_error_n: float = 0.0, spread: bool = False, friction_error: float = 0.0,
                    spread_key: jax.Array | None = None) -> np.ndarray:
    """``reading_params`` of the readings ``read_constants`` makes of ``truth`` (N, 8) with ``key`` (the world's);
    ``spread_key`` (default ``key``) draws the hypotheses around them (the filter's own): a simulated robot's
    hypotheses (N, K, 8)."""
    measured = read_constants(truth, error, key, weight_error_n, friction_error)
    return reading_params(params, measured, known, error, weight_error_n, friction_error, spread,
                          key if spread_key is None else spread_key)
