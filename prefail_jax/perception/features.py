"""Perception features of whole datasets: relative motion from projected contours, and images.

``extract_features(dataset_dir)`` adds ``features/`` to a dataset from ``prefail_jax.labeling``::

    features/manifest.json     schema version, contour points N, motion mode, ICP settings, image
                               size, arrays (shape and dtype of each)
    features/motion.npy        (F, 6) float32 relative motion per frame [top: angle, tu, tv,
                               side: angle, tu, tv] (rad, pixels at the dataset's image size)
    features/rel_pose.npy      (F, 10) float32 relative pose of object and carrier from the contours, per
                               camera (``prefail_jax.perception.relative_motion.relative_pose``)
    features/plan.npy          (F, 36) float32 the reference joint velocities at t + h, h in
                               ``PLAN_HORIZONS_S`` (the robot program's plan)
    features/carrier_plan.npy  (F, 66) float32 the carrier's specific force and angular velocity along the
                               plan (``CARRIER_HORIZONS_S``)
    features/carrier_stop.npy  (F, 48) float32 the same along an e-stop pressed now (``STOP_HORIZONS_S``)
    features/rel_size.npy      (F, 6) float32 the object's size against the carrier's from the contours, per
                               camera (``prefail_jax.perception.relative_motion.relative_size``)
    features/slip_bound.npy    (F, 4) float32 bounds on the friction from the slip seen so far in the
                               relative motion (``prefail_jax.perception.slip``)
    features/seen_place.npy    (F, 7) float32 the object's place and velocity on the carrier triangulated from
                               both cameras' outlines (``prefail_jax.perception.place``)
    features/seen_slide.npy    (F, 8) float32 the sliding-block forecast from that place (``place``)
    features/seen_slide_range.npy (F, 16) float32 the same at the ends of the friction range (``place``)
    features/object_state.npy  (F, 14) float32 PRIVILEGED object state in the carrier frame (ceilings)
    features/slide.npy         (F, 8) float32 PRIVILEGED sliding-block forecast from that state (ceilings)
    features/physics_params.npy (F, 9) float32 PRIVILEGED scenario constants (friction, mass, ...; ceilings)
    features/images.npy        (F, 2, H, W, 3) uint8 RGB of the top and side camera (``images=True``)
    features/masks.npy         (F, 2, H, W) int8 0 background, 1 carrier, 2 object (``masks=True``)

Trajectories are processed in chunks (padded to the longest, split over all devices) so memory
stays bounded; the directory is written under a temporary name and renamed at the end.
"""

from __future__ import annotations

import functools
import json
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
from tqdm import tqdm

from prefail_jax.atomic import atomic_directory, atomic_file
from prefail_jax.perception.camera import body_vertices, project, scenario_cameras, world_vertices
from prefail_jax.perception.contour import DEFAULT_POINTS, projected_contours
from prefail_jax.distributed import per_device, round_up, shard
from prefail_jax.perception.relative_motion import (DEFAULT_REFERENCE, check_reference, contour_features,
                                                    outline_centres, per_frame, relative_size)
from prefail_jax.perception.place import (PLACE, SLIDE_DT_S, SLIDE_STEPS, place_features, seen_forecasts,
                                         seen_position, slide_forecast)
from prefail_jax.perception.render import render_rollout, render_scene
from prefail_jax.perception.slip import slip_bounds, threshold_px
from prefail_jax.sim.config import SimConfig
from prefail_jax.sim.motion import nominal_reference
from prefail_jax.sim.types import Scenario
from prefail_jax.sim.world import carrier_kinematics, in_frame, rotate

FEATURES_SCHEMA = 1

PLAN_HORIZONS_S = (0.1, 0.2, 0.3, 0.5, 0.7, 1.0)
"""Look-ahead times (s) of the ``plan`` feature (``model.inputs.SCHEMA``): the reference joint velocities at t + h."""
CARRIER_HORIZONS_S = tuple(round(0.1 * i, 1) for i in range(11))
"""Look-ahead times (s) of the ``carrier_plan`` input: 0, 0.1, ..., 1 s along the nominal path."""
STOP_HORIZONS_S = tuple(round(0.05 * i, 2) for i in range(8))
"""Times (s) after pressing the e-stop now of the ``carrier_stop`` input: 0, 0.05, ..., 0.35 s."""
OBJECT_STATE = {"position": slice(0, 3), "velocity": slice(3, 6), "margin": slice(6, 8),
                "gravity": slice(8, 11), "up": slice(11, 14)}
"""The columns of ``object_state`` (F, 14), in the carrier frame: position (m), velocity (m/s), margins to
the panel's edges along x and y (fraction of the half size), the gravity direction, the object's up axis."""


@functools.partial(jax.jit, static_argnames=("cfg", "n_points", "image_size"))
def scenario_contours(cfg: SimConfig, scn: Scenario, object_pos, object_quat, carrier_pos, carrier_quat,
                      n_points: int = DEFAULT_POINTS, image_size: int | None = None):
    """Projected contours of object and carrier, each (B, 2 cameras, T, N, 2), from poses (B, T, ...).
    Jitted: called on its own (a trajectory at a time) it compiles once a shape instead of dispatching its
    hull and resampling operations one by one (20 s a trajectory on a 2-core CPU, 3 s with the compile)."""
    cams = scenario_cameras(cfg, scn, image_size)
    obj_local, car_local = body_vertices(cfg, scn)
    out = []
    for local, pos, quat in ((obj_local, object_pos, object_quat), (car_local, carrier_pos, carrier_quat)):
        world = world_vertices(local, jnp.asarray(pos, jnp.float32), jnp.asarray(quat, jnp.float32))
        per_cam = []
        for k in range(2):
            px, _ = project(world, cams.position[:, k][:, None, None, :], cams.rotation[k], cams.focal,
                            cams.width, cams.height)
            per_cam.append(projected_contours(px, n_points))  # (B, T, N, 2)
        out.append(jnp.stack(per_cam, axis=1))
    return out[0], out[1]


@functools.partial(jax.jit, static_argnums=(0, 6, 7, 8, 9, 10, 11))
def chunk_motion(cfg, scn, pos_o, quat_o, pos_c, quat_c, n_points, image_size, mode, iterations, trim,
                 reference=DEFAULT_REFERENCE):
    """``motion`` (B, T, 6), ``rel_pose`` (B, T, 10), ``rel_size`` (B, T, 6) and the object outlines'
    centres (B, 2 cameras, T, 2) (px; for ``seen_place``) of a chunk of B padded trajectories from their
    poses (B, T, 3) / (B, T, 4), sharded over the local devices (B a multiple of their count): contours of
    ``n_points`` in both cameras at ``image_size``, then the relative pose and size and the ICP relative
    motion (``mode``, ``iterations``, ``trim``, ``reference`` as in ``relative_motion``)."""
    def local(scn, pos_o, quat_o, pos_c, quat_c):
        obj, car = scenario_contours(cfg, scn, pos_o, quat_o, pos_c, quat_c, n_points, image_size)
        return (*contour_features(obj, car, mode, iterations, trim, reference), outline_centres(obj))
    return per_device(local)(scn, pos_o, quat_o, pos_c, quat_c)


@functools.partial(jax.jit, static_argnums=(0, 6, 7))
def chunk_size(cfg, scn, pos_o, quat_o, pos_c, quat_c, n_points, image_size):
    """``rel_size`` (B, T, 6) alone, as ``chunk_motion`` computes it, without the ICP (for datasets whose
    motion was extracted before the input existed: ``benchmarks/hidden_constants.py``)."""
    def local(scn, pos_o, quat_o, pos_c, quat_c):
        obj, car = scenario_contours(cfg, scn, pos_o, quat_o, pos_c, quat_c, n_points, image_size)
        return per_frame(relative_size(obj, car))
    return per_device(local)(scn, pos_o, quat_o, pos_c, quat_c)


@functools.partial(jax.jit, static_argnums=(0, 6, 7))
def chunk_centres(cfg, scn, pos_o, quat_o, pos_c, quat_c, n_points, image_size):
    """The object outlines' centres (B, 2 cameras, T, 2) alone, as ``chunk_motion`` gives them, without the
    ICP (for feature sets extracted before ``seen_place`` existed: ``benchmarks/observable_gap.py``)."""
    def local(scn, pos_o, quat_o, pos_c, quat_c):
        return outline_centres(scenario_contours(cfg, scn, pos_o, quat_o, pos_c, quat_c, n_points, image_size)[0])
    return per_device(local)(scn, pos_o, quat_o, pos_c, quat_c)


@functools.partial(jax.jit, static_argnums=(0, 7))
def chunk_seen(cfg: SimConfig, scn: Scenario, centres, carrier_pos, carrier_quat, first, path,
               image_size: int) -> dict:
    """``seen_place`` (B, T, 7), ``seen_slide`` (B, T, 8) and ``seen_slide_range`` (B, T, 16) of a chunk of
    padded trajectories: where both cameras place the object (``place.seen_position`` of the outlines'
    ``centres`` (B, 2, T, 2), the carrier's pose (B, T, 3) and (B, T, 4)) and the sliding forecasts from there
    (``place.seen_forecasts`` along each frame's ``carrier_path``, ``path`` (B, T, 63, 3): ``chunk_paths``).
    ``first`` (B, T) marks frame 0."""
    cams = scenario_cameras(cfg, scn, image_size)
    where = seen_position(cams.replace(position=cams.position[:, None]), jnp.swapaxes(centres, 1, 2), carrier_pos,
                          carrier_quat)
    place = place_features(where, first, float(cfg.physics.frame_rate_hz), scn.panel_half_size)
    return {"seen_place": place, **seen_forecasts(path, place[..., PLACE["position"]][..., :2],
                                                  place[..., PLACE["velocity"]], scn.panel_half_size[:, None, :])}


@functools.partial(jax.jit, static_argnums=(7,))
def state_features(scn, time, pos_o, quat_o, pos_c, quat_c, first, fps):
    """``plan`` (B, T, 36) and ``object_state`` (B, T, 14) of a chunk of padded trajectories (B, T);
    ``first`` (B, T) marks frame 0 (no velocity before it)."""
    horizons = jnp.asarray(PLAN_HORIZONS_S, jnp.float32)
    _, qd = jax.vmap(nominal_reference)(scn, time[..., None] + horizons)  # (B, T, H, 6)
    plan = qd.reshape(qd.shape[:2] + (-1,))
    local = in_frame(quat_c, pos_c, pos_o)  # (B, T, 3) object in the carrier frame
    vel = jnp.concatenate([jnp.zeros_like(local[:, :1]), jnp.diff(local, axis=1)], 1) * fps
    vel = jnp.where(first[..., None], 0.0, vel)
    half = scn.panel_half_size[:, None, :]
    margin = (half - jnp.abs(local[..., :2])) / half
    zero = jnp.zeros_like(local)
    gravity = in_frame(quat_c, zero, jnp.broadcast_to(jnp.array([0.0, 0.0, -1.0]), local.shape))
    up = in_frame(quat_c, zero, rotate(quat_o, jnp.broadcast_to(jnp.array([0.0, 0.0, 1.0]), local.shape)))
    parts = {"position": local, "velocity": vel, "margin": margin, "gravity": gravity, "up": up}
    return plan, jnp.concatenate([parts[k] for k in OBJECT_STATE], -1)


@functools.partial(jax.jit, static_argnums=(0,))
def carrier_features(cfg: SimConfig, scn: Scenario, time):
    """``carrier_plan`` (B, T, 66) and ``carrier_stop`` (B, T, 48) of a chunk of frames at ``time`` (B, T)
    (s): the carrier's specific force and angular velocity (``sim.world.carrier_kinematics``) along the
    nominal path at t + ``CARRIER_HORIZONS_S``, and along the braking path of an e-stop pressed at t,
    ``STOP_HORIZONS_S`` after it."""
    plan_h = jnp.asarray(CARRIER_HORIZONS_S, jnp.float32)
    stop_h = jnp.asarray(STOP_HORIZONS_S, jnp.float32)

    def one(sc, t):  # t (T,)
        plan = carrier_kinematics(cfg, sc, t[:, None] + plan_h)
        stop = jax.vmap(lambda t0: carrier_kinematics(cfg, sc, t0 + stop_h, stop_time=t0))(t)
        return tuple(jnp.concatenate(fo, -1).reshape(t.shape + (-1,)) for fo in (plan, stop))

    return jax.vmap(one)(scn, time)


@functools.partial(jax.jit, static_argnums=(0,))
def carrier_path(cfg: SimConfig, sc: Scenario, t: jax.Array, rate=1.0) -> jax.Array:
    """The ``carrier_path`` (T, 63, 3) of ONE scenario at times ``t`` (T,) (s; path time under a speed
    override ``rate``, as in ``sim.world.carrier_kinematics``): the carrier's specific force after each
    ``SLIDE_DT_S`` step along the plan (``SLIDE_STEPS[0]``), then along an e-stop pressed at t
    (``SLIDE_STEPS[1]``). What the sliding forecasts read; a robot's controller computes the same from its
    program."""
    plan_t = SLIDE_DT_S * jnp.arange(1, SLIDE_STEPS[0] + 1, dtype=jnp.float32)
    stop_t = SLIDE_DT_S * jnp.arange(1, SLIDE_STEPS[1] + 1, dtype=jnp.float32)
    plan, _ = carrier_kinematics(cfg, sc, t[:, None] + rate * plan_t, rate=rate)  # (T, K, 3)
    stop, _ = jax.vmap(lambda t0: carrier_kinematics(cfg, sc, t0 + rate * stop_t, stop_time=t0, rate=rate))(t)
    return jnp.concatenate([plan, stop], -2)


@functools.partial(jax.jit, static_argnums=(0,))
def chunk_paths(cfg: SimConfig, scn: Scenario, time) -> jax.Array:
    """The ``carrier_path`` (B, T, 63, 3) of a chunk of frames at ``time`` (B, T) (s), once for every
    forecast of the chunk."""
    return jax.vmap(lambda sc, t: carrier_path(cfg, sc, t))(scn, time)


@jax.jit
def slide_along(path, scn: Scenario, pos, vel, mu):
    """``slide`` (B, T, 8) along a chunk's ``path`` (B, T, 63, 3; ``chunk_paths``): where a point mass at the
    object's place ``pos`` (B, T, 2; m, carrier frame) moving at ``vel`` (B, T, 2; m/s) with friction ``mu``
    (B,) or (B, T) would slide along the plan and along an e-stop pressed now (``place.slide_forecast``)."""
    mu = jnp.broadcast_to(mu[:, None] if jnp.ndim(mu) == 1 else mu, pos.shape[:2])
    return slide_forecast(path, pos, vel, mu, scn.panel_half_size[:, None, :])


def slide_features(cfg: SimConfig, scn: Scenario, time, pos, vel, mu):
    """``slide_along`` the chunk's own ``chunk_paths`` at ``time`` (B, T)."""
    return slide_along(chunk_paths(cfg, scn, time), scn, pos, vel, mu)


@functools.partial(jax.jit, static_argnums=(0, 6))
def render_trajectories(cfg: SimConfig, scn: Scenario, pos_o, quat_o, pos_c, quat_c, image_size: int):
    """Images and masks of B trajectories in both cameras, one trajectory at a time (compiled once per
    shape; B a multiple of the devices, each renders its share).

    Args:
      cfg: the dataset's simulation config (cameras and scene); static.
      scn: the B scenarios.
      pos_o, quat_o, pos_c, quat_c: object and carrier poses, (B, T, 3) and (B, T, 4).
      image_size: the square images' side in pixels; static.

    Returns:
      rgb (B, T, 2, S, S, 3) uint8 and masks (B, T, 2, S, S) int8, cameras ``top``, ``side``.
    """
    return per_device(lambda *a: _local_images(cfg, *a, image_size))(scn, pos_o, quat_o, pos_c, quat_c)


def _local_images(cfg, scn, pos_o, quat_o, pos_c, quat_c, image_size):
    scene, cams = render_scene(cfg, scn), scenario_cameras(cfg, scn, image_size)

    def one(args):  # one trajectory at a time bounds the renderer's (pixels x faces) temporaries
        sc, cam_pos, po, qo, pc, qc = args
        cam = cams.replace(position=cam_pos[None])
        rgb, mask = render_rollout(jax.tree.map(lambda x: x[None], sc), cam, po[None], qo[None], pc[None],
                                   qc[None])
        return rgb[0], mask[0]

    return jax.lax.map(one, (scene, cams.position, pos_o, quat_o, pos_c, quat_c))


def frame_images(cfg: SimConfig, scn: Scenario, poses: tuple, image_size: int) -> jax.Array:
    """(B, 2, size, size, 3) uint8 images of both cameras at one frame (closed loops); ``poses`` are
    object position, object quaternion, carrier position, carrier quaternion, each (B, 1, ...)."""
    rgb, _ = render_trajectories(cfg, scn, *poses, image_size)
    return rgb[:, 0]


def physics_params(data) -> np.ndarray:
    """(F, 9) float32 PRIVILEGED per-frame copy of each trajectory's scenario constants: object-panel
    friction, object mass, COM offset (3), object half size (3), panel aspect (half x / half y)."""
    scn = data.scenario
    panel = np.asarray(scn.panel_half_size)
    per_traj = np.concatenate([np.asarray(scn.contact_friction)[:, None], np.asarray(scn.object_mass)[:, None],
                               np.asarray(scn.object_com), np.asarray(scn.object_half_size),
                               (panel[:, 0] / panel[:, 1])[:, None]], axis=1).astype(np.float32)
    return np.repeat(per_traj, np.diff(data.offsets), axis=0)


def chunk_scenarios(data, idx: np.ndarray) -> Scenario:
    """The scenarios of trajectories ``idx`` (B,), sharded over the local devices (``idx`` a multiple of their
    count) as every feature program of a chunk takes them."""
    return shard(jax.tree.map(lambda x: np.asarray(x)[idx], data.scenario))


def chunk_poses(data, idx: np.ndarray, t_max: int):
    """The scenarios of trajectories ``idx`` and their object and carrier poses (position (B, t_max, 3),
    quaternion (B, t_max, 4) each), padded to ``t_max`` frames (the last frame repeated) and sharded
    over the local devices (``idx`` a multiple of their count); also the (B, t_max) frame indices."""
    from prefail_jax.labeling.dataset import gather_frames

    frames = data.padded_frames(idx, t_max)
    scn = chunk_scenarios(data, idx)
    poses = shard(tuple(gather_frames(data.frames[name], frames)
                        for name in ("object_pos", "object_quat", "carrier_pos", "carrier_quat")))
    return scn, poses, frames


def _chunk_features(cfg: SimConfig, data, idx: np.ndarray, t_max: int, settings: tuple, render: bool,
                    motion: bool = True) -> dict:
    """Every feature of trajectories ``idx``, padded to ``t_max`` frames (the last frame repeated):
    ``settings`` = (contour points, image size, motion mode, ICP iterations, trim, motion reference);
    ``motion=False`` leaves out the contour features."""
    from prefail_jax.labeling.dataset import gather_frames

    n_points, image_size, mode, iterations, trim, reference = settings
    scn, poses, frames = chunk_poses(data, idx, t_max)
    out = {}
    if motion:
        motion_out = chunk_motion(cfg, scn, *poses, n_points, image_size, mode, iterations, trim, reference)
        out = dict(zip(("motion", "rel_pose", "rel_size"), motion_out[:3]))
    time = gather_frames(data.frames["time"], frames)
    first = np.arange(t_max)[None] == 0
    out["plan"], out["object_state"] = state_features(scn, shard(time), *poses, shard(np.broadcast_to(first, time.shape)),
                                                      float(cfg.physics.frame_rate_hz))
    out["carrier_plan"], out["carrier_stop"] = carrier_features(cfg, scn, shard(time))
    path = chunk_paths(cfg, scn, shard(time))  # what both sliding forecasts run along
    if motion:  # the plan's specific force now against the slip seen in the relative motion
        out["slip_bound"] = slip_bounds(out["motion"], out["carrier_plan"][..., :3],
                                        threshold_px(image_size, reference))
        out.update(chunk_seen(cfg, scn, motion_out[3], *poses[2:], shard(np.broadcast_to(first, time.shape)),
                              path, image_size))
    state = out["object_state"]  # the slide forecast starts from the true place and velocity
    pos, vel = (state[..., OBJECT_STATE[k]][..., :2] for k in ("position", "velocity"))  # in the panel's plane
    out["slide"] = slide_along(path, scn, pos, vel, scn.contact_friction)
    if render:
        out["images"], out["masks"] = render_trajectories(cfg, scn, *poses, image_size)
    out = {k: np.asarray(v) for k, v in out.items()}
    for name, values in out.items():  # every float feature (images and masks are integers)
        if values.dtype.kind == "f" and not np.all(np.isfinite(values)):
            raise FloatingPointError(f"{name} has non-finite values; check the dataset's poses")
    return out


def extract_features(dataset, n_points: int = DEFAULT_POINTS, mode: str = "accumulate",
                     iterations: int = 20, trim: float = 1.0, chunk: int = 64, images: bool = True,
                     masks: bool = False, image_size: int | None = None, progress: bool = True,
                     overwrite: bool = False, motion: bool = True, reference: str = DEFAULT_REFERENCE) -> Path:
    """Computes the relative motion (and images, masks) of every frame of a dataset into ``features/``
    (``dataset``: its directory, or the ``Dataset`` already loaded from it).

    ``image_size`` defaults to the dataset's ``visual.image_size``; motion is in pixels of that size, its
    translation taken at ``reference`` (``relative_motion.REFERENCES``; the manifest records it).
    ``motion=False`` leaves out the contour features (``motion``, ``rel_pose``, ``rel_size``,
    ``slip_bound``: the ICP, most of the cost) and writes only ``plan``, ``carrier_plan``,
    ``carrier_stop``, ``object_state``, ``slide`` and ``physics_params``: enough for the privileged and
    robot-state ceilings of large datasets; training an input it lacks names the missing array.
    """
    from prefail_jax.labeling.dataset import Dataset, load_dataset, scatter_padded

    data = dataset if isinstance(dataset, Dataset) else load_dataset(dataset)
    data.require_scenario("extract_features")
    out = data.path / "features"
    if out.exists() and not overwrite:
        raise FileExistsError(f"{out} exists; pass overwrite=True to recompute")
    cfg = SimConfig.from_dict(data.manifest["sim"])
    image_size = int(image_size or cfg.visual.image_size)
    if not 8 <= image_size <= 1024:
        raise ValueError(f"image_size: expected 8-1024 pixels, got {image_size}")
    check_reference(reference)
    n, t_max = len(data), int(data.trajectories["length"].max())
    chunk = round_up(chunk)  # whole trajectories per device; chunks are split over all devices
    skip = {name for name, wanted in (("images", images), ("masks", masks)) if not wanted}
    with atomic_directory(out, overwrite=overwrite) as tmp:
        arrays = {}
        what = ("relative motion" if motion else "state features") + (" + images" if images or masks else "")
        for lo in tqdm(range(0, n, chunk), desc=what, unit="chunk", disable=not progress):
            idx = np.arange(lo, lo + chunk).clip(max=n - 1)  # fixed chunk shape: one compilation
            chunk_out = _chunk_features(cfg, data, idx, t_max,
                                        (n_points, image_size, mode, iterations, trim, reference),
                                        images or masks, motion)
            arrays = arrays or {name: np.lib.format.open_memmap(tmp / f"{name}.npy", "w+", v.dtype,
                                                                (data.num_frames,) + v.shape[2:])
                                for name, v in chunk_out.items() if name not in skip}  # shaped as computed
            for name, values in chunk_out.items():
                if name in arrays:
                    scatter_padded(arrays[name], data, lo, values)
        np.save(tmp / "physics_params.npy", physics_params(data))
        for arr in arrays.values():
            arr.flush()
        arrays["physics_params"] = np.load(tmp / "physics_params.npy", mmap_mode="r")
        write_features_manifest(tmp, arrays, n_points, mode, {"iterations": iterations, "trim": trim}, image_size,
                                reference=reference)
        del arrays
    return out


def write_features_manifest(directory: Path, arrays: dict[str, np.ndarray], n_points: int, mode: str, icp: dict,
                            image_size: int, *, reference: str, **extra) -> None:
    """``directory/manifest.json`` of a features directory whose arrays are ``arrays`` (already saved);
    ``reference`` is where the relative motion's translation was taken (``motion_reference`` reads it)."""
    manifest = {"schema_version": FEATURES_SCHEMA, "n_points": n_points, "mode": mode, "icp": icp,
                "image_size": image_size, "reference": reference, **extra,
                "arrays": {k: {"shape": list(v.shape), "dtype": str(v.dtype)} for k, v in arrays.items()}}
    (Path(directory) / "manifest.json").write_text(json.dumps(manifest, indent=2))


def add_features(dataset, arrays: dict[str, np.ndarray], overwrite: bool = False) -> "Features":
    """Writes arrays of your own into a dataset's ``features/`` (one row per frame, (F, ...) float32) and
    lists them in its manifest, so that ``model.inputs`` can name them once they are in the input schema
    (``prefail_jax.model.inputs.register``). Each array is written to a temporary file and renamed, the
    manifest last; every array is checked before any is written. Returns the features anew. Raises
    ``DatasetError`` for a dataset without features, a wrong row count or dtype, or a name already there
    (unless ``overwrite``)."""
    from prefail_jax.labeling.dataset import Dataset, DatasetError, load_dataset

    data = dataset if isinstance(dataset, Dataset) else load_dataset(dataset, check_finite=False)
    manifest = load_features(data).manifest
    path = data.path / "features"
    arrays = {name: np.asarray(arr) for name, arr in arrays.items()}
    for name, arr in arrays.items():
        if arr.ndim < 2 or arr.shape[0] != data.num_frames or arr.dtype != np.float32:
            raise DatasetError(f"{name}: expected a float32 array of ({data.num_frames}, ...) (one row per frame), "
                               f"got {arr.dtype} {arr.shape}")
        if name in manifest["arrays"] and not overwrite:
            raise DatasetError(f"{path / name}.npy exists; pass overwrite=True to replace it")
    for name, arr in arrays.items():
        with atomic_file(path / f"{name}.npy") as tmp, open(tmp, "wb") as f:
            np.save(f, arr)
        manifest["arrays"][name] = {"shape": list(arr.shape), "dtype": str(arr.dtype)}
    with atomic_file(path / "manifest.json") as tmp:
        tmp.write_text(json.dumps(manifest, indent=2))
    return load_features(data)


def motion_reference(manifest: dict) -> str:
    """Where the relative motion of a features manifest (or a run's ``features`` record) was taken:
    ``origin`` for those written before the choice existed."""
    return str(manifest.get("reference", "origin"))


class Features(dict):
    """The feature arrays of a dataset, ``name -> (F, ...)`` (memory-mapped), with ``manifest`` (the
    parsed ``features/manifest.json``: image size, contour points, motion mode, ICP settings): load once,
    hand to training, evaluation and the benchmarks."""

    def __init__(self, arrays: dict, manifest: dict):
        super().__init__(arrays)
        self.manifest = manifest


def load_features(dataset) -> Features:
    """The ``features/`` arrays of a dataset (memory-mapped), validated against their manifest.
    ``dataset``: its directory, or the ``Dataset`` already loaded from it."""
    from prefail_jax.labeling.dataset import Dataset, DatasetError, load_dataset

    data = dataset if isinstance(dataset, Dataset) else load_dataset(dataset, check_finite=False)
    path = data.path / "features"
    if not (path / "manifest.json").is_file():
        raise DatasetError(f"{data.path}: no features; run prefail_jax.perception.features.extract_features first")
    manifest = json.loads((path / "manifest.json").read_text())
    if manifest.get("schema_version") != FEATURES_SCHEMA:
        raise DatasetError(f"{path}: features schema {manifest.get('schema_version')!r}, expected "
                           f"{FEATURES_SCHEMA}")
    out = {}
    for name, spec in manifest["arrays"].items():
        try:
            arr = np.load(path / f"{name}.npy", mmap_mode="r")
        except (ValueError, OSError) as err:
            raise DatasetError(f"{path / name}.npy: unreadable or truncated ({err})") from None
        if str(arr.dtype) != spec["dtype"]:
            raise DatasetError(f"{path / name}.npy: dtype {arr.dtype}, manifest says {spec['dtype']}")
        if list(arr.shape) != spec["shape"] or arr.shape[0] != data.num_frames:
            raise DatasetError(f"{path / name}.npy: shape {arr.shape} does not match the manifest "
                               f"{spec['shape']} or the dataset's {data.num_frames} frames")
        out[name] = arr
    return Features(out, manifest)
