"""Cheaper physics steps against the labels they give: the Newton solver's iteration caps (issue 14).

The device labeller's rate is bound by its work (a lane-frame costs the same busy or idle:
``benchmarks/results/gpu_h100_2026-12-22c.md``), so 1,000 labelled trajectories/s needs a cheaper step per
world. A step can not get fewer substeps (``physics.substeps`` keeps a step within 1-2 ms at 30 Hz), but its
solver can run fewer iterations. For each variant of ``physics.solver_iterations`` / ``ls_iterations`` this
labels the same scenarios with the native backend (C MuJoCo, the reference physics) and compares them with
the default's labels: outcome agreement, t_fail equal, t_stop equal where t_fail is, and the native
labelling time as a ratio to the default's; ``--mjx-worlds N`` adds the MJX rollout time of N worlds per
variant (after its compile), as a ratio too.

    python benchmarks/solver_levers.py --n 1024 --out benchmarks/results/solver_levers_cpu.md
    python benchmarks/solver_levers.py --n 1024 --mjx-worlds 64 --horizon 1.0 --mjx-families box   # CPU MJX ratios
    python benchmarks/solver_levers.py --n 16384 --mjx-worlds 16384     # GPU host: the MJX ratios that count
    python benchmarks/solver_levers.py --n 4096 --mjx-worlds 16384 --mjx-families cylinder --caps 4/6 20/20 10/10
"""

from __future__ import annotations

import argparse
import sys
import time

import jax
import numpy as np

from bench_label_device import agreement, cap_overrides, scenarios
from prefail_jax.labeling import LabelConfig, Labeler
from prefail_jax.sim import Simulator, sample_scenarios

VARIANTS = ("4/6", "3/6", "2/6", "4/3", "2/3", "20/20")  # Newton / line-search caps; 4/6 the default, 20/20 converged


def native_labels(cfg, scn):
    """(labels, seconds) of the native labeller (host bisection) on ``scn``."""
    t0 = time.perf_counter()
    _, labels = Labeler(Simulator(cfg, "native"), LabelConfig()).label_scenarios(scn)
    return labels, time.perf_counter() - t0


def mjx_seconds(cfg, worlds: int, seed: int) -> float:
    """Seconds of one MJX rollout of ``worlds`` scenarios of ``cfg``, after a first call that compiles."""
    sim = Simulator(cfg, "mjx")
    scn = sample_scenarios(jax.random.key(seed), cfg, worlds)
    sim.rollout(scn)
    t0 = time.perf_counter()
    sim.rollout(scn)
    return time.perf_counter() - t0


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--n", type=int, default=1024, help="scenarios labelled per variant (a dataset shard's draw)")
    p.add_argument("--mjx-worlds", type=int, default=0, help="also time an MJX rollout of this many worlds")
    p.add_argument("--horizon", type=float, default=None, help="physics.horizon_s of the MJX timing (CPU: short)")
    p.add_argument("--mjx-families", nargs="+", default=None,
                   help="shape buckets of the MJX timing (CPU: box alone, one compile a variant)")
    p.add_argument("--caps", nargs="+", default=list(VARIANTS), metavar="S/L",
                   help="Newton / line-search caps a row, the first the reference the others are compared with "
                        "(default: %(default)s)")
    p.add_argument("--out", default=None, help="markdown table, rewritten after every row")
    args = p.parse_args(argv)
    if args.n < 1 or args.mjx_worlds < 0:
        p.error("--n must be at least 1 and --mjx-worlds not negative")
    try:
        variants = [cap_overrides(c) for c in args.caps]
    except ValueError as e:
        p.error(str(e))
    lines = ["| solver_iterations | ls_iterations | native labelling time ratio | MJX rollout time ratio | "
             "fail rate | outcome agrees | t_fail equal | t_stop equal where t_fail equal |",
             "|---:|---:|---:|---:|---:|---:|---:|---:|"]
    ref = base_s = base_mjx = None
    base, scn = scenarios(args.n, 0, {})  # the caps change the physics, not the scenarios: sampled once
    native_labels(base.with_overrides(variants[0]), scn)  # warm-up: the first labelling also compiles the host's jitted
    # sampling and motion (the same for every variant): the first row took 3.6x its repeat (256 scenarios, 2-core CPU)
    for overrides in variants:
        cfg = base.with_overrides(overrides)
        labels, seconds = native_labels(cfg, scn)
        mjx_s = None
        if args.mjx_worlds:
            mjx_cfg = cfg if args.horizon is None else cfg.with_overrides({"physics.horizon_s": args.horizon})
            mjx_cfg = mjx_cfg.with_families(args.mjx_families) if args.mjx_families else mjx_cfg
            mjx_s = mjx_seconds(mjx_cfg, args.mjx_worlds, 1)
        if ref is None:
            ref, base_s, base_mjx = labels, seconds, mjx_s
        agree, teq = agreement(labels, ref)
        tfail = np.mean(labels.t_fail == ref.t_fail)
        mjx_ratio = f"{mjx_s / base_mjx:.2f}" if mjx_s is not None else "-"
        lines.append(f"| {cfg.physics.solver_iterations} | {cfg.physics.ls_iterations} | {seconds / base_s:.2f} | "
                     f"{mjx_ratio} | {labels.failed.mean():.3f} | {agree} | {tfail:.3f} | {teq} |")
        text = "\n".join(lines)
        print(text, file=sys.stderr, flush=True)
        if args.out:
            with open(args.out, "w") as f:
                f.write(f"Native labels of {args.n} scenarios per variant against the first row's"
                        + (f"; MJX rollout of {args.mjx_worlds} worlds ({' '.join(args.mjx_families or ['all'])} "
                           f"buckets, horizon {args.horizon or 'default'} s)" if args.mjx_worlds else "") + "\n\n"
                        + text + "\n")
    print("\n".join(lines))
    return 0


if __name__ == "__main__":
    sys.exit(main())
