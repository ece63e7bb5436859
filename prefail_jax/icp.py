"""Point-to-point 2D ICP, jitted and vectorised (paper Sec. IV-B, Eq. 3-4).

``icp(source, target)`` finds the rigid map ``target ~ R(angle) @ source + translation``. Each
iteration matches every source point to its nearest point on the target contour by brute force (N x M
point distances, what accelerators do best at N = 64-128, refined on the two contour segments at the
nearest sample; or to the nearest target point for unordered point sets), optionally keeps only the
best ``trim`` fraction of matches (outliers, occlusion), and solves the weighted 2D rigid fit in closed form. A fixed iteration budget
runs under ``lax.while_loop``; a per-problem convergence mask freezes problems whose update fell below
``tol``, so ``vmap`` over any batch shape works. Written here because no maintained JAX library has it.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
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


def rigid_fit(a: jax.Array, b: jax.Array, weights: jax.Array) -> tuple[jax.Array, jax.Array]:
    """Closed-form weighted least-squares 2D rigid map b ~ R a + t: (angle, t)."""
    w = weights / jnp.maximum(jnp.sum(weights), 1e-12)
    ca, cb = jnp.sum(w[:, None] * a, 0), jnp.sum(w[:, None] * b, 0)
    pa, pb = a - ca, b - cb
    cross = jnp.sum(w * (pa[:, 0] * pb[:, 1] - pa[:, 1] * pb[:, 0]))
    dot = jnp.sum(w * jnp.sum(pa * pb, -1))
    angle = jnp.arctan2(cross, dot)
    return angle, cb - rotation_matrix(angle) @ ca


def _closest(moved, target, closed):
    """Nearest target point of every moved point: (N, 2) points and (N,) squared distances."""
    if not closed:
        # |a|^2 - 2 a.b + |b|^2 as a matrix product: far faster than broadcasting the differences.
        cross = moved @ target.T  # (N, M)
        score = jnp.sum(target * target, -1)[None, :] - 2.0 * cross  # |a|^2 does not change the argmin
        nn = jnp.argmin(score, axis=1)
        matched = target[nn]
        return matched, jnp.sum((moved - matched) ** 2, -1)
    # Closest point on the closed target contour itself, not on its samples (that removes the local
    # minima where every match is one sample off). The nearest sample comes from the matrix product;
    # the foot of the perpendicular is then sought only on the two segments that meet there, which is
    # the exact answer for contours sampled densely relative to their curvature, at a 1/M of the cost
    # of testing every segment.
    cross = moved @ target.T
    nn = jnp.argmin(jnp.sum(target * target, -1)[None, :] - 2.0 * cross, axis=1)
    m = target.shape[0]
    vertex = target[nn]
    best, best_d2 = vertex, jnp.sum((moved - vertex) ** 2, -1)
    # A segment far longer than the contour's typical spacing bridges a gap (an occluded or missing
    # stretch), not the boundary: matching to it would pull the fit into the gap.
    seg_len = jnp.linalg.norm(jnp.roll(target, -1, axis=0) - target, axis=-1)
    boundary = seg_len <= 3.0 * jnp.median(seg_len)
    for other, seg in ((target[(nn + 1) % m], nn), (target[(nn - 1) % m], (nn - 1) % m)):
        ab = other - vertex
        u = jnp.clip(jnp.sum((moved - vertex) * ab, -1) / jnp.maximum(jnp.sum(ab * ab, -1), 1e-12), 0.0, 1.0)
        foot = vertex + u[:, None] * ab
        d2 = jnp.sum((moved - foot) ** 2, -1)
        closer = (d2 < best_d2) & boundary[seg]
        best, best_d2 = jnp.where(closer[:, None], foot, best), jnp.where(closer, d2, best_d2)
    return best, best_d2


def _match(moved, target, trim, closed):
    matched, dist2 = _closest(moved, target, closed)
    return matched, dist2, _trim_weights(dist2, trim)


def _trim_weights(dist2, trim):
    if trim >= 1.0:
        return jnp.ones_like(dist2)
    k = max(1, int(round(trim * dist2.shape[0])))
    threshold = jnp.sort(dist2)[k - 1]
    return (dist2 <= threshold).astype(dist2.dtype)


def icp(source: jax.Array, target: jax.Array, *, iterations: int = 60, tol: float = 1e-6,
        trim: float = 1.0, closed: bool = True, init_angle=0.0, init_translation=None) -> ICPResult:
    """Aligns ``source`` (N, 2) to ``target`` (M, 2). ``init_translation`` defaults to the centroid
    offset. ``trim`` in (0, 1] is the share of closest matches kept each iteration. ``closed``: the
    target is a closed contour (ordered points) and matches go to the nearest point on it; else to the
    nearest target point (unordered point sets). Jittable (keyword arguments are static Python
    numbers) and vmappable. ``init_angle=None`` starts from ``cyclic_init`` (large or unknown
    rotations); the default starts from zero rotation and the centroid offset (adjacent frames)."""
    if not 0.0 < trim <= 1.0:
        raise ValueError(f"trim: expected a share in (0, 1], got {trim}")
    source = jnp.asarray(source, jnp.float32)
    target = jnp.asarray(target, jnp.float32)
    if init_angle is None:
        if not closed or source.shape[0] != target.shape[0]:
            raise ValueError("init_angle=None (cyclic-shift initialisation) needs closed contours of "
                             "equal length")
        angle, translation = cyclic_init(source, target)
    else:
        angle = jnp.asarray(init_angle, jnp.float32)
        translation = (jnp.mean(target, 0) - rotation_matrix(angle) @ jnp.mean(source, 0)
                       if init_translation is None else jnp.asarray(init_translation, jnp.float32))
    scale = jnp.maximum(jnp.max(jnp.abs(source - jnp.mean(source, 0))), 1.0)

    def step(carry):
        angle, translation, done, count = carry
        moved = source @ rotation_matrix(angle).T + translation
        matched, _, keep = _match(moved, target, trim, closed)
        d_angle, d_t = rigid_fit(moved, matched, keep)
        new_angle = angle + d_angle
        new_t = rotation_matrix(d_angle) @ translation + d_t
        small = (jnp.abs(d_angle) < tol) & (jnp.linalg.norm(d_t) < tol * scale)
        angle = jnp.where(done, angle, new_angle)
        translation = jnp.where(done, translation, new_t)
        count = count + (~done).astype(jnp.int32)
        return angle, translation, done | small, count

    # A while loop, not a scan: under vmap it runs until every problem of the batch has converged
    # (or the budget is spent), and the mask keeps converged problems unchanged meanwhile.
    init = (angle, translation, jnp.asarray(False), jnp.asarray(0, jnp.int32))
    angle, translation, done, count = jax.lax.while_loop(
        lambda c: ~c[2] & (c[3] < iterations), step, init)
    moved = source @ rotation_matrix(angle).T + translation
    _, dist2, keep = _match(moved, target, trim, closed)
    residual = jnp.sqrt(jnp.sum(keep * dist2) / jnp.maximum(jnp.sum(keep), 1.0))
    angle = jnp.arctan2(jnp.sin(angle), jnp.cos(angle))
    return ICPResult(angle=angle, rotation=rotation_matrix(angle), translation=translation,
                     residual=residual, converged=done, iterations=count)


def cyclic_init(source: jax.Array, target: jax.Array) -> tuple[jax.Array, jax.Array]:
    """Global initial guess for two contours resampled evenly by arc length: the rigid fit of every
    cyclic correspondence i <-> i + k, keeping the best. Robust to large rotations, O(N^2)."""
    n = source.shape[0]
    shifted = jax.vmap(lambda k: jnp.roll(target, -k, axis=0))(jnp.arange(n))  # (N, N, 2)
    w = jnp.ones(n, source.dtype)
    angles, ts = jax.vmap(lambda t: rigid_fit(source, t, w))(shifted)
    moved = jnp.einsum("kij,nj->kni", rotation_matrix(angles), source) + ts[:, None, :]
    err = jnp.sum((moved - shifted) ** 2, axis=(1, 2))
    best = jnp.argmin(err)
    return angles[best], ts[best]


def icp_batch(source: jax.Array, target: jax.Array, **kwargs) -> ICPResult:
    """``icp`` over any leading batch shape: source (..., N, 2), target (..., M, 2)."""
    batch = source.shape[:-2]
    if target.shape[:-2] != batch:
        raise ValueError(f"icp_batch: batch shapes differ, {source.shape} vs {target.shape}")
    flat = jax.vmap(lambda s, t: icp(s, t, **kwargs))(source.reshape((-1,) + source.shape[-2:]),
                                                       target.reshape((-1,) + target.shape[-2:]))
    return jax.tree.map(lambda x: x.reshape(batch + x.shape[1:]), flat)
