"""2D ICP throughput: jit + vmap (this package) vs a NumPy + SciPy cKDTree loop on the same inputs.

Inputs are adjacent-frame-like problems: random convex polygons resampled to N contour points, moved by
a random rigid motion (up to 0.1 rad, 3 px) with 0.2 px noise. Every method runs the same iteration
budget with the same tolerance; the table gives frame pairs per second, the ratio, and each method's
median angle error. "point-to-point" is the same algorithm as the cKDTree loop (nearest target point)
through ``icp_batch``'s work queue; "one vmapped loop" is it without the queue; "closed contour"
matches to the nearest point on the target's segments (the feature default). Every timed call follows
an untimed warm-up of the same shape.

A second table compares ICP's starts (``init_angle``: 0.0 zero rotation and the centroid offset, None
the cyclic correspondence, "auto" the default) on two problem sets: the adjacent-frame problems above,
and large moves of random star-shaped polygons (rotation up to 0.25 rad, translation up to 6 px,
noise-free, the closed-contour matching): the share recovered within 0.01 rad and 0.5 px, iterations
and pairs/s.

    python benchmarks/bench_icp.py                          # CPU
    python benchmarks/bench_icp.py --batch 1000 100000      # GPU host
"""

from __future__ import annotations

import argparse
import json
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np
from scipy.spatial import cKDTree

from prefail_jax.perception.contour import projected_contours
from prefail_jax.perception.icp import icp_batch, rotation_matrix


def problems(batch: int, n: int, seed: int = 0):
    rng = np.random.default_rng(seed)
    k = rng.integers(3, 7, batch)
    verts = np.zeros((batch, 8, 2))
    for i in range(batch):
        a = np.sort(rng.uniform(0, 2 * np.pi, k[i]))
        r = rng.uniform(10, 30, k[i])
        verts[i] = (np.stack([r * np.cos(a), r * np.sin(a)], 1) + 32)[np.arange(8) % k[i]]
    src = np.asarray(projected_contours(jnp.asarray(verts), n))
    angle = rng.uniform(-0.1, 0.1, batch)
    t = rng.uniform(-3, 3, (batch, 2))
    rot = np.asarray(rotation_matrix(jnp.asarray(angle)))
    dst = np.einsum("bij,bnj->bni", rot, src) + t[:, None] + rng.normal(0, 0.2, src.shape)
    return src.astype(np.float32), dst.astype(np.float32), angle


def star_problems(batch: int, n: int, seed: int = 1):
    """Random star-shaped polygons (a radius per vertex, n vertices) moved by up to 0.25 rad and 6 px."""
    rng = np.random.default_rng(seed)
    a = np.sort(rng.uniform(0, 2 * np.pi, (batch, n)), axis=1)
    r = rng.uniform(20, 40, (batch, n))
    src = np.stack([r * np.cos(a), r * np.sin(a)], -1)
    angle = rng.uniform(-0.25, 0.25, batch)
    t = rng.uniform(-6, 6, (batch, 2))
    rot = np.asarray(rotation_matrix(jnp.asarray(angle)))
    dst = np.einsum("bij,bnj->bni", rot, src) + t[:, None]
    return src.astype(np.float32), dst.astype(np.float32), angle, t


def start_rows(n: int, batch: int, iterations: int, tol: float) -> list[dict]:
    """Recovery share, iterations and pairs/s of the three starts on both problem sets."""
    rows = []
    src, dst, angle = problems(batch, n)
    sets = {"adjacent frames": (src, dst, angle, None), "star, large move": star_problems(batch, n)}
    for name, (s, d, ang, t) in sets.items():
        for init in (0.0, None, "auto"):
            fn = jax.jit(lambda a, b: icp_batch(a, b, iterations=iterations, tol=tol, init_angle=init))
            jax.block_until_ready(fn(s, d))
            start = time.perf_counter()
            res = jax.block_until_ready(fn(s, d))
            wall = time.perf_counter() - start
            ok = np.abs(np.asarray(res.angle) - ang) < 0.01
            if t is not None:
                ok &= np.linalg.norm(np.asarray(res.translation) - t, axis=-1) < 0.5
            rows.append({"problems": name, "start": repr(init), "points": n, "batch": batch,
                         "recovered": float(ok.mean()), "mean_iterations": float(np.mean(res.iterations)),
                         "pairs_per_s": batch / wall})
            print(rows[-1], file=sys.stderr, flush=True)
    return rows


def kdtree_icp(src, dst, iterations, tol):
    """Reference loop: cKDTree nearest neighbours and the SVD rigid fit, one problem at a time."""
    angles, used = np.zeros(len(src)), np.zeros(len(src))
    for b in range(len(src)):
        tree = cKDTree(dst[b])
        rot, t = np.eye(2), dst[b].mean(0) - src[b].mean(0)
        for i in range(iterations):
            used[b] = i + 1
            moved = src[b] @ rot.T + t
            _, nn = tree.query(moved)
            m = dst[b][nn]
            ca, cb = moved.mean(0), m.mean(0)
            u, _, vt = np.linalg.svd((moved - ca).T @ (m - cb))
            d_rot = (u @ vt).T
            if np.linalg.det(d_rot) < 0:
                vt[-1] *= -1
                d_rot = (u @ vt).T
            d_t = cb - d_rot @ ca
            rot, t = d_rot @ rot, d_rot @ t + d_t
            if abs(np.arctan2(d_rot[1, 0], d_rot[0, 0])) < tol and np.linalg.norm(d_t) < tol:
                break
        angles[b] = np.arctan2(rot[1, 0], rot[0, 0])
    return angles, used.mean()


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--points", type=int, nargs="+", default=[64, 128])
    p.add_argument("--batch", type=int, nargs="+", default=[1000])
    p.add_argument("--iterations", type=int, default=30)
    p.add_argument("--tol", type=float, default=1e-6)
    p.add_argument("--kdtree-max", type=int, default=1000, help="problems timed on the cKDTree loop")
    p.add_argument("--json", default=None)
    args = p.parse_args(argv)
    rows = []
    variants = (("point-to-point", False, "auto"), ("point-to-point, one vmapped loop", False, None),
                ("closed contour", True, "auto"))
    for n in args.points:
        src, dst, angle = problems(max(args.batch), n)
        m = min(max(args.batch), args.kdtree_max)
        kdtree_icp(src[:4], dst[:4], args.iterations, args.tol)
        start = time.perf_counter()
        ang, used = kdtree_icp(src[:m], dst[:m], args.iterations, args.tol)
        base = {"method": "numpy + cKDTree loop", "points": n, "batch": m, "pairs_per_s": m / (time.perf_counter() - start),
                "median_angle_error": float(np.median(np.abs(ang - angle[:m])))}
        rows.append(base)
        for batch in args.batch:
            for name, closed, slots in variants:
                fn = jax.jit(lambda s, d: icp_batch(s, d, iterations=args.iterations, tol=args.tol,
                                                    closed=closed, slots=slots))
                jax.block_until_ready(fn(src[:batch], dst[:batch]))
                start = time.perf_counter()
                res = jax.block_until_ready(fn(src[:batch], dst[:batch]))
                wall = time.perf_counter() - start
                err = np.median(np.abs(np.asarray(res.angle) - angle[:batch]))
                rows.append({"method": f"jax {name}", "points": n, "batch": batch, "pairs_per_s": batch / wall,
                             "ratio": batch / wall / base["pairs_per_s"], "median_angle_error": err,
                             "mean_iterations": float(np.mean(np.asarray(res.iterations)))})
                print(rows[-1], file=sys.stderr, flush=True)
        base["ratio"], base["mean_iterations"] = 1.0, used
    device = jax.devices()[0].device_kind if jax.default_backend() != "cpu" else "cpu"
    print(f"\n2D ICP on {device}, {args.iterations} iterations max, tol {args.tol}; ratios to the cKDTree "
          f"loop at the same N, measured in this run\n")
    print("| method | N | batch | pairs/s | ratio to cKDTree loop | mean iterations | median angle error (rad) |")
    print("|---|---:|---:|---:|---:|---:|---:|")
    for r in rows:
        print(f"| {r['method']} | {r['points']} | {r['batch']} | {r['pairs_per_s']:,.0f} | {r['ratio']:.1f} | "
              f"{r['mean_iterations']:.1f} | {r['median_angle_error']:.1e} |")
    starts = [r for n in args.points for r in start_rows(n, min(args.batch), args.iterations, args.tol)]
    print(f"\nICP starts on {device} (closed contour; recovered: within 0.01 rad, and 0.5 px where the "
          f"translation is known)\n")
    print("| problems | start | N | batch | recovered | mean iterations | pairs/s |")
    print("|---|---|---:|---:|---:|---:|---:|")
    for r in starts:
        print(f"| {r['problems']} | {r['start']} | {r['points']} | {r['batch']} | {r['recovered']:.3f} | "
              f"{r['mean_iterations']:.1f} | {r['pairs_per_s']:,.0f} |")
    if args.json:
        with open(args.json, "w") as f:
            json.dump({"device": device, "rows": rows, "starts": starts}, f, indent=2, default=float)
    return 0


if __name__ == "__main__":
    sys.exit(main())
