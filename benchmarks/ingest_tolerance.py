"""How close ingested recordings come to the simulation (issue 17): a small simulated dataset, its
test recording (``prefail_jax.ingest.recording``) in the three formats, each ingested, and the median
absolute difference of every feature column from the features computed from the simulator's poses.

    python benchmarks/ingest_tolerance.py --n 8 --size 192 --out runs/ingest_tolerance
"""

from __future__ import annotations

import argparse
import shutil
import sys
from pathlib import Path

import numpy as np

from prefail_jax.ingest import TEST_TOPICS, ingest, read_folder, read_lerobot, read_rosbag
from prefail_jax.ingest.recording import RecordingConfig, write_test_recording
from prefail_jax.labeling import DatasetConfig, LabelConfig, generate_dataset, load_dataset
from prefail_jax.perception.features import extract_features, load_features

COLUMNS = {"motion": ["top angle", "top tu", "top tv", "side angle", "side tu", "side tv"],
           "rel_pose": [f"{cam} {k}" for cam in ("top", "side") for k in ("u", "v", "margin", "cos", "sin")]}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--n", type=int, default=8)
    p.add_argument("--size", type=int, default=192, help="camera resolution of the recording")
    p.add_argument("--seed", type=int, default=3)
    p.add_argument("--out", default="runs/ingest_tolerance")
    args = p.parse_args(argv)
    out = Path(args.out)
    shutil.rmtree(out, ignore_errors=True)
    cfg = DatasetConfig(num_trajectories=args.n, box_fraction=0.5, seed=args.seed, shard_size=args.n,
                        sim={"physics.horizon_s": 3.0})
    generate_dataset(out / "sim", cfg, LabelConfig(), backend="native", progress=False)
    extract_features(out / "sim", images=False, progress=False)
    sim = load_dataset(out / "sim")
    ref = load_features(sim)
    rec = write_test_recording(sim, out / "rec", cfg=RecordingConfig(size=args.size))
    readers = {"folder": read_folder(rec / "folder"), "bags": read_rosbag(sorted((rec / "bags").glob("episode_*")),
                                                                           TEST_TOPICS),
               "lerobot": read_lerobot(rec / "lerobot")}
    lines = [f"Ingested test recording ({args.n} episodes, {int(sim.trajectories['failed'].sum())} failures, "
             f"{args.size} px cameras) against the simulation's features: median |difference| per column\n",
             "| feature | " + " | ".join(readers) + " |", "|---|" + "---:|" * len(readers)]
    got = {}
    for fmt, episodes in readers.items():
        ingest(episodes, out / fmt, progress=False)
        got[fmt] = load_features(load_dataset(out / fmt))
    for name, cols in COLUMNS.items():
        for k, col in enumerate(cols):
            lines.append(f"| {name} {col} | " + " | ".join(
                f"{np.median(np.abs(got[f][name][:, k] - ref[name][:, k])):.3f}" for f in readers) + " |")
    text = "\n".join(lines)
    (out / "tolerance.md").write_text(text + "\n")
    print(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
