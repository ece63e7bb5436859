"""Backend parity at scale: the same scenarios on mjx and native; outcome agreement and t_fail gaps.

    python benchmarks/parity.py --n 512 [--families box cylinder ...]
"""

from __future__ import annotations

import argparse
import json
import sys

import jax
import numpy as np

from prefail_jax.sim import SimConfig, Simulator, sample_scenarios


def compare(native, mjx) -> dict:
    both_valid = np.asarray(native.valid) & np.asarray(mjx.valid)
    agree = (np.asarray(native.failed) == np.asarray(mjx.failed))[both_valid]
    both_fail = both_valid & np.asarray(native.failed) & np.asarray(mjx.failed)
    gap = np.abs(np.asarray(native.fail_frame) - np.asarray(mjx.fail_frame))[both_fail]
    return {"n": int(both_valid.size), "both_valid": int(both_valid.sum()),
            "outcome_agreement": float(agree.mean()) if agree.size else None,
            "native_fail_rate": float(np.asarray(native.failed).mean()),
            "mjx_fail_rate": float(np.asarray(mjx.failed).mean()),
            "median_tfail_gap": float(np.median(gap)) if gap.size else None,
            "p90_tfail_gap": float(np.percentile(gap, 90)) if gap.size else None}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__)
    p.add_argument("--n", type=int, default=512)
    p.add_argument("--families", nargs="+", default=None)
    p.add_argument("--seed", type=int, default=5)
    p.add_argument("--json", default=None)
    args = p.parse_args(argv)
    cfg = SimConfig().with_families(args.families) if args.families else SimConfig()
    scn = sample_scenarios(jax.random.key(args.seed), cfg, args.n)
    result = compare(Simulator(cfg, "native").rollout(scn), Simulator(cfg, "mjx").rollout(scn))
    print(json.dumps(result, indent=2))
    if args.json:
        with open(args.json, "w") as f:
            json.dump(result, f, indent=2)
    return 0


if __name__ == "__main__":
    sys.exit(main())
