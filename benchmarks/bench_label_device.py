"""The jitted device labeller (MJX) against the native host-driven labeller, in one run.

For each size n: the same scenarios (``shard_scenarios`` of a dataset config of n) labelled by the
native backend (C MuJoCo threads, host bisection) and by ``Labeler`` on MJX with the device labeller
(one jitted loop per shape bucket). Each size gets its own labeller, sized by its largest bucket,
compiled first (in parallel, timed apart); then it runs once (compiled). Printed: labelled trajectories/s (simulation and
search, not the dataset writing), the ratio to native, compile seconds per bucket (run the script
twice: the second process reads them from the persistent compilation cache), lane use, and how often
the two backends agree on the outcome and, where both fail at the same frame, on t_stop.

    python benchmarks/bench_label_device.py --n 4096 16384 --out results.md     # GPU host
    python benchmarks/bench_label_device.py --n 8 --lanes 8 --horizon 1.0       # CPU smoke run
    python benchmarks/bench_label_device.py --n 16384 --strategy kary --k 3      # K replays a failure a round
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time

import jax
import numpy as np

from prefail_jax.labeling import DatasetConfig, LabelConfig, Labeler
from prefail_jax.labeling.pipeline import shard_scenarios
from prefail_jax.sim import Simulator
from prefail_jax.sim.native import default_threads


def scenarios(n: int, seed: int, sim_overrides: dict):
    dcfg = DatasetConfig(num_trajectories=n, shard_size=n, seed=seed, sim=sim_overrides)
    return dcfg.sim_config(), shard_scenarios(dcfg, 0)


def per_s(rate: float) -> str:
    """A rate for the table: whole numbers from 10 on, two significant digits below (MJX on a CPU labels
    well under one trajectory a second, which a whole-number format printed as 0)."""
    return f"{rate:,.0f}" if rate >= 10 else f"{rate:.2g}"


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--n", type=int, nargs="+", default=[4096, 16384])
    p.add_argument("--lanes", type=int, default=4096)
    p.add_argument("--strategy", choices=("bisection", "kary"), default="bisection",
                   help="t_stop search of both labellers (kary: --k replays per failure per round)")
    p.add_argument("--k", type=int, default=3, help="candidate stop frames per failure per K-ary round")
    p.add_argument("--horizon", type=float, default=None, help="physics.horizon_s override (smoke runs)")
    p.add_argument("--skip-native", action="store_true")
    p.add_argument("--out", default=None, help="markdown table, rewritten after every row")
    args = p.parse_args(argv)
    label = LabelConfig(lanes=args.lanes, strategy=args.strategy, k=args.k)  # checked here, before any work
    overrides = {} if args.horizon is None else {"physics.horizon_s": args.horizon}
    cfg, _ = scenarios(max(args.n), 0, overrides)
    mjx_sim = Simulator(cfg, "mjx")
    rows, lines, compiled = [], [], {}
    device = jax.devices()[0].device_kind if jax.default_backend() != "cpu" else "cpu"

    def report():
        search = "bisection" if args.strategy == "bisection" else f"K-ary search, K = {args.k}"
        lines[:] = [f"Labelling on {device} ({os.cpu_count()} host cores), {search}; device labeller of at "
                    f"most {args.lanes} lanes, one per size, sized by its largest bucket\n",
                    "| n | backend | labelled traj/s | ratio to native | fail rate | rounds | worlds per call | "
                    "lane use | outcome agrees | t_stop equal where t_fail equal |",
                    "|---:|---|---:|---:|---:|---:|---:|---:|---:|---:|"]
        lines.extend(r["line"] for r in rows)
        for n, (wall, per_bucket) in compiled.items():
            lines.append(f"\nn = {n}: compile of every bucket {wall:.0f} s in parallel threads (cold unless the "
                         "cache held them); per bucket: " + ", ".join(f"{f} {t:.0f}" for f, t in per_bucket.items()))
        text = "\n".join(lines)
        if args.out:
            with open(args.out, "w") as f:
                f.write(text + "\n")
        return text

    for n in args.n:
        _, scn = scenarios(n, 1, overrides)
        lab = Labeler(mjx_sim, label)  # its own call size: this n's largest bucket
        t0 = time.perf_counter()
        per_bucket = lab.prepare(scn)
        compiled[n] = (time.perf_counter() - t0, per_bucket)
        print(report(), file=sys.stderr, flush=True)
        native = None
        if not args.skip_native:
            nat = Labeler(Simulator(cfg, "native"), label)  # the same search on the host
            t0 = time.perf_counter()
            _, native = nat.label_scenarios(scn)
            nat_rate = n / (time.perf_counter() - t0)
            rows.append({"n": n, "backend": "native", "rate": nat_rate, "line":
                         f"| {n} | native ({default_threads()} threads) | {per_s(nat_rate)} | 1.0 | "
                         f"{native.failed.mean():.2f} | {nat.stats['rounds']} | - | - | - | - |"})
            print(report(), file=sys.stderr, flush=True)
        t0 = time.perf_counter()
        _, dev = lab.label_scenarios(scn)
        rate = n / (time.perf_counter() - t0)
        agree = teq = "-"
        if native is not None:
            agree = f"{np.mean(dev.failed == native.failed):.3f}"
            same = dev.failed & native.failed & (dev.t_fail == native.t_fail)
            teq = f"{np.mean(dev.t_stop[same] == native.t_stop[same]):.3f} ({same.sum()})" if same.any() else "-"
        ratio = f"{rate / rows[-1]['rate']:.1f}" if native is not None else "-"
        use = lab.stats.get("lane_use", float("nan"))
        rows.append({"n": n, "backend": "mjx device", "rate": rate, "replays": lab.stats["replays"],
                     "worlds": lab.device_labeler.worlds,
                     "line": f"| {n} | mjx, device labeller | {per_s(rate)} | {ratio} | {dev.failed.mean():.2f} | "
                             f"{lab.stats['last_rounds']} | {lab.device_labeler.worlds} | {use:.2f} | {agree} | {teq} |"})
        print(report(), file=sys.stderr, flush=True)
    print(report())
    if args.out:
        with open(os.path.splitext(args.out)[0] + ".json", "w") as f:
            json.dump({"device": device, "strategy": args.strategy, "k": args.k,
                       "rows": [{k: v for k, v in r.items() if k != "line"} for r in rows],
                       "compile_s": {str(n): c for n, c in compiled.items()}}, f, indent=2)
    return 0


if __name__ == "__main__":
    sys.exit(main())
