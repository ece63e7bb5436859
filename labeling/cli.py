"""``python -m prefail_jax.labeling``: sample, simulate, label and write a dataset."""

from __future__ import annotations

import argparse
import json
import sys

from prefail_jax.configkit import ConfigError, split_override
from prefail_jax.distributed import initialize_from_env
from prefail_jax.labeling.config import PRESETS, LabelConfig, preset
from prefail_jax.labeling.curves import CURVES
from prefail_jax.labeling.pipeline import generate_dataset
from prefail_jax.labeling.search import STRATEGIES
from prefail_jax.sim.simulator import BACKENDS


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m prefail_jax.labeling", description=__doc__)
    p.add_argument("--out", required=True, help="dataset directory to create (must not exist)")
    p.add_argument("--preset", choices=sorted(PRESETS), default="small",
                   help="paper: ~540 boxes + ~5,240 diverse shapes; small: 384 for a CPU run")
    p.add_argument("--n", type=int, default=None, help="number of scenarios (default: the preset's)")
    p.add_argument("--box-fraction", type=float, default=None, help="share of box scenarios")
    p.add_argument("--seed", type=int, default=None)
    p.add_argument("--shard-size", type=int, default=None, help="scenarios per resumable shard")
    p.add_argument("--backend", choices=BACKENDS, default=None,
                   help="mjx or native (default: mjx with an accelerator, native otherwise)")
    p.add_argument("--threads", type=int, default=None, help="native threads (default: all cores)")
    p.add_argument("--strategy", choices=STRATEGIES, default="bisection", help="t_stop search")
    p.add_argument("--k", type=int, default=7, help="candidates per round for --strategy kary")
    p.add_argument("--depth", type=int, default=None,
                   help="bisection: levels of the bisection tree a round, the same labels in fewer rounds "
                        "(default: 2 on the device labeller, 1 for the host search)")
    p.add_argument("--curve", choices=CURVES, default="hermite", help="risk interpolation")
    p.add_argument("--set", nargs="*", default=[], metavar="SECTION.FIELD=VALUE",
                   help="simulator config overrides, e.g. physics.horizon_s=4")
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    initialize_from_env()  # a multi-host launch: every process labels its own shards
    try:
        fields = {"num_trajectories": args.n, "box_fraction": args.box_fraction, "seed": args.seed,
                  "shard_size": args.shard_size}
        fields = {k: v for k, v in fields.items() if v is not None}
        dcfg = preset(args.preset, **fields, sim=dict(split_override(o) for o in args.set))
        lcfg = LabelConfig(strategy=args.strategy, k=args.k, depth=args.depth, curve=args.curve)
        data, stats = generate_dataset(args.out, dcfg, lcfg, backend=args.backend, nthread=args.threads)
    except (ConfigError, FileExistsError, ValueError) as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    if data is None:  # another host joins the shards
        print(json.dumps({"out": args.out, "process": "worker", **stats}, indent=2))
        return 0
    print(json.dumps({"out": str(data.path), "counts": data.manifest["counts"], **stats}, indent=2))
    return 0
