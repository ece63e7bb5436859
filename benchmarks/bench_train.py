"""Training throughput: samples per second of the jitted train step (forward, backward, AdamW) for the
small CNN and ResNet-18 (and ResNet-50 on request), on synthetic windows already on the device, and
end to end with windows gathered from a dataset's memory-mapped arrays and with windows drawn on the
device (``train.device_data=on``) when ``--dataset`` is given.
Every timed loop follows a warm-up of the same shapes; ratios are to the small CNN in the same run.

    python benchmarks/bench_train.py                                   # CPU: small, resnet18
    python benchmarks/bench_train.py --batch 256 --backbones small resnet18 resnet50 --dataset data/paper
"""

from __future__ import annotations

import argparse
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np

from prefail_jax.model.config import RunConfig
from prefail_jax.model.network import dummy_window, init_variables
from prefail_jax.model.training import TrainState, make_optimizer, make_train_step


def step_rate(cfg: RunConfig, image_size: int, batch: int, steps: int) -> float:
    tx = make_optimizer(cfg, 1000)
    v = init_variables(cfg.model, image_size, jax.random.key(0))
    state = TrainState(step=jnp.zeros((), jnp.int32), params=v["params"], opt_state=tx.init(v["params"]),
                       norm=v["norm"])
    step = make_train_step(cfg, tx)
    window = jax.tree.map(lambda x: x + jnp.ones_like(x), dummy_window(cfg.model, image_size, batch))
    risk = jnp.linspace(0, 1, batch)
    label = (risk > 0.5).astype(jnp.float32)
    state, m = step(state, window, risk, label)
    jax.block_until_ready(m)
    start = time.perf_counter()
    for _ in range(steps):
        state, m = step(state, window, risk, label)
    jax.block_until_ready(m)
    return batch * steps / (time.perf_counter() - start)


def gather_rate(dataset: str, cfg: RunConfig, batch: int, batches: int) -> float:
    """Host-side batch assembly alone (one thread): windows gathered from the memory-mapped arrays."""
    from prefail_jax.perception.features import load_features
    from prefail_jax.labeling.dataset import load_dataset
    from prefail_jax.model.data import BalancedSampler, WindowSource

    data = load_dataset(dataset, check_finite=False)
    src = WindowSource.build(data, load_features(data), cfg.model, "train")
    sampler = BalancedSampler(src, batch, 0.5, 0.2, 0, 0.3)
    sampler.batch(0)
    start = time.perf_counter()
    for s in range(1, batches + 1):
        sampler.batch(s)
    return batch * batches / (time.perf_counter() - start)


def device_rate(dataset: str, cfg: RunConfig, steps: int) -> float:
    """End-to-end training steps whose batches are drawn on the device (``train.device_data=on``)."""
    from prefail_jax.perception.features import load_features
    from prefail_jax.labeling.dataset import load_dataset
    from prefail_jax.model.data import WindowSource
    from prefail_jax.model.device_data import to_device
    from prefail_jax.model.training import make_device_train_step

    data = load_dataset(dataset, check_finite=False)
    source = to_device(WindowSource.build(data, load_features(data), cfg.model, "train"))
    size = int(load_features(data)["images"].shape[-2]) if cfg.model.use_images else 8
    tx = make_optimizer(cfg, 1000)
    v = init_variables(cfg.model, size, jax.random.key(0))
    state = TrainState(step=jnp.zeros((), jnp.int32), params=v["params"], opt_state=tx.init(v["params"]),
                       norm=v["norm"])
    step = make_device_train_step(cfg, tx)
    state, m = step(state, source)
    jax.block_until_ready(m)
    start = time.perf_counter()
    for _ in range(steps):
        state, m = step(state, source)
    jax.block_until_ready(m)
    return cfg.train.batch_size * steps / (time.perf_counter() - start)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--backbones", nargs="+", default=["small", "resnet18"])
    p.add_argument("--batch", type=int, default=64)
    p.add_argument("--steps", type=int, default=10)
    p.add_argument("--image-size", type=int, default=64)
    p.add_argument("--dataset", default=None, help="also time host-side window assembly from this dataset")
    args = p.parse_args(argv)
    rows = []
    for backbone in args.backbones:
        cfg = RunConfig().with_overrides([f"model.backbone={backbone}"])
        rows.append((backbone, step_rate(cfg, args.image_size, args.batch, args.steps)))
        print(rows[-1], file=sys.stderr, flush=True)
    device = jax.devices()[0].device_kind if jax.default_backend() != "cpu" else "cpu"
    print(f"\ntraining step on {device}: batch {args.batch}, {args.image_size}x{args.image_size} images, "
          f"window 5, both cameras\n")
    print("| backbone | samples/s | ratio to small |")
    print("|---|---:|---:|")
    base = rows[0][1]
    for name, rate in rows:
        print(f"| {name} | {rate:,.0f} | {rate / base:.2f} |")
    if args.dataset:
        cfg = RunConfig().with_overrides([f"train.batch_size={args.batch}"])
        host = gather_rate(args.dataset, cfg, args.batch, 20)
        dev = device_rate(args.dataset, cfg, max(args.steps, 20))
        print(f"\nend to end on {args.dataset} (small CNN, paper inputs, batch {args.batch}):\n")
        print("| batches from | samples/s | ratio to host assembly |")
        print("|---|---:|---:|")
        print(f"| host window assembly (one thread, no training step) | {host:,.0f} | 1.00 |")
        print(f"| device windows (train.device_data=on), with the training step | {dev:,.0f} | {dev / host:.2f} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
