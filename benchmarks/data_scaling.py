"""Does more data move the ceiling? (issue 12). The same inputs trained on a growing share of the
training split's trajectories (outcome-stratified subsets, the same validation and test splits, the
same number of training samples), evaluated causally on the test split with the paper's rule.

    python benchmarks/data_scaling.py --dataset data/medium --out runs/scaling --fractions 0.25 0.5 1 \
        --set train.batch_size=256 train.steps_per_epoch=400 train.anticipation=6 train.device_data=on

If precision keeps rising up to the whole split, the trajectories (not the samples or the network)
limit the predictor, and a dataset larger than the paper's is the lever; if it is flat, they are not.
"""

from __future__ import annotations

import argparse
import re
import sys
from pathlib import Path

import numpy as np

from prefail_jax.evaluation import fit_and_score, format_metric
from prefail_jax.labeling.dataset import load_dataset
from prefail_jax.model.config import RunConfig
from prefail_jax.perception.features import load_features
from prefail_jax.predictor import to_json

SETS = {
    "privileged object state + robot + plan": ["object_state", "plan", "ee_pos", "joint_pos", "joint_vel", "past_risk"],
    "privileged object state + robot + plan + carrier": ["object_state", "plan", "carrier_plan", "carrier_stop",
                                                         "ee_pos", "joint_pos", "joint_vel", "past_risk"],
    "privileged state + physics + robot + plan + carrier": ["object_state", "physics_params", "plan", "carrier_plan",
                                                            "carrier_stop", "ee_pos", "joint_pos", "joint_vel",
                                                            "past_risk"],
    "the same without past risk": ["object_state", "physics_params", "plan", "carrier_plan", "carrier_stop", "ee_pos",
                                   "joint_pos", "joint_vel"],
    "the same + slide forecast": ["object_state", "physics_params", "plan", "carrier_plan", "carrier_stop", "slide",
                                  "ee_pos", "joint_pos", "joint_vel"],
    "observable without past risk": ["motion", "rel_pose", "plan", "ee_pos", "joint_pos", "joint_vel"],
    "robot + plan + carrier": ["plan", "carrier_plan", "carrier_stop", "ee_pos", "joint_pos", "joint_vel",
                               "past_risk"],
    "motion + relative pose + robot + plan": ["motion", "rel_pose", "plan", "ee_pos", "joint_pos", "joint_vel",
                                              "past_risk"],
}


def subset(data, fraction: float, seed: int) -> np.ndarray:
    """Split ids with only ``fraction`` of each outcome's training trajectories kept (the rest -1)."""
    split = data.trajectories["split"].copy()
    rng = np.random.default_rng(seed)
    for failed in (False, True):
        train = np.flatnonzero((split == 0) & (data.trajectories["failed"] == failed))
        drop = rng.permutation(train)[int(round(fraction * train.size)):]
        split[drop] = -1
    return split


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--dataset", required=True)
    p.add_argument("--out", default="runs/scaling")
    p.add_argument("--fractions", type=float, nargs="+", default=[0.25, 0.5, 1.0])
    p.add_argument("--sets", nargs="+", default=[next(iter(SETS)), "motion + relative pose + robot + plan"],
                   choices=list(SETS), metavar="SET",
                   help=f"input sets, of {list(SETS)}")
    p.add_argument("--epochs", type=int, default=4)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--set", nargs="*", default=[])
    args = p.parse_args(argv)
    data = load_dataset(args.dataset, check_finite=False)
    features = load_features(data)
    rows, out = {}, Path(args.out)
    lines = ["| inputs | share of training trajectories | trajectories | precision | accuracy | recall | eta | "
             "FP-1 | FP-2 |", "|---|---:|---:|---:|---:|---:|---:|---:|---:|"]
    for name in args.sets:
        for fraction in args.fractions:
            part = data.with_splits(subset(data, fraction, args.seed))
            cfg = RunConfig().with_overrides(args.set + [f"train.epochs={args.epochs}",
                                                         "model.inputs=" + repr(SETS[name]).replace("'", '"')])
            run_dir = out / f"{re.sub(r'[^a-z0-9]+', '_', name)}_{fraction:g}"
            print(f"[scaling] {name}, {fraction:g}: {run_dir}", file=sys.stderr)
            r = fit_and_score(part, run_dir, cfg, features)
            rows[f"{name} @ {fraction:g}"] = r
            n = int((part.trajectories["split"] == 0).sum())
            lines.append(f"| {name} | {fraction:g} | {n} | " + " | ".join(format_metric(r[k]) for k in
                         ("precision", "accuracy", "recall", "eta")) + f" | {r['FP-1']} | {r['FP-2']} |")
            out.mkdir(parents=True, exist_ok=True)
            (out / "scaling.md").write_text("\n".join(lines) + "\n")
            (out / "scaling.json").write_text(to_json(rows))
            print(lines[-1], flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
