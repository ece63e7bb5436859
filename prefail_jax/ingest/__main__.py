"""``python -m prefail_jax.ingest SRC --out DATASET``: a real robot's recordings -> the project's dataset.

SRC is a folder of episode folders (``--format folder``), a LeRobot v3 directory (``lerobot``), or a
folder of ROS bags / one bag (``rosbag``); ``auto`` tells them apart. Prints a summary (episodes,
failures, steps, dropped frames, clock gaps) as JSON; exits 2 with the reason on a bad recording,
writing nothing.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from prefail_jax.ingest.build import IngestConfig, ingest
from prefail_jax.ingest.episode import RecordingError
from prefail_jax.ingest.readers import BagTopics, FolderLayout, LeRobotKeys, read_folder, read_lerobot, read_rosbag
from prefail_jax.perception.relative_motion import REFERENCES

FORMATS = ("auto", "folder", "lerobot", "rosbag")
BAG_SUFFIXES = (".mcap", ".db3", ".bag")


def detect(src: Path) -> str:
    """The format of ``src``: LeRobot (meta/info.json), ROS bags, or episode folders."""
    if (src / "meta" / "info.json").is_file():
        return "lerobot"
    if src.suffix in BAG_SUFFIXES or (src / "metadata.yaml").is_file():
        return "rosbag"
    if src.is_dir() and any(p.suffix in BAG_SUFFIXES or (p / "metadata.yaml").is_file() for p in src.iterdir()):
        return "rosbag"
    return "folder"


def bag_paths(src: Path) -> list[Path]:
    if src.suffix in BAG_SUFFIXES or (src / "metadata.yaml").is_file():
        return [src]
    return sorted(p for p in src.iterdir() if p.suffix in BAG_SUFFIXES or (p / "metadata.yaml").is_file())


def episodes(src: Path, fmt: str, args):
    if fmt == "lerobot":
        return read_lerobot(src, LeRobotKeys(top=args.top_key, side=args.side_key, state=args.state_key,
                                             velocity=args.velocity_key, plan=args.plan_key))
    if fmt == "rosbag":
        topics = BagTopics(top=args.top_topic, side=args.side_topic, joints=args.joint_topic,
                           top_mask=args.top_mask_topic, side_mask=args.side_mask_topic)
        return read_rosbag(bag_paths(src), topics, annotations=src if src.is_dir() and not
                           (src / "metadata.yaml").is_file() else None)
    return read_folder(src, FolderLayout(robot_csv=args.robot_csv, time_column=args.time_column,
                                         q_prefix=args.q_prefix, qd_prefix=args.qd_prefix,
                                         tcp_prefix=args.tcp_prefix, plan_prefix=args.plan_prefix))


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m prefail_jax.ingest", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("src", help="recording: episode folders, a LeRobot v3 directory, or ROS bags")
    p.add_argument("--out", required=True, help="dataset directory to create (must not exist)")
    p.add_argument("--format", choices=FORMATS, default="auto")
    p.add_argument("--image-size", type=int, default=IngestConfig.image_size, help="model image size (px)")
    p.add_argument("--max-gap-ms", type=float, default=None,
                   help="drop camera pairs further apart (default: half the top camera's frame period)")
    p.add_argument("--curve", default=IngestConfig.curve, help="risk curve between the annotated knots")
    p.add_argument("--reference", choices=REFERENCES, default=IngestConfig.reference,
                   help="where the relative motion's translation is taken: that of the model's training features "
                        "(origin for checkpoints from before the choice)")
    p.add_argument("--seed", type=int, default=0, help="train / val / test split")
    f = FolderLayout()
    p.add_argument("--robot-csv", default=f.robot_csv, help="folder: the arm's RTDE CSV per episode")
    p.add_argument("--time-column", default=f.time_column, help="folder: the CSV's time stamp column (s)")
    p.add_argument("--q-prefix", default=f.q_prefix, help="folder: joint angle columns <prefix>_0 .. _5")
    p.add_argument("--qd-prefix", default=f.qd_prefix, help="folder: joint speed columns")
    p.add_argument("--tcp-prefix", default=f.tcp_prefix, help="folder: TCP pose columns (first 3: position)")
    p.add_argument("--plan-prefix", default=f.plan_prefix, help="folder: the program's reference joint speeds")
    d = BagTopics()
    p.add_argument("--top-topic", default=d.top)
    p.add_argument("--side-topic", default=d.side)
    p.add_argument("--joint-topic", default=d.joints)
    p.add_argument("--top-mask-topic", default=None, help="rosbag: mask images of the top camera (else by colour)")
    p.add_argument("--side-mask-topic", default=None)
    k = LeRobotKeys()
    p.add_argument("--top-key", default=k.top)
    p.add_argument("--side-key", default=k.side)
    p.add_argument("--state-key", default=k.state)
    p.add_argument("--velocity-key", default=None)
    p.add_argument("--plan-key", default=None)
    p.add_argument("--no-progress", action="store_true")
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    src = Path(args.src)
    if not src.exists():
        print(f"error: {src} does not exist", file=sys.stderr)
        return 2
    fmt = detect(src) if args.format == "auto" else args.format
    try:
        cfg = IngestConfig(image_size=args.image_size, curve=args.curve, seed=args.seed, reference=args.reference,
                           max_gap_s=None if args.max_gap_ms is None else args.max_gap_ms / 1e3)
        summary = ingest(episodes(src, fmt, args), args.out, cfg, progress=not args.no_progress,
                         source=f"{src} ({fmt})")
    except (RecordingError, FileExistsError, ValueError) as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    summary = {k: v for k, v in summary.items() if k != "per_episode"}
    print(json.dumps({"out": args.out, "format": fmt, **summary}, indent=2))  # the config is in the manifest
    return 0


if __name__ == "__main__":
    sys.exit(main())
