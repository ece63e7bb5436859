"""Where the native backend's time goes (issue 14 item 5): ``NativeRunner.run_bucket`` against bare
``mujoco.rollout`` calls of the same compiled scene, one difference added at a time, on the same
scenarios, 1 thread and all threads, all measured in this run.

    python benchmarks/bench_native.py --worlds 64 --threads 1 2 --json native.json

Rows, each adding one thing to the one before:

1. bare, arm still: one shared model, the set-points held at the start pose (the issue's reference);
2. + the planned motion: the same model, the set-points of the scenarios' plans (computed beforehand);
3. + one model per world: the scenarios' own mass, friction and sizes (``world.world_model``);
4. the runner end to end (``run_bucket``): + building those models, computing the set-points in JAX,
   and copying the frames out of the per-step states.

Printed: physics steps/s and the ratio to row 1 for each thread count (best of the repeats, the cases
taking turns), and the seconds the runner spends
outside ``mujoco.rollout`` (model building, set-points). Steps are physics steps per world.
"""

from __future__ import annotations

import argparse
import json
import sys
import time

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from mujoco import rollout as mj_rollout

from prefail_jax.sim import SimConfig, sample_scenarios, world
from prefail_jax.sim.native import NativeRunner, default_threads, step_controls
from prefail_jax.sim.scene import compile_scene
from prefail_jax.sim.types import SimState


def best_of(fns: list, repeats: int) -> list[float]:
    """Least wall seconds of ``repeats`` calls of each of ``fns`` after one untimed call each; the calls
    take turns (one of each per round), so a drift of the host's speed falls on all of them alike."""
    for fn in fns:
        fn()
    best = [float("inf")] * len(fns)
    for _ in range(repeats):
        for k, fn in enumerate(fns):
            t0 = time.perf_counter()
            fn()
            best[k] = min(best[k], time.perf_counter() - t0)
    return best


def inputs(cfg: SimConfig, n: int, seed: int) -> dict:
    """Scenarios of the box bucket, their start states, step times, plan set-points and per-world models."""
    info = compile_scene(cfg, "box")
    scn = jax.tree.map(np.asarray, sample_scenarios(jax.random.key(seed), cfg, n))
    state = world.reset_states(cfg, scn)
    ph = cfg.physics
    steps = (ph.num_frames - 1) * ph.substeps
    times = jnp.asarray(np.broadcast_to(np.arange(steps) * ph.timestep, (n, steps)).astype(np.float32))
    plan = np.asarray(step_controls(scn, times, jnp.full(n, 1e9, jnp.float32), jnp.ones_like(times), cfg.estop,
                                    cfg.servo), np.float64)
    qpos, qvel = np.asarray(state.qpos, np.float64), np.asarray(state.qvel, np.float64)
    init = np.concatenate([np.zeros((n, 1)), qpos, qvel], 1)
    still = np.broadcast_to(qpos[:, None, info.arm_qpos_adr], plan.shape).copy()
    updates = world.physics_updates(info, scn, cfg)
    models = [world.world_model(info, scn, cfg, i, updates) for i in range(n)]
    return {"info": info, "scn": scn, "state": SimState(qpos, qvel), "init": init, "plan": plan,
            "still": still, "models": models, "steps": steps, "times": times}


def measure(cfg: SimConfig, x: dict, nthread: int, repeats: int) -> list[dict]:
    n = x["init"].shape[0]
    pool = mj_rollout.Rollout(nthread=nthread)
    datas = [mujoco.MjData(x["info"].model) for _ in range(nthread)]
    shared = [x["info"].model] * n
    cases = [("bare, arm still", lambda: pool.rollout(shared, datas, x["init"], x["still"])),
             ("+ planned motion", lambda: pool.rollout(shared, datas, x["init"], x["plan"])),
             ("+ one model per world", lambda: pool.rollout(x["models"], datas, x["init"], x["plan"]))]
    runner = NativeRunner(cfg, nthread=nthread, chunk_size=n)
    never = np.full(n, 1e9)
    start = np.zeros(n, np.int64)
    cases.append(("runner end to end", lambda: runner.run_bucket("box", x["scn"], x["state"], start,
                                                                 cfg.physics.num_frames, never)))
    rows = []
    for (name, _), seconds in zip(cases, best_of([fn for _, fn in cases], repeats)):
        rows.append({"case": name, "threads": nthread, "worlds": n, "seconds": seconds,
                     "steps_per_s": n * x["steps"] / seconds})
        print(rows[-1], file=sys.stderr, flush=True)
    pool.close()
    runner.close()
    return rows


def overheads(cfg: SimConfig, x: dict, repeats: int) -> dict:
    """Seconds of the runner's host work outside ``mujoco.rollout`` for the whole batch."""
    scn, info, n, times = x["scn"], x["info"], x["init"].shape[0], x["times"]

    def build():
        updates = world.physics_updates(info, scn, cfg)
        return [world.world_model(info, scn, cfg, i, updates) for i in range(n)]

    def controls():
        return np.asarray(step_controls(scn, times, jnp.full(n, 1e9, jnp.float32), jnp.ones_like(times),
                                        cfg.estop, cfg.servo), np.float64)

    return dict(zip(("build models s", "set-points s"), best_of([build, controls], repeats)))


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--worlds", type=int, default=64)
    p.add_argument("--threads", type=int, nargs="+", default=None, help="default: 1 and all")
    p.add_argument("--horizon", type=float, default=5.0, help="physics.horizon_s (s)")
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--json", default=None)
    args = p.parse_args(argv)
    if args.worlds < 1 or args.repeats < 1 or args.horizon <= 0:
        p.error("--worlds and --repeats must be positive, --horizon > 0")
    threads = args.threads or sorted({1, default_threads()})
    cfg = SimConfig().with_families(["box"]).with_overrides({"physics.horizon_s": args.horizon})
    x = inputs(cfg, args.worlds, seed=5)
    rows = [r for t in threads for r in measure(cfg, x, t, args.repeats)]
    extra = overheads(cfg, x, args.repeats)
    print(f"\nNative backend, box bucket, {args.worlds} worlds x {x['steps']} steps of "
          f"{cfg.physics.timestep * 1e3:.2f} ms; best of {args.repeats}\n")
    print("| case | threads | steps/s | per thread | ratio to bare, arm still |")
    print("|---|---:|---:|---:|---:|")
    for r in rows:
        base = next(b for b in rows if b["threads"] == r["threads"])["steps_per_s"]
        print(f"| {r['case']} | {r['threads']} | {r['steps_per_s']:,.0f} | {r['steps_per_s'] / r['threads']:,.0f} | "
              f"{r['steps_per_s'] / base:.2f} |")
    print("\nhost work of the runner outside mujoco.rollout, whole batch: "
          + ", ".join(f"{k} {v:.3f}" for k, v in extra.items()))
    if args.json:
        with open(args.json, "w") as f:
            json.dump({"rows": rows, "overheads": extra}, f, indent=2)
    return 0


if __name__ == "__main__":
    sys.exit(main())
