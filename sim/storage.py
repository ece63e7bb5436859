"""Saving a simulated batch: one ``.npy`` per array plus ``batch.json``, written atomically.

Layout of a batch directory::

    batch.json              schema version, package version, config, seed, backend, summary
    scenario/<field>.npy    every Scenario field, leading axis B
    rollout/<field>.npy     every Rollout field, (B,) or (B, T, ...)

The directory is first written under a temporary name beside the target and renamed at the end, so an
interrupted run never leaves a batch that looks complete.
"""

from __future__ import annotations

import dataclasses
import json
import os
from pathlib import Path

import numpy as np

import prefail_jax
from prefail_jax.atomic import atomic_directory
from prefail_jax.sim.config import SimConfig
from prefail_jax.sim.types import Rollout, Scenario

SCHEMA_VERSION = 1


def summarize(rollout: Rollout, steps_per_second: float | None = None) -> dict:
    """Counts and rates of a batch: failures are counted among valid rollouts only."""
    valid = np.asarray(rollout.valid)
    failed = np.asarray(rollout.failed)
    n_valid = int(valid.sum())
    out = {
        "rollouts": int(valid.size), "valid": n_valid, "invalid": int(valid.size - n_valid),
        "failed": int(failed.sum()),
        "fail_rate": float(failed.sum() / max(n_valid, 1)),
        "invalid_rate": float(1 - n_valid / max(valid.size, 1)),
        "median_fail_frame": float(np.median(rollout.fail_frame[failed])) if failed.any() else None,
    }
    if steps_per_second is not None:
        out["steps_per_second"] = float(steps_per_second)
    return out


def save_batch(path: str | os.PathLike, cfg: SimConfig, scenarios: Scenario, rollout: Rollout,
               meta: dict | None = None) -> Path:
    """Writes the batch to ``path`` atomically; refuses to overwrite an existing directory."""
    with atomic_directory(path) as tmp:
        for group, obj in (("scenario", scenarios), ("rollout", rollout)):
            (tmp / group).mkdir()
            for f in dataclasses.fields(obj):
                np.save(tmp / group / f"{f.name}.npy", np.asarray(getattr(obj, f.name)))
        info = {"schema_version": SCHEMA_VERSION, "package_version": prefail_jax.__version__,
                "config": cfg.to_dict(), "summary": summarize(rollout), **(meta or {})}
        (tmp / "batch.json").write_text(json.dumps(info, indent=2))
    return Path(path)


def load_batch(path: str | os.PathLike, mmap: bool = True) -> tuple[SimConfig, Scenario, Rollout, dict]:
    """Reads a batch written by ``save_batch`` (arrays memory-mapped by default)."""
    path = Path(path)
    meta_file = path / "batch.json"
    if not meta_file.is_file():
        raise FileNotFoundError(f"{path}: no batch.json; not a simulated batch")
    meta = json.loads(meta_file.read_text())
    if meta.get("schema_version") != SCHEMA_VERSION:
        raise ValueError(f"{path}: schema version {meta.get('schema_version')} != {SCHEMA_VERSION}")
    parts = []
    for group, cls in (("scenario", Scenario), ("rollout", Rollout)):
        values = {}
        for f in dataclasses.fields(cls):
            file = path / group / f"{f.name}.npy"
            if not file.is_file():
                raise ValueError(f"{path}: missing {group}/{f.name}.npy")
            values[f.name] = np.load(file, mmap_mode="r" if mmap else None)
        parts.append(cls(**values))
    return SimConfig.from_dict(meta["config"]), parts[0], parts[1], meta
