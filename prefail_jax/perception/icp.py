"""Point-to-point 2D ICP, jitted and vectorised (paper Sec. IV-B, Eq. 3-4).

``icp(source, target)`` finds the rigid map ``target ~ R(angle) @ source + translation``. Each
iteration matches every source point to its nearest target point by brute force (N x M distances,
what accelerators do best at N = 64-128); for a closed contour the match is then refined onto the two
contour segments at that sample, and points facing a gap of the target (an occluded stretch) are left
out. It optionally keeps only the best ``trim`` share of matches (outliers, occlusion) and solves the
weighted 2D rigid fit in closed form. A fixed iteration budget runs under ``lax.while_loop`` with a
per-problem convergence mask, so ``vmap`` over any batch shape works; ``icp_batch`` runs many problems
through a work queue so that finished ones do not wait for slow ones. Written here because no
maintained JAX library has it.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct


@struct.dataclass
class ICPResult:
    angle: jax.Array  # (...,) rotation (rad), counter-clockwise in the (u, v) axes
    rotation: jax.Array  # (..., 2, 2)
    translation: jax.Array  # (..., 2) pixels
    residual: jax.Array  # (...,) RMS distance of the kept matches at the solution (pixels)
    converged: jax.Array  # (...,) bool: the last update was below tol
    iterations: jax.Array  # (...,) int32 iterations that changed the estimate


def rotation_matrix(angle: jax.Array) -> jax.Array:
    c, s = jnp.cos(angle), jnp.sin(angle)
    return jnp.stack([jnp.stack([c, -s], -1), jnp.stack([s, c], -1)], -2)


def rotate(angle: jax.Array, points: jax.Array) -> jax.Array:
    """Points (..., 2) rotated by ``angle`` (broadcast against ``points.shape[:-1]``), written out rather
    than as a matrix product: accelerators run float32 products at reduced precision by default
    (TF32 on NVIDIA GPUs, about 1e-3 relative), which kept ICP's updates from ever dropping below its
    tolerance there."""
    c, s = jnp.cos(angle), jnp.sin(angle)
    u, v = points[..., 0], points[..., 1]
    return jnp.stack([c * u - s * v, s * u + c * v], -1)


def rigid_fit(a: jax.Array, b: jax.Array, weights: jax.Array) -> tuple[jax.Array, jax.Array]:
    """Closed-form weighted least-squares 2D rigid map b ~ R a + t: (angle, t)."""
    w = weights / jnp.maximum(jnp.sum(weights), 1e-12)
    ca, cb = jnp.sum(w[:, None] * a, 0), jnp.sum(w[:, None] * b, 0)
    pa, pb = a - ca, b - cb
    cross = jnp.sum(w * (pa[:, 0] * pb[:, 1] - pa[:, 1] * pb[:, 0]))
    dot = jnp.sum(w * jnp.sum(pa * pb, -1))
    angle = jnp.arctan2(cross, dot)
    return angle, cb - rotate(angle, ca)


def _squared_distances(a, b):
    """(N, M) squared distances between point sets (N, 2) and (M, 2). With two coordinates the
    differences are cheaper than the |a|^2 - 2 a.b + |b|^2 matrix product and never negative."""
    du = a[:, None, 0] - b[None, :, 0]
    dv = a[:, None, 1] - b[None, :, 1]
    return du * du + dv * dv


def argmin_last(d2):
    """``argmin`` over the last axis of non-negative ``d2`` as one integer ``min`` reduction.

    Non-negative IEEE floats order like their bit patterns, so the low ceil(log2 M) mantissa bits can
    carry the column index: one reduction then yields the index of the smallest value (ties closer
    than a relative 2^(log2 M - 23), about 1e-5 at M = 128, go to the lower index). XLA's variadic
    argmin reduction is about 3x slower on CPU, and this is the inner loop of every ICP iteration.
    """
    m = d2.shape[-1]
    low = (1 << max(1, (m - 1).bit_length())) - 1
    key = jax.lax.bitcast_convert_type(jnp.maximum(d2, 0.0), jnp.int32)
    return jnp.min((key & ~low) | jnp.arange(m, dtype=jnp.int32), axis=-1) & low


# Gaps (chords over missing stretches of a closed target) tested against every point: the longest few.
MAX_GAPS = 4


def _boundary_segments(target):
    """(M,) bool: segment i -> i+1 of a closed contour is boundary. A segment far longer than the
    contour's typical spacing bridges a gap (an occluded or missing stretch), not the boundary:
    matching to it would pull the fit into the gap."""
    seg_len = jnp.linalg.norm(jnp.roll(target, -1, axis=0) - target, axis=-1)
    return seg_len <= 3.0 * jnp.median(seg_len)


def _gap_chords(target, boundary):
    """Start and end points (G, 2) of the ``MAX_GAPS`` longest gap segments, and (G,) bool: is a gap."""
    seg_len = jnp.linalg.norm(jnp.roll(target, -1, axis=0) - target, axis=-1)
    g = min(MAX_GAPS, target.shape[0])
    _, idx = jax.lax.top_k(jnp.where(boundary, -1.0, seg_len), g)
    return target[idx], target[(idx + 1) % target.shape[0]], ~boundary[idx]


def _foot(p, a, b):
    """Nearest point to points p (..., 2) on segments a -> b (..., 2), broadcast."""
    ab = b - a
    u = jnp.clip(jnp.sum((p - a) * ab, -1) / jnp.maximum(jnp.sum(ab * ab, -1), 1e-12), 0.0, 1.0)
    return a + u[..., None] * ab


def _closest(moved, target, boundary):
    """Nearest target point of every moved point: (N, 2) points, (N,) squared distances and (N,)
    bool ``matched`` (False where the point is nearer a gap of the target than its boundary: it lies
    where the target is missing, e.g. occluded, and has no counterpart). ``boundary`` is
    ``(_boundary_segments, _gap_chords)`` for a closed contour, None for a point set."""
    nn = argmin_last(_squared_distances(moved, target))
    vertex = target[nn]
    best, best_d2 = vertex, jnp.sum((moved - vertex) ** 2, -1)
    if boundary is None:
        return best, best_d2, jnp.ones(best_d2.shape, bool)
    boundary, (gap_start, gap_end, is_gap) = boundary
    # Closest point on the closed target contour itself, not on its samples (that removes the local
    # minima where every match is one sample off). The foot of the perpendicular is sought only on
    # the two segments that meet at the nearest sample, which is the exact answer for contours
    # sampled densely relative to their curvature, at 1/M of the cost of testing every segment.
    m = target.shape[0]
    for other, seg in ((target[(nn + 1) % m], nn), (target[(nn - 1) % m], (nn - 1) % m)):
        foot = _foot(moved, vertex, other)
        d2 = jnp.sum((moved - foot) ** 2, -1)
        closer = (d2 < best_d2) & boundary[seg]
        best, best_d2 = jnp.where(closer[:, None], foot, best), jnp.where(closer, d2, best_d2)
    # A gap's chord is long, so its ends need not be a point's nearest samples: every point is tested
    # against every gap chord. Matching a point that faces a gap to the gap's end would pull the fit
    # into the gap, so such points take no part in the fit.
    gap_foot = _foot(moved[:, None], gap_start[None], gap_end[None])  # (N, G, 2)
    gap_d2 = jnp.where(is_gap[None], jnp.sum((moved[:, None] - gap_foot) ** 2, -1), jnp.inf)
    return best, best_d2, ~(jnp.min(gap_d2, -1) < best_d2)


def _match(moved, target, trim, boundary):
    matched, dist2, has_match = _closest(moved, target, boundary)
    keep = _trim_weights(jnp.where(has_match, dist2, jnp.inf), trim) * has_match
    return matched, dist2, keep


def _trim_weights(dist2, trim):
    if trim >= 1.0:
        return jnp.ones_like(dist2)
    k = max(1, int(round(trim * dist2.shape[0])))
    threshold = jnp.sort(dist2)[k - 1]
    return (dist2 <= threshold).astype(dist2.dtype)


# ``init_angle="auto"`` takes the cyclic start only where the zero start is visibly off (RMS distance
# above AUTO_MIN_RMS_PX) and the cyclic start's RMS distance is below AUTO_CYCLIC_SHARE of it: adjacent
# frames (sub-pixel rotation effects) keep the zero start and its small rotation.
AUTO_MIN_RMS_PX = 1.0
AUTO_CYCLIC_SHARE = 0.5


def _start_residual(problem, angle, translation):
    """Mean squared point-to-contour distance of the source moved by (angle, translation)."""
    source, target, boundary, _ = problem
    moved = rotate(angle, source) + translation
    _, dist2, keep = _match(moved, target, 1.0, boundary)
    return jnp.sum(keep * dist2) / jnp.maximum(jnp.sum(keep), 1.0)


def _prepare(source, target, closed, init_angle, init_translation):
    """What the iterations of one problem need: (source, target, boundary, scale) and the initial
    (angle, translation)."""
    scale = jnp.maximum(jnp.max(jnp.abs(source - jnp.mean(source, 0))), 1.0)
    if closed:  # the target is fixed: its segments are classified once per problem
        segments = _boundary_segments(target)
        boundary = (segments, _gap_chords(target, segments))
    else:
        boundary = None
    problem = (source, target, boundary, scale)
    auto = isinstance(init_angle, str)
    if auto and init_angle != "auto":
        raise ValueError(f"init_angle: expected a number, None (cyclic) or 'auto', got {init_angle!r}")
    if auto and (not closed or source.shape[0] < target.shape[0]):
        init_angle = 0.0  # the cyclic start needs an ordered contour of at most the source's points
    if init_angle is None:
        if source.shape[0] < target.shape[0]:
            raise ValueError("init_angle=None (cyclic-shift initialisation) needs a target of at most "
                             "as many points as the source")
        return problem, cyclic_init(source, target)
    zero = jnp.asarray(0.0 if auto else init_angle, jnp.float32)
    translation = (jnp.mean(target, 0) - rotate(zero, jnp.mean(source, 0))
                   if init_translation is None else jnp.asarray(init_translation, jnp.float32))
    if not auto:
        return problem, (zero, translation)
    c_angle, c_translation = cyclic_init(source, target, prefer_small=True)
    zero_ms = _start_residual(problem, zero, translation)
    better = ((zero_ms > AUTO_MIN_RMS_PX**2)
              & (_start_residual(problem, c_angle, c_translation) < AUTO_CYCLIC_SHARE**2 * zero_ms))
    return problem, (jnp.where(better, c_angle, zero), jnp.where(better, c_translation, translation))


def _update(problem, angle, translation, trim, tol):
    """One ICP iteration: the new (angle, translation) and whether the update was below ``tol``."""
    source, target, boundary, scale = problem
    moved = rotate(angle, source) + translation
    matched, _, keep = _match(moved, target, trim, boundary)
    d_angle, d_t = rigid_fit(moved, matched, keep)
    small = (jnp.abs(d_angle) < tol) & (jnp.linalg.norm(d_t) < tol * scale)
    return angle + d_angle, rotate(d_angle, translation) + d_t, small


def _result(problem, angle, translation, trim, converged, iterations) -> ICPResult:
    source, target, boundary, _ = problem
    moved = rotate(angle, source) + translation
    _, dist2, keep = _match(moved, target, trim, boundary)
    residual = jnp.sqrt(jnp.sum(keep * dist2) / jnp.maximum(jnp.sum(keep), 1.0))
    angle = jnp.arctan2(jnp.sin(angle), jnp.cos(angle))
    return ICPResult(angle=angle, rotation=rotation_matrix(angle), translation=translation,
                     residual=residual, converged=converged, iterations=iterations)


def _check(iterations, trim):
    if not 0.0 < trim <= 1.0:
        raise ValueError(f"trim: expected a share in (0, 1], got {trim}")
    if not isinstance(iterations, int) or iterations < 1:
        raise ValueError(f"iterations: expected a positive int, got {iterations!r}")


def _points(name: str, x, batched: bool) -> jax.Array:
    """``x`` as float32 points, checked: (N, 2) for ``icp``, (..., N, 2) for ``icp_batch``, N >= 3."""
    if not hasattr(x, "shape"):
        x = np.asarray(x)
    dtype = getattr(x, "dtype", None)
    if dtype is None or not (jnp.issubdtype(dtype, jnp.floating) or jnp.issubdtype(dtype, jnp.integer)):
        raise ValueError(f"{name}: expected real-valued points, got dtype {dtype}")
    want = "(..., N, 2)" if batched else "(N, 2)"
    if (x.ndim < 2 if batched else x.ndim != 2) or x.shape[-1] != 2 or x.shape[-2] < 3:
        hint = " (transposed? points go along the first axis)" if x.ndim >= 2 and x.shape[-2] == 2 else ""
        raise ValueError(f"{name}: expected {want} pixel coordinates with N >= 3, got shape {tuple(x.shape)}{hint}")
    return jnp.asarray(x, jnp.float32)


def icp(source: jax.Array, target: jax.Array, *, iterations: int = 60, tol: float = 1e-6,
        trim: float = 1.0, closed: bool = True, init_angle="auto", init_translation=None) -> ICPResult:
    """Aligns ``source`` (N, 2) to ``target`` (M, 2). ``init_translation`` defaults to the centroid
    offset. ``trim`` in (0, 1] is the share of closest matches kept each iteration. ``closed``: the
    target is a closed contour (ordered points) and matches go to the nearest point on it; else to the
    nearest target point (unordered point sets). Jittable (keyword arguments are static Python
    numbers) and vmappable. ``init_angle`` is the start: a number (that rotation and the centroid
    offset, or ``init_translation``), ``None`` (``cyclic_init``: large or unknown rotations) or
    ``"auto"`` (default): for a closed target of at most the source's points, whichever of the zero and
    the cyclic start fits the target better (cyclic, preferring the smallest of about equally good
    rotations, only where the zero start is more than ``AUTO_MIN_RMS_PX`` off and the cyclic start's
    RMS distance is below ``AUTO_CYCLIC_SHARE`` of it: symmetric contours keep the small rotation),
    else zero. ``residual`` tells a wrong local minimum (pixels, not ~0) from a fit.
    For many problems prefer ``icp_batch``: it keeps finished problems from waiting for slow ones."""
    _check(iterations, trim)
    source = _points("source", source, batched=False)
    target = _points("target", target, batched=False)
    problem, (angle, translation) = _prepare(source, target, closed, init_angle, init_translation)

    def step(carry):
        angle, translation, done, count = carry
        new_angle, new_t, small = _update(problem, angle, translation, trim, tol)
        angle = jnp.where(done, angle, new_angle)
        translation = jnp.where(done, translation, new_t)
        count = count + (~done).astype(jnp.int32)
        return angle, translation, done | small, count

    # A while loop, not a scan: under vmap it runs until every problem of the batch has converged
    # (or the budget is spent), and the mask keeps converged problems unchanged meanwhile.
    init = (angle, translation, jnp.asarray(False), jnp.asarray(0, jnp.int32))
    angle, translation, done, count = jax.lax.while_loop(
        lambda c: ~c[2] & (c[3] < iterations), step, init)
    return _result(problem, angle, translation, trim, done, count)


def cyclic_init(source: jax.Array, target: jax.Array, prefer_small: bool = False
                ) -> tuple[jax.Array, jax.Array]:
    """Global initial guess for contours resampled evenly by arc length, target (M, 2) a contiguous
    stretch of at most as many points as source (N, 2) (all of it, or what occlusion left): the rigid
    fit of every cyclic correspondence target[j] <-> source[(j + k) mod N], keeping the best; with
    ``prefer_small``, the smallest rotation of the fits within ``CYCLIC_TIE_PX`` RMS (or 20%) of the
    best, since a symmetric contour (ellipse, rectangle, circle) fits several shifts about equally well.
    Robust to large rotations, O(N M)."""
    n, m = source.shape[0], target.shape[0]
    if m > n:
        raise ValueError(f"cyclic_init: target has more points ({m}) than source ({n})")
    shifted = jax.vmap(lambda k: jnp.roll(source, -k, axis=0)[:m])(jnp.arange(n))  # (N, M, 2)
    w = jnp.ones(m, source.dtype)
    angles, ts = jax.vmap(lambda s: rigid_fit(s, target, w))(shifted)
    moved = rotate(angles[:, None], shifted) + ts[:, None, :]
    err = jnp.sum((moved - target[None]) ** 2, axis=(1, 2))
    if prefer_small:
        tied = err <= 1.2 * jnp.min(err) + m * CYCLIC_TIE_PX**2
        best = jnp.argmin(jnp.where(tied, jnp.abs(angles), jnp.inf))
    else:
        best = jnp.argmin(err)
    return angles[best], ts[best]


CYCLIC_TIE_PX = 0.5


# ``icp_batch``'s work queue on CPU. Each while-loop iteration costs a fixed overhead (about 0.1 ms of
# small XLA operations on 2 cores) plus the work of its slots; a slot refilled about 32 times keeps the
# overhead to a few dozen rounds of the budget per call while problems that finish early hand their
# slots on at once. Measured (benchmarks/bench_icp.py, 2 cores, N = 64): point-to-point at batch 1,000
# 2.5x the one vmapped loop; the relative motion of 64 small-preset trajectories (38 k problems, 25%
# converged within 2 iterations, 57% at the budget of 20) 1.7x. Problems that all spend their whole
# budget lose up to a quarter at batch 1,000 (the overhead, no early finishers). Accelerators take the
# whole batch at once.
CPU_MIN_SLOTS = 32
CPU_REFILLS = 32


def icp_batch(source: jax.Array, target: jax.Array, *, slots: int | str | None = "auto",
              iterations: int = 60, tol: float = 1e-6, trim: float = 1.0, closed: bool = True,
              init_angle="auto", init_translation=None) -> ICPResult:
    """``icp`` over any leading batch shape: source (..., N, 2), target (..., M, 2).

    Problems run through a work queue of ``slots`` problems iterated together (vmapped); a problem
    that has converged or spent its budget hands its slot to the next unstarted one, so the batch
    costs about the sum of its problems' iterations rather than the slowest one's times the batch.
    ``slots=None`` iterates the whole batch together (one vmapped while loop); ``"auto"`` is
    ``max(CPU_MIN_SLOTS, batch // CPU_REFILLS)`` on the CPU backend and None elsewhere. Results do
    not depend on it beyond floating-point rounding. The other
    keyword arguments are ``icp``'s (``init_angle`` and ``init_translation`` shared by all problems)."""
    _check(iterations, trim)
    source, target = _points("source", source, batched=True), _points("target", target, batched=True)
    batch = source.shape[:-2]
    if target.shape[:-2] != batch:
        raise ValueError(f"icp_batch: batch shapes differ, {source.shape} vs {target.shape}")
    count = 1
    for size in batch:
        count *= size
    if slots == "auto":
        slots = max(CPU_MIN_SLOTS, count // CPU_REFILLS) if jax.default_backend() == "cpu" else None
    elif slots is not None and (not isinstance(slots, int) or slots < 1):
        raise ValueError(f"slots: expected a positive int, None or 'auto', got {slots!r}")
    source = jnp.asarray(source, jnp.float32).reshape((-1,) + source.shape[-2:])
    target = jnp.asarray(target, jnp.float32).reshape((-1,) + target.shape[-2:])
    kwargs = dict(iterations=iterations, tol=tol, trim=trim, closed=closed, init_angle=init_angle,
                  init_translation=init_translation)
    if slots is None or slots >= source.shape[0]:
        flat = jax.vmap(lambda s, t: icp(s, t, **kwargs))(source, target)
    else:
        flat = _queued(source, target, slots, **kwargs)
    return jax.tree.map(lambda x: x.reshape(batch + x.shape[1:]), flat)


def _queued(source, target, slots, iterations, tol, trim, closed, init_angle, init_translation):
    """``icp`` of every problem of a flat batch through a work queue of ``slots`` problems."""
    n = source.shape[0]
    problems, (angle0, translation0) = jax.vmap(
        lambda s, t: _prepare(s, t, closed, init_angle, init_translation))(source, target)
    take = lambda tree, idx: jax.tree.map(lambda x: x[idx], tree)

    def refill(args):
        finished, slot, upcoming, current, angle, translation, count = args
        # Finished slots take the next unstarted problems, in order.
        fresh = upcoming + jnp.cumsum(finished) - 1
        slot = jnp.where(finished, jnp.minimum(fresh, n), slot)
        load = jnp.minimum(slot, n - 1)
        pick = lambda new, old: jnp.where(finished.reshape((-1,) + (1,) * (old.ndim - 1)), new, old)
        current = jax.tree.map(pick, take(problems, load), current)
        return (slot, current, pick(angle0[load], angle), pick(translation0[load], translation),
                jnp.where(finished, 0, count))

    def body(c):
        slot, current, angle, translation, count, upcoming, out = c
        angle, translation, small = jax.vmap(lambda p, a, t: _update(p, a, t, trim, tol))(
            current, angle, translation)
        count = count + 1
        finished = (slot < n) & (small | (count >= iterations))  # slot n: nothing was left to load
        rows = jnp.where(finished, slot, n)  # out of range: dropped
        out = jax.tree.map(lambda o, v: o.at[rows].set(v, mode="drop"),
                           out, (angle, translation, small, count))
        # Most iterations finish no problem (always so while every problem needs its whole budget):
        # then the slots keep their problems and no gather runs.
        slot, current, angle, translation, count = jax.lax.cond(
            jnp.any(finished), refill, lambda a: (a[1], a[3], a[4], a[5], a[6]),
            (finished, slot, upcoming, current, angle, translation, count))
        return slot, current, angle, translation, count, upcoming + jnp.sum(finished), out

    out = (jnp.zeros(n, jnp.float32), jnp.zeros((n, 2), jnp.float32), jnp.zeros(n, bool),
           jnp.zeros(n, jnp.int32))
    first = jnp.arange(slots)
    init = (first, take(problems, first), angle0[first], translation0[first], jnp.zeros(slots, jnp.int32),
            jnp.asarray(slots), out)
    *_, (angle, translation, converged, count) = jax.lax.while_loop(
        lambda c: jnp.any(c[0] < n), body, init)
    return jax.vmap(lambda p, a, t, d, k: _result(p, a, t, trim, d, k))(
        problems, angle, translation, converged, count)
