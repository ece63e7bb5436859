"""Training batches gathered on the device: the split's per-frame inputs live in device memory and every
jitted train step draws its own balanced batch, so no window crosses the host-device link.

The host path (``prefail_jax.model.data.BalancedSampler``) assembles windows from memory-mapped arrays on
host threads: it serves data of any size but caps training near 10 k samples/s on the GPU machine. This
path serves whatever fits in device memory (``fits``): the paper preset's numeric inputs are ~0.2 GB,
its 64 x 64 images of both cameras ~20 GB. Same sampling as the host path (a ``high_risk_fraction``
share of frames with risk >= 0.5, drawn with replacement; past risks from the target with the per-window
noise scale and the all-zero dropout), drawn from ``jax.random`` with the key ``fold_in(key(seed),
step)``: batch ``s`` depends only on (seed, s), so a resumed run continues exactly. The draws differ
from the host path's NumPy ones: a run is reproducible within one path.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from prefail_jax.model.config import ModelConfig, TrainConfig
from prefail_jax.model.data import WindowSource, input_array
from prefail_jax.model.inputs import SCHEMA, per_frame


@struct.dataclass
class DeviceSource:
    """A split's training samples on the device."""

    arrays: dict  # name -> (F, ...) every per-frame input the model reads (all frames of the dataset)
    risk: jax.Array  # (F,) float32 target risk
    label: jax.Array  # (F,) float32 target class
    high: jax.Array  # (H,) int32 global frame index of the samples with risk >= 0.5
    low: jax.Array  # (L,) int32 the others


def source_bytes(source: WindowSource) -> int:
    """Device memory the split's inputs take (all frames of the dataset: windows index globally)."""
    total = 8 * source.data.num_frames
    for name in per_frame(source.cfg.inputs):
        arr = input_array(source.data, source.features, name)
        total += int(np.prod(arr.shape[1:], dtype=np.int64)) * arr.shape[0] * np.dtype(SCHEMA[name].dtype).itemsize
    return total


def fits(source: WindowSource, share: float = 0.5, device=None) -> bool:
    """Whether the inputs take at most ``share`` of the device's memory (False where it is not reported)."""
    device = device or jax.devices()[0]
    stats = device.memory_stats() if hasattr(device, "memory_stats") else None
    limit = (stats or {}).get("bytes_limit")
    return bool(limit) and source_bytes(source) <= share * limit


def to_device(source: WindowSource) -> DeviceSource:
    """Moves the split's inputs and targets to the default device."""
    arrays = {name: jax.device_put(np.asarray(input_array(source.data, source.features, name), SCHEMA[name].dtype))
              for name in per_frame(source.cfg.inputs)}
    frames = source.frames.astype(np.int32)
    return DeviceSource(arrays=arrays, risk=jnp.asarray(source.risk, jnp.float32),
                        label=jnp.asarray(source.label, jnp.float32), high=jnp.asarray(frames[source.high]),
                        low=jnp.asarray(frames[~source.high]))


def device_batch(source: DeviceSource, key: jax.Array, cfg: ModelConfig, t: TrainConfig):
    """(window, risk, label) of one balanced training batch drawn with ``key``; jittable (cfg, t static).

    Returns:
      window: name -> (B, m, ...) inputs, ``past_risk`` (B, m - 1) with the training noise.
      risk, label: (B,) float32 targets of each window's last frame.
    """
    b, m = t.batch_size, cfg.window
    n_high = int(round(b * t.high_risk_fraction))
    k_high, k_low, k_scale, k_off, k_jit, k_drop = jax.random.split(key, 6)
    picks = []
    if n_high:
        picks.append(source.high[jax.random.randint(k_high, (n_high,), 0, source.high.shape[0])])
    if n_high < b:
        picks.append(source.low[jax.random.randint(k_low, (b - n_high,), 0, source.low.shape[0])])
    last = jnp.concatenate(picks)
    idx = last[:, None] - (m - 1) + jnp.arange(m)[None]  # (B, m)
    window = {name: source.arrays[name][idx] for name in per_frame(cfg.inputs)}
    if cfg.use_past_risk:
        past = source.risk[idx[:, :-1]]
        scale = jax.random.uniform(k_scale, (b, 1), maxval=t.past_risk_noise)
        noisy = past + scale * (jax.random.normal(k_off, (b, 1)) + jax.random.normal(k_jit, past.shape))
        noisy = jnp.where(jax.random.uniform(k_drop, (b, 1)) < t.past_risk_dropout, 0.0, noisy)
        window["past_risk"] = jnp.clip(noisy, 0.0, 1.0)
    return window, source.risk[last], source.label[last]
