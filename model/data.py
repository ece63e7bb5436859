"""Training windows from a labelled dataset with features, assembled per batch from memory-mapped arrays.

A sample is frame i >= m - 1 of a trajectory (the first m - 1 frames are the predictor's warm-up):
its window is frames i - m + 1 .. i of every input, its past risks are the labels of frames
i - m + 1 .. i - 1 (perturbed with Gaussian noise in training only), its targets are the risk and the
class label of frame i. Nothing is materialised up front: a batch gathers its m frames per sample
from the memory-mapped ``frames/`` and ``features/`` arrays, so the paper-scale dataset with images
trains within a few GB of host RAM.

Past-risk augmentation (training only, paper appendix "Past Risk Data Augmentation"): at inference the
past risks are the model's own predictions, which start at 0 and err. So every training window gets
Gaussian noise of a per-window scale drawn from U(0, ``past_risk_noise``), as one offset for the
whole window plus a per-frame jitter of the same scale, and a ``past_risk_dropout`` share of windows
sees all-zero past risks (what the predictor feeds back before it has raised any risk), which keeps
the network from copying its last risk instead of reading the observation.

Batches are balanced: ``high_risk_fraction`` of every batch is drawn from samples with risk >= 0.5,
the rest from the others. Batch ``s`` depends only on (seed, s), so a resumed run sees exactly the
batches an uninterrupted one would.
"""

from __future__ import annotations

import dataclasses
from typing import Any

import numpy as np

from prefail_jax.errors import DatasetError
from prefail_jax.model.config import ModelConfig
from prefail_jax.model.inputs import SCHEMA, numeric, per_frame


def input_array(data, features: dict[str, np.ndarray], name: str) -> np.ndarray:
    """The (F, ...) per-frame array of input ``name``, from where the schema says it lives."""
    return features[name] if SCHEMA[name].source == "features" else data.frames[name]


@dataclasses.dataclass
class WindowSource:
    """Windows of one split. ``frames`` holds the global index of every sample's last frame."""

    data: Any  # a labeling.Dataset: path, manifest, offsets, frames, trajectories, split(), relabel()
    features: dict[str, np.ndarray]
    cfg: ModelConfig
    trajectories: np.ndarray  # trajectory indices of the split
    frames: np.ndarray  # (S,) int64 global frame index of each sample
    high: np.ndarray  # (S,) bool: risk >= 0.5
    risk: np.ndarray  # (F,) the risk label of every frame (the dataset's, or re-interpolated)
    label: np.ndarray  # (F,) int8 class of every frame: 1 strictly after the target's t_stop

    @classmethod
    def build(cls, data, features: dict[str, np.ndarray], cfg: ModelConfig, split: str,
              curve: str = "dataset", anticipation: int = 0) -> "WindowSource":
        """Windows of ``split``; ``curve`` re-interpolates the risk labels from t_stop and t_fail with
        another curve (``hermite``, ``bezier``, ``linear``, ``step``: paper Table III) instead of the
        dataset's own; ``anticipation`` > 0 moves the target's t_stop that many frames earlier."""
        check_inputs(data, features, cfg)
        traj = data.split(split)
        m = cfg.window
        starts, ends = data.offsets[traj] + m - 1, data.offsets[traj + 1]
        frames = np.concatenate([np.arange(a, b) for a, b in zip(starts, ends)] or [np.zeros(0, np.int64)])
        frames = frames.astype(np.int64)
        if curve == "dataset" and not anticipation:
            risk, label = np.asarray(data.frames["risk"]), np.asarray(data.frames["label"])
        else:
            risk, label = data.relabel(curve, anticipation)
        return cls(data, features, cfg, traj, frames, risk[frames] >= 0.5, risk, label)

    def __len__(self) -> int:
        return int(self.frames.size)

    def window(self, last: np.ndarray) -> dict[str, np.ndarray]:
        """Inputs of the windows ending at global frames ``last`` (B,), ground-truth past risks."""
        m = self.cfg.window
        idx = last[:, None] - (m - 1) + np.arange(m)[None]  # (B, m)
        flat = np.sort(np.unique(idx))  # memmap reads in order, once per frame
        pos = np.searchsorted(flat, idx)
        out = {}
        for name in per_frame(self.cfg.inputs):
            arr = input_array(self.data, self.features, name)
            out[name] = np.asarray(arr[flat], SCHEMA[name].dtype)[pos]
        if self.cfg.use_past_risk:
            out["past_risk"] = self.risk[flat].astype(np.float32)[pos[:, :-1]]
        return out

    def targets(self, last: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(risk, class) of the frames ``last`` (the target's: re-drawn or moved earlier if configured)."""
        return self.risk[last].astype(np.float32), self.label[last].astype(np.float32)


def check_inputs(data, features: dict[str, np.ndarray], cfg: ModelConfig) -> None:
    """Raises ``DatasetError`` when the dataset lacks something the network reads."""
    names = per_frame(cfg.inputs)
    missing = [n for n in names if SCHEMA[n].source == "features" and n not in features]
    if missing:
        raise DatasetError(f"{data.path}: features lack {missing}; run prefail_jax.perception.features.extract_features "
                           f"(images=True for images) on it, or leave those inputs out of model.inputs")
    for name in names:
        if SCHEMA[name].source == "frames" and name not in data.frames:
            raise DatasetError(f"{data.path}: frames lack {name!r}")
    arrays = {n: input_array(data, features, n) for n in numeric() if cfg.uses(n)}
    arrays["risk"] = data.frames["risk"]
    for name, arr in arrays.items():
        for lo in range(0, arr.shape[0], 1 << 18):
            bad = ~np.isfinite(np.asarray(arr[lo:lo + (1 << 18)]))
            if bad.any():
                row = lo + int(np.flatnonzero(bad.reshape(bad.shape[0], -1).any(1))[0])
                raise DatasetError(f"{data.path}: {name} has non-finite values (first at frame {row})")


def input_statistics(source: WindowSource, max_frames: int = 200_000, seed: int = 0) -> dict[str, np.ndarray]:
    """Mean and standard deviation of each numeric input over (a sample of) the split's frames."""
    rng = np.random.default_rng(seed)
    lo, hi = source.data.offsets[source.trajectories], source.data.offsets[source.trajectories + 1]
    frames = np.concatenate([np.arange(a, b) for a, b in zip(lo, hi)])
    if frames.size > max_frames:
        frames = np.sort(rng.choice(frames, max_frames, replace=False))
    stats = {}
    for name in numeric():
        if not source.cfg.uses(name):
            continue
        arr = input_array(source.data, source.features, name)
        values = np.asarray(arr[frames], np.float64)
        if not np.all(np.isfinite(values)):
            raise DatasetError(f"{source.data.path}: {name} has non-finite values")
        stats[f"{name}_mean"] = values.mean(0).astype(np.float32)
        stats[f"{name}_std"] = np.maximum(values.std(0), 1e-3).astype(np.float32)
    return stats


class BalancedSampler:
    """Batch ``step`` of a run: a fixed share of high-risk samples, drawn with replacement."""

    def __init__(self, source: WindowSource, batch_size: int, high_fraction: float, noise: float, seed: int,
                 dropout: float = 0.0):
        if len(source) == 0:
            raise DatasetError("the training split has no samples (trajectories shorter than the window?)")
        self.source, self.batch_size, self.noise, self.seed = source, batch_size, noise, seed
        self.dropout = dropout
        self.high_idx, self.low_idx = np.flatnonzero(source.high), np.flatnonzero(~source.high)
        n_high = int(round(batch_size * high_fraction))
        if self.high_idx.size == 0 and n_high > 0:
            raise DatasetError("the training split has no high-risk frames (no failures): balanced batches "
                               "need some, or set train.high_risk_fraction=0")
        if self.low_idx.size == 0 and n_high < batch_size:
            raise DatasetError("the training split has no low-risk frames")
        self.n_high = n_high

    def indices(self, step: int) -> np.ndarray:
        rng = np.random.default_rng([self.seed, step])
        high = self.high_idx[rng.integers(0, self.high_idx.size, self.n_high)] if self.n_high else []
        low = self.low_idx[rng.integers(0, self.low_idx.size, self.batch_size - self.n_high)] \
            if self.n_high < self.batch_size else []
        return self.source.frames[np.concatenate([high, low]).astype(np.int64)]

    def batch(self, step: int) -> tuple[dict[str, np.ndarray], np.ndarray, np.ndarray]:
        """(window, risk, label) of training batch ``step``; past risks carry the training noise."""
        last = self.indices(step)
        window = self.source.window(last)
        if "past_risk" in window and (self.noise > 0 or self.dropout > 0):
            rng = np.random.default_rng([self.seed, step, 1])
            past = window["past_risk"]
            scale = rng.uniform(0.0, self.noise, (past.shape[0], 1))
            noisy = past + scale * (rng.normal(size=(past.shape[0], 1)) + rng.normal(size=past.shape))
            noisy = np.where(rng.random((past.shape[0], 1)) < self.dropout, 0.0, noisy)
            window["past_risk"] = np.clip(noisy, 0.0, 1.0).astype(np.float32)
        risk, label = self.source.targets(last)
        return window, risk, label
