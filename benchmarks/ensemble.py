"""The mean risk of several trained runs against each member (README experiment log, rows 37, 47, 58).

Each run's best checkpoint predicts the test split causally (``evaluation.split.predict_dataset``); the
members' risk curves are averaged frame by frame and scored with the paper's rule at 0.5, as each member
is. The runs must read their inputs from the same dataset (``--dataset``) and feed back no past risk (a
fed-back risk would be each member's own, not the mean's).

    python benchmarks/ensemble.py --dataset data/large_ct --runs runs/gap_seen/seen_both_0 \\
        runs/gap_seen/seen_both_1 runs/gap_seen2/seen_both_2
"""

from __future__ import annotations

import argparse
import sys

import numpy as np

from prefail_jax.evaluation import format_metric
from prefail_jax.evaluation.metrics import evaluate_risks
from prefail_jax.evaluation.split import predict_dataset
from prefail_jax.labeling.dataset import load_dataset
from prefail_jax.model.checkpoint import load_checkpoint
from prefail_jax.perception.features import load_features

from observable_gap import register_stand_ins  # beside this script: runs on its stand-in inputs load too

COLUMNS = ("precision", "accuracy", "recall", "eta")


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--dataset", required=True)
    p.add_argument("--runs", nargs="+", required=True, help="run directories (two or more)")
    p.add_argument("--split", default="test")
    args = p.parse_args(argv)
    if len(args.runs) < 2:
        p.error("--runs: name at least two runs")
    register_stand_ins()
    data = load_dataset(args.dataset, check_finite=False)
    features = load_features(data)
    traj = data.split(args.split)
    failed, t_stop = data.trajectories["failed"][traj].astype(bool), data.trajectories["t_stop"][traj]
    print("| run | " + " | ".join(COLUMNS) + " | FP-1 / FP-2 |\n|---|" + "---:|" * len(COLUMNS) + "---|")
    risks = []
    for run in args.runs:
        ckpt = load_checkpoint(run, "best")
        if ckpt.model.use_past_risk:
            p.error(f"{run}: feeds back its own past risk; the mean of such members is not a causal predictor")
        risk, lengths = predict_dataset(ckpt.variables, ckpt.model, data, features, traj)
        risks.append(risk)
        _row(run, evaluate_risks(risk, lengths, failed, t_stop)[0])
    _row(f"mean of {len(risks)}", evaluate_risks(np.mean(risks, 0), lengths, failed, t_stop)[0])
    return 0


def _row(name: str, m: dict) -> None:
    print(f"| {name} | " + " | ".join(format_metric(m[k]) for k in COLUMNS) + f" | {m['FP-1']} / {m['FP-2']} |",
          flush=True)


if __name__ == "__main__":
    sys.exit(main())
