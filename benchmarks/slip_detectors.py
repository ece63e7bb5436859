"""Issue 12 / 17: how well does the observed slip signal of ``slip_bound`` find the true slip, and what does
mask noise do to it (README experiment log row 48)?

Two detectors of "the object slides on the carrier between two frames", per camera, the larger of both:

- ``motion change`` (what ``perception.slip.observed_step`` uses): the change of the accumulated
  relative motion's translation; in part 2, and in part 1 on features taken at the image origin (those
  before experiment log row 52), its ICP translations are about the image origin, so that the angle
  noise of a small outline (tens of milliradians on pixel masks) leaks in times the lever arm of the
  object's distance from the origin;
- ``at the centroid``: the two ICP steps of the frame pair (object and carrier) applied to the object
  outline's centroid, their difference: the object's own displacement against the carrier, where the
  object's angle noise does not reach (row 48; row 52 made the accumulated motion's translation
  centroid-referenced, the features' default now, which gives the same agreement).

Part 1 scores both against the privileged slip (the object's speed in the carrier frame over
``--speed`` m/s, ``object_state``) on ``--n`` test trajectories of a simulated dataset with ``motion``
and ``object_state`` features, the contours re-projected from its saved poses. Part 2 (``--recording``)
compares the frame-to-frame noise of both on the same episodes through three kinds of contours: projected
from the poses, from the renderer's clean masks, and from a test recording's masks (lossy video, a pixel
of boundary noise; ``ingest.recording.write_test_recording``):

    python benchmarks/slip_detectors.py --dataset data/large --n 64
    python benchmarks/slip_detectors.py --dataset data/sim16 --recording data/rec16 --n 16
"""

from __future__ import annotations

import argparse
import sys

import jax.numpy as jnp
import numpy as np

from prefail_jax.labeling import load_dataset
from prefail_jax.perception.features import OBJECT_STATE, chunk_poses, load_features, scenario_contours
from prefail_jax.perception.icp import icp_batch, rotate
from prefail_jax.perception.slip import motion_step
from prefail_jax.sim.config import SimConfig

ICP = {"iterations": 20, "trim": 1.0, "closed": True}  # the features' settings


def centroid_step(obj: np.ndarray, car: np.ndarray) -> np.ndarray:
    """(..., T) the object's displacement against the carrier (px) between frames t - 1 and t (0 at t = 0)
    from contours (..., T, N, 2) of both bodies: both ICP steps applied to the object's centroid at t - 1."""
    bodies = jnp.stack([jnp.asarray(obj, jnp.float32), jnp.asarray(car, jnp.float32)])
    steps = icp_batch(bodies[..., :-1, :, :], bodies[..., 1:, :, :], **ICP)
    centre = bodies[0, ..., :-1, :, :].mean(-2)
    moved = np.asarray(rotate(steps.angle, centre) + steps.translation)  # (2 bodies, ..., T - 1, 2)
    step = np.linalg.norm(moved[0] - moved[1], axis=-1)
    return np.concatenate([np.zeros(step.shape[:-1] + (1,)), step], -1)


def motion_change(motion: np.ndarray) -> np.ndarray:
    """(..., T) ``motion_step`` of accumulated motion (..., T, 6) from frame to frame (0 at t = 0)."""
    prev = np.concatenate([motion[..., :1, :], motion[..., :-1, :]], -2)
    return np.asarray(motion_step(prev, motion))


def detector_table(data, n: int, speed: float) -> str:
    """Part 1: agreement, true-positive and true-negative rate of both detectors over thresholds."""
    feats = load_features(data)
    for name in ("motion", "object_state"):
        if name not in feats:
            raise SystemExit(f"{data.path}: features lack {name!r}; extract_features(..., motion=True) first")
    cfg = SimConfig.from_dict(data.manifest["sim"])
    test = np.flatnonzero(data.trajectories["split"] == 2)[:n]
    t_max = int(data.trajectories["length"][test].max())
    scn, poses, frames = chunk_poses(data, test, t_max)
    size = int(feats.manifest["image_size"])
    obj, car = (np.asarray(c) for c in scenario_contours(cfg, scn, *poses, int(feats.manifest["n_points"]), size))
    signals = {"motion change": motion_change(np.asarray(feats["motion"])[frames]),
               "at the centroid": centroid_step(obj, car).max(1)}  # the larger camera
    valid = np.arange(t_max)[None] < data.trajectories["length"][test][:, None]
    valid[:, 0] = False
    velocity = np.asarray(feats["object_state"])[frames][..., OBJECT_STATE["velocity"]][..., :2]
    true = (np.linalg.norm(velocity, axis=-1) > speed)[valid]
    rows = [f"Slip detectors against the privileged slip (object speed > {speed} m/s in the carrier frame) on "
            f"{test.size} test trajectories of {data.path} ({int(valid.sum())} frame pairs, privileged slip "
            f"share {true.mean():.3f}; {size} px images)", "",
            "| detector | threshold (px) | agreement | true-positive rate | true-negative rate | balanced | share flagged |",
            "|---|---:|---:|---:|---:|---:|---:|"]
    for name, thresholds in (("motion change", (0.25, 0.5, 1.0)), ("at the centroid", (0.05, 0.1, 0.2, 0.3, 0.5))):
        for thr in thresholds:
            seen = signals[name][valid] > thr
            tpr, tnr = (seen & true).sum() / max(true.sum(), 1), (~seen & ~true).sum() / max((~true).sum(), 1)
            rows.append(f"| {name} | {thr} | {np.mean(seen == true):.3f} | {tpr:.3f} | {tnr:.3f} | "
                        f"{(tpr + tnr) / 2:.3f} | {seen.mean():.3f} |")
    return "\n".join(rows)


def recording_contours(data, recording: str, n: int) -> dict:
    """Part 2's contours, per episode, at the features' 64 px: (object, carrier) of the top camera (T, N, 2)
    projected from the poses, from the renderer's clean masks, and from the test recording's masks."""
    from prefail_jax.ingest import read_folder
    from prefail_jax.ingest.align import align, annotated_frames
    from prefail_jax.ingest.build import episode_contours
    from prefail_jax.ingest.recording import RecordingConfig, rendered_episodes

    cfg = SimConfig.from_dict(data.manifest["sim"])
    out = {"projected": [], "clean masks": [], "recorded masks": []}
    for i, ep in zip(range(n), read_folder(f"{recording}/folder")):
        length = int(data.trajectories["length"][i])
        al = align(ep)
        t0 = annotated_frames(ep.name, ep.annotation, al.time)[0]
        out["recorded masks"].append(episode_contours(ep.name, "top", ep.top.masks[al.top[t0:t0 + length]], 64, 64)[:2])
        clean = rendered_episodes(data, np.array([i]), RecordingConfig(size=ep.top.masks.shape[1]))["mask"]
        out["clean masks"].append(episode_contours(ep.name, "top", clean[0, :length, 0], 64, 64)[:2])
        scn, poses, _ = chunk_poses(data, np.array([i]), length)
        obj, car = scenario_contours(cfg, scn, *poses, 64, 64)
        out["projected"].append((np.asarray(obj)[0, 0], np.asarray(car)[0, 0]))
    return out


def noise_table(data, recording: str, n: int) -> str:
    """Part 2: frame-to-frame quantiles of both signals (top camera) for each kind of contours."""
    from prefail_jax.perception.relative_motion import relative_motion

    twin = lambda c: jnp.stack([jnp.asarray(c, jnp.float32)] * 2)  # the top camera twice: (2, T, N, 2)
    rows = [f"Frame-to-frame slip signals of the top camera on {n} episodes of {data.path} and their test "
            f"recording {recording} (px at 64 px; quantiles over every frame pair, slips included)", "",
            "| contours | signal | 25% | median | 75% | 90% |", "|---|---|---:|---:|---:|---:|"]
    for kind, episodes in recording_contours(data, recording, n).items():
        change, centroid = [], []
        for obj, car in episodes:
            motion = np.asarray(relative_motion(twin(obj), twin(car), iterations=ICP["iterations"],
                                                reference="origin"))
            change.append(motion_change(motion)[1:])
            centroid.append(centroid_step(obj, car)[1:])
        for name, values in (("motion change", change), ("at the centroid", centroid)):
            q = np.percentile(np.concatenate(values), [25, 50, 75, 90])
            rows.append(f"| {kind} | {name} | " + " | ".join(f"{x:.3f}" for x in q) + " |")
    return "\n".join(rows)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--dataset", required=True, help="a simulated dataset with motion and object_state features")
    p.add_argument("--n", type=int, default=64, help="test trajectories (part 1) / episodes (part 2)")
    p.add_argument("--speed", type=float, default=0.02, help="privileged slip: object speed over this (m/s)")
    p.add_argument("--recording", default=None, help="the dataset's test recording (write_test_recording): part 2")
    args = p.parse_args(argv)
    if args.n < 1:
        p.error("--n must be at least 1")
    data = load_dataset(args.dataset)
    print(detector_table(data, args.n, args.speed) if args.recording is None
          else noise_table(data, args.recording, args.n))
    return 0


if __name__ == "__main__":
    sys.exit(main())
