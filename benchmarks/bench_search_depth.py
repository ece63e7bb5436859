"""The host-driven t_stop search at 1, 2 and 3 bisection levels a round (native backend, issue 14).

Levels a round give bisection's t_stop in fewer rounds for more replays (``LabelConfig.depth``). On the
device labeller a round's latency is the cost, so 2 levels pay there (benchmarks/results/
gpu_h200_2026-12-22b.md); on the host the replays' work is, which this prints: the search of one batch
of nominal rollouts (simulated once, outside the timing), each depth run ``--repeats`` times interleaved,
the best time kept, the ratio to one level measured in the same run, and a check that t_stop is the same.

    python benchmarks/bench_search_depth.py --n 1024 --repeats 4
"""

from __future__ import annotations

import argparse
import sys
import time

import numpy as np

from prefail_jax.labeling import DatasetConfig, LabelConfig, Labeler
from prefail_jax.labeling.pipeline import shard_scenarios
from prefail_jax.sim import Simulator
from prefail_jax.sim.native import default_threads


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--n", type=int, default=1024, help="scenarios (default config)")
    p.add_argument("--depths", type=int, nargs="+", default=[1, 2, 3])
    p.add_argument("--repeats", type=int, default=4)
    p.add_argument("--seed", type=int, default=1)
    args = p.parse_args(argv)
    dcfg = DatasetConfig(num_trajectories=args.n, shard_size=args.n, seed=args.seed)
    scn = shard_scenarios(dcfg, 0)
    sim = Simulator(dcfg.sim_config(), "native")
    rollout, _ = Labeler(sim, LabelConfig(depth=1)).label_scenarios(scn)  # the rollouts searched, and a warm-up
    best, stats, t_stop = {}, {}, {}
    for _ in range(args.repeats):
        for d in args.depths:
            lab = Labeler(sim, LabelConfig(depth=d))
            t0 = time.perf_counter()
            labels = lab.label(scn, rollout)
            best[d] = min(best.get(d, np.inf), time.perf_counter() - t0)
            stats[d], t_stop[d] = lab.stats, labels.t_stop
    ref = args.depths[0]
    print(f"Host search (native, {default_threads()} threads), {args.n} scenarios, "
          f"{int((rollout.fail_frame >= 0).sum())} failures; best of {args.repeats}\n")
    print(f"| levels a round | rounds | replays | search s | ratio to {ref} level(s) | t_stop equal |")
    print("|---:|---:|---:|---:|---:|---|")
    for d in args.depths:
        same = "yes" if np.array_equal(t_stop[d], t_stop[ref]) else "NO"
        print(f"| {d} | {stats[d]['rounds']} | {stats[d]['replays']:,} | {best[d]:.2f} | "
              f"{best[d] / best[ref]:.2f} | {same} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
