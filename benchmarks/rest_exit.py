"""Can an e-stop replay end once the object is at rest? Checked against full-length replays (issue 14).

A replay runs ``SimConfig.replay_frames`` frames (the stop frame, then latency + ramp + ``estop.settle_s``)
and fails if the object falls within them. Once the arm has stopped the carrier holds still, so an object
that has come to rest on it stays there: a replay could end as safe at the first frame, after the arm's
stop, from which the object has been at rest for ``hold`` frames (the device labeller's
``LabelConfig.rest_speed``, ``rest_spin``, ``rest_frames``). This script runs full-length replays with
C MuJoCo around the boundaries that the t_stop search probes (every frame from ``t_stop - before`` to ``t_fail - 1`` of each failure)
and counts, for rest rules of several thresholds, the replays the rule would have called safe that
fell later (must be 0) and the replay frames it saves.

    python benchmarks/rest_exit.py --n 1024 --threads 2 --out benchmarks/results/rest_exit_cpu.md
"""

from __future__ import annotations

import argparse
import math

import jax
import numpy as np

from prefail_jax.labeling import LabelConfig, Labeler
from prefail_jax.labeling.device import object_motion, rest_exit_frames
from prefail_jax.sim import SimConfig, Simulator, sample_scenarios
from prefail_jax.sim.scene import compile_scene
from prefail_jax.sim.types import SimState

_DEFAULT = LabelConfig()
RULES = [(_DEFAULT.rest_speed, _DEFAULT.rest_spin, _DEFAULT.rest_frames),
         (0.002, 0.02, 3), (0.005, 0.05, 3), (0.01, 0.1, 3), (0.005, 0.05, 1), (0.01, 0.1, 5), (0.02, 0.2, 3),
         (0.02, 0.2, 5), (0.05, 0.5, 3)]
"""(object speed m/s, angular speed rad/s, frames held) of the rules tried; the first is the default."""


def probes(t_fail: np.ndarray, t_stop: np.ndarray, before: int) -> tuple[np.ndarray, np.ndarray]:
    """(failure row, stop frame) pairs: every frame from t_stop - before to t_fail - 1."""
    rows, frames = [], []
    for i, (tf, ts) in enumerate(zip(t_fail, t_stop)):
        f = np.arange(max(0, ts - before), tf)
        rows.append(np.full(f.size, i))
        frames.append(f)
    return np.concatenate(rows), np.concatenate(frames)


def replay_speeds(sim: Simulator, scn, rollout, rows, frames) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Full-length replays of (row, stop frame) pairs: object speed and angular speed (P, R) and the
    fall frame counted from the stop frame (P,), -1 for none; invalid replays count as falls at 0."""
    info = compile_scene(sim.cfg, sim.cfg.object.families[0])
    r = sim.cfg.replay_frames
    state = SimState(np.asarray(rollout.qpos)[rows, frames], np.asarray(rollout.qvel)[rows, frames])
    rep = sim.replay(jax.tree.map(lambda x: np.asarray(x)[rows], scn), state, frames, r,
                     stop_time=frames / sim.cfg.physics.frame_rate_hz)
    lin, ang = (np.asarray(x) for x in object_motion(info, np.asarray(rep.qvel)))
    fall = np.where(np.asarray(rep.fail_frame) >= 0, np.asarray(rep.fail_frame) - frames, -1)
    return lin, ang, np.where(np.asarray(rep.valid), fall, 0)


def rule_row(cfg: SimConfig, lin, ang, fall, rule) -> dict:
    """What one rest rule does to these replays: exits, exits before a fall (wrong), frames saved."""
    v, w, hold = rule
    exit_at = rest_exit_frames(cfg, lin < v, ang < w, hold)  # (P,) frame of the exit, -1 none
    r = cfg.replay_frames
    exits = (exit_at >= 0) & ((fall < 0) | (fall > exit_at))  # a replay that fell first ended then
    wrong = exits & (fall >= 0)  # the rule called it safe, and it fell later
    end = np.where(fall >= 0, fall, r - 1)  # the frame a replay ends on without the rule
    saved = np.where(exits & ~wrong, end - exit_at, 0)
    return {"rule": rule, "exits": int(exits.sum()), "wrong": int(wrong.sum()), "safe": int((fall < 0).sum()),
            "frames": int((end + 1).sum()), "saved": int(saved.sum()),
            "median_exit": float(np.median(exit_at[exits])) if exits.any() else math.nan,
            "late_falls": sorted(zip(exit_at[wrong].tolist(), fall[wrong].tolist()))}


def late_falls(row: dict) -> str:
    """The table cell of a rule's exits that fell later: their count and the first four (exit, fall) frames."""
    late = " ".join(f"({e}, {f})" for e, f in row["late_falls"][:4]) + (" ..." if row["wrong"] > 4 else "")
    return f"{row['wrong']} {late}"


def emit(lines: list[str], out: str | None) -> None:
    """Prints the table and writes it to ``out`` (None: nowhere)."""
    text = "\n".join(lines)
    print(text)
    if out:
        with open(out, "w") as f:
            f.write(text + "\n")


def native_draw(doc: str, argv, **extra) -> tuple:
    """(args, cfg, sim, scenarios) of a rest benchmark: ``--n`` default scenarios of ``--seed`` on the native
    backend of ``--threads``; ``extra``: more integer options, name -> (default, help)."""
    p = argparse.ArgumentParser(description=doc, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--n", type=int, default=1024)
    p.add_argument("--seed", type=int, default=5)
    for name, (default, text) in extra.items():
        p.add_argument(f"--{name}", type=int, default=default, help=text)
    p.add_argument("--threads", type=int, default=None)
    p.add_argument("--out", default=None)
    args = p.parse_args(argv)
    cfg = SimConfig()
    sim = Simulator(cfg, "native", nthread=args.threads)
    return args, cfg, sim, sample_scenarios(jax.random.key(args.seed), cfg, args.n)


def main(argv=None) -> int:
    args, cfg, sim, scn = native_draw(__doc__, argv, before=(8, "frames before t_stop probed"))
    rollout, labels = Labeler(sim, LabelConfig()).label_scenarios(scn)
    failed = np.flatnonzero(labels.failed & (labels.t_stop >= 0))
    rows, frames = probes(labels.t_fail[failed], labels.t_stop[failed], args.before)
    lin, ang, fall = replay_speeds(sim, scn, rollout, failed[rows], frames)
    lines = [f"Rest exit against full-length replays: {args.n} default scenarios (seed {args.seed}), "
             f"{failed.size} failures, {rows.size} replays (every stop frame from t_stop - {args.before} to "
             f"t_fail - 1), {cfg.replay_frames} frames each, C MuJoCo\n",
             "| object speed (m/s) | angular speed (rad/s) | frames held | replays that fell | safe | exits | "
             "exits that fell later (exit frame, fall frame) | median exit frame | replay frames saved |",
             "|---:|---:|---:|---:|---:|---:|---|---:|---:|"]
    for rule in dict.fromkeys(RULES):  # the default once, first
        r = rule_row(cfg, lin, ang, fall, rule)
        lines.append(f"| {rule[0]} | {rule[1]} | {rule[2]} | {rows.size - r['safe']} | {r['safe']} | {r['exits']} | "
                     f"{late_falls(r)} | {r['median_exit']:.0f} | {r['saved'] / r['frames']:.1%} |")
    emit(lines, args.out)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
