"""The jitted device labeller (MJX) against the native host-driven labeller, in one run.

For each size n: the same scenarios (``shard_scenarios`` of a dataset config of n) labelled by the
native backend (C MuJoCo threads, host bisection) and by ``Labeler`` on MJX with the device labeller
(one jitted loop per shape bucket). Each size gets its own labeller, sized by its largest bucket,
compiled first (in parallel, timed apart); then it runs once (compiled). Printed: labelled trajectories/s (simulation and
search, not the dataset writing), the ratio to native, compile seconds per bucket (run the script
twice: the second process reads them from the persistent compilation cache), lane use, and how often
the two backends agree on the outcome and, where both fail at the same frame, on t_stop, and the replay
frames a failure cost (the device labeller ends a replay once the object is at rest: ``--compare-rest``
adds a row without that, whose agreement columns compare it with the first device row when there is no
native row; a nominal rollout ends at its fall or at rest after the motion: ``--compare-rollout-exit``
adds a row of full-length rollouts).

    python benchmarks/bench_label_device.py --n 4096 16384 --out results.md     # GPU host
    python benchmarks/bench_label_device.py --n 8 --lanes 8 --horizon 1.0       # CPU smoke run
    python benchmarks/bench_label_device.py --n 64 --lanes 64 --families box --skip-native --compare-rest  # CPU: ticks
    python benchmarks/bench_label_device.py --n 16384 --strategy kary --k 3      # K replays a failure a round
    python benchmarks/bench_label_device.py --n 16384 --depth 1 --skip-native    # 1 bisection level a round (default 2)
    python benchmarks/bench_label_device.py --n 16384 --compare-mixed            # + every bucket in one loop
    python benchmarks/bench_label_device.py --n 16384 --skip-native --compare-rollout-exit  # + full rollouts
    python benchmarks/bench_label_device.py --n 16384 --compare-concurrent       # + the buckets' loops at once
    python benchmarks/bench_label_device.py --n 16384 --mjx-impl warp --compare-impl  # MuJoCo Warp, + MJX-JAX
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import sys
import time

import jax
import numpy as np

from prefail_jax.labeling import DatasetConfig, LabelConfig, Labeler
from prefail_jax.labeling.pipeline import shard_scenarios
from prefail_jax.sim import SimConfig, Simulator
from prefail_jax.sim.config import GRAPH_SCHEDULES, MJX_IMPLS, WARP_GRAPHS, PhysicsConfig
from prefail_jax.sim.native import default_threads


def scenarios(n: int, seed: int, sim_overrides: dict):
    families = sim_overrides.get("object.families")
    share = DatasetConfig.box_fraction if families is None else SimConfig().with_families(families).object.box_fraction
    dcfg = DatasetConfig(num_trajectories=n, shard_size=n, seed=seed, sim=sim_overrides, box_fraction=share)
    return dcfg.sim_config(), shard_scenarios(dcfg, 0)


def cap_overrides(cap: str) -> dict:
    """The ``physics`` overrides of one ``"S/L"`` variant: S Newton iterations, L line-search iterations.

    Raises:
      ValueError: ``cap`` is not two positive whole numbers joined by ``/``.
    """
    parts = cap.split("/")
    if len(parts) != 2 or not all(x.isdigit() and int(x) > 0 for x in parts):
        raise ValueError(f"a solver cap is written S/L with two positive whole numbers (4/6), not {cap!r}")
    return {"physics.solver_iterations": int(parts[0]), "physics.ls_iterations": int(parts[1])}


def per_s(rate: float) -> str:
    """A rate for the table: whole numbers from 10 on, two significant digits below (MJX on a CPU labels
    well under one trajectory a second, which a whole-number format printed as 0)."""
    return f"{rate:,.0f}" if rate >= 10 else f"{rate:.2g}"


def agreement(dev, ref) -> tuple[str, str]:
    """Outcome agreement of two labellings of the same scenarios, and t_stop equality where both fail at
    the same frame (with the count)."""
    same = dev.failed & ref.failed & (dev.t_fail == ref.t_fail)
    teq = f"{np.mean(dev.t_stop[same] == ref.t_stop[same]):.3f} ({same.sum()})" if same.any() else "-"
    return f"{np.mean(dev.failed == ref.failed):.3f}", teq


def save_labels(path: str | None, saved: dict, key: str, labels) -> None:
    """Adds one row's labels to ``saved`` and rewrites the .npz at ``path`` (nothing where path is None)."""
    if path is None:
        return
    for field in ("failed", "t_fail", "t_stop"):
        saved[f"{key}_{field}"] = np.asarray(getattr(labels, field))
    np.savez(path, **saved)


def saved_labels(path: str, key: str):
    """The labels (failed, t_fail, t_stop) that ``save_labels`` wrote under ``key`` in ``path``."""
    with np.load(path) as f:
        if f"{key}_failed" not in f:
            have = sorted(k.removesuffix("_failed") for k in f if k.endswith("_failed"))
            raise SystemExit(f"{path} holds no labels {key} (it has {have})")
        return argparse.Namespace(**{field: f[f"{key}_{field}"] for field in ("failed", "t_fail", "t_stop")})


def device_labelers(lab, sim, label, args, scn, compiled: dict):
    """(name, labeller) of the device rows: the prepared one, (``--compare-concurrent``) its compiled
    programs launched the other way (``label.concurrent``), then (``--compare-rest``) one without the
    rest exit, (``--compare-rollout-exit``) one whose rollouts run every frame, (``--compare-mixed``) one of
    every bucket in one loop on ``--mixed-lanes`` lanes, (``--compare-caps``) one per solver cap and
    (``--compare-impl``) one on MJX's other implementation (``physics.mjx_impl``), each
    compiled before it runs (its compile time is not in its rate; ``compiled``: name -> seconds)."""
    impl = sim.cfg.physics.mjx_impl
    yield "device labeller" + (", all buckets in one loop" if label.mixed else "") + (
        ", buckets at once" if label.concurrent else "") + (f", MJX-{impl}" if impl != "jax" else ""), lab
    if args.compare_concurrent and not label.mixed:  # the same compiled programs, launched the other way
        other = lab.sharing_programs(dataclasses.replace(label, concurrent=not label.concurrent))
        yield "device labeller, " + ("buckets one after another" if label.concurrent else "buckets at once"), other
    variants = []
    if args.compare_rest:
        variants.append(("device labeller, no rest exit", dataclasses.replace(label, rest_speed=0.0)))
    if args.compare_rollout_exit:
        variants.append(("device labeller, full-length rollouts", dataclasses.replace(label, rollout_exit=False)))
    if args.compare_mixed and not label.mixed:
        variants.append(("device labeller, all buckets in one loop",
                         dataclasses.replace(label, mixed=True, lanes=args.mixed_lanes)))
    variants = [(name, cfg, sim) for name, cfg in variants]
    for cap in args.compare_caps:  # a converged solver, or a cheaper one: what its step costs the device labeller
        variants.append((f"device labeller, Newton / line-search caps {cap}", label,
                         Simulator(sim.cfg.with_overrides(cap_overrides(cap)), "mjx")))
    if args.compare_impl:
        other_impl = "jax" if impl == "warp" else "warp"
        variants.append((f"device labeller, MJX-{other_impl}", label,
                         Simulator(sim.cfg.with_overrides({"physics.mjx_impl": other_impl}), "mjx")))
    for name, cfg, on in variants:
        other = Labeler(on, cfg)
        t0 = time.perf_counter()
        other.prepare(scn)
        compiled[f"n = {scn.batch_size}, {name}"] = time.perf_counter() - t0
        yield name, other


def parse_args(argv):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--n", type=int, nargs="+", default=[4096, 16384])
    p.add_argument("--lanes", type=int, default=4096)
    p.add_argument("--strategy", choices=("bisection", "kary"), default="bisection",
                   help="t_stop search of both labellers (kary: --k replays per failure per round)")
    p.add_argument("--k", type=int, default=3, help="candidate stop frames per failure per K-ary round")
    p.add_argument("--depth", type=int, default=None,
                   help="bisection: levels of the bisection tree a round, the same t_stop in fewer rounds "
                        "(default: LabelConfig's, 2 on the device labeller and 1 for the native row)")
    p.add_argument("--horizon", type=float, default=None, help="physics.horizon_s override (smoke runs)")
    p.add_argument("--families", nargs="+", default=None, help="shape buckets sampled (CPU runs: box alone)")
    p.add_argument("--mjx-impl", choices=MJX_IMPLS, default="jax",
                   help="physics.mjx_impl of the device labeller: MJX's JAX code or MuJoCo Warp through MJX")
    p.add_argument("--warp-graph", choices=WARP_GRAPHS, default="auto",
                   help="physics.warp_graph: how Warp graphs its step (with --mjx-impl warp)")
    for flag, text in (
            ("--skip-native", "no native row"),
            ("--compare-rest", "a second device row without the rest exit of replays (label.rest_speed=0), same scenarios"),
            ("--compare-rollout-exit", "add a row whose nominal rollouts run every frame (label.rollout_exit false)"),
            ("--mixed", "the device labeller with every bucket in one loop (label.mixed) on --mixed-lanes lanes"),
            ("--compare-mixed", "a device row with every bucket in one loop (label.mixed), same scenarios"),
            ("--concurrent", "label.concurrent true: the buckets' loops launched at once, not one after another"),
            ("--no-autotune", "label.autotune false: the device programs compile without XLA's GPU autotuning"),
            ("--compare-concurrent", "a row of the same compiled labeller launched the other way (label.concurrent "
                                     "toggled)"),
            ("--compare-impl", "a row on MJX's other implementation (physics.mjx_impl: jax <-> warp)")):
        p.add_argument(flag, action="store_true", help=text)
    p.add_argument("--compare-caps", nargs="+", default=[], metavar="S/L",
                   help="a device row per S/L: the solver capped at S Newton and L line-search iterations "
                        "(physics.solver_iterations / ls_iterations; 20/20 converges), same scenarios")
    p.add_argument("--unroll", type=int, default=1, help="label.unroll: substeps a scan iteration of the device labeller")
    p.add_argument("--mixed-lanes", type=int, default=16384, help="lanes of the one-loop labeller")
    p.add_argument("--out", default=None, help="markdown table, rewritten after every row")
    p.add_argument("--graph-schedule", choices=GRAPH_SCHEDULES, default=PhysicsConfig.graph_schedule,
                   help="physics.graph_schedule: how XLA schedules the kernels of a CUDA graph on a GPU "
                        "(default: the config's)")
    p.add_argument("--compare-labels", default=None,
                   help="a --save-labels file of another process: the first device row's outcome and t_stop "
                        "agreement with its row of the same key (run-to-run, or across XLA options)")
    p.add_argument("--save-labels", default=None,
                   help="also write every row's labels (failed, t_fail, t_stop) to this .npz, keys n<N>_<row> (and "
                        "n<N>_device for a size's first device row), so that another process's labels (other "
                        "XLA flags, another machine) can be compared")
    args = p.parse_args(argv)
    try:
        [cap_overrides(c) for c in args.compare_caps]
    except ValueError as e:
        p.error(str(e))
    return args


def replay_frames_per_failure(stats: dict, labels, substeps: int) -> float:
    return stats["replay_steps"] / substeps / max(int(labels.failed.sum()), 1)


def native_row(n: int, cfg, label: LabelConfig, scn) -> tuple[dict, object]:
    """The native labeller's row (the same search on the host threads) and its labels."""
    nat = Labeler(Simulator(cfg, "native"), label)
    t0 = time.perf_counter()
    _, labels = nat.label_scenarios(scn)
    rate = n / (time.perf_counter() - t0)
    per_failure = replay_frames_per_failure(nat.stats, labels, cfg.physics.substeps)
    return {"n": n, "backend": "native", "rate": rate, "replay_frames_per_failure": per_failure,
            "line": f"| {n} | native ({default_threads()} threads) | {per_s(rate)} | 1.0 | {labels.failed.mean():.2f} | "
                    f"{nat.stats['rounds']} | - | - | - | - | {per_failure:.0f} | - | - |"}, labels


def device_row(n: int, name: str, lab: Labeler, scn, ref, native_rate) -> tuple[dict, object]:
    """A device labeller's row and its labels; ``ref``: the labels its agreement columns compare with
    (None: none), ``native_rate``: the native row's rate (None: none)."""
    t0 = time.perf_counter()
    _, labels = lab.label_scenarios(scn)
    rate = n / (time.perf_counter() - t0)
    agree, teq = agreement(labels, ref) if ref is not None else ("-", "-")
    ratio = f"{rate / native_rate:.1f}" if native_rate else "-"
    st, worlds = lab.stats, lab.device_labeler.worlds
    per_failure = replay_frames_per_failure(st, labels, lab.sim.cfg.physics.substeps)
    per_rollout = st["rollout_frames"] / n
    return {"n": n, "backend": f"mjx {name}", "rate": rate, "replays": st["replays"],
            "rest_exits": st["rest_exits"], "replay_frames_per_failure": per_failure,
            "rollout_frames_per_scenario": per_rollout, "rollout_rest_exits": st["rollout_rest_exits"],
            "ticks": st["last_ticks"], "lane_use": st.get("lane_use"), "worlds": worlds,
            "line": f"| {n} | mjx, {name} | {per_s(rate)} | {ratio} | {labels.failed.mean():.2f} | "
                    f"{st['last_rounds']} | {worlds} | {st['last_ticks']} | {st.get('lane_use', float('nan')):.2f} | "
                    f"{per_rollout:.0f} | {per_failure:.0f} | {agree} | {teq} |"}, labels


def main(argv=None) -> int:
    args = parse_args(argv)
    label = LabelConfig(lanes=args.mixed_lanes if args.mixed else args.lanes, strategy=args.strategy, k=args.k,
                        depth=args.depth, mixed=args.mixed, unroll=args.unroll,
                        concurrent=args.concurrent, autotune=not args.no_autotune)  # checked before any work
    overrides = {} if args.horizon is None else {"physics.horizon_s": args.horizon}
    if args.mjx_impl != "jax":
        overrides["physics.mjx_impl"] = args.mjx_impl
    if args.warp_graph != "auto":
        overrides["physics.warp_graph"] = args.warp_graph
    if args.graph_schedule != PhysicsConfig.graph_schedule:
        overrides["physics.graph_schedule"] = args.graph_schedule
    if args.families:
        overrides["object.families"] = list(args.families)
    cfg, _ = scenarios(max(args.n), 0, overrides)
    mjx_sim = Simulator(cfg, "mjx")
    rows, lines, compiled, compiled_rows, saved, compared = [], [], {}, {}, {}, {}
    device = jax.devices()[0].device_kind if jax.default_backend() != "cpu" else "cpu"

    def report():
        search = (f"bisection, {label.search_depth(on_device=True)} level(s) a round on the device, "
                  f"{label.search_depth(on_device=False)} on the host" if args.strategy == "bisection"
                  else f"K-ary search, K = {args.k}")
        lines[:] = [f"Labelling on {device} ({os.cpu_count()} host cores), {search}; device labeller of at "
                    f"most {args.lanes} lanes, one per size, sized by its largest bucket"
                    + (f"; every bucket in one loop on at most {args.mixed_lanes} lanes" if args.mixed or args.compare_mixed
                       else "") + (f"; {args.unroll} substeps a scan iteration" if args.unroll != 1 else "") + "\n",
                    "| n | backend | labelled traj/s | ratio to native | fail rate | rounds | worlds per call | "
                    "loop ticks | lane use | rollout frames per scenario | replay frames per failure | outcome agrees | "
                    "t_stop equal where t_fail equal |",
                    "|---:|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|"]
        lines.extend(r["line"] for r in rows)
        for n, (wall, per_bucket) in compiled.items():
            lines.append(f"\nn = {n}: compile of every bucket {wall:.0f} s in parallel threads (cold unless the "
                         "cache held them); per bucket: " + ", ".join(f"{f} {t:.0f}" for f, t in per_bucket.items()))
        lines.extend(f"compile of {name}: {t:.0f} s" for name, t in compiled_rows.items())
        lines.extend(f"n = {n}: the first device row against {args.compare_labels}: outcome agrees {agree}, "
                     f"t_stop equal where t_fail equal {teq}" for n, (agree, teq) in compared.items())
        text = "\n".join(lines)
        if args.out:
            with open(args.out, "w") as f:
                f.write(text + "\n")
        return text

    def progress():  # the table so far, after every row
        print(report(), file=sys.stderr, flush=True)

    for n in args.n:
        _, scn = scenarios(n, 1, overrides)
        lab = Labeler(mjx_sim, label)  # its own call size: this n's largest bucket
        t0 = time.perf_counter()
        per_bucket = lab.prepare(scn)
        compiled[n] = (time.perf_counter() - t0, per_bucket)
        progress()
        ref = native_rate = None
        if not args.skip_native:
            row, ref = native_row(n, cfg, label, scn)
            rows.append(row)
            save_labels(args.save_labels, saved, f"n{n}_{len(rows) - 1}", ref)
            native_rate = row["rate"]
            progress()
        for name, lab in device_labelers(lab, mjx_sim, label, args, scn, compiled_rows):
            first = not any(r["n"] == n and r["backend"] != "native" for r in rows)
            row, labels = device_row(n, name, lab, scn, ref, native_rate)
            rows.append(row)
            save_labels(args.save_labels, saved, f"n{n}_{len(rows) - 1}", labels)
            if first:  # this size's first device row: under its own key too, and against another process's
                save_labels(args.save_labels, saved, f"n{n}_device", labels)
                if args.compare_labels:
                    compared[n] = agreement(labels, saved_labels(args.compare_labels, f"n{n}_device"))
            ref = labels if ref is None else ref  # no native row: the first device row
            progress()
    print(report())
    if args.out:
        with open(os.path.splitext(args.out)[0] + ".json", "w") as f:
            json.dump({"device": device, "strategy": args.strategy, "k": args.k, "depth": args.depth,
                       "rows": [{k: v for k, v in r.items() if k != "line"} for r in rows],
                       "compile_s": {str(n): c for n, c in compiled.items()}, "compile_rows_s": compiled_rows},
                      f, indent=2)
    return 0


if __name__ == "__main__":
    sys.exit(main())
