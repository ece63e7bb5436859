"""Issue 12: what the hidden constants are worth and what a robot sees of them (experiment log rows 40-42).

The privileged sets give the true constants (``physics_params``, or a part of it: friction; mass and COM;
sizes) to a model that knows only the object's margins to the panel's edges; the observable sets give
what the cameras tell of them: ``slip_bound`` (``prefail_jax.perception.slip``: the plan's specific force
now against the slip seen in the relative motion) and ``rel_size`` (the object's size against the
carrier's from the contours, ``relative_motion.relative_size``). A PRIVILEGED twin of the slip bound
takes the true slip (the object's speed in the carrier frame, ``object_state``, over ``--speed`` m/s).
Each set is trained with the experiment log's recipe (row 25: no fed-back risk, high-risk fraction 0.15,
anticipation 10, 12 epochs of 400 x 256) and scored on the test split with the paper's rule:

    python benchmarks/hidden_constants.py --dataset data/large --out runs/constants \
        --sets margins "margins + true sizes" "margins + observed size"
    python benchmarks/hidden_constants.py --dataset data/large --out runs/constants \
        --sets observable "observable + slip bound" "observable + slip bound + size"

The dataset needs state features (``extract_features(..., motion=False)``); the observable sets need
``motion`` as well. For a dataset extracted before the inputs existed, ``slip_bound`` (at ``--pixels``,
0.5 at 64 px by default) and ``rel_size`` (from contours re-projected from the saved poses, no ICP) are
computed and written into its features (``add_features``), with the privileged inputs, which are
registered for this process.
"""

from __future__ import annotations

import argparse
import json
import re
import sys
from pathlib import Path

import numpy as np
from tqdm import tqdm

from prefail_jax.evaluation import fit_and_score, format_metric
from prefail_jax.labeling.dataset import gather_frames, load_dataset, scatter_padded
from prefail_jax.model.config import RunConfig
from prefail_jax.model.inputs import SCHEMA, InputSpec, register
from prefail_jax.distributed import round_up
from prefail_jax.perception.contour import DEFAULT_POINTS
from prefail_jax.perception.features import (OBJECT_STATE, add_features, chunk_poses, chunk_size, load_features,
                                             motion_reference)
from prefail_jax.sim.config import SimConfig
from prefail_jax.perception.slip import bounds_from_slip, force_ratio, slip_bounds, slipped, threshold_px

ROBOT = ["plan", "carrier_plan", "carrier_stop", "ee_pos", "joint_pos", "joint_vel"]
OBSERVABLE = ["motion", "rel_pose"] + ROBOT
SETS = {
    "margins": ["margins"] + ROBOT,
    "margins + friction bound": ["margins", "friction_bound"] + ROBOT,
    "margins + true constants": ["margins", "physics_params"] + ROBOT,
    "margins + true friction": ["margins", "true_friction"] + ROBOT,
    "margins + true mass and COM": ["margins", "true_mass_com"] + ROBOT,
    "margins + true sizes": ["margins", "true_sizes"] + ROBOT,
    "margins + true object size": ["margins", "true_object_size"] + ROBOT,
    "margins + true panel aspect": ["margins", "true_panel_aspect"] + ROBOT,
    "observable": OBSERVABLE,
    "observable + slip bound": OBSERVABLE + ["slip_bound"],
    "observable + size": OBSERVABLE + ["rel_size"],
    "observable + slip bound + size": OBSERVABLE + ["slip_bound", "rel_size"],
    "margins + observed size": ["margins", "rel_size"] + ROBOT,
    "observable + privileged friction bound": OBSERVABLE + ["friction_bound"],
    "observable, no carrier forces": ["motion", "rel_pose", "plan", "ee_pos", "joint_pos", "joint_vel"],
    "observable, no carrier forces, + slip bound": ["motion", "rel_pose", "plan", "ee_pos", "joint_pos",
                                                    "joint_vel", "slip_bound"],
}
RECIPE = ["train.epochs=12", "train.batch_size=256", "train.steps_per_epoch=400", "train.anticipation=10",
          "train.high_risk_fraction=0.15", "train.device_data=on"]
INPUTS = (
    InputSpec("margins", "features", (2,), "float32", "state",
              "PRIVILEGED: the object's margins to the panel's edges only (object_state's margin columns)"),
    InputSpec("friction_bound", "features", (4,), "float32", "state",
              "slip_bound's friction bounds from the PRIVILEGED slip (benchmarks/hidden_constants.py)"),
    InputSpec("true_friction", "features", (1,), "float32", "state", "PRIVILEGED: physics_params' friction"),
    InputSpec("true_mass_com", "features", (4,), "float32", "state", "PRIVILEGED: physics_params' mass and COM"),
    InputSpec("true_sizes", "features", (4,), "float32", "state",
              "PRIVILEGED: physics_params' object half size and panel aspect"),
    InputSpec("true_object_size", "features", (3,), "float32", "state", "PRIVILEGED: the object's half size"),
    InputSpec("true_panel_aspect", "features", (1,), "float32", "state", "PRIVILEGED: the panel's aspect"),
)
CONSTANTS = {"true_friction": slice(0, 1), "true_mass_com": slice(1, 5), "true_sizes": slice(5, 9),
             "true_object_size": slice(5, 8), "true_panel_aspect": slice(8, 9)}
"""Which columns of ``physics_params`` each privileged part holds (``perception.features.physics_params``)."""


def per_trajectory(fn, data, *flat):
    """``fn`` applied to per-frame arrays (F, ...) padded to (N, T, ...) by trajectory (the last frame
    repeated), its (N, T, ...) result back as (F, ...)."""
    frames = data.padded_frames(np.arange(len(data)), int(data.trajectories["length"].max()))
    out = np.asarray(fn(*(gather_frames(x, frames) for x in flat)))
    valid = np.arange(frames.shape[1])[None] < data.trajectories["length"][:, None]
    return out[valid]  # row-major: trajectory after trajectory, each frame in order


def observed_size(data, features, chunk: int = 64) -> np.ndarray:
    """(F, 6) ``rel_size`` of every frame from contours re-projected from the saved poses (the ICP is not
    needed), in chunks of ``chunk`` trajectories padded to the longest (one compilation)."""
    cfg = SimConfig.from_dict(data.manifest["sim"])
    n_points = int(features.manifest.get("n_points", DEFAULT_POINTS))
    size, t_max, chunk = int(features.manifest["image_size"]), int(data.trajectories["length"].max()), round_up(chunk)
    out = np.zeros((data.num_frames, 6), np.float32)
    for lo in tqdm(range(0, len(data), chunk), desc="rel_size from the saved poses", unit="chunk"):
        scn, poses, _ = chunk_poses(data, np.arange(lo, lo + chunk).clip(max=len(data) - 1), t_max)
        scatter_padded(out, data, lo, np.asarray(chunk_size(cfg, scn, *poses, n_points, size)))
    return out


def write_inputs(data, features, speed: float, pixels):
    """Computes and writes the margins, the privileged bounds, the parts of the true constants and
    ``slip_bound``; returns the features anew and what both slip signals agree on."""
    state = np.asarray(features["object_state"])
    force = np.asarray(features["carrier_plan"][:, 0:3])  # horizon 0: the plan's specific force now
    true_slip = np.linalg.norm(state[:, OBJECT_STATE["velocity"]][:, :2], axis=1) > speed
    arrays = {"margins": state[:, OBJECT_STATE["margin"]].astype(np.float32),
              "friction_bound": per_trajectory(lambda f, s: bounds_from_slip(force_ratio(f), s), data, force,
                                               true_slip)}
    arrays.update({k: np.asarray(features["physics_params"][:, cols]) for k, cols in CONSTANTS.items()})
    stats = {"privileged slip share": float(true_slip.mean())}
    if "motion" in features:
        motion = np.asarray(features["motion"])
        arrays["slip_bound"] = per_trajectory(lambda m, f: slip_bounds(m, f, pixels), data, motion, force)
        seen = np.array(slipped(np.concatenate([motion[:1], motion[:-1]]), motion, pixels))  # a writable copy
        seen[data.offsets[:-1]] = False  # no slip at a trajectory's first frame
        stats.update({"observed slip share": float(seen.mean()),
                      "observed agrees with privileged": float(np.mean(seen == true_slip))})
    if "rel_size" not in features and "motion" in features:  # extracted before rel_size existed
        arrays["rel_size"] = observed_size(data, features)
    mu, last = np.asarray(data.scenario.contact_friction), data.offsets[1:] - 1
    for name in ("friction_bound", "slip_bound"):
        if name in arrays:
            stats[f"{name}: correlation of the final lower bound with the friction"] = float(
                np.corrcoef(mu, arrays[name][last, 0])[0, 1])
    return add_features(data, arrays, overwrite=True), stats


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--dataset", required=True)
    p.add_argument("--out", default="runs/friction_bound")
    p.add_argument("--sets", nargs="+", default=["margins", "margins + friction bound"], choices=list(SETS))
    p.add_argument("--speed", type=float, default=0.02, help="privileged slip: object speed over this (m/s)")
    p.add_argument("--pixels", type=float, default=None,
                   help="observed slip: motion change over this (px; default 0.5 at 64 px, perception.slip)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--set", nargs="*", default=[], help="more RunConfig overrides")
    args = p.parse_args(argv)
    for spec in INPUTS:
        if spec.name not in SCHEMA:
            register(spec)
    data = load_dataset(args.dataset, check_finite=False)
    features = load_features(data)
    if any("motion" in SETS[s] for s in args.sets) and "motion" not in features:
        p.error(f"{args.dataset} has no motion features: extract_features(..., motion=True) first")
    pixels = args.pixels if args.pixels is not None else threshold_px(int(features.manifest["image_size"]),
                                                                      motion_reference(features.manifest))
    features, stats = write_inputs(data, features, args.speed, pixels)
    print(json.dumps(stats, indent=1), file=sys.stderr)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    lines = ["| inputs | precision | accuracy | recall | eta | FP-1 / FP-2 |", "|---|---:|---:|---:|---:|---|"]
    for name in args.sets:
        cfg = RunConfig().with_overrides(RECIPE + args.set + [f"train.seed={args.seed}",
                                                              "model.inputs=" + json.dumps(SETS[name])])
        r = fit_and_score(data, out / f"{re.sub(r'[^a-z0-9]+', '_', name)}_{args.seed}", cfg, features)
        lines.append(f"| {name} | " + " | ".join(format_metric(r[k]) for k in ("precision", "accuracy", "recall",
                                                                               "eta")) + f" | {r['FP-1']} / {r['FP-2']} |")
        print(lines[-1], flush=True)
        (out / "table.md").write_text("\n".join(lines) + "\n\n" + json.dumps(stats, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
