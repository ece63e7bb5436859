"""What the slip seen so far tells about the hidden friction: the ``slip_bound`` input (experiment log
rows 40-41).

A still object under a lateral-to-normal specific-force ratio r = |f_xy| / f_z of the carrier shows that
its friction coefficient is at least r; the frame at which it starts to slide shows that it is at most
about r. Per frame, causally, from the plan's specific force now (``carrier_plan``'s horizon 0) and a slip
signal (the relative motion of the object against the carrier changed by more than a camera's
``threshold`` pixels since the frame before, in a camera that has one: ``slipped``, ``SLIP_PIXELS``), four
values:

    0  lower bound: the largest r seen while the object was still
    1  upper bound: the smallest peak r (this frame and the ``ONSET_FRAMES`` - 1 before) at a slip
       onset, ``CAP`` until the first onset
    2  slipped yet (0 or 1)
    3  share of the frames so far that slipped

One step function, ``bound_step``, serves the streaming predictor (one frame at a time, its state in
``SlipState``) and the datasets (``slip_bounds``: the same step under ``lax.scan``), so both give the same
numbers. The slip signal is any boolean series: ``observed_step`` makes it from the relative motion; the
privileged ceilings pass the true one to ``bounds_from_slip`` (``benchmarks/hidden_constants.py``).
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
from flax import struct

from prefail_jax.perception.relative_motion import DEFAULT_REFERENCE, check_reference

CAP = 3.0
"""The upper bound before any slip onset (a ratio no carrier motion of the task reaches)."""
ONSET_FRAMES = 4
"""Frames whose largest ratio is taken as the one that started a slip (the ICP sees it a frame or two late)."""
SLIP_PIXELS = {"origin": (0.5, 0.5), "centroid": (0.1, float("inf"))}
"""Observed slip: a change of the relative motion of more than this many pixels at 64 px images between two
frames, per camera (top, side; scaled with the image side: ``threshold_px``), per reference of its
translation (``relative_motion.REFERENCES``): each the best agreement with the true slip on simulated data
(experiment log rows 40, 52 and 53). At the centroid the top camera alone decides: the side camera sees the
carrier as a thin sliver, and its motion is the noisier one (in simulation, and more so on masks)."""


def threshold_px(image_size: int, reference: str = DEFAULT_REFERENCE) -> tuple[float, float]:
    """The observed-slip thresholds (top, side) in pixels at ``image_size`` for motion taken at
    ``reference`` (``SLIP_PIXELS`` at 64 px)."""
    return tuple(px * image_size / 64.0 for px in SLIP_PIXELS[check_reference(reference)])


def force_ratio(force: jax.Array) -> jax.Array:
    """Lateral over normal specific force (..., ) of the carrier's specific force ``force`` (..., 3) in
    its own frame (g; ``carrier_plan[..., 0:3]``); the normal part is floored at 1e-3 g."""
    return jnp.linalg.norm(force[..., :2], axis=-1) / jnp.maximum(force[..., 2], 1e-3)


def camera_steps(prev: jax.Array, motion: jax.Array) -> jax.Array:
    """Each camera's translation change (..., 2) (px; top, side) from ``prev`` to ``motion`` (..., 6), the
    relative motion's layout [angle, tu, tv] per camera."""
    change = motion - prev
    return jnp.stack([jnp.linalg.norm(change[..., 1:3], axis=-1), jnp.linalg.norm(change[..., 4:6], axis=-1)], -1)


def motion_step(prev: jax.Array, motion: jax.Array) -> jax.Array:
    """The larger of both cameras' translation change (px) from ``prev`` to ``motion`` (..., 6)."""
    return jnp.max(camera_steps(prev, motion), -1)


def slipped(prev: jax.Array, motion: jax.Array, threshold) -> jax.Array:
    """Observed slip (...) bool: a camera's translation change from ``prev`` to ``motion`` (..., 6) over its
    ``threshold`` (px; one for both cameras, or (top, side) as ``threshold_px`` gives them)."""
    return jnp.any(camera_steps(prev, motion) > jnp.asarray(threshold, jnp.float32), -1)


@struct.dataclass
class SlipState:
    """The running bounds of one trajectory (add leading axes with ``jax.vmap``)."""

    lower: jax.Array  # () largest still ratio so far
    upper: jax.Array  # () smallest onset peak so far (CAP before any)
    slipping: jax.Array  # () bool: the previous frame slipped
    slips: jax.Array  # () float32 frames slipped so far
    count: jax.Array  # () float32 frames seen
    recent: jax.Array  # (ONSET_FRAMES - 1,) ratios of the previous frames, the latest last (0 before frame 0)
    prev_motion: jax.Array  # (6,) the previous frame's relative motion (observed slip)


def init_slip() -> SlipState:
    """The state before a trajectory's first frame."""
    zero = jnp.zeros((), jnp.float32)
    return SlipState(lower=zero, upper=jnp.full((), CAP, jnp.float32), slipping=jnp.zeros((), bool), slips=zero,
                     count=zero, recent=jnp.zeros(ONSET_FRAMES - 1, jnp.float32),
                     prev_motion=jnp.zeros(6, jnp.float32))


def bound_step(state: SlipState, ratio: jax.Array, slip: jax.Array) -> tuple[SlipState, jax.Array]:
    """One frame: ``ratio`` () the carrier's force ratio now, ``slip`` () bool whether the object slips
    now (never an onset at a trajectory's first frame). Returns the new state and the bounds (4,)."""
    slip = jnp.logical_and(slip, state.count > 0)
    onset = jnp.logical_and(slip, jnp.logical_not(state.slipping))
    peak = jnp.minimum(jnp.maximum(ratio, jnp.max(state.recent)), CAP)
    lower = jnp.maximum(state.lower, jnp.where(slip, 0.0, ratio))
    upper = jnp.minimum(state.upper, jnp.where(onset, peak, CAP))
    slips, count = state.slips + slip, state.count + 1.0
    new = state.replace(lower=lower, upper=upper, slipping=slip, slips=slips, count=count,
                        recent=jnp.concatenate([state.recent[1:], ratio[None]]))
    return new, jnp.stack([lower, upper, (slips > 0).astype(jnp.float32), slips / count]).astype(jnp.float32)


def observed_step(state: SlipState, motion: jax.Array, force: jax.Array, threshold) -> tuple[SlipState, jax.Array]:
    """One frame of the observed bounds from the relative motion (6,) and the carrier's specific force
    now (3,), ``threshold`` as in ``slipped``: the streaming predictor's form. Returns the new state and
    ``slip_bound`` (4,)."""
    slip = slipped(state.prev_motion, motion, threshold)
    state, bound = bound_step(state, force_ratio(force), slip)
    return state.replace(prev_motion=jnp.asarray(motion, jnp.float32)), bound


@functools.partial(jax.jit, static_argnames=("threshold",))
def slip_bounds(motion: jax.Array, force: jax.Array, threshold) -> jax.Array:
    """``slip_bound`` (B, T, 4) of B trajectories from their relative motion (B, T, 6) and the carrier's
    specific force now (B, T, 3), each from frame 0 (padding after a trajectory's end does not change its
    frames); ``threshold`` as in ``slipped`` (a float or a tuple: static). The same numbers as
    ``observed_step`` frame by frame."""
    def one(m, f):
        _, out = jax.lax.scan(lambda s, x: observed_step(s, x[0], x[1], threshold), init_slip(), (m, f))
        return out
    return jax.vmap(one)(jnp.asarray(motion, jnp.float32), jnp.asarray(force, jnp.float32))


@jax.jit
def bounds_from_slip(ratio: jax.Array, slip: jax.Array) -> jax.Array:
    """The bounds (B, T, 4) of B trajectories from any slip series (B, T) bool and the force ratio (B, T)
    (the privileged ceilings pass the true slip)."""
    def one(r, s):
        _, out = jax.lax.scan(lambda st, x: bound_step(st, x[0], x[1]), init_slip(), (r, s))
        return out
    return jax.vmap(one)(jnp.asarray(ratio, jnp.float32), jnp.asarray(slip, bool))
