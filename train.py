"""PREFAIL-JAX main job.

Until the network and training stages land (issue 5), ``python train.py`` runs the pipeline's first
stages on its default: it builds the labelled dataset if it is absent (``small`` preset with C MuJoCo
on a CPU, ``paper`` preset with MJX when an accelerator is present; resumable), adds the relative-motion
features if they are absent, and prints the dataset's counts. Both are kept under ``data/<preset>`` and
reused by later runs.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import jax

from prefail_jax.features import extract_features
from prefail_jax.labeling import LabelConfig, generate_dataset, load_dataset, preset
from prefail_jax.labeling.config import ConfigError
from prefail_jax.sim.config import _split_override


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    accel = jax.default_backend() != "cpu"
    p.add_argument("--preset", choices=("small", "paper"), default="paper" if accel else "small",
                   help="dataset preset (default: paper with an accelerator, small on CPU)")
    p.add_argument("--dataset", default=None, help="dataset directory (default data/<preset>)")
    p.add_argument("--backend", choices=("mjx", "native"), default=None,
                   help="simulator backend (default: mjx with an accelerator, native otherwise)")
    p.add_argument("--set", nargs="*", default=[], metavar="SECTION.FIELD=VALUE",
                   help="simulator config overrides for a new dataset")
    args = p.parse_args(argv)
    path = Path(args.dataset or f"data/{args.preset}")
    try:
        if not (path / "manifest.json").exists():
            dcfg = preset(args.preset, sim=dict(_split_override(o) for o in args.set))
            print(f"building dataset {path} ({args.preset} preset, {dcfg.num_trajectories} scenarios)",
                  file=sys.stderr)
            generate_dataset(path, dcfg, LabelConfig(), backend=args.backend)
        data = load_dataset(path)
        if not (data.path / "features" / "manifest.json").exists():
            extract_features(path)
    except (ConfigError, FileExistsError, ValueError) as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    print(json.dumps({"dataset": str(path), "counts": data.manifest["counts"],
                      "features": str(path / "features")}, indent=2))
    print("training arrives with issue 5; the dataset and its features are ready", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
