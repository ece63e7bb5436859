"""Closed loop on MJX with the predictor in the loop: worlds per second and where the time goes.

For each batch size n: n box scenarios (one shape bucket), an untrained network of the default model
config (small CNN over both cameras' images, relative motion, robot state, past risks) watching every
frame through ``PredictorWatcher``, the speed policy (``closed_loop.speed_loop`` on MJX: one jitted
loop), timed after an untimed warm-up call of the same shape. Then the parts of one frame on the same
batch, each jitted alone and timed after a warm-up: physics (the substeps of one frame), rendering
(both cameras), contours (both bodies, both cameras), ICP (the 4 contour pairs per world, the
checkpoint's iterations) and the network (``step_features``). Shares are of the parts' sum; beside
them the loop's own time per frame (the difference: the rest of the loop and what fusing changes).

    python benchmarks/bench_closed_loop.py --n 1024 4096 --out results.md     # GPU host
    python benchmarks/bench_closed_loop.py --n 8 --horizon 0.3                # CPU smoke run
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from prefail_jax.evaluation import closed_loop as cl
from prefail_jax.perception.features import frame_images, scenario_contours
from prefail_jax.perception.icp import icp
from prefail_jax.model.config import ModelConfig, RunConfig
from prefail_jax.model.network import init_variables
from prefail_jax.predictor import Checkpoint, init_stream, step_features
from prefail_jax.sim import SimConfig, Simulator, motion, sample_scenarios, world
from prefail_jax.sim.mjx_backend import physics_stepper, put_model, start_data
from prefail_jax.sim.motion import NEVER


def timed(fn, *args, reps: int = 3) -> float:
    """Seconds per call of ``fn(*args)`` after one warm-up call (compilation)."""
    jax.block_until_ready(fn(*args))
    t0 = time.perf_counter()
    for _ in range(reps):
        jax.block_until_ready(fn(*args))
    return (time.perf_counter() - t0) / reps


def frame_parts(sim_cfg: SimConfig, ckpt: Checkpoint, scn, reps: int) -> dict:
    """Seconds per frame of each part of the loop, on the reset states of ``scn``."""
    scn = jax.tree.map(jnp.asarray, scn)
    reset = world.reset_states(sim_cfg, scn)
    qpos, qvel = jnp.asarray(reset.qpos, jnp.float32), jnp.asarray(reset.qvel, jnp.float32)
    model = put_model(sim_cfg, "box")
    ph, size = sim_cfg.physics, ckpt.image_size
    times = jnp.broadcast_to(jnp.arange(ph.substeps) * ph.timestep, (scn.batch_size, ph.substeps))
    ctrl = jax.vmap(lambda s, t: motion.controls(s, t, NEVER, sim_cfg.estop, servo=sim_cfg.servo))(scn, times)
    data = start_data(sim_cfg, "box", qpos, qvel)
    physics = jax.jit(lambda d, u: physics_stepper(sim_cfg, "box", model, scn)(d, u))
    out = world.frame_outputs(sim_cfg, scn, qpos[:, None], qvel[:, None], 0)
    poses = tuple(jnp.asarray(getattr(out, k), jnp.float32) for k in ("object_pos", "object_quat", "carrier_pos",
                                                                      "carrier_quat"))  # (B, 1, ...)
    contours = jax.jit(lambda *p: scenario_contours(sim_cfg, scn, *p, ckpt.n_points, size))
    obj, car = contours(*poses)
    pairs = jnp.stack([obj[:, :, 0], car[:, :, 0]], 1).reshape(-1, ckpt.n_points, 2)  # (B * 4, N, 2)
    iters = int(ckpt.icp.get("iterations", 20))
    icp_fn = jax.jit(jax.vmap(lambda a, b: icp(a, b, iterations=iters).angle))
    stream = jax.vmap(lambda _: init_stream(ckpt.model, size, ckpt.n_points))(jnp.arange(scn.batch_size))
    feats = {k: jnp.zeros((scn.batch_size,) + b.shape[2:], b.dtype) for k, b in stream.buffers.items()}  # one frame
    net = jax.jit(jax.vmap(lambda s, f: step_features(ckpt.variables, s, f, ckpt.model)))
    return {"physics": timed(physics, data, ctrl, reps=reps),
            "rendering": timed(jax.jit(lambda *p: frame_images(sim_cfg, scn, p, size)), *poses, reps=reps),
            "contours": timed(contours, *poses, reps=reps),
            "ICP": timed(icp_fn, pairs, pairs + 0.5, reps=reps),
            "network": timed(net, stream, feats, reps=reps)}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--n", type=int, nargs="+", default=[1024, 4096])
    p.add_argument("--horizon", type=float, default=None, help="physics.horizon_s (default: the config's)")
    p.add_argument("--min-speed", type=float, default=0.5)
    p.add_argument("--reps", type=int, default=3, help="timed calls per part")
    p.add_argument("--out", default=None, help="markdown table, rewritten after every row")
    args = p.parse_args(argv)
    sim_cfg = SimConfig().with_families(["box"])
    if args.horizon is not None:
        sim_cfg = sim_cfg.with_overrides({"physics.horizon_s": args.horizon})
    model_cfg = ModelConfig()
    size = int(sim_cfg.visual.image_size)
    ckpt = Checkpoint(variables=init_variables(model_cfg, size, jax.random.key(0)), config=RunConfig(model=model_cfg),
                      image_size=size, icp={}, step=0, path=Path("."), n_points=64)
    sim = Simulator(sim_cfg, "mjx")
    device = jax.devices()[0].device_kind if jax.default_backend() != "cpu" else "cpu"
    lines = [f"Closed loop (speed policy, min speed {args.min_speed}) on MJX, {device}; model inputs "
             f"{', '.join(model_cfg.inputs)}; {sim.num_frames - 1} nominal frames\n",
             "| worlds | loop s | worlds/s | frames | loop ms/frame | physics | rendering | contours | ICP | network |",
             "|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|"]
    for n in args.n:
        scn = sample_scenarios(jax.random.key(n), sim_cfg, n)
        watcher = cl.PredictorWatcher(ckpt, sim)
        loop = lambda: cl.speed_loop(sim, scn, cl.LoopConfig(min_speed=args.min_speed), watcher)
        t0 = time.perf_counter()
        loop()
        compile_s = time.perf_counter() - t0
        t0 = time.perf_counter()
        out = loop()
        loop_s = time.perf_counter() - t0
        parts = frame_parts(sim_cfg, ckpt, scn, args.reps)
        total = sum(parts.values())
        frames = out.risk.shape[1] + 1
        shares = " | ".join(f"{parts[k] / total:.0%}" for k in ("physics", "rendering", "contours", "ICP", "network"))
        lines.append(f"| {n} | {loop_s:.2f} | {n / loop_s:.3g} | {frames} | {loop_s / frames * 1e3:.2f} | {shares} |")
        print(f"n={n}: first call {compile_s:.1f} s (compilation), parts ms/frame: "
              + ", ".join(f"{k} {v * 1e3:.2f}" for k, v in parts.items()), file=sys.stderr)
        if args.out:
            Path(args.out).write_text("\n".join(lines) + "\n")
    print("\n".join(lines))
    return 0


if __name__ == "__main__":
    sys.exit(main())
