"""Generating a labelled dataset end to end: sample, simulate, label, write; sharded and resumable.

``generate_dataset(out, dataset_cfg, label_cfg)`` splits the run into shards of
``dataset_cfg.shard_size`` scenarios. Shard i samples its scenarios from ``fold_in(key(seed), i)``, so a
shard's content does not depend on which shards ran before it. Finished shards are written atomically
under ``<out>.partial/``; a rerun with the same settings skips them. When every shard is there they are
joined, split 8:1:1 stratified by outcome and family, written atomically to ``out``, and the partial
directory is removed.
"""

from __future__ import annotations

import dataclasses
import json
import math
import shutil
import time
from pathlib import Path
from typing import Any

import jax
import numpy as np
from tqdm import tqdm

from prefail_jax.atomic import atomic_file
from prefail_jax.labeling import dataset as ds
from prefail_jax.labeling.config import DatasetConfig, LabelConfig
from prefail_jax.labeling.labeler import Labeler
from prefail_jax.sim.scenario import sample_scenarios
from prefail_jax.sim.simulator import Simulator


def _plan(dcfg: DatasetConfig, lcfg: LabelConfig, sim: Simulator) -> dict[str, Any]:
    return {"dataset": dcfg.to_dict(), "label": dataclasses.asdict(lcfg), "sim": sim.cfg.to_dict(),
            "backend": sim.backend}


def shard_scenarios(dcfg: DatasetConfig, index: int):
    """The scenarios of shard ``index`` (deterministic in the seed and the index)."""
    lo = index * dcfg.shard_size
    count = min(dcfg.shard_size, dcfg.num_trajectories - lo)
    key = jax.random.fold_in(jax.random.key(dcfg.seed), index)
    return sample_scenarios(key, dcfg.sim_config(), count)


def _wait_for_shard(path: Path, timeout_s: float = 24 * 3600.0) -> ds.Dataset:
    """A shard written by another host, once it loads (atomic writes: it appears complete)."""
    deadline = time.perf_counter() + timeout_s
    while True:
        try:
            return ds.load_dataset(path, check_finite=False)
        except ds.DatasetError:
            if time.perf_counter() > deadline:
                raise
            time.sleep(5.0)


def _finish_interrupted(out: Path, partial: Path, plan: dict) -> tuple[ds.Dataset, dict[str, Any]]:
    """``out`` and ``out.partial`` both exist: a run killed after its final rename, before removing the
    partial directory. If ``out`` is that run's finished dataset, finish the clean-up; else refuse."""
    try:
        done = ds.load_dataset(out, check_finite=False)
    except ds.DatasetError as err:
        raise FileExistsError(f"{out} already exists and is not a finished dataset ({err}); choose a new "
                              f"output directory") from None
    if any(done.manifest.get(k) != v for k, v in json.loads(json.dumps(plan)).items()):
        raise FileExistsError(f"{out} already exists with other settings; choose a new output directory")
    shutil.rmtree(partial)
    return done, {"shards": 0, "resumed_shards": 0, "finished_earlier": True}


def _open_partial(partial: Path, plan: dict) -> None:
    """Creates the partial directory with its ``plan.json``, or checks that an interrupted run there
    had the same settings."""
    partial.mkdir(parents=True, exist_ok=True)
    plan_file = partial / "plan.json"
    if plan_file.exists():
        previous = json.loads(plan_file.read_text())
        if previous != json.loads(json.dumps(plan)):
            changed = sorted(k for k in plan if previous.get(k) != json.loads(json.dumps(plan[k])))
            raise ValueError(f"{partial} holds an interrupted run with different settings ({changed}); "
                             f"rerun with the same settings to resume, or delete it to start over")
    else:
        with atomic_file(plan_file) as tmp:  # a kill mid-write leaves no half-written plan
            tmp.write_text(json.dumps(plan, indent=2))


def _shard(i: int, shard_dir: Path, dcfg: DatasetConfig, sim: Simulator, labeler: Labeler,
           stats: dict) -> tuple[ds.Dataset, bool]:
    """Shard ``i``: the finished one on disk (resumed: True), or simulated, labelled and written."""
    if shard_dir.exists():
        try:
            return ds.load_dataset(shard_dir), True
        except ds.DatasetError:
            shutil.rmtree(shard_dir)  # never finished cleanly: redo it
    scn = shard_scenarios(dcfg, i)
    t0 = time.perf_counter()
    if labeler.on_device:  # rollouts and search in one jitted loop: no separate simulate time
        rollout, labels = labeler.label_scenarios(scn)
        t1 = t0
    else:
        rollout = sim.rollout(scn)
        t1 = time.perf_counter()
        labels = labeler.label(scn, rollout)
    t2 = time.perf_counter()
    offsets, frames, traj, scenario = ds.trajectory_arrays(scn, rollout, labels)
    ds.write_arrays(shard_dir, offsets, frames, traj, scenario,
                    {"shard": i, "scenarios": scn.batch_size, "invalid": int((~np.asarray(labels.valid)).sum())})
    stats["simulate_s"] += t1 - t0
    stats["label_s"] += t2 - t1
    stats["write_s"] += time.perf_counter() - t2
    # Reopened memory-mapped so finished shards leave memory; just written, so no finiteness pass
    # (the joined dataset is checked when it is loaded at the end).
    return ds.load_dataset(shard_dir, check_finite=False), False


def _join(out: Path, shards: list, dcfg: DatasetConfig, plan: dict, sim: Simulator, labeler: Labeler) -> dict:
    """Writes the dataset from its shards (splits drawn, counts and the e-stop model in the manifest);
    returns the counts."""
    invalid = sum(int(sh.manifest["invalid"]) for sh in shards)
    families = list(sim.cfg.object.families)
    offsets, frames, traj, scenario = ds.concatenate(shards)
    traj["split"] = ds.stratified_split(traj["failed"], traj["family"], dcfg.split, dcfg.seed)
    summary = ds.summarize_labels(traj, invalid, families)
    summary["splits"] = {name: int((traj["split"] == k).sum()) for name, k in ds.SPLITS.items()}
    manifest = {**plan, "families": families, "seed": dcfg.seed, "counts": summary,
                "failure_rate": summary["failure_rate"], "estop_model": sim.cfg.estop.__dict__ | {
                    "kind": "per-joint linear velocity ramp after a latency",
                    "replay_frames": labeler.replay_frames},
                "t_stop_definition": "latest frame whose e-stop prevents the fall (bisection/kary: a "
                                     "boundary, safe at t_stop and failing at t_stop + 1; sweep: the "
                                     "latest safe frame before the first frame from which every later "
                                     "stop fails)"}
    ds.write_arrays(out, offsets, frames, traj, scenario, manifest)
    return summary


def generate_dataset(out, dcfg: DatasetConfig | None = None, lcfg: LabelConfig | None = None, *,
                     backend: str | None = None, nthread: int | None = None, progress: bool = True,
                     sim: Simulator | None = None) -> tuple[ds.Dataset, dict[str, Any]]:
    """Builds the dataset at ``out``; returns it (loaded) and run statistics. In a multi-host run every
    process calls this with the same arguments; each labels its own shards, process 0 joins them and
    the others return ``(None, stats)``."""
    dcfg, lcfg = dcfg or DatasetConfig(), lcfg or LabelConfig()
    out = Path(out)
    partial = out.parent / f"{out.name}.partial"
    if out.exists() and not partial.exists():
        raise FileExistsError(f"{out} already exists; choose a new output directory")
    sim = sim or Simulator(dcfg.sim_config(), backend, nthread=nthread)
    if sim.cfg != dcfg.sim_config():
        raise ValueError("sim: the simulator's config differs from dataset_cfg.sim_config()")
    labeler = Labeler(sim, lcfg)
    plan = _plan(dcfg, lcfg, sim)
    if out.exists():
        return _finish_interrupted(out, partial, plan)
    _open_partial(partial, plan)
    if labeler.on_device:  # shard 0 fixes the device labeller's call size, resumed or not: the same labels
        labeler.prepare(shard_scenarios(dcfg, 0))
    num_shards = math.ceil(dcfg.num_trajectories / dcfg.shard_size)
    stats = {"shards": num_shards, "resumed_shards": 0, "simulate_s": 0.0, "label_s": 0.0, "write_s": 0.0}
    start = time.perf_counter()
    bar = tqdm(total=dcfg.num_trajectories, unit="traj", desc=f"labelling ({sim.backend})", disable=not progress)
    # Across hosts (jax.distributed), process p labels shards p, p + P, ...; process 0 then waits for
    # the others' shards (a shared filesystem) and writes the dataset.
    rank, ranks = jax.process_index(), jax.process_count()
    shards = []
    for i in range(rank, num_shards, ranks):
        shard, resumed = _shard(i, partial / f"shard_{i:05d}", dcfg, sim, labeler, stats)
        shards.append(shard)
        stats["resumed_shards"] += int(resumed)
        bar.update(shard.manifest["scenarios"])
        bar.set_postfix(fail=f"{np.mean(shard.trajectories['failed']):.2f}", replays=labeler.stats["replays"])
    bar.close()
    if ranks > 1:
        if rank != 0:
            return None, stats
        shards = [_wait_for_shard(partial / f"shard_{i:05d}") for i in range(num_shards)]
    t3 = time.perf_counter()
    summary = _join(out, shards, dcfg, plan, sim, labeler)
    shutil.rmtree(partial)
    stats["write_s"] += time.perf_counter() - t3
    stats.update(labeler.stats, wall_s=time.perf_counter() - start, trajectories=summary["trajectories"],
                 failure_rate=summary["failure_rate"])
    stats["trajectories_per_s"] = dcfg.num_trajectories / max(stats["wall_s"], 1e-9)
    return ds.load_dataset(out), stats
