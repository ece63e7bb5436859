"""Host memory of the main job on a paper-scale dataset with images (issue: within 12 GB of host RAM).

Writes a synthetic dataset of the paper's size (``prefail_jax.synthetic``: 5,780 trajectories of up to
150 frames, 64x64 images of both cameras, about 21 GB on disk) unless it exists, then runs
``python train.py`` on it (a short training budget, then the causal evaluation of the whole test split
and the report) in a child process whose memory is sampled every 0.2 s from /proc. Two peaks are
reported: anonymous memory (what the job itself allocates, the figure the 12 GB bar is about) and the
resident set, which also counts pages of the memory-mapped arrays the kernel keeps resident and can
drop at any time.

    python benchmarks/bench_memory.py                        # paper scale (needs ~22 GB of disk)
    python benchmarks/bench_memory.py --trajectories 400     # a quick look
"""

from __future__ import annotations

import argparse
import json
import shutil
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

LIMIT_GB = 12.0


def _status_kb(pid: int) -> dict[str, int]:
    out = {}
    try:
        with open(f"/proc/{pid}/status") as f:
            for line in f:
                key, _, value = line.partition(":")
                if key in ("VmRSS", "RssAnon", "RssFile"):
                    out[key] = int(value.split()[0])
    except (FileNotFoundError, ProcessLookupError):
        pass
    return out


def run_sampled(cmd: list[str], log: Path) -> dict:
    """Runs ``cmd``, sampling its memory; returns wall time, return code and peak figures in GB."""
    peaks = {"VmRSS": 0, "RssAnon": 0, "RssFile": 0}
    start = time.perf_counter()
    with open(log, "w") as out:
        proc = subprocess.Popen(cmd, stdout=out, stderr=subprocess.STDOUT)

        def sample():
            while proc.poll() is None:
                for key, value in _status_kb(proc.pid).items():
                    peaks[key] = max(peaks[key], value)
                time.sleep(0.2)

        sampler = threading.Thread(target=sample, daemon=True)
        sampler.start()
        rc = proc.wait()
        sampler.join()
    return {"rc": rc, "wall_s": time.perf_counter() - start,
            **{f"peak_{k}_gb": v / 2**20 for k, v in peaks.items()}}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--trajectories", type=int, default=5780)
    p.add_argument("--length", type=int, default=150, help="frames of a successful trajectory")
    p.add_argument("--image-size", type=int, default=64)
    p.add_argument("--steps", type=int, default=300, help="training steps")
    p.add_argument("--batch", type=int, default=64)
    p.add_argument("--dataset", default=None, help="where the synthetic dataset goes (default: a temporary "
                                                   "directory, removed afterwards)")
    p.add_argument("--json", default=None)
    args = p.parse_args(argv)

    from prefail_jax.synthetic import write_synthetic_dataset

    work = Path(tempfile.mkdtemp(prefix="prefail_mem_"))  # the run, and the dataset unless --dataset
    dataset = Path(args.dataset) if args.dataset else work / "data"
    try:
        build_s = 0.0
        if not (dataset / "features" / "manifest.json").is_file():
            start = time.perf_counter()
            write_synthetic_dataset(dataset, n=args.trajectories, length=args.length,
                                    image_size=args.image_size, seed=0)
            build_s = time.perf_counter() - start
        images_gb = (dataset / "features" / "images.npy").stat().st_size / 2**30
        run = work / "run"
        cmd = [sys.executable, "train.py", "--dataset", str(dataset), "--run", str(run), "--epochs", "1",
               "--no-progress", "--set", f"train.steps_per_epoch={args.steps}",
               f"train.batch_size={args.batch}"]
        result = run_sampled(cmd, work / "train.log")
        if result["rc"] != 0:
            print((work / "train.log").read_text()[-3000:], file=sys.stderr)
    finally:
        shutil.rmtree(work, ignore_errors=True)

    print(f"\nHost memory of `python train.py` ({args.steps} steps of batch {args.batch}, then the causal "
          f"evaluation of the test split) on a synthetic dataset of {args.trajectories} trajectories, "
          f"{args.image_size}x{args.image_size} images ({images_gb:.1f} GB of images on disk; written in "
          f"{build_s:.0f} s)\n")
    print("| figure | value |")
    print("|---|---:|")
    print(f"| exit code | {result['rc']} |")
    print(f"| wall time (s) | {result['wall_s']:.0f} |")
    print(f"| peak anonymous memory (GB) | {result['peak_RssAnon_gb']:.2f} |")
    print(f"| peak resident set incl. mapped file pages (GB) | {result['peak_VmRSS_gb']:.2f} |")
    print(f"| within {LIMIT_GB:.0f} GB (anonymous) | {'yes' if result['peak_RssAnon_gb'] <= LIMIT_GB else 'NO'} |")
    if args.json:
        Path(args.json).write_text(json.dumps({**vars(args), **result, "images_gb": images_gb}, indent=2))
    return result["rc"]


if __name__ == "__main__":
    sys.exit(main())
