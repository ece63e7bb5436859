"""How close ingested recordings come to the simulation (issue 17): a small simulated dataset, its
test recording (``prefail_jax.ingest.recording``) in the three formats, each ingested, and the median
absolute difference of every feature column from the features computed from the simulator's poses; with
``--references origin centroid`` both ways of taking the relative motion's translation
(``perception.relative_motion.REFERENCES``), side by side in one table, and the share of steps the slip
detector flags (median over episodes; in simulation it is the true slip that counts).

    python benchmarks/ingest_tolerance.py --n 8 --size 192 --out runs/ingest_tolerance
    python benchmarks/ingest_tolerance.py --n 8 --size 192 --formats folder --references origin centroid
"""

from __future__ import annotations

import argparse
import shutil
import sys
from pathlib import Path

import numpy as np

from prefail_jax.ingest import TEST_TOPICS, IngestConfig, ingest, read_folder, read_lerobot, read_rosbag
from prefail_jax.ingest.recording import RecordingConfig, write_test_recording
from prefail_jax.labeling import DatasetConfig, LabelConfig, generate_dataset, load_dataset
from prefail_jax.perception.features import extract_features, load_features
from prefail_jax.perception.relative_motion import DEFAULT_REFERENCE, REFERENCES

COLUMNS = {"motion": ["top angle", "top tu", "top tv", "side angle", "side tu", "side tv"],
           "rel_pose": [f"{cam} {k}" for cam in ("top", "side") for k in ("u", "v", "margin", "cos", "sin")]}
FORMATS = ("folder", "bags", "lerobot")


def readers(rec: Path, formats) -> dict:
    """The test recording's episodes in each of ``formats`` (fresh iterators)."""
    make = {"folder": lambda: read_folder(rec / "folder"),
            "bags": lambda: read_rosbag(sorted((rec / "bags").glob("episode_*")), TEST_TOPICS),
            "lerobot": lambda: read_lerobot(rec / "lerobot")}
    return {f: make[f]() for f in formats}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--n", type=int, default=8)
    p.add_argument("--size", type=int, default=192, help="camera resolution of the recording")
    p.add_argument("--seed", type=int, default=3)
    p.add_argument("--formats", nargs="+", choices=FORMATS, default=list(FORMATS))
    p.add_argument("--references", nargs="+", choices=REFERENCES, default=[DEFAULT_REFERENCE])
    p.add_argument("--out", default="runs/ingest_tolerance")
    args = p.parse_args(argv)
    out = Path(args.out)
    shutil.rmtree(out, ignore_errors=True)
    cfg = DatasetConfig(num_trajectories=args.n, box_fraction=0.5, seed=args.seed, shard_size=args.n,
                        sim={"physics.horizon_s": 3.0})
    generate_dataset(out / "sim", cfg, LabelConfig(), backend="native", progress=False)
    sim = load_dataset(out / "sim")
    rec = write_test_recording(sim, out / "rec", cfg=RecordingConfig(size=args.size))
    ref, got, slip = {}, {}, {}
    for reference in args.references:
        extract_features(sim, images=False, progress=False, overwrite=True, reference=reference)
        ref[reference] = {k: np.asarray(v) for k, v in load_features(sim).items()}
        slip[(reference, "simulation")] = float(np.median(
            [ref[reference]["slip_bound"][sim.offsets[i + 1] - 1, 3] for i in range(len(sim))]))
        for fmt, episodes in readers(rec, args.formats).items():
            summary = ingest(episodes, out / f"{fmt}_{reference}", IngestConfig(reference=reference), progress=False)
            got[(reference, fmt)] = load_features(load_dataset(out / f"{fmt}_{reference}"))
            slip[(reference, fmt)] = summary["slip_share_median"]
    keys = list(got)
    lines = [f"Ingested test recording ({args.n} episodes, {int(sim.trajectories['failed'].sum())} failures, "
             f"{args.size} px cameras) against the simulation's features: median |difference| per column "
             "(format, reference of the motion's translation)\n",
             "| feature | " + " | ".join(f"{f}, {r}" for r, f in keys) + " |", "|---|" + "---:|" * len(keys)]
    for name, cols in COLUMNS.items():
        for k, col in enumerate(cols):
            lines.append(f"| {name} {col} | " + " | ".join(
                f"{np.median(np.abs(got[key][name][:, k] - ref[key[0]][name][:, k])):.3f}" for key in keys) + " |")
    lines.append("| slip_share_median (simulation: " + ", ".join(
        f"{r} {slip[(r, 'simulation')]:.2f}" for r in args.references) + ") | "
        + " | ".join(f"{slip[key]:.2f}" for key in keys) + " |")
    text = "\n".join(lines)
    (out / "tolerance.md").write_text(text + "\n")
    print(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
