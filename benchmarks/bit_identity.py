"""Are two datasets (and their features) the same to the bit? Issue 18's check that a refactor changed
no result: build the same preset with the code before and after, then compare.

    git worktree add /tmp/before <rev>                      # the code before; put it first on PYTHONPATH
    python -m prefail_jax.labeling --preset paper --backend native --out /tmp/bit/after
    python benchmarks/bit_identity.py /tmp/bit/before /tmp/bit/after

Every ``.npy`` the two share is compared for dtype, shape and bytes; arrays only one side has are
listed (a new feature is not a difference); the manifests are compared without the keys that record
when and how fast a build ran. Exit status 0 when everything shared is identical, 1 otherwise.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

TIMING_KEYS = {"wall_s", "label_s", "write_s", "simulate_s", "trajectories_per_s", "created", "timings", "seconds"}


def _strip(value):
    """A manifest without its timing keys (recursively)."""
    if isinstance(value, dict):
        return {k: _strip(v) for k, v in value.items() if k not in TIMING_KEYS}
    if isinstance(value, list):
        return [_strip(v) for v in value]
    return value


def compare_manifests(x: dict, y: dict) -> str:
    """Manifests compared without timings; an ``arrays`` entry only one side has (a new feature) is
    named, not a difference."""
    x, y = _strip(x), _strip(y)
    extra = []
    if isinstance(x.get("arrays"), dict) and isinstance(y.get("arrays"), dict):
        shared = x["arrays"].keys() & y["arrays"].keys()
        extra = sorted(x["arrays"].keys() ^ y["arrays"].keys())
        x = {**x, "arrays": {k: x["arrays"][k] for k in shared}}
        y = {**y, "arrays": {k: y["arrays"][k] for k in shared}}
    if x != y:
        return "DIFFERENT (manifest)"
    return "identical" + (f" (arrays on one side only: {', '.join(extra)})" if extra else "")


def compare(a: Path, b: Path) -> dict:
    """Per relative path: "identical", "DIFFERENT (...)", or "only in a" / "only in b"."""
    files_a = {p.relative_to(a) for p in a.rglob("*") if p.suffix in (".npy", ".json")}
    files_b = {p.relative_to(b) for p in b.rglob("*") if p.suffix in (".npy", ".json")}
    out = {}
    for rel in sorted(files_a | files_b):
        if rel not in files_b or rel not in files_a:
            out[str(rel)] = "only in " + ("a" if rel in files_a else "b")
            continue
        if rel.suffix == ".json":
            out[str(rel)] = compare_manifests(json.loads((a / rel).read_text()), json.loads((b / rel).read_text()))
            continue
        x, y = np.load(a / rel, mmap_mode="r"), np.load(b / rel, mmap_mode="r")
        if x.dtype != y.dtype or x.shape != y.shape:
            out[str(rel)] = f"DIFFERENT ({x.dtype}{x.shape} against {y.dtype}{y.shape})"
        else:
            out[str(rel)] = "identical" if np.array_equal(x.view(np.uint8), y.view(np.uint8)) else "DIFFERENT (values)"
    return out


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("a", type=Path)
    p.add_argument("b", type=Path)
    p.add_argument("--features-only", action="store_true", help="compare features/ only")
    args = p.parse_args(argv)
    a, b = (args.a / "features", args.b / "features") if args.features_only else (args.a, args.b)
    for path in (a, b):
        if not path.is_dir():
            print(f"error: {path} is not a directory", file=sys.stderr)
            return 2
    result = compare(a, b)
    print("| file | result |\n|---|---|")
    for rel, verdict in result.items():
        print(f"| {rel} | {verdict} |")
    different = [r for r, v in result.items() if v.startswith("DIFFERENT")]
    shared = sum(v.startswith(("identical", "DIFFERENT")) for v in result.values())
    print(f"\n{shared - len(different)} of {shared} shared files identical"
          + (f"; different: {different}" if different else ""))
    return 1 if different else 0


if __name__ == "__main__":
    sys.exit(main())
