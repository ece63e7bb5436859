"""Can a nominal rollout end before its last frame? Checked against full-length C MuJoCo rollouts (issue 14).

The device labeller's rate is bound by the lane-frames it steps, and the nominal rollouts are most of them
(150 frames a scenario against about 75 replay frames). Two exits would keep every label:

- **at the fall**: a dataset cuts a failure off after t_fail, and the t_stop search replays only from
  frames before it, so the frames after the first fall are never used;
- **at rest after the motion**: once the reference motion has ended (``sim.motion.motion_end_time``) the
  carrier holds still, and an object at rest on it stays there (the replays' rest exit, ``rest_exit.py``):
  the rollout can end as a success at the first frame from which the object has been at rest for ``hold``
  frames, the states after it held at that frame's.

For rules of several thresholds this counts the rollouts whose rest exit came before a fall (the label
would change: must be 0), the rollouts that went invalid only after their fall (valid with the exit), how
far the held states are from the simulated ones (object position and rotation, arm joints), and the
share of rollout frames saved.

    python benchmarks/rollout_exit.py --n 2048 --out benchmarks/results/rollout_exit_cpu.md
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np

from prefail_jax.labeling import LabelConfig
from prefail_jax.labeling.device import motion_end_frames, object_motion, rest_exit_frames
from prefail_jax.sim import world
from prefail_jax.sim.scene import compile_scene
from rest_exit import emit, late_falls, native_draw

_DEFAULT = LabelConfig()
RULES = [(_DEFAULT.rest_speed, _DEFAULT.rest_spin, _DEFAULT.rest_frames), (0.002, 0.02, 3), (0.005, 0.05, 3),
         (0.01, 0.1, 3), (0.002, 0.02, 1), (0.02, 0.2, 3)]
"""(object speed m/s, angular speed rad/s, frames held) of the rules tried; the first is the default."""


def held_error(info, qpos: np.ndarray, exit_at: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Largest difference, over the frames after each exit, between the held state and the simulated
    one: object position (mm), object rotation (deg), arm joints (rad); (B,) each, 0 where no exit."""
    b, t, _ = qpos.shape
    o = info.object_qpos_adr
    rows = np.arange(b)
    held = qpos[rows, np.maximum(exit_at, 0)]  # (B, nq)
    later = (np.arange(t)[None, :] > exit_at[:, None]) & (exit_at[:, None] >= 0)
    pos = np.linalg.norm(qpos[..., o:o + 3] - held[:, None, o:o + 3], axis=-1) * 1e3
    dot = np.abs(np.sum(qpos[..., o + 3:o + 7] * held[:, None, o + 3:o + 7], axis=-1))
    rot = np.degrees(2 * np.arccos(np.clip(dot, 0.0, 1.0)))
    arm = np.max(np.abs(qpos[..., info.arm_qpos_adr] - held[:, None, info.arm_qpos_adr]), axis=-1)
    return tuple(np.max(np.where(later, x, 0.0), axis=1) for x in (pos, rot, arm))


def rule_row(cfg, info, rollout, motion_end, rule) -> dict:
    """What one rule does to these rollouts: rest exits, exits before a fall (wrong), held-state error,
    frames saved with and without the exit at the fall."""
    qpos, qvel = np.asarray(rollout.qpos), np.asarray(rollout.qvel)
    lin, ang = (np.asarray(x) for x in object_motion(info, qvel))
    t = qpos.shape[1]
    fall = np.asarray(rollout.fail_frame)
    exit_at = rest_exit_frames(cfg, lin < rule[0], ang < rule[1], rule[2], start=motion_end)
    exits = (exit_at >= 0) & ((fall < 0) | (fall > exit_at))
    wrong = exits & (fall >= 0)
    right = np.where(exits & ~wrong, exit_at, -1)
    pos, rot, arm = held_error(info, qpos, right)
    end = np.where(fall >= 0, fall, np.where(right >= 0, right, t - 1))
    return {"rule": rule, "exits": int((right >= 0).sum()), "wrong": int(wrong.sum()),
            "late_falls": sorted(zip(exit_at[wrong].tolist(), fall[wrong].tolist())),
            "median_exit": float(np.median(right[right >= 0])) if (right >= 0).any() else math.nan,
            "pos": float(pos.max()), "rot": float(rot.max()), "arm": float(arm.max()),
            "pos_p99": float(np.percentile(pos[right >= 0], 99)) if (right >= 0).any() else math.nan,
            "frames": float(np.mean(end + 1)), "saved": 1.0 - float(np.sum(end + 1)) / (qpos.shape[0] * t)}


def header(args, cfg, scn, rollout, motion_end) -> list[str]:
    fall = np.asarray(rollout.fail_frame)
    valid = np.asarray(rollout.valid)
    t = cfg.physics.num_frames
    only_fall = _fall_only_share(rollout, t)
    late_invalid = _invalid_after_fall(cfg, scn, rollout)
    return [f"Nominal rollout exits against full-length rollouts: {args.n} default scenarios (seed {args.seed}), "
            f"{t} frames each, C MuJoCo. Failures {int((fall >= 0).sum())} (median fall frame "
            f"{np.median(fall[fall >= 0]):.0f}), invalid {int((~valid).sum())}, of which invalid only after a "
            f"fall {late_invalid}; motion end frame median {np.median(motion_end):.0f} (90th percentile "
            f"{np.percentile(motion_end, 90):.0f}). Exit at the fall alone: {only_fall:.1%} of rollout frames "
            "saved.\n",
            "| object speed (m/s) | angular speed (rad/s) | frames held | rest exits | exits that fell later "
            "(exit frame, fall frame) | median exit frame | held error: object mm (max / p99), deg, arm rad | "
            "mean rollout frames | rollout frames saved (fall and rest) |",
            "|---:|---:|---:|---:|---|---:|---|---:|---:|"]


def _fall_only_share(rollout, t: int) -> float:
    fall = np.asarray(rollout.fail_frame)
    end = np.where(fall >= 0, fall, t - 1)
    return 1.0 - float(np.sum(end + 1)) / (fall.size * t)


def _invalid_after_fall(cfg, scn, rollout) -> int:
    """Rollouts that go invalid but only after their first fall (a labeller that ends at the fall keeps
    them as failures)."""
    rows = np.flatnonzero(~np.asarray(rollout.valid))
    if not rows.size:
        return 0
    sub = jax.tree.map(lambda x: np.asarray(x)[rows], scn)
    q, v = np.asarray(rollout.qpos)[rows], np.asarray(rollout.qvel)[rows]
    flags = jax.vmap(lambda qq, vv: world.frame_flags(cfg, sub, qq, vv), in_axes=1, out_axes=1)
    fallen, sane = (np.asarray(x) for x in flags(jnp.asarray(q, jnp.float32), jnp.asarray(v, jnp.float32)))
    first_fall = np.where(fallen.any(1), fallen.argmax(1), q.shape[1])
    first_bad = np.where((~sane).any(1), (~sane).argmax(1), q.shape[1])
    return int(np.sum(first_bad > first_fall))


def main(argv=None) -> int:
    args, cfg, sim, scn = native_draw(__doc__, argv)
    rollout = sim.rollout(scn)
    info = compile_scene(cfg, cfg.object.families[0])
    motion_end = np.asarray(motion_end_frames(cfg, scn))
    lines = header(args, cfg, scn, rollout, motion_end)
    for rule in dict.fromkeys(RULES):
        r = rule_row(cfg, info, rollout, motion_end, rule)
        lines.append(f"| {rule[0]} | {rule[1]} | {rule[2]} | {r['exits']} | {late_falls(r)} | "
                     f"{r['median_exit']:.0f} | {r['pos']:.2f} / {r['pos_p99']:.2f}, {r['rot']:.2f}, {r['arm']:.4f} | "
                     f"{r['frames']:.1f} | {r['saved']:.1%} |")
    emit(lines, args.out)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
