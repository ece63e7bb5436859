"""Generating a labelled dataset end to end: sample, simulate, label, write; sharded and resumable.

``generate_dataset(out, dataset_cfg, label_cfg)`` splits the run into shards of
``dataset_cfg.shard_size`` scenarios. Shard i samples its scenarios from ``fold_in(key(seed), i)``, so a
shard's content does not depend on which shards ran before it. Finished shards are written atomically
under ``<out>.partial/``; a rerun with the same settings skips them. When every shard is there they are
joined, split 8:1:1 stratified by outcome and family, written atomically to ``out``, and the partial
directory is removed. The device labeller takes shards in groups of up to ``DEVICE_GROUP`` scenarios
(one labelling per group, then each shard written), so that its calls fill the accelerator.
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


def _shard_count(dcfg: DatasetConfig, index: int) -> int:
    """Scenarios in shard ``index`` (the last shard holds the rest)."""
    return min(dcfg.shard_size, dcfg.num_trajectories - index * dcfg.shard_size)


def shard_scenarios(dcfg: DatasetConfig, index: int):
    """The scenarios of shard ``index`` (deterministic in the seed and the index)."""
    key = jax.random.fold_in(jax.random.key(dcfg.seed), index)
    return sample_scenarios(key, dcfg.sim_config(), _shard_count(dcfg, index))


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


DEVICE_GROUP = 16384
"""Scenarios the device labeller takes in one go: shards are labelled together up to this many, since
its calls are sized by the group's largest shape bucket and a small shard's calls would leave most
lanes of the accelerator idle (the paper preset's three 2,048-scenario shards: 18 calls of about 350
scenarios each, against 6 of about 1,000). The host path labels shard by shard."""


def _shard_groups(indices: list[int], dcfg: DatasetConfig, on_device: bool) -> list[list[int]]:
    """Shard ``indices`` in the groups that are simulated and labelled together."""
    size = max(1, DEVICE_GROUP // dcfg.shard_size) if on_device else 1
    return [indices[k:k + size] for k in range(0, len(indices), size)]


def _group_scenarios(dcfg: DatasetConfig, indices: list[int]):
    """The scenarios of shards ``indices``, one batch in their order."""
    parts = [shard_scenarios(dcfg, i) for i in indices]
    return parts[0] if len(parts) == 1 else jax.tree.map(lambda *x: np.concatenate(x), *parts)


def _load_shard(shard_dir: Path) -> ds.Dataset | None:
    """A finished shard from disk, or None (a shard that never finished cleanly is removed)."""
    if shard_dir.exists():
        try:
            return ds.load_dataset(shard_dir)
        except ds.DatasetError:
            shutil.rmtree(shard_dir)  # never finished cleanly: redo it
    return None


def _shard_group(indices: list[int], partial: Path, dcfg: DatasetConfig, sim: Simulator, labeler: Labeler,
                 stats: dict) -> list[tuple[ds.Dataset, bool]]:
    """Shards ``indices`` as (dataset, resumed): the finished ones from disk, the others simulated and
    labelled together, then written shard by shard."""
    done = {i: _load_shard(partial / f"shard_{i:05d}") for i in indices}
    todo = [i for i in indices if done[i] is None]
    if todo:
        scn = _group_scenarios(dcfg, todo)
        t0 = time.perf_counter()
        if labeler.on_device:  # rollouts and search in one jitted loop: no separate simulate time
            rollout, labels = labeler.label_scenarios(scn)
            t1 = t0
        else:
            rollout = sim.rollout(scn)
            t1 = time.perf_counter()
            labels = labeler.label(scn, rollout)
        stats["simulate_s"] += t1 - t0
        stats["label_s"] += time.perf_counter() - t1
        lo = 0
        for i in todo:
            rows = slice(lo, lo + _shard_count(dcfg, i))  # views: the group's arrays are not copied
            lo = rows.stop
            parts = tuple(jax.tree.map(lambda x: np.asarray(x)[rows], t) for t in (scn, rollout, labels))
            done[i] = _write_shard(i, partial / f"shard_{i:05d}", *parts, stats)
    return [(done[i], i not in todo) for i in indices]


def _write_shard(i: int, shard_dir: Path, scn, rollout, labels, stats: dict) -> ds.Dataset:
    """Writes shard ``i`` atomically and reopens it memory-mapped, so finished shards leave memory."""
    t0 = time.perf_counter()
    offsets, frames, traj, scenario = ds.trajectory_arrays(scn, rollout, labels)
    ds.write_arrays(shard_dir, offsets, frames, traj, scenario,
                    {"shard": i, "scenarios": scn.batch_size, "invalid": int((~np.asarray(labels.valid)).sum())})
    stats["write_s"] += time.perf_counter() - t0
    # Just written, so no finiteness pass (the joined dataset is checked when it is loaded at the end).
    return ds.load_dataset(shard_dir, check_finite=False)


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
    num_shards = math.ceil(dcfg.num_trajectories / dcfg.shard_size)
    # Across hosts (jax.distributed), process p labels shards p, p + P, ...; process 0 then waits for
    # the others' shards (a shared filesystem) and writes the dataset.
    rank, ranks = jax.process_index(), jax.process_count()
    groups = _shard_groups(list(range(rank, num_shards, ranks)), dcfg, labeler.on_device)
    if labeler.on_device:  # the first group fixes the device labeller's call size, resumed or not: the same labels
        labeler.prepare(_group_scenarios(dcfg, _shard_groups(list(range(num_shards)), dcfg, True)[0]))
    stats = {"shards": num_shards, "resumed_shards": 0, "simulate_s": 0.0, "label_s": 0.0, "write_s": 0.0}
    start = time.perf_counter()
    bar = tqdm(total=dcfg.num_trajectories, unit="traj", desc=f"labelling ({sim.backend})", disable=not progress)
    shards = []
    for group in groups:
        for shard, resumed in _shard_group(group, partial, dcfg, sim, labeler, stats):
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
