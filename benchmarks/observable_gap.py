"""Issue 12: what the observable model lacks against the privileged ceiling (experiment log row 54).

Row 53's observable set (``motion``, ``rel_pose``, ``rel_size``, ``plan``, ``slip_bound``, robot state; a
10-frame window, the recipe of rows 25 and 50) plus one privileged part at a time, then the observable
stand-ins for the one that helps most, the sliding forecast:

    base          the observable set alone
    params        + the hidden constants (``physics_params``)
    state         + the true object state (``object_state``)
    family        + the shape family, one-hot (what a camera could tell)
    slide         + the privileged forecast (``slide``: true place, velocity and friction)
    all           + all four
    slide_prior   + the forecast from the true place and velocity at ``place.PRIOR_FRICTION``
    slide_clipped + the same at the prior clipped into ``slip_bound``'s bounds (a friction estimate)
    slide_rest    + the same from rest (velocity 0)
    seen_slide    + ``seen_slide`` (from the triangulated place, ``perception.place``; no privileged part)
    seen_both     + ``seen_place`` and ``seen_slide``
    gravity       seen_both + gravity in the carrier's frame (exact from the arm's kinematics; the true
                  carrier pose's, ``object_state``'s gravity columns)
    gravity_up    gravity + the object's up axis in the carrier's frame (PRIVILEGED: its tilt)
    range         seen_both + ``seen_slide_range`` (the seen forecast at the ends of the friction range)
    range5        range + the seen forecast at two frictions between (``MID_FRICTIONS``: five in all)
    twin          range + ``twin_prior`` (PRIVILEGED: C MuJoCo restarted from the true state every 3rd frame
                  under the constants' prior, 45 frames of plan; written by ``twin_ceiling.py --write-feature``)

    python benchmarks/observable_gap.py --dataset data/large --seeds 0 1 --sets base slide seen_slide
    python benchmarks/observable_gap.py --dataset data/large --sets range --set train.high_risk_fraction=0.05 \\
        --out runs/gap_hr05                                                  # the recipe overridden

The dataset needs features with the motion (``extract_features``); the stand-ins (family, the slide
variants) are computed and written into its features when missing (``add_features``), and a feature
set extracted before ``seen_place`` existed gets it from contours re-projected from the saved poses.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np
from tqdm import tqdm

from prefail_jax.configkit import ConfigError
from prefail_jax.distributed import shard
from prefail_jax.evaluation import fit_and_score, format_metric
from prefail_jax.labeling.dataset import gather_frames, load_dataset, scatter_padded
from prefail_jax.model.config import RunConfig
from prefail_jax.model.inputs import SCHEMA, InputSpec, register
from prefail_jax.perception.features import (OBJECT_STATE, add_features, chunk_centres, chunk_paths, chunk_poses,
                                             chunk_scenarios, chunk_seen, load_features, slide_along)
from prefail_jax.perception.place import PLACE, PRIOR_FRICTION, SEEN_FRICTIONS
from prefail_jax.predictor import SEEN_INPUTS
from prefail_jax.sim.config import SimConfig

BASE = ["motion", "rel_pose", "rel_size", "plan", "slip_bound", "ee_pos", "joint_pos", "joint_vel"]
RECIPE = ["train.epochs=12", "train.batch_size=256", "train.steps_per_epoch=400", "train.anticipation=10",
          "train.high_risk_fraction=0.15", "train.device_data=on", "model.window=10"]
SLIDES = ("slide_prior", "slide_clipped", "slide_rest")
SETS = {"base": [], "params": ["physics_params"], "state": ["object_state"], "family": ["family"],
        "slide": ["slide"], "all": ["physics_params", "object_state", "slide", "family"],
        **{name: [name] for name in SLIDES}, "seen_slide": ["seen_slide"], "seen_both": ["seen_place", "seen_slide"],
        "gravity": ["seen_place", "seen_slide", "carrier_gravity"],
        "gravity_up": ["seen_place", "seen_slide", "carrier_gravity", "object_up"],
        "range": ["seen_place", "seen_slide", "seen_slide_range"],
        "range5": ["seen_place", "seen_slide", "seen_slide_range", "seen_slide_mid"],
        "twin": ["seen_place", "seen_slide", "seen_slide_range", "twin_prior"]}
MID_FRICTIONS = {"seen_slide_mid": (0.575, 0.85)}
"""Stand-in forecasts (8 columns per friction) halfway between ``place.SEEN_FRICTIONS``' prior and range ends."""
STAND_INS = (InputSpec("family", "features", (6,), "float32", "state", "PRIVILEGED: the shape family, one-hot"),
             *(InputSpec(name, "features", (8,), "float32", "state", f"PRIVILEGED stand-in: {name}")
               for name in SLIDES),
             InputSpec("carrier_gravity", "features", (3,), "float32", "state",
                       "gravity in the carrier's frame (the arm's kinematics; from object_state)"),
             InputSpec("object_up", "features", (3,), "float32", "state", "PRIVILEGED: the object's up axis"),
             *(InputSpec(name, "features", (8 * len(mus),), "float32", "state", f"the seen forecast at {mus}")
               for name, mus in MID_FRICTIONS.items()),
             InputSpec("twin_prior", "features", (2,), "float32", "state",
                       "PRIVILEGED: C MuJoCo restarted from the true state under the constants' prior "
                       "(benchmarks/twin_ceiling.py --write-feature twin_prior)"))
EXTERNAL = {"twin_prior": "python benchmarks/twin_ceiling.py --dataset DIR --twins prior --write-feature twin_prior"}
"""Stand-ins another script writes (too slow to compute here), with the command that does."""
STATE_PARTS = {"carrier_gravity": "gravity", "object_up": "up"}


def forecasts(data, sources: dict, variants: dict, desc: str, chunk: int = 256) -> dict[str, np.ndarray]:
    """Sliding forecasts (F, 8) of a dataset, one per variant: ``sources`` name (F, C) arrays gathered per
    chunk of padded trajectories, ``variants`` name -> a function of the gathered dict that gives the
    forecast's start (place (B, T, 2), velocity (B, T, 2), friction (B, T))."""
    cfg = SimConfig.from_dict(data.manifest["sim"])
    t_max = int(data.trajectories["length"].max())
    out = {name: np.zeros((data.num_frames, 8), np.float32) for name in variants}
    for lo in tqdm(range(0, len(data), chunk), desc=desc, unit="chunk"):
        idx = np.arange(lo, lo + chunk).clip(max=len(data) - 1)
        frames = data.padded_frames(idx, t_max)
        scn = chunk_scenarios(data, idx)  # placed as extract_features places them: its compiled paths serve
        rows = {k: gather_frames(x, frames) for k, x in {"time": data.frames["time"], **sources}.items()}
        path = chunk_paths(cfg, scn, shard(rows["time"]))  # once for every variant
        for name, start in variants.items():
            scatter_padded(out[name], data, lo, np.asarray(slide_along(path, scn, *start(rows))))
    return out


def slide_variants(data, features) -> dict[str, np.ndarray]:
    """The three forecasts of ``SLIDES`` (F, 8) from the true place: at the prior, at the prior clipped into
    ``slip_bound``'s bounds, and from rest at the clipped prior."""
    bound = np.asarray(features["slip_bound"])
    clipped = np.minimum(np.maximum(PRIOR_FRICTION, bound[:, 0]), bound[:, 1]).astype(np.float32)
    pos = lambda r: r["state"][..., OBJECT_STATE["position"]][..., :2]  # noqa: E731
    vel = lambda r: r["state"][..., OBJECT_STATE["velocity"]][..., :2]  # noqa: E731
    variants = {"slide_prior": lambda r: (pos(r), vel(r), np.full(r["time"].shape, PRIOR_FRICTION, np.float32)),
                "slide_clipped": lambda r: (pos(r), vel(r), r["mu"]),
                "slide_rest": lambda r: (pos(r), 0 * vel(r), r["mu"])}
    return forecasts(data, {"state": np.asarray(features["object_state"]), "mu": clipped}, variants, "slide variants")


def seen_from_place(data, place, frictions: dict, chunk: int = 256) -> dict[str, np.ndarray]:
    """Seen forecasts (F, 8 k) from ``seen_place`` ``place`` (F, 7), one per name of ``frictions`` (name -> its k
    frictions, as ``place.SEEN_FRICTIONS``), for feature sets extracted before they existed and stand-ins."""
    def start(mu):
        return lambda r: (r["seen"][..., PLACE["position"]][..., :2], r["seen"][..., PLACE["velocity"]],
                          np.full(r["time"].shape, mu, np.float32))
    variants = {(n, k): start(mu) for n, mus in frictions.items() for k, mu in enumerate(mus)}
    parts = forecasts(data, {"seen": np.asarray(place)}, variants, "seen forecasts", chunk)
    return {n: np.concatenate([parts[(n, k)] for k in range(len(mus))], -1) for n, mus in frictions.items()}


def seen_inputs(data, features, chunk: int = 256) -> dict[str, np.ndarray]:
    """``seen_place``, ``seen_slide`` and ``seen_slide_range`` (F, 7), (F, 8), (F, 16) as ``extract_features``
    writes them, from contours re-projected from the saved poses (no ICP)."""
    cfg = SimConfig.from_dict(data.manifest["sim"])
    size, n_points = int(features.manifest["image_size"]), int(features.manifest["n_points"])
    t_max = int(data.trajectories["length"].max())
    out = {name: np.zeros((data.num_frames,) + SCHEMA[name].shape, np.float32) for name in SEEN_INPUTS}
    for lo in tqdm(range(0, len(data), chunk), desc="seen place", unit="chunk"):
        scn, poses, frames = chunk_poses(data, np.arange(lo, lo + chunk).clip(max=len(data) - 1), t_max)
        first = shard(np.broadcast_to(np.arange(t_max)[None] == 0, frames.shape))
        time = shard(gather_frames(data.frames["time"], frames))
        centres = chunk_centres(cfg, scn, *poses, n_points, size)
        for name, values in chunk_seen(cfg, scn, centres, *poses[2:], first, chunk_paths(cfg, scn, time), size).items():
            scatter_padded(out[name], data, lo, np.asarray(values))
    return out


def register_stand_ins() -> None:
    """Adds ``STAND_INS`` to the input schema (once a process), so that runs reading them train and load."""
    for spec in STAND_INS:
        if spec.name not in SCHEMA:
            register(spec)


def stand_ins(data, features, sets):
    """Writes the stand-ins ``sets`` read and lack into the features; returns the features anew."""
    needed = {name for s in sets for name in SETS[s]} - set(features)
    for name in needed & set(EXTERNAL):
        raise SystemExit(f"features/{name}.npy is missing: run {EXTERNAL[name]} first")
    arrays = {}
    if "family" in needed:
        family = np.repeat(np.asarray(data.trajectories["family"]), np.diff(data.offsets))
        arrays["family"] = np.eye(len(data.manifest["families"]), dtype=np.float32)[family]
    if needed & set(SLIDES):
        arrays.update(slide_variants(data, features))
    for name in needed & set(STATE_PARTS):
        arrays[name] = np.ascontiguousarray(np.asarray(features["object_state"])[:, OBJECT_STATE[STATE_PARTS[name]]])
    if "seen_place" in needed:
        arrays.update(seen_inputs(data, features))
    forecast = {n: mus for n, mus in {**SEEN_FRICTIONS, **MID_FRICTIONS}.items() if n in needed - set(arrays)}
    if forecast:  # the forecasts alone, from the place
        arrays.update(seen_from_place(data, arrays.get("seen_place", features.get("seen_place")), forecast))
    return add_features(data, arrays) if arrays else features


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--dataset", required=True)
    p.add_argument("--out", default="runs/gap")
    p.add_argument("--sets", nargs="+", default=["base", "slide", "seen_slide"], choices=list(SETS))
    p.add_argument("--seeds", nargs="+", type=int, default=[0])
    p.add_argument("--set", nargs="*", default=[], metavar="SECTION.FIELD=VALUE",
                   help="overrides of the recipe (RECIPE), e.g. train.high_risk_fraction=0.05")
    args = p.parse_args(argv)
    try:  # a bad override stops here, before the data are read
        recipe = RunConfig().with_overrides(RECIPE + args.set)
    except ConfigError as e:
        p.error(f"--set: {e}")
    register_stand_ins()
    data = load_dataset(args.dataset, check_finite=False)
    features = stand_ins(data, load_features(data), args.sets)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    lines = ["| set | seed | precision | accuracy | recall | eta | FP-1 / FP-2 |", "|---|---:|---:|---:|---:|---:|---|"]
    for name in args.sets:
        for seed in args.seeds:
            inputs = "model.inputs=" + json.dumps(BASE + SETS[name])
            cfg = recipe.with_overrides([f"train.seed={seed}", inputs])
            r = fit_and_score(data, out / f"{name}_{seed}", cfg, features)
            lines.append(f"| {name} | {seed} | " + " | ".join(format_metric(r[k]) for k in
                                                            ("precision", "accuracy", "recall", "eta"))
                         + f" | {r['FP-1']} / {r['FP-2']} |")
            print(lines[-1], flush=True)
            (out / "table.md").write_text("\n".join(lines) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
