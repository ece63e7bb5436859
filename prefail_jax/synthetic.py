"""Synthetic labelled datasets with features, in the real on-disk formats, of any size.

The failures announce themselves: from a few frames before t_stop the relative motion grows and a
bright patch appears in the top camera's image, so a network can learn them in a few hundred steps.
Loading, training and evaluation run on such a dataset unchanged. Uses: tests (tiny sizes), and the
memory benchmark (``benchmarks/bench_memory.py``), which needs a dataset of the paper's size with
images (about 21 GB at 64x64) without simulating it. Images are written straight into a memory-mapped
``.npy`` file, chunk by chunk, so writing one never holds it in RAM.

    from prefail_jax.synthetic import write_synthetic_dataset
    write_synthetic_dataset("data/synthetic", n=40, length=24, image_size=16)
"""

from __future__ import annotations

import os
from pathlib import Path

import jax
import numpy as np

from prefail_jax.perception.features import write_features_manifest
from prefail_jax.perception.relative_motion import DEFAULT_REFERENCE
from prefail_jax.model.inputs import SCHEMA
from prefail_jax.labeling.curves import risk_curve
from prefail_jax.labeling.dataset import stratified_split, write_arrays
from prefail_jax.sim import SimConfig, sample_scenarios

ONSET_FRAMES = 4  # the signal starts this many frames before t_stop


def write_synthetic_dataset(path: str | os.PathLike, n: int = 40, length: int = 24, image_size: int = 16,
                            seed: int = 0, chunk_frames: int = 16384) -> Path:
    """Writes a dataset of ``n`` trajectories (every other one fails) of up to ``length`` frames with
    motion features (and the schema's other numeric inputs) and (F, 2, image_size, image_size, 3) uint8
    images; returns its path."""
    if n < 10 or length < 12 or image_size < 4:
        raise ValueError(f"synthetic dataset: need n >= 10 (8:1:1 split), length >= 12 and image_size >= 4, "
                         f"got n={n}, length={length}, image_size={image_size}")
    path = Path(path)
    rng = np.random.default_rng(seed)
    cfg = SimConfig()
    scn = jax.tree.map(np.asarray, sample_scenarios(jax.random.key(seed), cfg, n))
    traj, offsets = _trajectories(rng, n, length)
    traj["split"] = stratified_split(traj["failed"], traj["family"], seed=seed).astype(np.int8)
    frames, ramp = _frames(rng, cfg, traj, offsets)
    manifest = {"config": {}, "sim": cfg.to_dict(), "families": list(cfg.object.families),
                "counts": {"trajectories": n, "failures": int(traj["failed"].sum())}, "synthetic": True}
    write_arrays(path, offsets, frames, traj, dict(vars(scn)), manifest)
    _write_features(path / "features", rng, ramp, image_size, chunk_frames)
    return path


def _trajectories(rng: np.random.Generator, n: int, length: int) -> tuple[dict, np.ndarray]:
    """Outcomes, t_fail, t_stop and lengths of ``n`` trajectories (every other one fails, and ends at
    its t_fail), and the frame offsets (n + 1,)."""
    failed = np.arange(n) % 2 == 0
    t_fail = np.where(failed, rng.integers(length - 8, length - 1, n), -1)
    t_stop = np.where(failed, t_fail - rng.integers(3, 6, n), -1)
    lengths = np.where(failed, t_fail + 1, length)
    offsets = np.concatenate([[0], np.cumsum(lengths)]).astype(np.int64)
    traj = {"t_fail": t_fail.astype(np.int32), "t_stop": t_stop.astype(np.int32), "failed": failed,
            "monotone": np.ones(n, bool), "length": lengths.astype(np.int32), "family": np.zeros(n, np.int32)}
    return traj, offsets


def _frames(rng: np.random.Generator, cfg: SimConfig, traj: dict, offsets: np.ndarray) -> tuple[dict, np.ndarray]:
    """The per-frame arrays (noise robot state, resting poses, the risk curves and labels), and the
    signal's ramp (F,): 0 until ``ONSET_FRAMES`` before a failure's t_stop, then 1, 2, ..."""
    n, total = len(traj["failed"]), int(offsets[-1])
    failed, t_stop = traj["failed"], traj["t_stop"]
    traj_of_frame = np.repeat(np.arange(n), traj["length"])
    step = np.arange(total) - offsets[traj_of_frame]  # frame index within its trajectory
    frames = {"time": (step / cfg.physics.frame_rate_hz).astype(np.float32),
              "joint_pos": rng.normal(0, 1, (total, 6)).astype(np.float32),
              "joint_vel": rng.normal(0, 1, (total, 6)).astype(np.float32),
              "ee_pos": rng.normal(0, 0.3, (total, 3)).astype(np.float32),
              "object_pos": np.zeros((total, 3), np.float32),
              "object_quat": np.tile(np.float32([1, 0, 0, 0]), (total, 1)),
              "carrier_pos": np.zeros((total, 3), np.float32),
              "carrier_quat": np.tile(np.float32([1, 0, 0, 0]), (total, 1)),
              "object_com_z": np.zeros(total, np.float32), "carrier_com_z": np.zeros(total, np.float32)}
    risk = np.zeros(total, np.float32)
    for i in np.flatnonzero(failed):
        lo, hi = offsets[i], offsets[i + 1]
        risk[lo:hi] = np.asarray(risk_curve(int(t_stop[i]), int(traj["t_fail"][i]), int(hi - lo), "hermite"))
    frames["risk"] = risk
    frames["label"] = (failed[traj_of_frame] & (step > t_stop[traj_of_frame])).astype(np.int8)
    onset = np.maximum(t_stop - ONSET_FRAMES, 0)[traj_of_frame]
    signal = failed[traj_of_frame] & (step >= onset)
    return frames, np.where(signal, step - onset, -1).astype(np.float32)


def _write_features(feat: Path, rng: np.random.Generator, ramp: np.ndarray, image_size: int,
                    chunk_frames: int) -> None:
    """``feat/``: motion that follows the signal, the schema's other numeric inputs as noise (except the
    privileged object state, whose carrier-frame x position and velocity follow it too: the object heads
    for the edge), and images with a bright patch in the top camera once the signal has begun."""
    total, signal = len(ramp), ramp >= 0
    ramp = np.maximum(ramp, 0.0)
    motion = rng.normal(0, 0.05, (total, 6)).astype(np.float32)
    motion[:, 0] += 0.2 * ramp
    motion[:, 3] -= 0.2 * ramp
    arrays = {"motion": motion}
    for name in ("rel_pose", "plan", "object_state", "physics_params"):
        arrays[name] = rng.normal(0, 0.05, (total,) + SCHEMA[name].shape).astype(np.float32)
    arrays["object_state"][:, 0] += 0.2 * ramp
    arrays["object_state"][:, 3] += 0.2 * signal
    feat.mkdir()
    for name, arr in arrays.items():
        np.save(feat / f"{name}.npy", arr)
    shape = (total, 2, image_size, image_size, 3)
    images = np.lib.format.open_memmap(feat / "images.npy", mode="w+", dtype=np.uint8, shape=shape)
    for lo in range(0, total, chunk_frames):
        hi = min(lo + chunk_frames, total)
        block = rng.integers(0, 40, (hi - lo,) + shape[1:], dtype=np.uint8)
        block[signal[lo:hi], 0, :4, :4] = 250  # the top camera's patch once the signal has begun
        images[lo:hi] = block
    images.flush()
    arrays["images"] = images
    write_features_manifest(feat, arrays, 64, "accumulate", {"iterations": 20, "trim": 1.0}, image_size,
                            reference=DEFAULT_REFERENCE, synthetic=True)
