"""Object-vs-carrier relative motion from contours (paper Eq. 3-4, appendix "Reliability of 2D ICP").

For each body and camera, ICP between the contours of adjacent frames gives the step motion
(angle, translation) from frame i - 1 to i; composing the steps gives the motion from t0 to t_i
(``accumulate``), as the appendix describes. ``mode="direct"`` instead aligns t0 to t_i directly,
starting each frame from the previous frame's estimate. The relative motion is
``R_oc = R_oo - R_cc`` (angles) and ``T_oc = T_oo - T_cc`` (pixels) per camera, 6 values per frame,
ordered ``[top: angle, tu, tv, side: angle, tu, tv]``; it is 0 at t0. The translations are taken at the
object's t0 centroid by default (``REFERENCES``, ``relative_at``), at the image origin with
``reference="origin"``.

Defaults are for adjacent frames of projected contours: matching to the contour's segments
(``closed=True``; nearest-sample matching converges in far fewer iterations, but its per-step bias
accumulates into a drift of tens of pixels over 150 frames on trajectories where the object does not
move) with a 20-iteration budget. All adjacent-frame steps of a batch go through one ``icp_batch``.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp

from prefail_jax.perception.icp import icp, icp_batch, rotate

MODES = ("accumulate", "direct")
REFERENCES = ("origin", "centroid")
DEFAULT_REFERENCE = "centroid"
"""Where the relative translation is taken: ``origin``, the ICP translations about the image origin (the
paper's T_oo - T_cc; features written before the choice existed); ``centroid`` (the default), the
displacement of the object outline's frame-0 centroid against the point of the carrier that was there at
t0, so that a small outline's angle noise on pixel masks does not come in times its distance from the
image origin: the same quality in simulation, 20x closer to the simulation's on the test recording's
masks (experiment log row 52)."""


def compose_step(angle: jax.Array, t: jax.Array, d_angle: jax.Array,
                 d_t: jax.Array) -> tuple[jax.Array, jax.Array]:
    """Motion from t0 to frame i from that to frame i - 1 (angle (...), t (..., 2)) and the step
    from i - 1 to i: (angle + d_angle, R(d_angle) t + d_t). Broadcasts over leading axes."""
    return angle + d_angle, rotate(d_angle, t) + d_t


def compose(steps_angle: jax.Array, steps_t: jax.Array) -> tuple[jax.Array, jax.Array]:
    """Cumulative motion from t0 of step motions (T - 1,) and (T - 1, 2): (T,) angles, (T, 2)."""

    def step(carry, x):
        angle, t = compose_step(*carry, *x)
        return (angle, t), (angle, t)

    init = (jnp.zeros((), steps_angle.dtype), jnp.zeros(2, steps_t.dtype))
    _, (angles, ts) = jax.lax.scan(step, init, (steps_angle, steps_t))
    return (jnp.concatenate([jnp.zeros(1, angles.dtype), angles]),
            jnp.concatenate([jnp.zeros((1, 2), ts.dtype), ts]))


def outline_centres(contours: jax.Array) -> jax.Array:
    """Centroids (..., 2) of outlines (..., N, 2) sampled evenly along their length (their mean; pixels)."""
    return jnp.mean(contours, axis=-2)


def check_reference(reference: str) -> str:
    """``reference`` if it is one of ``REFERENCES``, else a ``ValueError`` that lists them."""
    if reference not in REFERENCES:
        raise ValueError(f"reference: unknown {reference!r}; choose from {REFERENCES}")
    return reference


def relative_at(angle: jax.Array, translation: jax.Array, anchor: jax.Array, reference: str) -> jax.Array:
    """Relative motion (..., 3) [angle, tu, tv] of the object against the carrier from both bodies'
    motions since t0, ``angle`` (2 bodies, ...) and ``translation`` (2 bodies, ..., 2), object first.

    ``reference="origin"``: (angle_o - angle_c, t_o - t_c). ``"centroid"``: the translation part is where
    the object's t0 centroid ``anchor`` (..., 2) went minus where the carrier's motion took it,
    (R(angle_o) - R(angle_c)) anchor + t_o - t_c, so that the angle noise of a small outline does not
    come in times its distance from the image origin."""
    t = translation[0] - translation[1]
    if check_reference(reference) == "centroid":
        t = t + rotate(angle[0], anchor) - rotate(angle[1], anchor)
    return jnp.concatenate([(angle[0] - angle[1])[..., None], t], -1)


def body_motion(contours: jax.Array, mode: str = "accumulate", **icp_kwargs) -> tuple[jax.Array, jax.Array]:
    """Motion from t0 of one body in one camera: contours (T, N, 2) -> angle (T,), translation (T, 2)."""
    if mode not in MODES:
        raise ValueError(f"mode: unknown {mode!r}; choose from {MODES}")
    if mode == "accumulate":
        steps = icp_batch(contours[:-1], contours[1:], **icp_kwargs)
        return compose(steps.angle, steps.translation)

    def step(carry, target):
        angle, t = carry
        r = icp(contours[0], target, init_angle=angle, init_translation=t, **icp_kwargs)
        return (r.angle, r.translation), (r.angle, r.translation)

    zero = (jnp.zeros((), jnp.float32), jnp.zeros(2, jnp.float32))
    _, (angles, ts) = jax.lax.scan(step, zero, contours[1:])
    return jnp.concatenate([jnp.zeros(1), angles]), jnp.concatenate([jnp.zeros((1, 2)), ts])


@functools.partial(jax.jit, static_argnames=("mode", "iterations", "trim", "closed", "reference"))
def relative_motion(object_contours: jax.Array, carrier_contours: jax.Array, mode: str = "accumulate",
                    iterations: int = 20, trim: float = 1.0, closed: bool = True,
                    reference: str = DEFAULT_REFERENCE) -> jax.Array:
    """(..., T, 6) relative motion from contours (..., 2 cameras, T, N, 2) of object and carrier, its
    translation taken at ``reference`` (``REFERENCES``)."""
    if object_contours.shape[:-2] != carrier_contours.shape[:-2] or object_contours.shape[-4] != 2:
        raise ValueError(f"contours: expected (..., 2, T, N, 2) for both bodies, got "
                         f"{object_contours.shape} and {carrier_contours.shape}")
    batch = object_contours.shape[:-4]
    t, n = object_contours.shape[-3:-1]
    flat = lambda c: c.reshape((-1,) + c.shape[-3:])  # (B * 2, T, N, 2)
    icp_kwargs = dict(iterations=iterations, trim=trim, closed=closed)
    if mode == "accumulate":
        # Every adjacent-frame step of every body, camera and rollout is one independent problem:
        # solved as one batch, then composed per sequence.
        bodies = jnp.stack([flat(object_contours), flat(carrier_contours)])  # (2, B * 2, T, N, 2)
        steps = icp_batch(bodies[:, :, :-1], bodies[:, :, 1:], **icp_kwargs)
        angles, ts = jax.vmap(jax.vmap(compose))(steps.angle, steps.translation)
        (oa, ca), (ot, ct) = angles, ts
    else:
        motion = jax.vmap(lambda c: body_motion(c, mode, **icp_kwargs))
        oa, ot = motion(flat(object_contours))
        ca, ct = motion(flat(carrier_contours))
    anchor = outline_centres(flat(object_contours)[:, :1])  # (B * 2, 1, 2) the object's centroid at t0
    rel = relative_at(jnp.stack([oa, ca]), jnp.stack([ot, ct]), anchor, reference)  # (B * 2, T, 3)
    return per_frame(rel.reshape(batch + (2, t, 3)))


def per_frame(values: jax.Array) -> jax.Array:
    """Per-camera values (..., 2, T, k) laid out per frame as (..., T, 2 k), the top camera first: the layout
    of ``motion``, ``rel_pose`` and ``rel_size``."""
    out = jnp.moveaxis(values, -3, -2)  # (..., T, 2, k)
    return out.reshape(out.shape[:-2] + (-1,))


def _second_moments(contour: jax.Array):
    """Centroid (..., 2), centred points (..., N, 2), the second moments cxx, cyy, cxy (...) and their
    eigenvalues' spread sqrt((cxx - cyy)^2 + 4 cxy^2) (...) of contours (..., N, 2) (arc-length samples:
    their mean is the outline's centroid)."""
    centre = outline_centres(contour)
    d = contour - centre[..., None, :]
    cxx, cyy = jnp.mean(d[..., 0] ** 2, -1), jnp.mean(d[..., 1] ** 2, -1)
    cxy = jnp.mean(d[..., 0] * d[..., 1], -1)
    return centre, d, cxx, cyy, cxy, jnp.sqrt((cxx - cyy) ** 2 + 4 * cxy**2)


def _principal_axes(contour: jax.Array) -> tuple[jax.Array, jax.Array, jax.Array, jax.Array]:
    """Centroid (..., 2), principal-axis angle (...), anisotropy in [0, 1] (...) and the centred
    points (..., N, 2) of contours (..., N, 2)."""
    centre, d, cxx, cyy, cxy, spread = _second_moments(contour)
    angle = 0.5 * jnp.arctan2(2 * cxy, cxx - cyy)
    return centre, angle, spread / jnp.maximum(cxx + cyy, 1e-9), d


@jax.jit
def relative_pose(object_contour: jax.Array, carrier_contour: jax.Array) -> jax.Array:
    """(..., 5) pose of the object on the carrier in one image, from contours (..., N, 2) (pixels).

    [u, v, margin, a cos 2d, a sin 2d]: the object's centroid offset from the carrier's in the
    carrier's principal axes, each divided by the carrier's half extent along that axis (+-1 at its
    outline); the margin 1 - max(|u|, |v|) to the nearest edge (negative off the panel); d the angle
    of the object's principal axis against the carrier's, weighted by the object's anisotropy a (0 for
    a round outline, whose axis is undefined). Invariant to a rigid motion of the whole image."""
    co, ao, eo, _ = _principal_axes(object_contour)
    cc, ac, _, d = _principal_axes(carrier_contour)
    # Into the carrier's principal axes: a rotation by -ac (written out: no reduced-precision product).
    half = jnp.max(jnp.abs(rotate(-ac[..., None], d)), axis=-2)  # (..., 2)
    uv = rotate(-ac, co - cc) / jnp.maximum(half, 1e-6)
    margin = 1.0 - jnp.max(jnp.abs(uv), -1)
    delta = 2.0 * (ao - ac)
    return jnp.concatenate([uv, margin[..., None], (eo * jnp.cos(delta))[..., None],
                            (eo * jnp.sin(delta))[..., None]], -1)


@jax.jit
def relative_size(object_contour: jax.Array, carrier_contour: jax.Array) -> jax.Array:
    """(..., 3) the object's size against the carrier's in one image, from contours (..., N, 2) (pixels,
    outlines in order, as ``projected_contours`` and ``contours_from_masks`` give them).

    [major, minor, area]: the object outline's RMS extents along its principal axes (square roots of the
    second moments' eigenvalues) over the square root of the carrier outline's area, and the area of the
    object's outline over the carrier's (shoelace). What the cameras tell of the object's hidden size (the
    top camera its footprint, the side camera its height); invariant to a rigid motion and a scaling of
    the image, and well defined for round and square outlines alike."""
    def area(c):
        x, y = c[..., 0], c[..., 1]
        return 0.5 * jnp.abs(jnp.sum(x * jnp.roll(y, -1, -1) - jnp.roll(x, -1, -1) * y, -1))

    _, _, cxx, cyy, _, spread = _second_moments(object_contour)
    eig = jnp.stack([0.5 * (cxx + cyy + spread), jnp.maximum(0.5 * (cxx + cyy - spread), 0.0)], -1)
    carrier = jnp.maximum(area(carrier_contour), 1e-6)
    return jnp.concatenate([jnp.sqrt(eig / carrier[..., None]), (area(object_contour) / carrier)[..., None]], -1)


def contour_features(object_contours: jax.Array, carrier_contours: jax.Array, mode: str, iterations: int,
                     trim: float, reference: str) -> tuple[jax.Array, jax.Array, jax.Array]:
    """``motion`` (..., T, 6), ``rel_pose`` (..., T, 10) and ``rel_size`` (..., T, 6) of contours (..., 2
    cameras, T, N, 2) of object and carrier: what the datasets' extraction and the ingest of recordings
    compute from the contours (``mode``, ``iterations``, ``trim``, ``reference`` as in ``relative_motion``)."""
    return (relative_motion(object_contours, carrier_contours, mode=mode, iterations=iterations, trim=trim,
                            reference=reference),
            per_frame(relative_pose(object_contours, carrier_contours)),
            per_frame(relative_size(object_contours, carrier_contours)))
