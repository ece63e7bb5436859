"""PREFAIL-JAX main job.

Until the labelling and training stages land (issues 3-5), ``python train.py`` runs the first stage of
the pipeline on its default: it samples a batch of randomized lift-and-place scenarios, simulates them
(MJX with an accelerator, C MuJoCo otherwise), prints the summary and saves the batch under
``runs/<name>/sim``.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

from prefail_jax.sim.cli import main as sim_main


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--n", type=int, default=256, help="scenarios to simulate (default 256)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--backend", choices=("mjx", "native"), default=None)
    p.add_argument("--run-dir", default=None, help="output directory (default runs/<timestamp>)")
    p.add_argument("--set", nargs="*", default=[], metavar="SECTION.FIELD=VALUE",
                   help="simulator config overrides")
    args = p.parse_args(argv)
    run_dir = Path(args.run_dir or f"runs/{time.strftime('%Y%m%d-%H%M%S')}")
    sim_args = ["--n", str(args.n), "--seed", str(args.seed), "--out", str(run_dir / "sim")]
    if args.backend:
        sim_args += ["--backend", args.backend]
    if args.set:
        sim_args += ["--set", *args.set]
    code = sim_main(sim_args)
    if code == 0:
        print(f"batch written to {run_dir / 'sim'}", file=sys.stderr)
    return code


if __name__ == "__main__":
    sys.exit(main())
