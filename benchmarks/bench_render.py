"""Renderer throughput: frames per second (one frame = both cameras, RGB + masks) of the jitted batch
renderer on sampled scenarios and simulated poses, against MuJoCo's own renderer (``mujoco.Renderer``,
both cameras, RGB) on the same frames when a GL backend works. Every timed call follows a warm-up.

    python benchmarks/bench_render.py                       # CPU, 64x64
    python benchmarks/bench_render.py --batch 64 256 --size 64 128
"""

from __future__ import annotations

import argparse
import os
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np

from prefail_jax.perception.camera import scenario_cameras
from prefail_jax.perception.render import render_rollout, render_scene
from prefail_jax.sim import SimConfig, Simulator, sample_scenarios


def mujoco_fps(cfg, scn, rollout, size, frames) -> float | None:
    """Frames per second of mujoco.Renderer drawing both cameras (None without a GL backend)."""
    os.environ.setdefault("MUJOCO_GL", "egl")
    try:
        import mujoco

        from prefail_jax.sim import compile_scene, world
        info = compile_scene(cfg, cfg.object.families[int(scn.bucket[0])])
        model = world.world_model(info, jax.tree.map(np.asarray, scn), cfg, 0)
        data = mujoco.MjData(model)
        renderer = mujoco.Renderer(model, size, size)
    except Exception as err:  # no GL: report and skip the comparison
        print(f"mujoco.Renderer unavailable ({err}); comparison skipped", file=sys.stderr)
        return None
    qpos = np.asarray(rollout.qpos)[0]
    start = time.perf_counter()
    for t in range(frames):
        data.qpos[:] = qpos[t % qpos.shape[0]]
        mujoco.mj_forward(model, data)
        for cam in ("top", "side"):
            renderer.update_scene(data, camera=cam)
            renderer.render()
    renderer.close()
    return frames / (time.perf_counter() - start)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--batch", type=int, nargs="+", default=[16], help="trajectories per call")
    p.add_argument("--frames", type=int, default=150, help="frames per trajectory")
    p.add_argument("--size", type=int, nargs="+", default=[64])
    args = p.parse_args(argv)
    cfg = SimConfig()
    n = max(args.batch)
    scn = sample_scenarios(jax.random.key(0), cfg, n)
    rollout = Simulator(cfg, "native").rollout(scn)
    t = min(args.frames, rollout.object_pos.shape[1])
    poses = [jnp.asarray(np.asarray(getattr(rollout, k))[:, :t]) for k in
             ("object_pos", "object_quat", "carrier_pos", "carrier_quat")]
    rows = []
    for size in args.size:
        ref = mujoco_fps(cfg, scn, rollout, size, 200)
        for batch in args.batch:
            sub = scn.take(np.arange(batch))
            fn = jax.jit(render_rollout)
            inputs = (render_scene(cfg, sub), scenario_cameras(cfg, sub, size), *[x[:batch] for x in poses])
            jax.block_until_ready(fn(*inputs))
            start = time.perf_counter()
            jax.block_until_ready(fn(*inputs))
            fps = batch * t / (time.perf_counter() - start)
            rows.append((size, batch, fps, ref))
            print(rows[-1], file=sys.stderr, flush=True)
    device = jax.devices()[0].device_kind if jax.default_backend() != "cpu" else "cpu"
    print(f"\nrenderer on {device}: frames/s (a frame = top + side camera), {t} frames per trajectory\n")
    print("| size | trajectories per call | prefail_jax frames/s | mujoco.Renderer frames/s (1 thread) | ratio |")
    print("|---:|---:|---:|---:|---:|")
    for size, batch, fps, ref in rows:
        r = f"{ref:,.0f}" if ref else "n/a"
        ratio = f"{fps / ref:.1f}" if ref else "n/a"
        print(f"| {size} | {batch} | {fps:,.0f} | {r} | {ratio} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
