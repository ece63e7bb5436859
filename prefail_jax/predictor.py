"""The PREFAIL predictor as pure functions, for other JAX code (paper section III, appendix "Past Risk
Data Augmentation").

- ``load_checkpoint(path)`` -> ``Checkpoint`` (network variables, ``ModelConfig``, image size, the ICP
  settings the features were made with);
- ``predict(variables, window, cfg)`` -> risk (B,) of windows (``prefail_jax.model.network`` documents
  the window dict); jit- and vmap-able, no state anywhere;
- the streaming form: ``init_stream(cfg, image_size)`` and ``step(variables, state, frame, cfg)`` ->
  ``(state, risk)`` keeps the sliding window of frames and of its own past predicted risks. The first
  m - 1 frames are the warm-up: the risk is 0 there (and that 0 is what later windows see as past
  risk). ``frame`` holds what a live system has at one frame: ``images`` (2, H, W, 3) uint8,
  ``object_contour`` and ``carrier_contour`` (2 cameras, N, 2) pixels (projected, or from masks with
  ``prefail_jax.perception.contour.contours_from_masks``), ``ee_pos`` (3,), ``joint_pos`` (6,), ``joint_vel``
  (6,); the state accumulates the ICP motion of both bodies from the first frame, exactly as
  ``prefail_jax.perception.features`` does for datasets (and the running slip bounds of ``slip_bound``,
  ``prefail_jax.perception.slip``, where the model reads them: the frame then carries the carrier's force
  now, ``carrier_force`` (3,), or ``carrier_plan``; and where it reads the seen place and slide,
  ``perception.place``, the carrier's pose ``carrier_pos`` (3,) and ``carrier_quat`` (4,; wxyz, the arm's
  kinematics of ``joint_pos``) and, for the forecasts, ``carrier_path`` (63, 3), with the cell's calibration
  passed as ``cell``).
  ``step_features`` takes precomputed ``motion`` (6,) (and ``rel_pose``, ``rel_size``, ``slip_bound``)
  instead of the contours (evaluation); the two agree.
- ``run_stream(variables, frames, cfg)``: the streaming form under ``lax.scan`` over a trajectory's
  frames (leading axis T), vmapped over trajectories by the caller or by ``jax.vmap``;
  ``causal_risks(variables, frames, cfg)`` gives the same risks for whole batches of recorded
  trajectories faster (the encoder runs on all frames at once; only the head is scanned).

Validation: shapes and dtypes are checked when the functions are traced; NaN inputs are rejected when
the arrays are concrete (called outside ``jit``); under ``jit`` a NaN input yields a NaN risk.
"""

from __future__ import annotations

import functools
import json

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from prefail_jax.perception.icp import icp
from prefail_jax.model.checkpoint import Checkpoint, load_checkpoint  # noqa: F401  (the predictor's loader)
from prefail_jax.model.config import ModelConfig
from prefail_jax.model.network import RiskNet, input_shapes
from prefail_jax.perception.relative_motion import (DEFAULT_REFERENCE, check_reference, compose_step, outline_centres,
                                                    relative_at, relative_pose, relative_size)
from prefail_jax.perception.place import SEEN_FRICTIONS, SLIDE_STEPS, Cell, place_row, seen_forecasts, seen_position
from prefail_jax.perception.slip import SlipState, init_slip, observed_step, threshold_px

SEEN_INPUTS = ("seen_place", *SEEN_FRICTIONS)
"""The inputs that need the cell's calibration (``step``'s ``cell``) and the carrier's pose in the frame."""
CONTOUR_INPUTS = ("motion", "rel_pose", "rel_size", "slip_bound", *SEEN_INPUTS)
"""What ``step`` computes from the raw contours (and, for the seen place, the cell's calibration)."""


class InputError(ValueError):
    """An input to the predictor has the wrong shape, dtype or non-finite values."""


def _check_finite(name, x):
    if not isinstance(x, jax.core.Tracer) and jnp.issubdtype(jnp.asarray(x).dtype, jnp.floating):
        if not bool(np.all(np.isfinite(np.asarray(x)))):
            raise InputError(f"{name}: non-finite values (NaN or inf)")


def check_window(window: dict, cfg: ModelConfig) -> int:
    """Checks a window dict against what the network reads; returns its batch size."""
    if cfg.use_images and "images" in window and window["images"].ndim == 6:
        image_size = int(window["images"].shape[-2])
    else:
        image_size = 64
    batch = None
    for name, (shape, dtype) in input_shapes(cfg, image_size).items():
        if name not in window:
            raise InputError(f"window: missing {name!r} (needed by this model); has {sorted(window)}")
        x = window[name]
        got = tuple(x.shape)
        if len(got) != len(shape) + 1 or got[1:] != tuple(shape):
            raise InputError(f"window[{name!r}]: expected shape (B, {', '.join(map(str, shape))}), got {got}")
        if name == "images" and x.dtype != jnp.uint8:
            raise InputError(f"window['images']: expected uint8 RGB, got {x.dtype}")
        if name != "images" and not jnp.issubdtype(x.dtype, jnp.floating):
            raise InputError(f"window[{name!r}]: expected a float array, got {x.dtype}")
        if batch is not None and got[0] != batch:
            raise InputError(f"window: batch sizes differ ({name!r} has {got[0]}, others {batch})")
        batch = got[0]
        _check_finite(f"window[{name!r}]", x)
    return int(batch)


@functools.partial(jax.jit, static_argnames=("cfg",))
def _predict(variables, window, cfg):
    return jax.nn.sigmoid(RiskNet(cfg).apply(variables, window))


def predict(variables: dict, window: dict, cfg: ModelConfig) -> jax.Array:
    """Risk (B,) in [0, 1] of a batch of windows. Pure; ``cfg`` is static (hashable)."""
    check_window(window, cfg)
    return _predict(variables, {k: window[k] for k in input_shapes(cfg, 8)}, cfg)


@struct.dataclass
class StreamState:
    """The streaming predictor's state for one trajectory (add leading axes with ``jax.vmap``)."""

    buffers: dict  # name -> (m, ...) the last m frames of every input the network reads
    past_risk: jax.Array  # (m - 1,) own predictions of the previous frames
    count: jax.Array  # () int32 frames seen
    prev_contours: jax.Array  # (2 bodies, 2 cameras, N, 2) previous frame's contours
    angle: jax.Array  # (2, 2) accumulated rotation since t0 per body and camera
    translation: jax.Array  # (2, 2, 2) accumulated translation
    anchor: jax.Array  # (2, 2) the object outline's centroid at the first frame per camera (px)
    slip: SlipState  # the running friction bounds of ``slip_bound`` (perception.slip)
    slip_threshold: jax.Array  # (2,) observed-slip thresholds (top, side) in pixels at the model's image size
    place: jax.Array  # (3,) the previous frame's seen place of the object in the carrier's frame (m)
    reference: str = struct.field(pytree_node=False, default=DEFAULT_REFERENCE)  # of the motion's translation


def init_stream(cfg: ModelConfig, image_size: int, n_points: int = 64,
                reference: str = DEFAULT_REFERENCE) -> StreamState:
    """The empty state before the first frame; ``image_size`` is the side (px) of the images the
    contours are in (the motion's pixels), ``n_points`` the contours' points, ``reference`` where the
    motion's translation is taken (``relative_motion.REFERENCES``; that of the training features:
    ``motion_reference(checkpoint.features)``)."""
    try:
        check_reference(reference)
    except ValueError as err:
        raise InputError(str(err)) from None
    m = cfg.window
    buffers = {k: jnp.zeros(s, d) for k, (s, d) in input_shapes(cfg, image_size).items() if k != "past_risk"}
    return StreamState(buffers=buffers, past_risk=jnp.zeros(m - 1, jnp.float32), count=jnp.zeros((), jnp.int32),
                       prev_contours=jnp.zeros((2, 2, n_points, 2), jnp.float32),
                       angle=jnp.zeros((2, 2), jnp.float32), translation=jnp.zeros((2, 2, 2), jnp.float32),
                       anchor=jnp.zeros((2, 2), jnp.float32), slip=init_slip(),
                       slip_threshold=jnp.asarray(threshold_px(image_size, reference), jnp.float32),
                       place=jnp.zeros(3, jnp.float32),
                       reference=reference)


def _check_frame(frame: dict, state: StreamState, needs_contours: bool) -> None:
    for name, x in state.buffers.items():
        if name in CONTOUR_INPUTS and needs_contours:
            continue
        if name not in frame:
            raise InputError(f"frame: missing {name!r}; has {sorted(frame)}")
        if tuple(frame[name].shape) != tuple(x.shape[1:]):
            raise InputError(f"frame[{name!r}]: expected shape {tuple(x.shape[1:])}, got {tuple(frame[name].shape)}")
        if name == "images" and frame[name].dtype != jnp.uint8:
            raise InputError(f"frame['images']: expected uint8 RGB, got {frame[name].dtype}")
        _check_finite(f"frame[{name!r}]", frame[name])
    if needs_contours and "slip_bound" in state.buffers:
        _carrier_force_now(frame)
    if needs_contours and any(n in state.buffers for n in SEEN_INPUTS):
        wants = {"carrier_pos": (3,), "carrier_quat": (4,)}
        if any(n in state.buffers for n in SEEN_FRICTIONS):
            wants["carrier_path"] = (sum(SLIDE_STEPS), 3)
        for name, shape in wants.items():
            if name not in frame or tuple(jnp.shape(frame[name])) != shape:
                got = tuple(jnp.shape(frame[name])) if name in frame else "missing"
                raise InputError(f"frame[{name!r}]: expected shape {shape}, got {got} (the model reads "
                                 f"{[n for n in SEEN_INPUTS if n in state.buffers]}; perception.place)")
            _check_finite(f"frame[{name!r}]", frame[name])
    if needs_contours:
        want = tuple(state.prev_contours.shape[1:])
        for name in ("object_contour", "carrier_contour"):
            if name not in frame:
                raise InputError(f"frame: missing {name!r} (or pass precomputed motion to step_features)")
            if tuple(frame[name].shape) != want:
                raise InputError(f"frame[{name!r}]: expected shape {want}, got {tuple(frame[name].shape)}")
            _check_finite(f"frame[{name!r}]", frame[name])


def _carrier_force_now(frame: dict) -> jax.Array:
    """The carrier's specific force now (3,) that ``slip_bound`` reads: ``frame["carrier_force"]`` (3,) (a
    robot's: ``prefail_jax.sim.world.carrier_force`` of its joint states), else ``frame["carrier_plan"][:3]``
    (66,) (simulated frames)."""
    if "carrier_force" in frame and tuple(jnp.shape(frame["carrier_force"])) == (3,):
        return jnp.asarray(frame["carrier_force"], jnp.float32)
    if "carrier_plan" in frame and tuple(jnp.shape(frame["carrier_plan"])) == (66,):
        return jnp.asarray(frame["carrier_plan"], jnp.float32)[:3]
    got = {k: tuple(jnp.shape(frame[k])) for k in ("carrier_force", "carrier_plan") if k in frame}
    raise InputError("frame: the model reads 'slip_bound', which needs the carrier's force now: 'carrier_force' "
                     f"(3,) or 'carrier_plan' (66,); got {got or 'neither'}")


def step_features(variables: dict, state: StreamState, frame: dict, cfg: ModelConfig):
    """One frame with precomputed ``motion``: (new state, risk). Pure and jittable (``cfg`` static)."""
    _check_frame(frame, state, needs_contours=False)
    buffers = {k: jnp.concatenate([b[1:], jnp.asarray(frame[k], b.dtype)[None]]) for k, b in state.buffers.items()}
    count = state.count + 1
    window = {k: b[None] for k, b in buffers.items()}
    if cfg.use_past_risk:
        window["past_risk"] = state.past_risk[None]
    risk = jax.nn.sigmoid(RiskNet(cfg).apply(variables, window))[0]
    risk = jnp.where(count >= cfg.window, risk, 0.0)  # warm-up: no prediction before m frames
    past = jnp.concatenate([state.past_risk[1:], risk[None]])
    return state.replace(buffers=buffers, past_risk=past, count=count), risk


def step(variables: dict, state: StreamState, frame: dict, cfg: ModelConfig, iterations: int = 20,
         trim: float = 1.0, cell: Cell | None = None):
    """One frame from raw inputs (images, contours, robot state, and the plan if the model reads it):
    runs the ICP accumulation (and, if the model reads them, the contours' relative pose and size, the
    slip bounds from the relative motion and the carrier's force, ``_carrier_force_now``, and the seen
    place and slide, ``_seen``), then ``step_features``.
    ``iterations`` and ``trim`` must be those the training features used (``Checkpoint.icp``); ``cell``
    (``perception.place.Cell``, the cameras' calibration and the panel's size) is needed by a model that
    reads one of ``SEEN_INPUTS``."""
    _check_frame(frame, state, needs_contours=True)
    if cell is None and any(n in state.buffers for n in SEEN_INPUTS):  # before any work on the frame
        raise InputError(f"step: the model reads one of {SEEN_INPUTS}, which need the cell's calibration: "
                         "pass cell=perception.place.Cell(cameras, panel_half, frame_rate_hz)")
    contours = jnp.stack([jnp.asarray(frame["object_contour"], jnp.float32),
                          jnp.asarray(frame["carrier_contour"], jnp.float32)])  # (2, 2, N, 2)
    steps = jax.vmap(jax.vmap(lambda a, b: icp(a, b, iterations=iterations, trim=trim)))(state.prev_contours,
                                                                                           contours)
    first = state.count == 0
    d_angle = jnp.where(first, 0.0, steps.angle)
    d_t = jnp.where(first, 0.0, steps.translation)
    angle, translation = compose_step(state.angle, state.translation, d_angle, d_t)
    centres = outline_centres(contours[0])  # (2 cameras, 2)
    anchor = jnp.where(first, centres, state.anchor)
    rel = relative_at(angle, translation, anchor, state.reference)  # (2 cameras, 3)
    features = {k: v for k, v in frame.items() if k not in ("object_contour", "carrier_contour")}
    features["motion"] = rel.reshape(6)
    if "rel_pose" in state.buffers:
        features["rel_pose"] = relative_pose(contours[0], contours[1]).reshape(10)
    if "rel_size" in state.buffers:
        features["rel_size"] = relative_size(contours[0], contours[1]).reshape(6)
    slip = state.slip
    if "slip_bound" in state.buffers:
        slip, features["slip_bound"] = observed_step(slip, features["motion"], _carrier_force_now(frame),
                                                       state.slip_threshold)
    place = state.place
    if any(n in state.buffers for n in SEEN_INPUTS):
        forecasts = tuple(n for n in SEEN_FRICTIONS if n in state.buffers)
        place, seen = _seen(cell, centres, frame, state.place, first, forecasts)
        features.update(seen)
    state = state.replace(prev_contours=contours, angle=angle, translation=translation, anchor=anchor, slip=slip,
                          place=place)
    return step_features(variables, state, {k: features[k] for k in state.buffers}, cfg)


def _seen(cell: Cell, centres: jax.Array, frame: dict, prev: jax.Array, first: jax.Array,
          forecasts: tuple[str, ...]):
    """The seen place (3,) and the ``seen_place`` (7,) row of one frame and the ``forecasts`` the model reads
    (``seen_slide`` (8,), ``seen_slide_range`` (16,)), as ``perception.features.chunk_seen`` computes them for
    datasets, from the object outlines' ``centres`` (2 cameras, 2), the frame's carrier pose (and
    ``carrier_path`` for the forecasts) and the previous place."""
    where = seen_position(cell.cameras, centres, jnp.asarray(frame["carrier_pos"], jnp.float32),
                          jnp.asarray(frame["carrier_quat"], jnp.float32))
    vel = jnp.where(first, 0.0, (where[:2] - prev[:2]) * cell.frame_rate_hz)
    out = {"seen_place": place_row(where, vel, cell.panel_half)}
    if forecasts:
        out.update(seen_forecasts(jnp.asarray(frame["carrier_path"], jnp.float32), where[:2], vel, cell.panel_half,
                                  forecasts))
    return where, out


@functools.partial(jax.jit, static_argnames=("cfg", "raw", "iterations", "trim", "image_size", "reference"))
def run_stream(variables: dict, frames: dict, cfg: ModelConfig, raw: bool = False, iterations: int = 20,
               trim: float = 1.0, image_size: int = 64, reference: str = DEFAULT_REFERENCE,
               cell: Cell | None = None) -> jax.Array:
    """Risks (T,) of one trajectory: the streaming predictor under ``lax.scan`` over ``frames`` (each
    array with a leading axis T). ``raw``: frames carry contours, else precomputed motion;
    ``image_size``: the contours' image side (px) where the frames carry no images; ``reference``: as
    in ``init_stream``; ``cell``: as in ``step``."""
    image_size = frames["images"].shape[-2] if "images" in frames else image_size
    n_points = frames["object_contour"].shape[-2] if raw else 64
    state = init_stream(cfg, image_size, n_points, reference)

    def body(s, f):
        return step(variables, s, f, cfg, iterations, trim, cell) if raw else step_features(variables, s, f, cfg)

    _, risks = jax.lax.scan(body, state, frames)
    return risks


def causal_risks(variables: dict, frames: dict, cfg: ModelConfig, encode_batch: int = 1024) -> np.ndarray:
    """Risks (B, T) of trajectories from precomputed per-frame inputs (each (B, T, ...), host arrays):
    the same numbers as ``run_stream`` over each trajectory, computed faster. The observation
    encoder (E1, E2) never sees past risks, so it runs for every frame's window at once, in batches of
    ``encode_batch`` windows; only the small head (E3, E4) is scanned over the frames."""
    net = RiskNet(cfg)
    names = [k for k in input_shapes(cfg, 8) if k != "past_risk"]
    b, t = next(iter(frames[k] for k in names)).shape[:2]
    m = cfg.window
    # Window of frame i: frames i - m + 1 .. i, clipped at 0 (warm-up frames are never scored).
    idx = np.clip(np.arange(t)[:, None] - (m - 1) + np.arange(m)[None], 0, None)  # (T, m)
    enc = jax.jit(lambda v, w: net.apply(v, w, method=RiskNet.encode))
    obs = [k for k in names if k == "images" or k in cfg.observation_inputs]
    rows = np.stack(np.meshgrid(np.arange(b), np.arange(t), indexing="ij"), -1).reshape(-1, 2)
    encoded = []
    for lo in range(0, rows.shape[0], encode_batch):
        r = rows[lo:lo + encode_batch]
        pad = encode_batch - r.shape[0]
        r = np.concatenate([r, np.repeat(r[-1:], pad, 0)]) if pad else r  # fixed shape: one compilation
        window = {k: jnp.asarray(np.asarray(frames[k])[r[:, :1], idx[r[:, 1]]]) for k in obs}
        if not obs:
            window = {names[0]: jnp.zeros((r.shape[0], 1))}
        encoded.append(np.asarray(enc(variables, window))[:encode_batch - pad])
    encoded = jnp.asarray(np.concatenate(encoded).reshape(b, t, -1))
    state_windows = {k: jnp.asarray(np.asarray(frames[k])[:, idx]) for k in cfg.state_inputs}  # (B, T, m, d)
    return np.asarray(_scan_head(variables, encoded, state_windows, cfg))


@functools.partial(jax.jit, static_argnames=("cfg",))
def _scan_head(variables, encoded, state_windows, cfg):
    net = RiskNet(cfg)
    m = cfg.window

    def body(past, x):
        t, enc, states = x
        window = dict(states)
        if cfg.use_past_risk:
            window["past_risk"] = past
        risk = jax.nn.sigmoid(net.apply(variables, enc, window, method=RiskNet.head))
        risk = jnp.where(t >= m - 1, risk, 0.0)
        return jnp.concatenate([past[:, 1:], risk[:, None]], 1), risk

    b, t = encoded.shape[:2]
    xs = (jnp.arange(t), jnp.moveaxis(encoded, 1, 0), {k: jnp.moveaxis(v, 1, 0) for k, v in state_windows.items()})
    _, risks = jax.lax.scan(body, jnp.zeros((b, m - 1), jnp.float32), xs)
    return jnp.moveaxis(risks, 0, 1)


def to_json(obj, indent: int | None = 2) -> str:
    """JSON with NaN written as null (metrics with empty denominators); ``indent=None``: one line."""
    def clean(x):
        if isinstance(x, float) and not np.isfinite(x):
            return None
        if isinstance(x, dict):
            return {k: clean(v) for k, v in x.items()}
        if isinstance(x, (list, tuple)):
            return [clean(v) for v in x]
        if isinstance(x, (np.floating, np.integer)):
            return clean(x.item())
        return x
    return json.dumps(clean(obj), indent=indent)
