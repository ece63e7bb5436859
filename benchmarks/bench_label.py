"""Labelling throughput end to end, and the cost of the t_stop search strategies.

Table 1: labelled trajectories per second for the whole pipeline (sample, simulate, search, write) on
each backend, after an untimed warm-up run of the same size (compilation). Table 2: for one batch,
sequential replay rounds, replays and simulated steps per labelled failure for bisection, K-ary and the
exhaustive sweep, with their agreement with the sweep's t_stop.

    python benchmarks/bench_label.py                                  # CPU: native only, small n
    python benchmarks/bench_label.py --n 4096 16384 --backends native mjx --json out.json   # GPU host
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time

import jax
import numpy as np

from prefail_jax.labeling import DatasetConfig, LabelConfig, Labeler, generate_dataset
from prefail_jax.labeling.pipeline import shard_scenarios
from prefail_jax.sim import Simulator
from prefail_jax.sim.native import default_threads


def end_to_end(sim: Simulator, n: int, strategy: str, k: int) -> dict:
    with tempfile.TemporaryDirectory() as tmp:
        for run, seed in (("warm", 1), ("timed", 2)):
            dcfg = DatasetConfig(num_trajectories=n, shard_size=n, seed=seed,
                                 box_fraction=sim.cfg.object.box_fraction)
            start = time.perf_counter()
            _, stats = generate_dataset(f"{tmp}/{run}", dcfg, LabelConfig(strategy=strategy, k=k),
                                        sim=sim, progress=False)
            wall = time.perf_counter() - start
    return {"trajectories": n, "wall_s": wall, "trajectories_per_s": n / wall,
            "simulate_s": stats["simulate_s"], "label_s": stats["label_s"], "rounds": stats["rounds"],
            "failure_rate": stats["failure_rate"]}


def strategies(sim: Simulator, n: int, k: int) -> list[dict]:
    scn = shard_scenarios(DatasetConfig(num_trajectories=n, shard_size=n, seed=3,
                                        box_fraction=sim.cfg.object.box_fraction), 0)
    rollout = sim.rollout(scn)
    rows, results = [], {}
    for strategy in ("sweep", "bisection", "kary"):
        Labeler(sim, LabelConfig(strategy=strategy, k=k)).label(scn.take(np.arange(min(n, 16))),
                                                                jax.tree.map(lambda x: x[:16], rollout))
        lab = Labeler(sim, LabelConfig(strategy=strategy, k=k))
        start = time.perf_counter()
        labels = lab.label(scn, rollout)
        wall = time.perf_counter() - start
        results[strategy] = labels
        failures = max(int(labels.failed.sum()), 1)
        rows.append({"strategy": strategy if strategy != "kary" else f"kary (K={k})",
                     "failures": int(labels.failed.sum()), "rounds": lab.stats["rounds"],
                     "replays_per_failure": lab.stats["replays"] / failures,
                     "steps_per_failure": lab.stats["replay_steps"] / failures, "wall_s": wall})
    sweep = results["sweep"]
    f = sweep.failed
    for row, strategy in zip(rows, ("sweep", "bisection", "kary")):
        row["agrees_with_sweep"] = float(np.mean(results[strategy].t_stop[f] == sweep.t_stop[f]))
        row["non_monotone"] = int((f & ~sweep.monotone).sum())
    return rows


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    accel = jax.default_backend() != "cpu"
    p.add_argument("--n", type=int, nargs="+", default=[4096, 16384] if accel else [256])
    p.add_argument("--backends", nargs="+", default=["native", "mjx"] if accel else ["native"])
    p.add_argument("--strategy", default="bisection", help="search used end to end")
    p.add_argument("--k", type=int, default=7)
    p.add_argument("--strategy-n", type=int, default=512 if accel else 96,
                   help="batch size of the strategy comparison")
    p.add_argument("--strategy-backend", default=None, help="default: mjx with an accelerator")
    p.add_argument("--json", default=None)
    args = p.parse_args(argv)

    e2e = []
    for backend in args.backends:
        sim = Simulator(backend=backend)
        for n in args.n:
            r = {"backend": backend if backend != "native" else f"native ({default_threads()} threads)",
                 **end_to_end(sim, n, args.strategy, args.k)}
            e2e.append(r)
            print(r, file=sys.stderr, flush=True)
    strat = strategies(Simulator(backend=args.strategy_backend), args.strategy_n, args.k)

    device = jax.devices()[0].device_kind if accel else "cpu"
    print(f"\nLabelling end to end ({args.strategy}) on {device}, {os.cpu_count()} host cores\n")
    print("| backend | trajectories | labelled traj/s | simulate s | search s | rounds | fail rate |")
    print("|---|---:|---:|---:|---:|---:|---:|")
    for r in e2e:
        print(f"| {r['backend']} | {r['trajectories']} | {r['trajectories_per_s']:,.1f} | "
              f"{r['simulate_s']:.1f} | {r['label_s']:.1f} | {r['rounds']} | {r['failure_rate']:.2f} |")
    print(f"\nt_stop search on {args.strategy_n} scenarios ({strat[0]['failures']} failures, "
          f"{strat[0]['non_monotone']} not monotone)\n")
    print("| strategy | sequential rounds | replays / failure | simulated steps / failure | wall s | "
          "t_stop = sweep's |")
    print("|---|---:|---:|---:|---:|---:|")
    for r in strat:
        print(f"| {r['strategy']} | {r['rounds']} | {r['replays_per_failure']:.1f} | "
              f"{r['steps_per_failure']:,.0f} | {r['wall_s']:.1f} | {r['agrees_with_sweep']:.2f} |")
    if args.json:
        with open(args.json, "w") as f:
            json.dump({"device": device, "end_to_end": e2e, "strategies": strat}, f, indent=2)
    return 0


if __name__ == "__main__":
    sys.exit(main())
