"""Per-frame risk labels of one trajectory from its t_stop and t_fail (paper appendix "Splines").

The knots are (t0 = 0, 0), (t_stop, 0.5) and (t_fail, 1). Between them the curve is one of:

- ``hermite`` (default, the paper's): the monotone piecewise-cubic Hermite interpolant (PCHIP,
  Fritsch-Carlson slopes), identical to ``scipy.interpolate.PchipInterpolator`` on the three knots;
- ``bezier``: on each segment a cubic Bezier ease with control values (0, 0, 1, 1), i.e. zero slope at
  every knot (smoothstep);
- ``linear``: piecewise linear;
- ``step``: 0 before t_stop, 0.5 at t_stop, 1 after.

Successful trajectories are 0 everywhere. Frames after t_fail are cut off by the dataset writer (the
appendix's hard cut-off); here they are 1. A failure with no safe frame (``t_stop = -1``) has the single
segment from (-1, 0.5) to (t_fail, 1). The binary class is 1 strictly after t_stop.

Written here rather than taken from a library: three knots need a dozen lines, and none of the packages
this project already depends on has a jittable monotone spline. A test checks it against SciPy.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp

CURVES = ("hermite", "bezier", "linear", "step")


def _pchip_end_slope(h0, h1, m0, m1):
    """SciPy's shape-preserving three-point end slope of PCHIP."""
    d = ((2 * h0 + h1) * m0 - h0 * m1) / (h0 + h1)
    d = jnp.where(jnp.sign(d) != jnp.sign(m0), 0.0, d)
    return jnp.where((jnp.sign(m0) != jnp.sign(m1)) & (jnp.abs(d) > 3 * jnp.abs(m0)), 3 * m0, d)


def _hermite(u, h, y0, y1, d0, d1):
    """Cubic Hermite on one segment of width h at normalized position u in [0, 1]."""
    h00 = 2 * u**3 - 3 * u**2 + 1
    h10 = u**3 - 2 * u**2 + u
    h01 = -2 * u**3 + 3 * u**2
    h11 = u**3 - u**2
    return h00 * y0 + h10 * h * d0 + h01 * y1 + h11 * h * d1


def risk_curve(t_stop, t_fail, num_frames: int, kind: str = "hermite") -> jax.Array:
    """(num_frames,) float32 risk of one trajectory; ``t_fail < 0`` means it succeeded (all 0).

    ``t_stop`` and ``t_fail`` are integer frames (scalars; ``jax.vmap`` this over a batch). Jittable with
    ``num_frames`` and ``kind`` static.
    """
    if kind not in CURVES:
        raise ValueError(f"curve: unknown {kind!r}; choose from {CURVES}")
    t = jnp.arange(num_frames, dtype=jnp.float32)
    t_stop = jnp.asarray(t_stop, jnp.float32)
    t_fail = jnp.asarray(t_fail, jnp.float32)
    two_segments = t_stop > 0  # else t0 and t_stop coincide (or no frame is safe): one segment
    x0 = jnp.where(two_segments, 0.0, t_stop)
    h0 = jnp.maximum(t_stop - x0, 1e-6)
    h1 = jnp.maximum(t_fail - t_stop, 1e-6)
    in_first = two_segments & (t <= t_stop)
    u = jnp.clip(jnp.where(in_first, (t - x0) / h0, (t - t_stop) / h1), 0.0, 1.0)
    lo = jnp.where(in_first, 0.0, 0.5)
    if kind == "linear":
        r = lo + 0.5 * u
    elif kind == "bezier":
        r = lo + 0.5 * (3 * u**2 - 2 * u**3)
    elif kind == "step":
        r = jnp.where(t < t_stop, 0.0, jnp.where(t == t_stop, 0.5, 1.0))
    else:
        m0, m1 = 0.5 / h0, 0.5 / h1
        w1, w2 = 2 * h1 + h0, h1 + 2 * h0
        d_mid = jnp.where(two_segments, (w1 + w2) / (w1 / m0 + w2 / m1), m1)
        d_start = _pchip_end_slope(h0, h1, m0, m1)
        d_end = jnp.where(two_segments, _pchip_end_slope(h1, h0, m1, m0), m1)
        first = _hermite(u, h0, 0.0, 0.5, d_start, d_mid)
        second = _hermite(u, h1, 0.5, 1.0, d_mid, d_end)
        r = jnp.where(in_first, first, second)
    r = jnp.where(t >= t_fail, 1.0, r)
    return jnp.where(t_fail < 0, 0.0, jnp.clip(r, 0.0, 1.0)).astype(jnp.float32)


def class_labels(t_stop, t_fail, num_frames: int) -> jax.Array:
    """(..., num_frames) int8 for t_stop, t_fail of any shape (...): 1 strictly after t_stop in a
    failed trajectory, else 0."""
    t = jnp.arange(num_frames)
    t_stop, t_fail = jnp.asarray(t_stop)[..., None], jnp.asarray(t_fail)[..., None]
    return ((t_fail >= 0) & (t > t_stop)).astype(jnp.int8)


def risk_curves(t_stop, t_fail, num_frames: int, kind: str = "hermite") -> jax.Array:
    """(B, num_frames) risks of a batch: ``risk_curve`` vmapped."""
    return _risk_curves(jnp.asarray(t_stop), jnp.asarray(t_fail), num_frames, kind)


@functools.partial(jax.jit, static_argnames=("num_frames", "kind"))
def _risk_curves(t_stop, t_fail, num_frames, kind):
    return jax.vmap(lambda s, f: risk_curve(s, f, num_frames, kind))(t_stop, t_fail)
