"""Do the twin and the network err on the same trajectories? Their alarms fused (issue 12, log row 86).

The particle-filter twin (``twin_filter.py``, a ``--save``d run) and the trained network (the mean risk of the
given runs' best checkpoints, ``evaluation.split.predict_dataset``) predict the same sampled validation and
test trajectories of the dataset the twin's samples were drawn from. Each frame reads the twin's latest
restart at or before it (causal: a restart at frame g uses the state of frame g). Two fused rules:

- ``both``: alarm where the twin's posterior share of a fall within H frames reaches a and the network's
  risk reaches b (the two must agree);
- ``mean``: alarm where the mean of that share and the network's risk reaches a threshold.

Every rule (H, a, b or the threshold) is scored with the paper's rule on validation; the best there
(precision, then accuracy) is scored on test, beside the twin alone (``twin_filter.py``'s own rules) and the
network alone (its risk at 0.5) on the same trajectories.

    python benchmarks/twin_network.py --twin runs/filter_robot_own.npz --dataset data/paper \\
        --runs runs/gp_bis/range_0 runs/gp_bis/range_1 runs/gp_bis/range_2
"""

from __future__ import annotations

import argparse
import json
import sys
from itertools import product
from pathlib import Path

import numpy as np

from prefail_jax.evaluation.metrics import alarm_frames
from prefail_jax.evaluation.split import predict_dataset
from prefail_jax.labeling.dataset import load_dataset
from prefail_jax.model.checkpoint import load_checkpoint
from prefail_jax.perception.features import load_features
from prefail_jax.twin.filter import RULE_SHARES, posterior_risk

from twin_ceiling import score, table  # beside this script
from twin_filter import best_rule, read_splits, rules

SHARES = RULE_SHARES
"""The twin's posterior shares a fused rule may require (``twin_filter``'s)."""
RISKS = (0.2, 0.35, 0.5, 0.65, 0.8)
"""The network risks ``both`` may require."""


def twin_frames(run: dict[str, np.ndarray], horizon: int, frames: int) -> np.ndarray:
    """(N, frames) the twin's posterior share of a fall within ``horizon`` frames at every frame: its latest
    restart's at or before the frame (0 before the first)."""
    share = posterior_risk(run["fall_in"], run["weight"], horizon)
    latest = np.searchsorted(run["grid"], np.arange(frames), side="right") - 1
    return np.where(latest >= 0, share[:, np.maximum(latest, 0)], 0.0)


def fused_rules(run: dict[str, np.ndarray], net: np.ndarray, look: int) -> dict[str, dict]:
    """Paper-rule scores of every fused rule on one split: ``run`` a ``twin_filter`` split's run, ``net``
    (N, T) the network's risk of the same trajectories (0 past each one's length)."""
    out, length = {}, run["length"]
    for horizon in (2 * look // 3, look):
        share = twin_frames(run, horizon, net.shape[1])
        for a, b in product(SHARES, RISKS):
            flag = ((share >= a) & (net >= b)).astype(float)
            out[f"both: twin within {horizon} >= {a:g}, network >= {b:g}"] = score(
                alarm_frames(flag, length, 0.5), run["failed"], run["t_stop"])
        for th in RISKS:
            out[f"mean: (twin within {horizon} + network) / 2 >= {th:g}"] = score(
                alarm_frames(0.5 * (share + net), length, th), run["failed"], run["t_stop"])
    return out


def causal_runs(runs: list[str]) -> list:
    """The best checkpoints of the trained ``runs``, refusing one that feeds back its own past risk (the mean of
    such runs is not a causal predictor)."""
    ckpts = [load_checkpoint(run, "best") for run in runs]
    for run, ckpt in zip(runs, ckpts):
        if ckpt.model.use_past_risk:
            raise SystemExit(f"{run}: feeds back its own past risk; the mean of such runs is not a causal predictor")
    return ckpts


def network_risk(data, features, ckpts: list, traj: np.ndarray, length: np.ndarray) -> np.ndarray:
    """(N, T) the mean causal risk of the checkpoints ``ckpts`` (``causal_runs``) on the dataset's trajectories
    ``traj``; their lengths must be the twin run's (the same labels)."""
    risks = []
    for ckpt in ckpts:
        risk, lengths = predict_dataset(ckpt.variables, ckpt.model, data, features, traj)
        if not np.array_equal(lengths, length):
            raise SystemExit("the dataset's lengths differ from the twin run's (another dataset or labels)")
        risks.append(risk)
    return np.mean(risks, 0)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--twin", type=Path, required=True, help="a twin_filter.py --save'd run")
    p.add_argument("--dataset", default="data/paper", help="the dataset its samples were drawn from")
    p.add_argument("--runs", nargs="+", required=True, help="trained run directories (their risks averaged)")
    p.add_argument("--look", type=int, default=None, help="the twin's look-ahead (default: the saved run's)")
    p.add_argument("--out", type=Path, default=None, help="write the report there too (markdown)")
    args = p.parse_args(argv)
    twin = read_splits(args.twin, ("val", "test", "run"))
    settings = twin.pop("run")
    look = args.look or int(json.loads(str(settings["args"])).get("look", 45))
    data = load_dataset(args.dataset, check_finite=False)
    features = load_features(data)
    ckpts = causal_runs(args.runs)
    rows = {}
    for split in ("val", "test"):
        run = twin[split]
        net = network_risk(data, features, ckpts, run["pick"], run["length"])
        twin_rows = rules(run, look)
        rows[split] = {"network": score(alarm_frames(net, run["length"], 0.5), run["failed"], run["t_stop"]),
                       **{f"twin: {k}": v for k, v in twin_rows.items()}, **fused_rules(run, net, look)}
    picked = [best_rule({k: v for k, v in rows["val"].items() if k.startswith(kind)})
              for kind in ("twin", "both", "mean")]
    chosen = {f"{name.partition(':')[0]} (picked on val: {name.partition(': ')[2]})": rows["test"][name]
              for name in picked}
    text = (f"`{args.twin}` and the mean risk of {len(args.runs)} run(s) ({', '.join(args.runs)}), "
            f"{twin['val']['pick'].size} validation and {twin['test']['pick'].size} test trajectories\n\n"
            "### Test, rules picked on validation\n\n"
            + table({"network at 0.5": rows["test"]["network"], **chosen})
            + "\n\n### Validation (network at 0.5, then the best of each kind)\n\n"
            + table({"network at 0.5": rows["val"]["network"],
                     **{name: rows["val"][name] for name in picked}}) + "\n")
    print(text)
    if args.out:
        args.out.write_text(f"# Twin and network fused\n\n`python benchmarks/twin_network.py "
                            f"{' '.join(argv or sys.argv[1:])}`\n\n" + text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
