"""``python -m prefail_jax.sim``: sample, simulate and save a batch of scenarios."""

from __future__ import annotations

import argparse
import json
import sys
import time

import jax
from tqdm import tqdm

from prefail_jax.sim.config import ConfigError, SimConfig
from prefail_jax.sim.scenario import sample_scenarios
from prefail_jax.sim.simulator import BACKENDS, Simulator
from prefail_jax.sim.storage import save_batch, summarize


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m prefail_jax.sim", description=__doc__)
    p.add_argument("--n", type=int, default=256, help="number of scenarios (default 256)")
    p.add_argument("--out", default=None, help="directory to write the batch to (must not exist)")
    p.add_argument("--seed", type=int, default=0, help="PRNG seed of the scenario sampler")
    p.add_argument("--backend", choices=BACKENDS, default=None,
                   help="mjx or native (default: mjx with an accelerator, native otherwise)")
    p.add_argument("--threads", type=int, default=None, help="native threads (default: all cores)")
    p.add_argument("--config", default=None, help="JSON file with config sections to override")
    p.add_argument("--set", nargs="*", default=[], metavar="SECTION.FIELD=VALUE",
                   help="config overrides, e.g. physics.horizon_s=3 object.families='[\"box\"]'")
    return p


def load_config(config_file: str | None, overrides: list[str]) -> SimConfig:
    cfg = SimConfig()
    if config_file:
        with open(config_file) as f:
            cfg = SimConfig.from_dict(json.load(f))
    return cfg.with_overrides(overrides) if overrides else cfg


def run(args: argparse.Namespace) -> dict:
    if args.n < 1:
        raise ConfigError(f"--n must be at least 1, got {args.n}")
    cfg = load_config(args.config, args.set)
    scenarios = sample_scenarios(jax.random.key(args.seed), cfg, args.n)
    sim = Simulator(cfg, args.backend, nthread=args.threads)
    start = time.perf_counter()
    with tqdm(total=args.n, unit="rollout", desc=f"simulating ({sim.backend})") as bar:
        rollout = sim.rollout(scenarios, progress=bar.update)
    wall = time.perf_counter() - start
    summary = summarize(rollout, sim.stats["steps"] / max(sim.stats["seconds"], 1e-9))
    summary.update(backend=sim.backend, wall_seconds=wall, rollouts_per_second=args.n / wall)
    if args.out:
        save_batch(args.out, cfg, scenarios, rollout, {"seed": args.seed, "backend": sim.backend})
        summary["out"] = args.out
    return summary


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        summary = run(args)
    except (ConfigError, FileExistsError, ValueError) as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    print(json.dumps(summary, indent=2))
    return 0
