"""Issue 12 lever: what the slip seen so far tells about the hidden friction (experiment log row 40).

A still object under a lateral-to-normal specific-force ratio r = |f_xy| / f_z of the carrier shows that
its friction coefficient is at least r; the frame at which it starts to slide shows that it is at most
about r. Per frame, causally, from the plan's specific force now (``carrier_plan``, horizon 0) and a slip
signal: the largest r seen while still (a lower bound), the smallest peak r of the last 4 frames at a slip
onset (an upper bound, capped at 3), whether the object has slipped, and the share of frames slipping so
far. The slip signal is either PRIVILEGED (the object's speed in the carrier frame, ``object_state``,
over ``--speed`` m/s) or OBSERVED (the relative motion's change from one frame to the next in either
camera, ``motion``, over ``--pixels`` px).

Each set is trained with the experiment log's recipe (row 25: no fed-back risk, high-risk fraction
0.15, anticipation 10, 12 epochs of 400 x 256) and scored on the test split with the paper's rule:

    python benchmarks/friction_bound.py --dataset data/large --out runs/friction_bound \
        --sets margins "margins + friction bound"            # privileged slip
    python benchmarks/friction_bound.py --dataset data/large --out runs/friction_bound \
        --sets observable "observable + observed friction bound"

The dataset needs state features (``extract_features(..., motion=False)``); the observed sets need
``motion`` as well. The bounds and the margins-only input are written into its features
(``add_features``, overwriting earlier ones) and registered as inputs for this process.
"""

from __future__ import annotations

import argparse
import json
import re
import sys
from pathlib import Path

import numpy as np

from prefail_jax.evaluation import fit_and_score, format_metric
from prefail_jax.labeling.dataset import load_dataset
from prefail_jax.model.config import RunConfig
from prefail_jax.model.inputs import SCHEMA, InputSpec, register
from prefail_jax.perception.features import OBJECT_STATE, add_features, load_features

CAP = 3.0
ONSET_FRAMES = 4
ROBOT = ["plan", "carrier_plan", "carrier_stop", "ee_pos", "joint_pos", "joint_vel"]
OBSERVABLE = ["motion", "rel_pose"] + ROBOT
SETS = {
    "margins": ["margins"] + ROBOT,
    "margins + friction bound": ["margins", "friction_bound"] + ROBOT,
    "margins + true constants": ["margins", "physics_params"] + ROBOT,
    "observable": OBSERVABLE,
    "observable + observed friction bound": OBSERVABLE + ["friction_bound_observed"],
    "observable + privileged friction bound": OBSERVABLE + ["friction_bound"],
}
RECIPE = ["train.epochs=12", "train.batch_size=256", "train.steps_per_epoch=400", "train.anticipation=10",
          "train.high_risk_fraction=0.15", "train.device_data=on"]
INPUTS = (
    InputSpec("margins", "features", (2,), "float32", "state",
              "PRIVILEGED: the object's margins to the panel's edges only (object_state's margin columns)"),
    InputSpec("friction_bound", "features", (4,), "float32", "state",
              "friction bounds from the PRIVILEGED slip (benchmarks/friction_bound.py)"),
    InputSpec("friction_bound_observed", "features", (4,), "float32", "state",
              "friction bounds from the slip seen in the relative motion (benchmarks/friction_bound.py)"),
)


def force_ratio(carrier_plan: np.ndarray) -> np.ndarray:
    """(F,) lateral over normal specific force of the carrier now, from ``carrier_plan`` (F, 66)."""
    f = carrier_plan[:, 0:3]  # horizon 0: the plan's specific force (g) in the carrier frame
    return (np.linalg.norm(f[:, :2], axis=1) / np.maximum(f[:, 2], 1e-3)).astype(np.float32)


def bounds(ratio: np.ndarray, slip: np.ndarray, offsets: np.ndarray) -> np.ndarray:
    """(F, 4) float32 per frame, causal within each trajectory: lower bound, upper bound, slipped yet,
    share of frames slipping so far. ``ratio`` (F,), ``slip`` (F,) bool, ``offsets`` (N + 1,)."""
    out = np.zeros((ratio.size, 4), np.float32)
    for a, b in zip(offsets[:-1], offsets[1:]):
        r, s = ratio[a:b], slip[a:b]
        out[a:b, 0] = np.maximum.accumulate(np.where(s, 0.0, r))
        onset = s & ~np.concatenate([[True], s[:-1]])  # frame 0 is no onset
        peak = r.copy()  # the largest ratio of this frame and the ONSET_FRAMES - 1 before it
        for k in range(1, min(ONSET_FRAMES, r.size)):
            peak[k:] = np.maximum(peak[k:], r[:-k])
        out[a:b, 1] = np.minimum.accumulate(np.where(onset, np.minimum(peak, CAP), CAP))
        out[a:b, 2] = np.maximum.accumulate(s)
        out[a:b, 3] = np.cumsum(s) / np.arange(1, b - a + 1)
    return out


def observed_slip(motion: np.ndarray, offsets: np.ndarray, pixels: float) -> np.ndarray:
    """(F,) bool: the relative motion's translation (px, either camera) changed by more than ``pixels``
    since the frame before (never at a trajectory's first frame)."""
    step = np.zeros(motion.shape[0], np.float32)
    change = np.diff(motion, axis=0)
    step[1:] = np.maximum(np.linalg.norm(change[:, 1:3], axis=1), np.linalg.norm(change[:, 4:6], axis=1))
    step[offsets[:-1]] = 0.0
    return step > pixels


def write_inputs(data, features, speed: float, pixels: float):
    """Computes and writes the margins and both bounds; returns the features anew and what each slip
    signal agrees on."""
    state = np.asarray(features["object_state"])
    ratio = force_ratio(np.asarray(features["carrier_plan"]))
    true_slip = np.linalg.norm(state[:, OBJECT_STATE["velocity"]][:, :2], axis=1) > speed
    arrays = {"margins": state[:, OBJECT_STATE["margin"]].astype(np.float32),
              "friction_bound": bounds(ratio, true_slip, data.offsets)}
    stats = {"privileged slip share": float(true_slip.mean())}
    if "motion" in features:
        seen = observed_slip(np.asarray(features["motion"]), data.offsets, pixels)
        arrays["friction_bound_observed"] = bounds(ratio, seen, data.offsets)
        stats.update({"observed slip share": float(seen.mean()),
                      "observed agrees with privileged": float(np.mean(seen == true_slip))})
    mu, last = np.asarray(data.scenario.contact_friction), data.offsets[1:] - 1
    for name in ("friction_bound", "friction_bound_observed"):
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
    p.add_argument("--pixels", type=float, default=0.5, help="observed slip: motion change over this (px)")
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
    features, stats = write_inputs(data, features, args.speed, args.pixels)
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
