"""Contours: silhouette outlines resampled to N points evenly by arc length.

Projected contours (simulation) are the convex hull of a body's projected vertices; mask contours (real
data, e.g. SAM2 masks) come from ``cv2.findContours``. Both return (..., N, 2) float32 pixel
coordinates in the same conventions (``prefail_jax.perception.camera``), so everything downstream takes either.
"""

from __future__ import annotations

import functools

import cv2
import jax
import jax.numpy as jnp
import numpy as np

DEFAULT_POINTS = 64


def hull_mask(points: jax.Array, eps: float = 1e-6) -> jax.Array:
    """(P,) bool: which of the 2D points (P, 2) are convex hull vertices (jittable, O(P^3)).

    Point i is a vertex when some edge i -> j has every other point strictly on its left or on the
    segment; duplicates keep only their first copy, collinear interior points are dropped."""
    p = points
    n = p.shape[0]
    same = jnp.all(jnp.abs(p[:, None] - p[None]) <= eps, axis=-1)
    first = ~jnp.any(jnp.tril(same, -1), axis=1)  # not a repeat of an earlier point
    d = p[None, :, :] - p[:, None, :]  # (i, j): j - i
    rel = p[None, None, :, :] - p[:, None, None, :]  # (i, j, k): k - i
    cross = d[:, :, None, 0] * rel[..., 1] - d[:, :, None, 1] * rel[..., 0]
    scale = jnp.maximum(jnp.max(jnp.abs(p)), 1.0)
    left = cross > eps * scale
    on_line = jnp.abs(cross) <= eps * scale
    dot = jnp.sum(d[:, :, None, :] * rel, axis=-1)
    len2 = jnp.sum(d * d, axis=-1)[:, :, None]
    # Relative tolerance: dot and len2 are computed along different paths (XLA fuses them differently
    # for different batch shapes), so an absolute one flips decisions at the segment's far end.
    tol = 1e-5 * jnp.maximum(len2, 1.0)
    between = on_line & (dot >= -tol) & (dot <= len2 + tol)
    eye = jnp.eye(n, dtype=bool)
    others = first[None, None, :] & ~eye[:, None, :] & ~eye[None, :, :]  # k is neither end i nor j
    ok = jnp.all(left | between | ~others, axis=2)
    edge = ok & first[None, :] & first[:, None] & ~jnp.eye(n, dtype=bool) & (len2[..., 0] > eps**2)
    return jnp.any(edge, axis=1) & first


def resample_closed(vertices: jax.Array, valid: jax.Array, n: int = DEFAULT_POINTS) -> jax.Array:
    """N points evenly by arc length along the closed polygon of the ``valid`` vertices (P, 2) taken
    in order (invalid ones are skipped), starting at the first valid vertex."""
    order = jnp.argsort(~valid, stable=True)  # valid vertices first, order kept
    v = vertices[order]
    k = jnp.maximum(jnp.sum(valid), 1)
    idx = jnp.arange(v.shape[0])
    nxt = v[jnp.where(idx + 1 < k, idx + 1, 0)]
    seg = jnp.where(idx < k, jnp.linalg.norm(nxt - v, axis=-1), 0.0)
    cum = jnp.cumsum(seg)
    total = cum[-1]
    s = jnp.arange(n) * (total / n)
    which = jnp.clip(jnp.searchsorted(cum, s, side="right"), 0, v.shape[0] - 1)
    start = cum[which] - seg[which]
    frac = jnp.where(seg[which] > 0, (s - start) / jnp.where(seg[which] > 0, seg[which], 1.0), 0.0)
    return v[which] + frac[:, None] * (nxt[which] - v[which])


def hull_polygon(points: jax.Array) -> tuple[jax.Array, jax.Array]:
    """Convex hull of 2D points (P, 2) as a closed polygon (P, 2), counter-clockwise on screen (v
    down), and its vertex count: hull vertices in order, then the non-hull points collapsed onto the
    last hull vertex, so every extra edge has zero length (fixed shape, jittable)."""
    mask = hull_mask(points)
    centre = jnp.sum(jnp.where(mask[:, None], points, 0.0), 0) / jnp.maximum(jnp.sum(mask), 1)
    rel = points - centre
    # With v pointing down, decreasing atan2(v, u) runs counter-clockwise as seen on the screen.
    angle = jnp.where(mask, -jnp.arctan2(rel[:, 1], rel[:, 0]), jnp.inf)
    order = jnp.argsort(angle)
    ordered, valid = points[order], mask[order]
    count = jnp.sum(valid)
    last = ordered[jnp.maximum(count - 1, 0)]
    return jnp.where(valid[:, None], ordered, last), count


def hull_contour(points: jax.Array, n: int = DEFAULT_POINTS) -> jax.Array:
    """(N, 2) contour of the convex hull of 2D points (P, 2), counter-clockwise on screen (v down)."""
    polygon, count = hull_polygon(points)
    return resample_closed(polygon, jnp.arange(points.shape[0]) < jnp.maximum(count, 1), n)


def projected_contours(pixels: jax.Array, n: int = DEFAULT_POINTS) -> jax.Array:
    """Contours (..., N, 2) of projected vertex sets (..., P, 2), vmapped over all leading axes."""
    flat = pixels.reshape((-1,) + pixels.shape[-2:])
    out = jax.vmap(lambda p: hull_contour(p, n))(flat)
    return out.reshape(pixels.shape[:-2] + (n, 2))


def _largest_blob(mask: np.ndarray) -> np.ndarray:
    """(P, 2) float32 boundary pixels of the largest blob of a binary mask (H, W), traced by OpenCV at
    integer pixel centres and shifted by half a pixel to this package's convention."""
    mask = np.asarray(mask)
    if mask.ndim != 2:
        raise ValueError(f"mask: expected (H, W), got shape {mask.shape}")
    found, _ = cv2.findContours((mask > 0).astype(np.uint8), cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
    if not found:
        raise ValueError("mask: no foreground pixels, so no contour")
    return max(found, key=cv2.contourArea)[:, 0, :].astype(np.float32) + 0.5


def contour_from_mask(mask: np.ndarray, n: int = DEFAULT_POINTS) -> np.ndarray:
    """(N, 2) float32 contour of the largest blob of a binary mask (H, W) (OpenCV, host side).

    OpenCV traces pixel centres at integer coordinates; they are shifted by half a pixel to this
    package's convention (pixel centres at half-integers). Raises ``ValueError`` on an empty mask."""
    c = _largest_blob(mask)
    if c.shape[0] < 3:
        c = np.concatenate([c, c + [[0.5, 0.0]], c + [[0.0, 0.5]]])[:3]
    # OpenCV's external contours run clockwise on screen; reverse to match ``hull_contour``.
    c = c[::-1]
    return np.asarray(resample_closed(jnp.asarray(c), jnp.ones(c.shape[0], bool), n))


def contours_from_masks(masks: np.ndarray, n: int = DEFAULT_POINTS) -> np.ndarray:
    """Contours (..., N, 2) of binary masks (..., H, W): the mask twin of ``projected_contours``."""
    masks = np.asarray(masks)
    flat = masks.reshape((-1,) + masks.shape[-2:])
    out = np.stack([contour_from_mask(m, n) for m in flat]) if flat.shape[0] else np.zeros((0, n, 2))
    return out.reshape(masks.shape[:-2] + (n, 2)).astype(np.float32)


def mask_hull_contour(mask: np.ndarray, n: int = DEFAULT_POINTS, max_vertices: int = 256) -> np.ndarray:
    """(N, 2) float32 contour of the convex hull of the largest blob of a binary mask (H, W): the mask
    twin of ``hull_contour`` (same orientation, pixel centres at half-integers), so that a body partly
    hidden by another (the carrier under the object) keeps the outline that its projection has.
    Raises ``ValueError`` on an empty mask."""
    hull = cv2.convexHull(_largest_blob(mask))[:, 0, :]
    if hull.shape[0] < 3:  # a line or a point: widen it by half a pixel so that the hull has an area
        hull = np.concatenate([hull, hull[:1] + [[0.5, 0.0]], hull[:1] + [[0.0, 0.5]]])[:3]
    area = np.sum(hull[:, 0] * np.roll(hull[:, 1], -1) - np.roll(hull[:, 0], -1) * hull[:, 1])
    if area > 0:  # hull_contour's orientation: counter-clockwise on screen, negative shoelace area
        hull = hull[::-1]
    hull = hull[:max_vertices]
    padded = np.zeros((max_vertices, 2), np.float32)
    padded[:hull.shape[0]] = hull
    valid = np.arange(max_vertices) < hull.shape[0]
    return np.asarray(_resample_padded(jnp.asarray(padded), jnp.asarray(valid), n))


@functools.partial(jax.jit, static_argnums=(2,))
def _resample_padded(vertices, valid, n):
    return resample_closed(vertices, valid, n)
