"""Simulator throughput: native (C MuJoCo, 1 thread and all threads) vs mjx at several world counts.

Prints one Markdown table with steps/s, rollouts/s and the ratio to native on all threads, all measured
in this run on this host. Every timed call follows an untimed warm-up of the same shape (compilation).

    python benchmarks/bench_sim.py                      # defaults: box bucket, 5 s rollouts
    python benchmarks/bench_sim.py --mjx-worlds 1024 4096 16384 --native-worlds 1024 --json out.json

Steps are physics steps (1.96 ms each by default) per world; a rollout is one full horizon.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time

import jax
import numpy as np

from prefail_jax.sim import SimConfig, Simulator, sample_scenarios
from prefail_jax.sim.native import default_threads


def measure(sim: Simulator, cfg: SimConfig, n: int, seed: int) -> dict:
    warm = sample_scenarios(jax.random.key(seed + 1000), cfg, n)
    sim.rollout(warm)
    scn = sample_scenarios(jax.random.key(seed), cfg, n)
    sim.stats.update(steps=0, seconds=0.0)
    start = time.perf_counter()
    rollout = sim.rollout(scn)
    wall = time.perf_counter() - start
    return {"steps_per_s": sim.stats["steps"] / sim.stats["seconds"], "rollouts_per_s": n / wall,
            "fail_rate": float(np.asarray(rollout.failed).mean()),
            "valid_rate": float(np.asarray(rollout.valid).mean())}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--families", nargs="+", default=["box"], help="shape buckets to sample")
    p.add_argument("--native-worlds", type=int, default=256)
    p.add_argument("--native-single-worlds", type=int, default=32)
    p.add_argument("--mjx-worlds", type=int, nargs="*", default=[1024, 4096, 16384])
    p.add_argument("--unroll", type=int, nargs="+", default=[1])
    p.add_argument("--set", nargs="*", default=[], help="config overrides section.field=value")
    p.add_argument("--json", default=None, help="also write the rows as JSON here")
    args = p.parse_args(argv)

    cfg = SimConfig().with_families(args.families).with_overrides(args.set)
    rows = []
    threads = default_threads()
    for label, nthread, n in (("native 1 thread", 1, args.native_single_worlds),
                              (f"native {threads} threads", threads, args.native_worlds)):
        r = measure(Simulator(cfg, "native", nthread=nthread), cfg, n, seed=1)
        rows.append({"backend": label, "worlds": n, **r})
        print(rows[-1], file=sys.stderr, flush=True)
    if jax.default_backend() != "cpu" or os.environ.get("BENCH_MJX_ON_CPU"):
        for unroll in args.unroll:
            sim = Simulator(cfg, "mjx", unroll=unroll)
            for n in args.mjx_worlds:
                r = measure(sim, cfg, n, seed=2)
                rows.append({"backend": f"mjx (unroll {unroll})", "worlds": n, **r})
                print(rows[-1], file=sys.stderr, flush=True)
    else:
        print("no accelerator: mjx rows skipped (set BENCH_MJX_ON_CPU=1 to force)", file=sys.stderr)

    base = rows[1]["steps_per_s"]
    device = jax.devices()[0].device_kind if jax.default_backend() != "cpu" else "cpu"
    print(f"\nSimulator throughput on {device}, {os.cpu_count()} host cores, families {args.families}, "
          f"step {cfg.physics.timestep * 1e3:.2f} ms, {cfg.physics.num_frames} frames per rollout\n")
    print("| backend | worlds | steps/s | rollouts/s | ratio to native all threads | fail rate |")
    print("|---|---:|---:|---:|---:|---:|")
    for r in rows:
        print(f"| {r['backend']} | {r['worlds']} | {r['steps_per_s']:,.0f} | {r['rollouts_per_s']:,.1f} | "
              f"{r['steps_per_s'] / base:.2f} | {r['fail_rate']:.2f} |")
    if args.json:
        with open(args.json, "w") as f:
            json.dump({"device": device, "config": cfg.to_dict(), "rows": rows}, f, indent=2)
    return 0


if __name__ == "__main__":
    sys.exit(main())
