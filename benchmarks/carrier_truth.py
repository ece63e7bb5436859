"""How far is the carrier's true motion from the plan the predictor reads? (issue 12, README experiment log).

Re-simulates saved scenarios of flat-bottomed families on C MuJoCo with every physics step kept and takes
the carrier's true specific force from MuJoCo's own accelerations (``mj_rnePostConstraint``), against
the reference motion's (``sim.world.carrier_kinematics``, what ``carrier_plan`` and ``slide`` use):

- the tracking error before t_fail (failures) or over the run (successes), split into a slow part (the
  arm lagging its plan: 39 ms means of both) and a fast one (vibration about the true force's mean);
- both with and without the object on the carrier (which of them is the object's doing?);
- the sliding-block forecast (``sim.world.coulomb_slide``, 1.5 s from every frame's true place and
  velocity) driven by the true force against the reference's: the AUC of its least margin for the outcome.

    python benchmarks/carrier_truth.py --dataset data/large --per-family 40 --out benchmarks/results/carrier_truth_cpu.md
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from mujoco import rollout as mj_rollout
from sklearn.metrics import roc_auc_score

from prefail_jax.labeling.dataset import load_dataset
from prefail_jax.perception.features import OBJECT_STATE, load_features
from prefail_jax.sim import world
from prefail_jax.sim.config import SimConfig
from prefail_jax.sim.motion import NEVER
from prefail_jax.sim.native import step_controls
from prefail_jax.sim.scene import compile_scene
from prefail_jax.sim.world import GRAVITY, carrier_kinematics, coulomb_slide, reset_states

FLAT = ("box", "cylinder", "hex_prism", "wedge")
EVERY = 4  # physics steps per forecast step (7.8 ms at the default 1.96 ms step)
HF_STEPS = 20  # the high-frequency part: the force minus its moving mean over this many steps (39 ms)


def true_forces(cfg: SimConfig, family: str, scn, frames: int, remove_object: bool = False) -> np.ndarray:
    """(B, frames * substeps, 3) the carrier's specific force (g, its own frame) at every physics step of the
    nominal rollouts of ``scn`` (one bucket); ``remove_object`` moves the object off the carrier first."""
    info = compile_scene(cfg, family)
    updates = world.physics_updates(info, scn, cfg)
    models = [world.world_model(info, scn, cfg, i, updates) for i in range(scn.batch_size)]
    state = reset_states(cfg, scn)
    qpos = np.array(state.qpos, np.float64)
    if remove_object:
        qpos[:, info.object_qpos_adr:info.object_qpos_adr + 3] = [5.0, 5.0, 0.5]
    n = frames * cfg.physics.substeps
    times = np.broadcast_to(np.arange(n) * cfg.physics.timestep, (scn.batch_size, n))
    ctrl = np.asarray(step_controls(scn, jnp.asarray(times, jnp.float32), jnp.full(scn.batch_size, NEVER),
                                    jnp.ones(times.shape, jnp.float32), cfg.estop, cfg.servo), np.float64)
    init = np.concatenate([np.zeros((scn.batch_size, 1)), qpos, np.asarray(state.qvel, np.float64)], 1)
    with mj_rollout.Rollout(nthread=2) as pool:
        states, _ = pool.rollout(models, [mujoco.MjData(info.model) for _ in range(2)], init, ctrl)
    out, acc = np.zeros((scn.batch_size, n, 3)), np.zeros(6)
    for w, model in enumerate(models):
        data = mujoco.MjData(model)
        for k in range(n):
            data.qpos[:], data.qvel[:] = states[w, k, 1:1 + info.nq], states[w, k, 1 + info.nq:]
            data.ctrl[:] = ctrl[w, k]
            mujoco.mj_forward(model, data)
            mujoco.mj_rnePostConstraint(model, data)
            mujoco.mj_objectAcceleration(model, data, mujoco.mjtObj.mjOBJ_BODY, info.carrier_body, acc, 1)
            out[w, k] = acc[3:] / GRAVITY
    return out


def moving_mean(force: np.ndarray) -> np.ndarray:
    """(n - 2 HF_STEPS, 3) the mean of ``force`` (n, 3) over HF_STEPS steps around each step."""
    kernel = np.ones(HF_STEPS) / HF_STEPS
    return np.stack([np.convolve(force[:, c], kernel, mode="same") for c in range(3)], 1)[HF_STEPS:-HF_STEPS]


def split_error(true: np.ndarray, ref: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per step (n - 2 HF_STEPS,): the slow tracking error |mean(true) - mean(ref)| (the arm's lag) and the
    fast part of the true force |true - mean(true)| (vibration), both in g."""
    slow = np.linalg.norm(moving_mean(true) - moving_mean(ref), axis=1)
    return slow, np.linalg.norm(true[HF_STEPS:-HF_STEPS] - moving_mean(true), axis=1)


def least_margin(force: np.ndarray, state: np.ndarray, half: np.ndarray, mu: float, substeps: int, dt: float):
    """(T,) the sliding-block forecast's least margin (fraction of the half size) from each of T frames."""
    horizon = int(round(1.5 / dt / EVERY))
    steps = np.arange(state.shape[0])[:, None] * substeps + EVERY * np.arange(horizon)[None]
    padded = np.concatenate([force, np.tile([[0.0, 0.0, 1.0]], (EVERY * horizon, 1))])
    path, _ = coulomb_slide(jnp.asarray(padded[steps], jnp.float32), state[:, OBJECT_STATE["position"]][:, :2],
                           state[:, OBJECT_STATE["velocity"]][:, :2], mu, EVERY * dt)
    return np.asarray(jnp.min((half - jnp.abs(path)) / half, axis=(-2, -1)))


def world_row(cfg, data, features, i: int, true: np.ndarray, idle: np.ndarray) -> dict:
    """Tracking error, vibration and both forecasts of trajectory ``i``."""
    ph, tr = cfg.physics, data.trajectories
    s, n = ph.substeps, true.shape[0]
    ref = np.asarray(carrier_kinematics(cfg, jax.tree.map(lambda x: x[i], data.scenario),
                                        jnp.asarray((np.arange(n) + 1) * ph.timestep, jnp.float32))[0])
    failed, length = bool(tr["failed"][i]), int(tr["length"][i])
    upto = max(int(tr["t_fail"][i]), 4) * s if failed else n  # before the fall: not the landing's shock
    state = features["object_state"][data.offsets[i]:data.offsets[i] + length]
    end = max(int(tr["t_stop"][i]), 0) + 1 if failed else length
    scn = data.scenario
    half, mu = np.asarray(scn.panel_half_size[i]), float(np.asarray(scn.contact_friction)[i])
    margins = [least_margin(f, state, half, mu, s, ph.timestep)[min(10, end - 1):end].min() for f in (true, ref)]
    span = slice(3 * s, upto)
    (slow, fast), (slow_idle, fast_idle) = split_error(true[span], ref[span]), split_error(idle[span], ref[span])
    return {"failed": failed, "error max": np.linalg.norm(true - ref, axis=1)[span].max(),
            "slow p99": np.percentile(slow, 99), "slow p99 without object": np.percentile(slow_idle, 99),
            "fast p99": np.percentile(fast, 99), "fast p99 without object": np.percentile(fast_idle, 99),
            "margin true": margins[0], "margin reference": margins[1]}


def summary(rows: list[dict]) -> list[str]:
    y = np.array([r["failed"] for r in rows])
    col = lambda k: np.array([r[k] for r in rows])
    lines = ["| | failures | successes |", "|---|---:|---:|"]
    for key, text in (("error max", "largest |true - planned| specific force (g), median over runs"),
                      ("slow p99", "slow tracking error (39 ms means of both), 99th percentile (g), median"),
                      ("slow p99 without object", "the same with the object taken off the carrier"),
                      ("fast p99", "vibration (true force minus its 39 ms mean), 99th percentile (g), median"),
                      ("fast p99 without object", "the same with the object taken off the carrier")):
        lines.append(f"| {text} | {np.median(col(key)[y]):.3f} | {np.median(col(key)[~y]):.3f} |")
    for key in ("margin true", "margin reference"):
        fell = col(key) < 0
        lines.append(f"| slide forecast on the {key.split()[1]} force: falls foreseen (least margin < 0) | "
                     f"{fell[y].mean():.2f} | {fell[~y].mean():.2f} |")
    lines += ["", f"{len(rows)} runs, {int(y.sum())} failures. AUC of the forecast's least margin for the outcome: "
              f"true force {roc_auc_score(y, -col('margin true')):.3f}, planned force "
              f"{roc_auc_score(y, -col('margin reference')):.3f}; AUC of the largest tracking error alone "
              f"{roc_auc_score(y, col('error max')):.3f}."]
    return lines


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--dataset", required=True)
    p.add_argument("--per-family", type=int, default=40, help="runs of each flat-bottomed family")
    p.add_argument("--out", type=Path)
    args = p.parse_args(argv)
    data = load_dataset(args.dataset, check_finite=False)
    features = load_features(data)
    cfg = SimConfig.from_dict(data.manifest["sim"])
    families, rows = data.manifest["families"], []
    frames = int(data.trajectories["length"].max())
    for family in (f for f in FLAT if f in families):
        idx = np.flatnonzero(data.trajectories["family"] == families.index(family))[:args.per_family]
        scn = jax.tree.map(lambda x: np.asarray(x)[idx], data.scenario)
        true, idle = (true_forces(cfg, family, scn, frames, remove_object=r) for r in (False, True))
        rows += [world_row(cfg, data, features, i, true[w], idle[w]) for w, i in enumerate(idx)]
        print(f"[carrier_truth] {family}: {len(rows)} runs", file=sys.stderr, flush=True)
    text = "\n".join(summary(rows))
    print(text)
    if args.out:
        args.out.write_text(f"# The carrier's true motion against the plan (`{' '.join(sys.argv)}`)\n\n{text}\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
