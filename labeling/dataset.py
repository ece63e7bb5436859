"""Labelled datasets on disk: memory-mappable ``.npy`` arrays plus ``manifest.json``.

Layout of a dataset directory (N trajectories, F frames in all after the hard cut-off)::

    manifest.json                 schema version, configs, seeds, counts, failure rate, e-stop model,
                                  backend, package version, and the shape and dtype of every array
    offsets.npy                   (N + 1,) int64: trajectory i is frames offsets[i]:offsets[i + 1]
    frames/<name>.npy             (F, ...) per-frame arrays of all trajectories, concatenated
    trajectories/<name>.npy       (N, ...) per-trajectory arrays (t_fail, t_stop, split, ...)
    scenario/<field>.npy          (N, ...) every ``Scenario`` field (what was simulated)

Per-frame arrays: ``time`` (s), ``joint_pos``/``joint_vel`` (6), ``ee_pos`` (3), ``object_pos``,
``object_quat`` (wxyz), ``carrier_pos``, ``carrier_quat``, ``object_com_z``, ``carrier_com_z``,
``risk`` (float32 in [0, 1]) and ``label`` (int8, 1 after t_stop). Frames after t_fail are cut off.
Per-trajectory: ``t_fail``/``t_stop`` (int32, -1 when none), ``failed``, ``monotone``, ``length``,
``split`` (int8: 0 train, 1 validation, 2 test), ``family`` (int32 index into the manifest's
``families``). Invalid rollouts are never written; the manifest counts them.

Every directory is written under a temporary name and renamed at the end, so a crash never leaves a
dataset that loads. ``load_dataset`` checks the schema, every array's shape and dtype against the
manifest and the offsets, and that float arrays are finite; anything else raises ``DatasetError``.
"""

from __future__ import annotations

import dataclasses
import json
import os
from pathlib import Path
from typing import Any, Iterable

import numpy as np

import prefail_jax
from prefail_jax.atomic import atomic_directory
from prefail_jax.errors import DatasetError
from prefail_jax.sim.types import Rollout, Scenario

SCHEMA_VERSION = 1
FRAME_FIELDS = ("time", "joint_pos", "joint_vel", "ee_pos", "object_pos", "object_quat", "carrier_pos",
                "carrier_quat", "object_com_z", "carrier_com_z")
RECORDED_FIELDS = ("time", "joint_pos", "joint_vel", "ee_pos")
"""The per-frame arrays of a dataset ingested from a real robot's recordings (``manifest["source"] ==
"recording"``, ``prefail_jax.ingest``): no object poses and no scenario arrays, which only a simulator
knows."""
SPLITS = {"train": 0, "val": 1, "test": 2}


@dataclasses.dataclass
class Dataset:
    """A loaded dataset; arrays are memory-mapped (read-only) unless loaded with ``mmap=False``."""

    path: Path
    manifest: dict
    offsets: np.ndarray
    frames: dict[str, np.ndarray]
    trajectories: dict[str, np.ndarray]
    scenario: Scenario | None  # None for recordings of a real robot

    @property
    def simulated(self) -> bool:
        """True for a simulated dataset; False for one ingested from recordings (no scenario, no poses)."""
        return self.scenario is not None

    def require_scenario(self, what: str) -> Scenario:
        """The scenario arrays, or a ``DatasetError`` saying that ``what`` needs a simulated dataset."""
        if self.scenario is None:
            raise DatasetError(f"{self.path}: {what} re-simulates or projects the scenarios, and this dataset "
                               f"was ingested from recordings (it has none)")
        return self.scenario

    def with_splits(self, split: np.ndarray) -> "Dataset":
        """The same dataset with other split ids ((N,) int8: 0 train, 1 val, 2 test, -1 in none;
        cross-validation, or training on a subset)."""
        split = np.asarray(split, np.int8)
        if split.shape != (len(self),) or not np.isin(split, [-1, *SPLITS.values()]).all():
            raise ValueError(f"split: expected ({len(self)},) ids in -1, {sorted(SPLITS.values())}, got {split.shape}")
        return dataclasses.replace(self, trajectories={**self.trajectories, "split": split})

    def relabel(self, curve: str = "dataset", anticipation: int = 0) -> tuple[np.ndarray, np.ndarray]:
        """(F,) float32 risk and (F,) int8 class of every frame, re-drawn with ``curve`` (``hermite``,
        ``bezier``, ``linear``, ``step``, or ``dataset``: the one the dataset was labelled with) from the
        trajectories' t_stop and t_fail, with t_stop ``anticipation`` frames earlier (never before frame
        0); unpreventable failures keep -1."""
        from prefail_jax.labeling.curves import class_labels, risk_curves

        if curve == "dataset":
            curve = self.manifest.get("label", {}).get("curve", "hermite")

        lengths = self.trajectories["length"]
        t_stop = np.asarray(self.trajectories["t_stop"]).astype(np.int64)
        t_stop = np.where(t_stop >= 0, np.maximum(t_stop - anticipation, 0), t_stop)
        t_fail, t_max = self.trajectories["t_fail"], int(lengths.max())
        curves = np.asarray(risk_curves(t_stop, t_fail, t_max, curve))
        classes = np.asarray(class_labels(t_stop, t_fail, t_max))
        join = lambda a: np.concatenate([a[i, :n] for i, n in enumerate(lengths)])
        return join(curves).astype(np.float32), join(classes).astype(np.int8)

    def __len__(self) -> int:
        return self.offsets.size - 1

    @property
    def num_frames(self) -> int:
        return int(self.offsets[-1])

    def split(self, name: str) -> np.ndarray:
        """Trajectory indices of the ``train``, ``val`` or ``test`` split."""
        if name not in SPLITS:
            raise ValueError(f"split: unknown {name!r}; choose from {sorted(SPLITS)}")
        return np.flatnonzero(self.trajectories["split"] == SPLITS[name])

    def padded_frames(self, traj: np.ndarray, t_max: int) -> np.ndarray:
        """(B, t_max) global frame index of every frame of trajectories ``traj``, each trajectory's last
        frame repeated past its end (fixed-shape batches of trajectories)."""
        lengths = self.trajectories["length"][traj]
        return self.offsets[traj][:, None] + np.minimum(np.arange(t_max)[None], lengths[:, None] - 1)

    def trajectory(self, i: int) -> dict[str, np.ndarray]:
        """Per-frame arrays of trajectory ``i`` (views) plus its per-trajectory values."""
        lo, hi = int(self.offsets[i]), int(self.offsets[i + 1])
        out = {k: v[lo:hi] for k, v in self.frames.items()}
        out.update({k: v[i] for k, v in self.trajectories.items()})
        return out


def gather_frames(array: np.ndarray, frames: np.ndarray) -> np.ndarray:
    """Rows ``frames`` (any shape of global frame indices) of a per-frame array, shaped
    ``frames.shape + array.shape[1:]``."""
    return np.asarray(array[frames.ravel()]).reshape(frames.shape + array.shape[1:])


def scatter_padded(dest: np.ndarray, data: Dataset, first: int, values: np.ndarray) -> None:
    """Writes a chunk of padded per-trajectory values (B, T, ...) of trajectories ``first``, ``first`` + 1,
    ... (as ``padded_frames`` gathers them) into the per-frame array ``dest`` (F, ...): each trajectory's
    own frames only; rows past the dataset's last trajectory (a chunk's clipped repeats) are skipped."""
    lengths = data.trajectories["length"]
    for j, i in enumerate(range(first, min(first + values.shape[0], len(data)))):
        dest[data.offsets[i]:data.offsets[i + 1]] = values[j, :lengths[i]]


def trajectory_arrays(scn: Scenario, rollout: Rollout, labels, family_index: np.ndarray | None = None
                      ) -> tuple[np.ndarray, dict, dict, dict]:
    """The valid trajectories of a labelled batch as (offsets, frames, trajectories, scenario) arrays,
    cut off after t_fail. ``family_index`` maps the batch's bucket to the manifest's families."""
    keep = np.flatnonzero(np.asarray(labels.valid))
    length = np.asarray(labels.length)[keep].astype(np.int64)
    offsets = np.concatenate([[0], np.cumsum(length)]).astype(np.int64)
    rows = np.repeat(keep, length)
    cols = np.concatenate([np.arange(n) for n in length]) if keep.size else np.zeros(0, np.int64)
    frames = {k: np.asarray(getattr(rollout, k))[rows, cols] for k in FRAME_FIELDS}
    frames["risk"] = np.asarray(labels.risk, np.float32)[rows, cols]
    frames["label"] = np.asarray(labels.label, np.int8)[rows, cols]
    bucket = np.asarray(scn.bucket)[keep]
    traj = {
        "t_fail": np.asarray(labels.t_fail, np.int32)[keep],
        "t_stop": np.asarray(labels.t_stop, np.int32)[keep],
        "failed": np.asarray(labels.failed, bool)[keep],
        "monotone": np.asarray(labels.monotone, bool)[keep],
        "length": length.astype(np.int32),
        "family": (bucket if family_index is None else family_index[bucket]).astype(np.int32),
    }
    scenario = {f.name: np.asarray(getattr(scn, f.name))[keep] for f in dataclasses.fields(Scenario)}
    return offsets, frames, traj, scenario


def stratified_split(failed: np.ndarray, family: np.ndarray, shares=(0.8, 0.1, 0.1), seed: int = 0
                     ) -> np.ndarray:
    """(N,) int8 split ids: within every (failed, family) stratum the trajectories are shuffled and
    cut by ``shares``, so failures and successes (and boxes and diverse shapes) spread evenly."""
    rng = np.random.default_rng(seed)
    split = np.zeros(failed.size, np.int8)
    bounds = np.cumsum(shares)[:2]
    for f in np.unique(failed):
        for fam in np.unique(family):
            idx = np.flatnonzero((failed == f) & (family == fam))
            idx = rng.permutation(idx)
            n = idx.size
            cut = np.round(bounds * n).astype(int)
            split[idx[cut[0]:cut[1]]] = 1
            split[idx[cut[1]:]] = 2
    return split


def save_arrays(directory: Path, offsets: np.ndarray, frames: dict, traj: dict, scenario: dict,
                manifest: dict) -> None:
    """Writes the arrays and manifest of one dataset into an existing empty ``directory`` (the caller
    makes it atomic: ``write_arrays``, or a writer that adds ``features/`` in the same step)."""
    arrays = {"offsets": offsets}
    arrays.update({f"frames/{k}": v for k, v in frames.items()})
    arrays.update({f"trajectories/{k}": v for k, v in traj.items()})
    arrays.update({f"scenario/{k}": v for k, v in scenario.items()})
    for group in ("frames", "trajectories", "scenario"):
        (directory / group).mkdir()
    for name, value in arrays.items():
        np.save(directory / f"{name}.npy", np.ascontiguousarray(value))
    manifest = {**manifest, "schema_version": SCHEMA_VERSION, "package_version": prefail_jax.__version__,
                "arrays": {k: {"shape": list(v.shape), "dtype": str(v.dtype)} for k, v in arrays.items()}}
    with open(directory / "manifest.json", "w") as f:
        json.dump(manifest, f, indent=2)


def stratified_folds(failed: np.ndarray, family: np.ndarray, k: int, seed: int = 0) -> np.ndarray:
    """(N,) int fold ids 0..k-1 for k-fold cross-validation: within every (failed, family) stratum the
    trajectories are shuffled and dealt round-robin, so every fold holds its share of failures."""
    if not 2 <= k <= failed.size:
        raise ValueError(f"folds: expected 2 to {failed.size} (the trajectories), got {k}")
    rng = np.random.default_rng(seed)
    folds = np.zeros(failed.size, np.int64)
    start = 0
    for f in np.unique(failed):
        for fam in np.unique(family):
            idx = rng.permutation(np.flatnonzero((failed == f) & (family == fam)))
            folds[idx] = (start + np.arange(idx.size)) % k
            start += idx.size  # the next stratum continues the deal: folds stay even in size
    return folds


def write_arrays(path: str | os.PathLike, offsets: np.ndarray, frames: dict, traj: dict,
                 scenario: dict, manifest: dict) -> Path:
    """Writes one dataset (or shard) directory atomically; refuses to overwrite."""
    with atomic_directory(path) as tmp:
        save_arrays(tmp, offsets, frames, traj, scenario, manifest)
    return Path(path)


def load_dataset(path: str | os.PathLike, mmap: bool = True, check_finite: bool = True) -> Dataset:
    """Loads and validates a dataset (or shard) directory."""
    path = Path(path)
    manifest_file = path / "manifest.json"
    if not manifest_file.is_file():
        raise DatasetError(f"{path}: no manifest.json (not a dataset, or a run that never finished)")
    try:
        manifest = json.loads(manifest_file.read_text())
    except json.JSONDecodeError as err:
        raise DatasetError(f"{manifest_file}: not valid JSON ({err})") from None
    if manifest.get("schema_version") != SCHEMA_VERSION:
        raise DatasetError(f"{path}: schema version {manifest.get('schema_version')!r}, this package "
                           f"reads {SCHEMA_VERSION}")
    arrays = {}
    for name, spec in manifest.get("arrays", {}).items():
        file = path / f"{name}.npy"
        if not file.is_file():
            raise DatasetError(f"{path}: {name}.npy is missing")
        try:
            arr = np.load(file, mmap_mode="r" if mmap else None, allow_pickle=False)
        except (ValueError, OSError, EOFError) as err:
            raise DatasetError(f"{file}: unreadable or truncated ({err})") from None
        if list(arr.shape) != spec["shape"] or str(arr.dtype) != spec["dtype"]:
            raise DatasetError(f"{file}: {arr.dtype}{list(arr.shape)} does not match the manifest's "
                               f"{spec['dtype']}{spec['shape']}")
        arrays[name] = arr
    recorded = manifest.get("source", "simulation") == "recording"
    fields = RECORDED_FIELDS if recorded else FRAME_FIELDS
    required = (["offsets"] + [f"frames/{k}" for k in fields + ("risk", "label")]
                + [f"trajectories/{k}" for k in ("t_fail", "t_stop", "failed", "length", "family")])
    missing = [r for r in required if r not in arrays]
    if missing:
        raise DatasetError(f"{path}: the manifest lists no {missing}")
    offsets = np.asarray(arrays["offsets"])
    n = offsets.size - 1
    if n < 0 or offsets[0] != 0 or np.any(np.diff(offsets) < 1):
        raise DatasetError(f"{path}: offsets must start at 0 and increase")
    for name, arr in arrays.items():
        group = name.split("/")[0]
        expect = offsets[-1] if group == "frames" else n if group in ("trajectories", "scenario") else None
        if expect is not None and arr.shape[0] != expect:
            raise DatasetError(f"{path}: {name} has {arr.shape[0]} rows, expected {expect}")
        if check_finite and arr.dtype.kind == "f":
            for lo in range(0, arr.shape[0], 1 << 16):
                if not np.all(np.isfinite(arr[lo:lo + (1 << 16)])):
                    raise DatasetError(f"{path}: {name} holds non-finite values")
    if not np.array_equal(np.diff(offsets), arrays["trajectories/length"]):
        raise DatasetError(f"{path}: trajectories/length disagrees with offsets")
    group = lambda g: {k.split("/", 1)[1]: v for k, v in arrays.items() if k.startswith(g + "/")}
    scn_fields = group("scenario")
    missing = [f.name for f in dataclasses.fields(Scenario) if f.name not in scn_fields]
    if missing and not recorded:
        raise DatasetError(f"{path}: scenario arrays missing: {missing}")
    return Dataset(path=path, manifest=manifest, offsets=offsets, frames=group("frames"),
                   trajectories=group("trajectories"), scenario=None if recorded else Scenario(**scn_fields))


def concatenate(parts: Iterable[Dataset]) -> tuple[np.ndarray, dict, dict, dict]:
    """Arrays of several shards joined in order (frames, trajectories, scenario, offsets)."""
    parts = list(parts)
    if not parts:
        raise DatasetError("no shards to join")
    lengths = np.concatenate([p.trajectories["length"] for p in parts]).astype(np.int64)
    offsets = np.concatenate([[0], np.cumsum(lengths)]).astype(np.int64)
    join = lambda get: {k: np.concatenate([np.asarray(get(p)[k]) for p in parts]) for k in get(parts[0])}
    scenario = {f.name: np.concatenate([np.asarray(getattr(p.scenario, f.name)) for p in parts])
                for f in dataclasses.fields(Scenario)}
    return offsets, join(lambda p: p.frames), join(lambda p: p.trajectories), scenario


def summarize_labels(traj: dict[str, np.ndarray], invalid: int, families: list[str]) -> dict[str, Any]:
    """Counts for a manifest: trajectories, failures, failure rate, per family, monotonicity."""
    failed = traj["failed"]
    n = int(failed.size)
    out = {"trajectories": n, "failures": int(failed.sum()), "successes": int(n - failed.sum()),
           "invalid_excluded": int(invalid), "failure_rate": float(failed.mean()) if n else 0.0,
           "non_monotone": int((~traj["monotone"]).sum()) if "monotone" in traj else None,
           "no_safe_frame": int((failed & (traj["t_stop"] < 0)).sum())}
    out["per_family"] = {fam: {"trajectories": int((traj["family"] == k).sum()),
                               "failures": int((failed & (traj["family"] == k)).sum())}
                         for k, fam in enumerate(families)}
    return out
