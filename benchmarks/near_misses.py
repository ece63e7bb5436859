"""Are a trained run's false alarms on successes near misses? (README experiment log, row 38.)

For every test trajectory the privileged ``object_state`` features give how far the object slid on the
carrier, its least margin to the panel's edges (fraction of the half size) and its largest tilt. The
successes that raise an alarm (FP-1, paper rule at 0.5) are compared with those that do not, and the
metrics are recomputed without the near-miss successes (least margin below ``--margin`` or tilt above
``--tilt``): what the run would score on a task whose successes are clean. Then the failures alarmed in
time against those alarmed late: how much the object had moved by t_stop.

    python benchmarks/near_misses.py --dataset data/large --run runs/slide_large/the_same_slide_forecast_1

Needs a dataset with ``object_state`` features (``extract_features``) and a run trained on it.
"""

from __future__ import annotations

import argparse
import sys

import numpy as np

from prefail_jax.evaluation.metrics import alarm_frames, evaluate_risks
from prefail_jax.evaluation.split import predict_dataset
from prefail_jax.labeling.dataset import load_dataset
from prefail_jax.model.checkpoint import load_checkpoint
from prefail_jax.perception.features import OBJECT_STATE, load_features


def physics(state: np.ndarray, offsets: np.ndarray, traj: np.ndarray) -> np.ndarray:
    """(N, 3): largest slip (m) from the first frame, least edge margin, largest tilt (deg) per trajectory."""
    out = np.empty((traj.size, 3))
    for k, i in enumerate(traj):
        x = state[offsets[i]:offsets[i + 1]]
        pos, up = x[:, OBJECT_STATE["position"]][:, :2], x[:, OBJECT_STATE["up"]]
        out[k, 0] = np.linalg.norm(pos - pos[0], axis=1).max()
        out[k, 1] = x[:, OBJECT_STATE["margin"]].min()
        out[k, 2] = np.degrees(np.arccos(np.clip(up[:, 2], -1.0, 1.0))).max()  # the up axis' z, carrier frame
    return out


def summary(name: str, rows: np.ndarray) -> str:
    slip, margin, tilt = rows.T
    return (f"| {name} | {rows.shape[0]} | {np.median(slip) * 1e3:.0f} ({np.percentile(slip, 90) * 1e3:.0f}) | "
            f"{np.median(margin):.2f} ({np.percentile(margin, 10):.2f}) | {np.median(tilt):.1f} "
            f"({np.percentile(tilt, 90):.1f}) |")


def late_alarms(state: np.ndarray, offsets: np.ndarray, traj: np.ndarray, t_fail, t_stop, first) -> list[str]:
    """Table lines: the failures alarmed in time (TP) against those alarmed late (FP-2, alarm after t_stop):
    the lead t_fail - t_stop, how far the object had slid by t_stop and its least margin up to t_stop (what
    the cameras could have seen when the e-stop was last useful), and the alarm's frame against t_stop."""
    lines = ["| failures | n | t_fail - t_stop, frames: median (10th-90th) | slid by t_stop, mm: median (90th) | "
             "least margin up to t_stop: median | alarm - t_stop, frames: median |", "|---|---:|---:|---:|---:|---:|"]
    slid, margin = np.empty(traj.size), np.empty(traj.size)
    for k, i in enumerate(traj):
        x = state[offsets[i]:offsets[i] + int(t_stop[k]) + 1]  # failures with a safe frame: t_stop >= 0
        pos = x[:, OBJECT_STATE["position"]][:, :2]
        slid[k], margin[k] = np.linalg.norm(pos - pos[0], axis=1).max(), x[:, OBJECT_STATE["margin"]].min()
    for name, keep in (("alarm in time (TP)", (first >= 0) & (first <= t_stop)), ("alarm late (FP-2)", first > t_stop)):
        lead = t_fail[keep] - t_stop[keep]
        lines.append(f"| {name} | {keep.sum()} | {np.median(lead):.0f} ({np.percentile(lead, 10):.0f}-"
                     f"{np.percentile(lead, 90):.0f}) | {np.median(slid[keep]) * 1e3:.0f} "
                     f"({np.percentile(slid[keep], 90) * 1e3:.0f}) | {np.median(margin[keep]):.2f} | "
                     f"{np.median(first[keep] - t_stop[keep]):+.0f} |")
    return lines


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--dataset", required=True)
    p.add_argument("--run", required=True, help="a run directory (its checkpoints/best)")
    p.add_argument("--margin", type=float, default=0.2, help="near miss: least margin below this")
    p.add_argument("--tilt", type=float, default=30.0, help="near miss: largest tilt above this (deg)")
    args = p.parse_args(argv)
    data = load_dataset(args.dataset, check_finite=False)
    features = load_features(data)
    if "object_state" not in features:
        p.error(f"{args.dataset} has no object_state features; run extract_features on it first")
    ckpt = load_checkpoint(args.run)
    traj = data.split("test")
    failed = data.trajectories["failed"][traj].astype(bool)
    t_stop = data.trajectories["t_stop"][traj]
    risk, length = predict_dataset(ckpt.variables, ckpt.model, data, features, traj)
    first = alarm_frames(risk, length, 0.5)  # the paper rule's alarm frame, -1 if none
    alarm = first >= 0
    phys = physics(np.asarray(features["object_state"]), data.offsets, traj)
    success = ~failed
    print(f"Test split of {args.dataset} ({traj.size} trajectories), run {args.run}, paper rule at 0.5\n")
    print("| trajectories | n | slip mm, median (90th) | least margin, median (10th) | tilt deg, median (90th) |")
    print("|---|---:|---:|---:|---:|")
    print(summary("successes without an alarm", phys[success & ~alarm]))
    print(summary("successes with an alarm (FP-1)", phys[success & alarm]))
    print(summary("failures", phys[failed]))
    near = success & ((phys[:, 1] < args.margin) | (phys[:, 2] > args.tilt))
    print(f"\nnear-miss successes (least margin < {args.margin} or tilt > {args.tilt} deg): {near.sum()} of "
          f"{success.sum()}, {np.sum(near & alarm)} of them alarmed, of {np.sum(success & alarm)} FP-1\n")
    print("| evaluated on | precision | accuracy | recall | TP | FP-1 | FP-2 |")
    print("|---|---:|---:|---:|---:|---:|---:|")
    for name, keep in (("the test split", np.ones(traj.size, bool)), ("without the near-miss successes", ~near)):
        s = evaluate_risks(risk[keep], length[keep], failed[keep], t_stop[keep])[0]
        print(f"| {name} | {s['precision']:.3f} | {s['accuracy']:.3f} | {s['recall']:.3f} | {s['TP']} | "
              f"{s['FP-1']} | {s['FP-2']} |")
    fails = failed & (t_stop >= 0)
    print("\n" + "\n".join(late_alarms(np.asarray(features["object_state"]), data.offsets, traj[fails],
                                         data.trajectories["t_fail"][traj][fails], t_stop[fails], first[fails])))
    return 0


if __name__ == "__main__":
    sys.exit(main())
