"""Recorded episodes -> a dataset in the project's format, with its features, in one atomic step.

Per episode: align the cameras and the arm (``align``), place t0 / t_stop / t_fail on the step time
line, keep the steps from t0 to t_fail (the simulated sets' hard cut-off), take the masks (the
user's, or by colour, ``segment``), the convex-hull contours of carrier and object per camera scaled to
the model's image size, then the relative motion by the same ICP as simulated data, the relative pose,
the images resized to ``image_size``, the slip bounds (from the motion and the carrier's force by the
arm's kinematics) and, when the arm log holds the program's reference, the plan.
The manifest says ``"source": "recording"``: no scenario and no object poses, so ``train.py`` and
``evaluate.py`` run on it and re-simulating commands (closed loop, feature re-extraction) refuse it.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Iterable

import cv2
import jax
import jax.numpy as jnp
import numpy as np
from tqdm import tqdm

from prefail_jax.atomic import atomic_directory
from prefail_jax.configkit import ConfigError, check_choice, check_scalar
from prefail_jax.perception.contour import DEFAULT_POINTS, mask_hull_contour
from prefail_jax.perception.features import write_features_manifest
from prefail_jax.ingest.align import align, annotated_frames, resample
from prefail_jax.ingest.episode import Episode, RecordingError, check_episode
from prefail_jax.ingest.segment import SegmentConfig, segment
from prefail_jax.labeling.curves import CURVES, risk_curve
from prefail_jax.labeling.dataset import save_arrays, stratified_split, summarize_labels
from prefail_jax.perception.relative_motion import DEFAULT_REFERENCE, MODES, REFERENCES, contour_features
from prefail_jax.perception.slip import slip_bounds, threshold_px
from prefail_jax.sim.config import SimConfig
from prefail_jax.sim.world import carrier_force, flange_positions

PAD = 32  # episodes are padded to a multiple of this many steps: few ICP compilations


@dataclasses.dataclass(frozen=True)
class IngestConfig:
    image_size: int = 64  # pixels of the model's square images; motion is in pixels of this size
    n_points: int = DEFAULT_POINTS  # contour points
    mode: str = "accumulate"  # relative-motion mode (``prefail_jax.perception.relative_motion.MODES``)
    iterations: int = 20  # ICP iterations per frame pair
    trim: float = 1.0  # ICP trimming share
    reference: str = DEFAULT_REFERENCE  # where the relative motion's translation is taken (``REFERENCES``)
    curve: str = "hermite"  # risk curve between the annotated knots (``labeling.curves.CURVES``)
    max_gap_s: float | None = None  # camera pairing limit; None: half the top camera's frame period
    segment: SegmentConfig = SegmentConfig()  # colour segmentation for episodes without masks
    split: tuple[float, float, float] = (0.8, 0.1, 0.1)
    seed: int = 0

    def __post_init__(self):
        check_scalar("ingest.image_size", self.image_size, 8, 1024, integer=True)
        check_scalar("ingest.n_points", self.n_points, 3, 1024, integer=True)
        check_scalar("ingest.iterations", self.iterations, 1, 1000, integer=True)
        check_scalar("ingest.trim", self.trim, 0.1, 1.0)
        check_choice("ingest.mode", self.mode, MODES)
        check_choice("ingest.reference", self.reference, REFERENCES)
        check_choice("ingest.curve", self.curve, CURVES)
        if self.max_gap_s is not None:
            check_scalar("ingest.max_gap_s", self.max_gap_s, 1e-6, 10.0)
        if len(self.split) != 3 or abs(sum(self.split) - 1) > 1e-6 or min(self.split) < 0:
            raise ConfigError(f"ingest.split: expected three shares summing to 1, got {self.split}")


def episode_contours(name: str, cam: str, labels: np.ndarray, n: int, size: int
                     ) -> tuple[np.ndarray, np.ndarray, int]:
    """Object and carrier contours (T, N, 2) in pixels of a ``size`` x ``size`` image from label masks
    (T, H, W), and the number of frames in which a body was not seen: there its last contour is held
    (a body hidden for a moment, or a mask that lost it). A body unseen in the first frame is refused."""
    h, w = labels.shape[1:]
    scale = np.array([size / w, size / h], np.float32)
    out, unseen = {1: [], 2: []}, 0
    for t, frame in enumerate(labels):
        for label, what in ((1, "carrier"), (2, "object")):
            if np.any(frame == label):
                out[label].append(mask_hull_contour(frame == label, n) * scale)
            elif t == 0:
                raise RecordingError(f"{name}: camera {cam}, first step (t0): no {what} pixels in the mask")
            else:
                out[label].append(out[label][-1])
                unseen += 1
    return np.stack(out[2]), np.stack(out[1]), unseen


_motion = jax.jit(contour_features, static_argnums=(2, 3, 4, 5))
"""``motion`` (T, 6), ``rel_pose`` (T, 10) and ``rel_size`` (T, 6) of one episode's contours (2, T, N, 2)."""


def episode_carrier_force(ep: Episode, time: np.ndarray, sim_cfg: SimConfig) -> np.ndarray:
    """The carrier's specific force (T, 3) (g, its own frame) at ``time`` (T,) (s, the recording's clock)
    from the logged joint states at the arm's own rate (``sim.world.carrier_force``), resampled: with the
    program's reference speeds where the log holds them (``target_qd``; the simulated sets take the plan's
    force), else with the measured ones."""
    arm = ep.joints
    speeds = arm.target_velocity if arm.target_velocity is not None else arm.velocity
    return resample(time, arm.stamps, carrier_force(sim_cfg, arm.stamps, arm.position, speeds))


def episode_slip_bound(force: np.ndarray, motion: np.ndarray, image_size: int,
                       reference: str = DEFAULT_REFERENCE) -> np.ndarray:
    """``slip_bound`` (T, 4) of an episode's steps from the carrier's force (T, 3) and the relative motion
    (T, 6) taken at ``reference``: the running bounds of simulated data (``perception.slip.slip_bounds``),
    padded like the motion."""
    n = motion.shape[0]
    pad = [(0, 0), (0, -(-n // PAD) * PAD - n), (0, 0)]
    bound = slip_bounds(np.pad(motion[None], pad, mode="edge"), np.pad(force[None], pad, mode="edge"),
                        threshold_px(image_size, reference))
    return np.asarray(bound)[0, :n].astype(np.float32)


def episode_arrays(ep: Episode, cfg: IngestConfig, sim_cfg: SimConfig) -> dict:
    """Frames, per-trajectory values, features and a summary of one episode."""
    check_episode(ep)
    al = align(ep, cfg.max_gap_s)
    t0, t_stop, t_fail = annotated_frames(ep.name, ep.annotation, al.time)
    end = t_fail + 1 if t_fail >= 0 else al.time.size
    steps = np.arange(t0, end)
    if steps.size < 2:
        raise RecordingError(f"{ep.name}: {steps.size} step from t0 on; an episode needs at least 2")
    contours, images, unseen = {}, [], 0
    for cam, index in (("top", al.top), ("side", al.side)):
        stream = getattr(ep, cam)
        frames = index[steps]
        labels = stream.masks[frames] if stream.masks is not None else segment(stream.images[frames], cfg.segment)
        *contours[cam], k = episode_contours(ep.name, cam, labels, cfg.n_points, cfg.image_size)
        unseen += k
        images.append(np.stack([cv2.resize(img, (cfg.image_size, cfg.image_size), interpolation=cv2.INTER_AREA)
                                for img in stream.images[frames]]))
    n = steps.size
    padded = np.minimum(np.arange(-(-n // PAD) * PAD), n - 1)  # the last step repeated: zero motion
    obj = np.stack([contours["top"][0], contours["side"][0]])[:, padded]
    car = np.stack([contours["top"][1], contours["side"][1]])[:, padded]
    motion, pose, size = (np.asarray(a)[:n] for a in _motion(jnp.asarray(obj), jnp.asarray(car), cfg.mode,
                                                         cfg.iterations, cfg.trim, cfg.reference))
    rel_stop = t_stop - t0 if t_stop >= 0 else -1
    rel_fail = t_fail - t0 if t_fail >= 0 else -1
    risk = np.asarray(risk_curve(rel_stop, rel_fail, n, cfg.curve), np.float32)
    label = ((np.arange(n) > rel_stop) & (rel_fail >= 0)).astype(np.int8)
    ee = al.tcp[steps] if al.tcp is not None else flange_positions(sim_cfg, al.joint_pos[steps])
    features = {"motion": motion.astype(np.float32), "rel_pose": pose.astype(np.float32),
                "rel_size": size.astype(np.float32),
                "images": np.stack(images, 1)}
    if al.plan is not None:
        features["plan"] = al.plan[steps].astype(np.float32)
    features["slip_bound"] = episode_slip_bound(episode_carrier_force(ep, al.time[steps], sim_cfg),
                                                features["motion"], cfg.image_size, cfg.reference)
    return {"frames": {"time": (al.time[steps] - al.time[t0]).astype(np.float32),
                       "joint_pos": al.joint_pos[steps].astype(np.float32),
                       "joint_vel": al.joint_vel[steps].astype(np.float32), "ee_pos": np.asarray(ee, np.float32),
                       "risk": risk, "label": label},
            "traj": {"t_fail": rel_fail, "t_stop": rel_stop, "failed": rel_fail >= 0, "monotone": True,
                     "length": n, "family": 0},
            "features": features,
            "summary": {"episode": ep.name, "steps": int(n), "dropped_frames": al.dropped, "unseen_bodies": unseen,
                        "max_gap_ms": float(al.gap.max() * 1e3), "median_gap_ms": float(np.median(al.gap) * 1e3),
                        "frame_rate_hz": float(1.0 / np.median(np.diff(al.time))), "failed": bool(rel_fail >= 0),
                        "slip_share": float(features["slip_bound"][-1, 3])}}


def ingest(episodes: Iterable[Episode], out: str | Path, cfg: IngestConfig = IngestConfig(), *,
           progress: bool = True, source: str = "") -> dict:
    """Writes the dataset ``out`` (with ``features/``) from ``episodes``; returns the summary. Nothing is
    written unless every episode is usable (``RecordingError`` names the first that is not)."""
    out = Path(out)
    if out.exists():
        raise FileExistsError(f"{out} already exists; choose a new output directory")
    sim_cfg = SimConfig()
    parts = [episode_arrays(ep, cfg, sim_cfg) for ep in tqdm(episodes, desc="ingesting", unit="episode",
                                                            disable=not progress)]
    if not parts:
        raise RecordingError(f"{source or 'the recording'}: no episodes")
    with_plan = ["plan" in p["features"] for p in parts]
    if any(with_plan) and not all(with_plan):
        missing = [p["summary"]["episode"] for p, w in zip(parts, with_plan) if not w]
        raise RecordingError(f"{missing[0]}: no reference joint velocities (plan), which other episodes have")
    lengths = np.array([p["traj"]["length"] for p in parts], np.int64)
    offsets = np.concatenate([[0], np.cumsum(lengths)]).astype(np.int64)
    frames = {k: np.concatenate([p["frames"][k] for p in parts]) for k in parts[0]["frames"]}
    dtypes = {"t_fail": np.int32, "t_stop": np.int32, "failed": bool, "monotone": bool, "length": np.int32,
              "family": np.int32}
    traj = {k: np.array([p["traj"][k] for p in parts], dt) for k, dt in dtypes.items()}
    traj["split"] = stratified_split(traj["failed"], traj["family"], cfg.split, cfg.seed)
    summary = summarize(parts, source)
    manifest = {"source": "recording", "families": ["recorded"], "counts": summarize_labels(traj, 0, ["recorded"]),
                "label": {"curve": cfg.curve}, "t_stop_definition": "annotated (latest frame an e-stop saves it)",
                "frame_rate_hz": summary["frame_rate_hz"],
                "ingest": {**{k: v for k, v in dataclasses.asdict(cfg).items() if k != "segment"},
                           "segment": dataclasses.asdict(cfg.segment), "summary": summary}}
    with atomic_directory(out) as tmp:
        save_arrays(tmp, offsets, frames, traj, {}, manifest)
        (tmp / "features").mkdir()
        feats = {k: np.concatenate([p["features"][k] for p in parts]) for k in parts[0]["features"]}
        for name, arr in feats.items():
            np.save(tmp / "features" / f"{name}.npy", arr)
        write_features_manifest(tmp / "features", feats, cfg.n_points, cfg.mode,
                                {"iterations": cfg.iterations, "trim": cfg.trim}, cfg.image_size,
                                reference=cfg.reference, contours="masks (convex hull)")
    return summary


def summarize(parts: list[dict], source: str) -> dict:
    """Episodes, failures, steps, dropped frames, clock gaps and the median share of steps the slip
    detector flags (near 1: the motion's frame-to-frame noise is above ``perception.slip``'s threshold)."""
    s = [p["summary"] for p in parts]
    return {"source": source, "episodes": len(s), "failures": int(sum(x["failed"] for x in s)),
            "steps": int(sum(x["steps"] for x in s)), "dropped_frames": int(sum(x["dropped_frames"] for x in s)),
            "unseen_bodies": int(sum(x["unseen_bodies"] for x in s)),
            "max_gap_ms": max(x["max_gap_ms"] for x in s), "median_gap_ms": float(np.median([x["median_gap_ms"] for x in s])),
            "frame_rate_hz": float(np.median([x["frame_rate_hz"] for x in s])),
            "slip_share_median": float(np.median([x["slip_share"] for x in s])), "per_episode": s}
