"""Training of the risk network: jitted chunks of steps, balanced batches, Orbax checkpoints, resume.

``fit(data, run_dir, cfg, features=..., validate=...)`` trains on the dataset's ``train`` split and
writes under ``run_dir``::

    config.json                 the run record: RunConfig, dataset, feature settings (model.checkpoint)
    metrics.jsonl               one line per chunk of steps (loss terms, learning rate) and per epoch
                                (validation metrics); TensorBoard event files too where tensorboardX
                                is installed
    checkpoints/latest/<step>/  the latest state (every epoch, and when interrupted)
    checkpoints/best/<step>/    the best epoch by validation score (causal accuracy + 0.001 * eta)

Each checkpoint holds ``state`` (step, parameters, optimizer state), ``variables`` (what the
predictor needs: parameters and input normalization) and ``meta`` (config, image size, ICP settings,
epoch, metrics). Batch ``s`` depends only on (seed, s) and the state carries the step, so a run
resumed from any checkpoint continues exactly as an uninterrupted one.

Loss (paper Eq. 5-7): ``alpha * BCE(logit, class after t_stop) + (1 - alpha) * MSE(risk)``.
"""

from __future__ import annotations

import collections
import concurrent.futures
import json
import math
import time
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
import optax
from flax import struct
from tqdm import tqdm

from prefail_jax.distributed import data_mesh, replicate, shard
from prefail_jax.configkit import ConfigError
from prefail_jax.model import checkpoint
from prefail_jax.model.config import RunConfig
from prefail_jax.model.data import BalancedSampler, WindowSource, input_statistics
from prefail_jax.model.device_data import DeviceSource, device_batch, to_device
from prefail_jax.model.device_data import fits as device_fits
from prefail_jax.model.network import RiskNet, init_variables

FEATURE_SETTINGS = ("n_points", "mode", "reference")
"""What a checkpoint records of its training features' settings (``Checkpoint.features``): contour points,
motion mode, the motion translation's reference."""


@struct.dataclass
class TrainState:
    step: jax.Array
    params: Any
    opt_state: Any
    norm: Any
    ema: Any = None
    """the moving average of ``params`` (``train.ema`` > 0), None when off."""

    def variables(self) -> dict:
        """What validation and the predictor use: the averaged parameters where kept, and the normalisation."""
        return {"params": self.params if self.ema is None else self.ema, "norm": self.norm}


def average(ema, params, step, decay: float):
    """One Polyak step: the moving average of the parameters after step ``step`` (0-based), its decay ramped
    as ``min(decay, (1 + step) / (10 + step))``."""
    ramp = jnp.minimum(decay, (1.0 + step) / (10.0 + step))
    return optax.incremental_update(params, ema, 1.0 - ramp)


def make_optimizer(cfg: RunConfig, total_steps: int) -> optax.GradientTransformation:
    t = cfg.train
    warmup = min(t.warmup_steps, max(total_steps - 1, 0))
    schedule = optax.warmup_cosine_decay_schedule(0.0, t.learning_rate, warmup, max(total_steps, warmup + 1),
                                                  end_value=0.05 * t.learning_rate)
    parts = [optax.clip_by_global_norm(t.grad_clip)] if t.grad_clip > 0 else []
    return optax.chain(*parts, optax.adamw(schedule, weight_decay=t.weight_decay))


def loss_terms(params, norm, window, risk, label, cfg: RunConfig):
    logit = RiskNet(cfg.model).apply({"params": params, "norm": norm}, window)
    bce = jnp.mean(optax.sigmoid_binary_cross_entropy(logit, label))
    mse = jnp.mean((jax.nn.sigmoid(logit) - risk) ** 2)
    alpha = cfg.train.alpha
    return alpha * bce + (1 - alpha) * mse, {"bce": bce, "mse": mse}


def _update(cfg: RunConfig, tx: optax.GradientTransformation):
    """One optimisation step (state, window, risk, label) -> (state, metrics), not jitted."""

    def one(state: TrainState, window, risk, label):
        (loss, aux), grads = jax.value_and_grad(loss_terms, has_aux=True)(state.params, state.norm, window, risk,
                                                                          label, cfg)
        updates, opt_state = tx.update(grads, state.opt_state, state.params)
        params = optax.apply_updates(state.params, updates)
        metrics = {"loss": loss, **aux, "grad_norm": optax.tree.norm(grads)}
        ema = None if state.ema is None else average(state.ema, params, state.step, cfg.train.ema)
        return state.replace(step=state.step + 1, params=params, opt_state=opt_state, ema=ema), metrics

    return one


def make_train_step(cfg: RunConfig, tx: optax.GradientTransformation):
    """The jitted train step (state, window, risk, label) -> (state, metrics); the state is donated.

    A chunk of steps is moved to the device at once and the steps index into it. They are separate
    calls rather than one ``lax.scan``: XLA on CPU runs convolutions inside a loop body on one thread,
    30x slower than the same steps dispatched one by one (measured: 15 vs 460 samples/s)."""
    return jax.jit(_update(cfg, tx), donate_argnums=(0,))


def make_device_train_step(cfg: RunConfig, tx: optax.GradientTransformation):
    """The jitted train step (state, device source) -> (state, metrics) that draws its own batch on the
    device (``prefail_jax.model.device_data``) with the key ``fold_in(key(seed), step)``."""
    one = _update(cfg, tx)

    def step(state: TrainState, source: DeviceSource):
        key = jax.random.fold_in(jax.random.key(cfg.train.seed), state.step)
        return one(state, *device_batch(source, key, cfg.model, cfg.train))

    return jax.jit(step, donate_argnums=(0,))


def use_device_data(cfg: RunConfig, source: WindowSource, mesh) -> bool:
    """``train.device_data``: "on", "off", or "auto" (one accelerator whose memory holds the inputs)."""
    mode = cfg.train.device_data
    if mode != "off" and mesh.size > 1:
        if mode == "on":
            raise ConfigError("train.device_data=on needs one device; use auto or off with several")
        return False
    if mode == "auto":
        return jax.default_backend() != "cpu" and device_fits(source)
    return mode == "on"


class _Log:
    """metrics.jsonl plus TensorBoard where a writer is installed."""

    def __init__(self, run_dir: Path):
        self.file = open(run_dir / "metrics.jsonl", "a")
        try:
            from tensorboardX import SummaryWriter  # optional
            self.tb = SummaryWriter(str(run_dir / "tensorboard"))
        except ImportError:
            self.tb = None

    def write(self, record: dict) -> None:
        self.file.write(json.dumps(record) + "\n")
        self.file.flush()
        if self.tb is not None:
            for k, v in record.items():
                if isinstance(v, (int, float)) and k != "step" and np.isfinite(v):
                    self.tb.add_scalar(k, v, record["step"])

    def close(self) -> None:
        self.file.close()
        if self.tb is not None:
            self.tb.close()


def _chunk_runner(cfg: RunConfig, tx, sampler: BalancedSampler, source: WindowSource, mesh, first: int, total: int):
    """``(run_chunk, close)``: ``run_chunk(state, step)`` runs the ``steps_per_chunk`` steps from ``step`` on,
    returning (state, per-step metrics). Batches come from the device (``use_device_data``) or are
    assembled on 4 host threads (memory-mapped gathers release the GIL) ahead of the device."""
    k = cfg.train.steps_per_chunk
    if use_device_data(cfg, source, mesh):
        device_source, device_step = to_device(source), make_device_train_step(cfg, tx)

        def run_device(state, step):
            per_step = []
            for _ in range(k):
                state, m = device_step(state, device_source)
                per_step.append(m)
            return state, per_step

        return run_device, lambda: None

    train_step, workers = make_train_step(cfg, tx), 4
    pool = concurrent.futures.ThreadPoolExecutor(max_workers=workers)

    def host_chunk(first_step: int):
        batches = [sampler.batch(s) for s in range(first_step, first_step + k)]
        window = {name: np.stack([b[0][name] for b in batches]) for name in batches[0][0]}
        return window, np.stack([b[1] for b in batches]), np.stack([b[2] for b in batches])

    pending = collections.deque(pool.submit(host_chunk, s) for s in range(first, min(first + workers * k, total), k))

    def run_host(state, step):
        batch = pending.popleft().result()
        if step + workers * k < total:
            pending.append(pool.submit(host_chunk, step + workers * k))
        window, risk, label = shard(batch, mesh, axis=1)  # (chunk, batch, ...): split the batch
        per_step = []
        for j in range(k):
            state, m = train_step(state, jax.tree.map(lambda x: x[j], window), risk[j], label[j])
            per_step.append(m)
        return state, per_step

    return run_host, lambda: pool.shutdown(wait=False, cancel_futures=True)


def _dataset_id(data) -> dict:
    return {"path": str(data.path), "counts": data.manifest["counts"], "num_frames": data.num_frames}


def _validation_score(summary: dict) -> float:
    acc, eta = summary["accuracy"], summary["eta"]
    return (acc if np.isfinite(acc) else 0.0) + 1e-3 * (eta if np.isfinite(eta) else 0.0)


def _schedule(t, train_src: WindowSource) -> tuple[int, int]:
    """(steps per epoch, total steps): an epoch is ``steps_per_epoch`` (or one pass over the training
    samples), rounded up to whole chunks."""
    k = t.steps_per_chunk
    steps_per_epoch = t.steps_per_epoch or max(1, math.ceil(len(train_src) / t.batch_size))
    steps_per_epoch = k * math.ceil(steps_per_epoch / k)
    return steps_per_epoch, t.epochs * steps_per_epoch


def _initial_state(cfg: RunConfig, tx, train_src: WindowSource, image_size: int, latest) -> tuple[TrainState, list]:
    """A fresh state (initialised parameters, the training split's input statistics), or the latest
    checkpoint's with its validation history."""
    t = cfg.train
    variables = init_variables(cfg.model, image_size, jax.random.key(t.seed))
    norm = {k_: jnp.asarray(v) for k_, v in input_statistics(train_src, seed=t.seed).items()}
    norm = {**jax.tree.map(jnp.asarray, dict(variables.get("norm", {}))), **norm}
    state = TrainState(step=jnp.zeros((), jnp.int32), params=variables["params"],
                       opt_state=tx.init(variables["params"]), norm=norm,
                       ema=jax.tree.map(jnp.copy, variables["params"]) if t.ema > 0 else None)  # donated apart
    restored = checkpoint.restore_state(latest, checkpoint.state_dict(state))
    if restored is None:
        return state, []
    s, meta = restored
    state = TrainState(step=jnp.asarray(s["step"]), params=s["params"], opt_state=s["opt_state"], norm=s["norm"],
                       ema=s.get("ema"))
    return state, list(meta.get("history", []))


class _EpochEnd:
    """Validates a state, logs it, and saves it as best (if it is) and as latest."""

    def __init__(self, validate, meta_base: dict, history: list, log: "_Log", best, latest):
        self.validate, self.meta_base, self.history = validate, meta_base, history
        self.log, self.best, self.latest = log, best, latest

    def __call__(self, state: TrainState, step: int, epoch: float, bar) -> None:
        val = self.validate(state.variables())
        score = _validation_score(val)
        entry = {"step": step, "kind": "val", "epoch": epoch, "score": score, **val}
        self.history.append(entry)
        self.log.write(entry)
        bar.set_postfix(val_acc=f"{val['accuracy']:.3f}", val_eta=f"{val['eta']:.3f}")
        meta = {**self.meta_base, "step": step, "epoch": epoch, "validation": val, "history": self.history}
        # best before latest: a run killed between the two resumes from the previous latest, redoes the
        # epoch bit for bit and finds its best already saved; the other order would lose this best.
        checkpoint.save(self.best, state, meta, metrics={"score": score})
        checkpoint.save(self.latest, state, meta)

    def interrupted(self, state: TrainState) -> None:
        checkpoint.save(self.latest, state, {**self.meta_base, "step": int(state.step), "history": self.history,
                                             "interrupted": True})


def _run_steps(state, t, run_chunk, epoch_end: _EpochEnd, log: "_Log", steps_per_epoch: int, total: int,
               stop_after_steps: int | None, progress: bool):
    """The training loop from the state's step: chunks of steps, a log line per chunk, an epoch end
    every ``steps_per_epoch``; stops at ``total``, at ``stop_after_steps`` or when out of time.
    Returns (state, step, samples, seconds, stopped early)."""
    k, step = t.steps_per_chunk, int(state.step)
    bar = tqdm(total=total, initial=step, desc="training", unit="step", disable=not progress)
    t0, samples = time.time(), 0
    try:
        while step < total and (stop_after_steps is None or step < stop_after_steps):
            if t.time_limit_s and time.time() - t0 > t.time_limit_s:
                stop_after_steps = step  # out of time: checkpointed by the caller, resumable
                break
            state, per_step = run_chunk(state, step)
            metrics = {name: float(np.mean([m[name] for m in jax.device_get(per_step)])) for name in per_step[0]}
            step += k
            samples += k * t.batch_size
            if not np.isfinite(metrics["loss"]):
                raise FloatingPointError(f"step {step}: the loss is {metrics['loss']}; lower train.learning_rate")
            log.write({"step": step, "kind": "train", **metrics,
                       "samples_per_s": samples / max(time.time() - t0, 1e-9)})
            bar.update(k)
            bar.set_postfix(loss=f"{metrics['loss']:.4f}")
            if step % steps_per_epoch == 0:
                epoch_end(state, step, step // steps_per_epoch, bar)
        if t.time_limit_s and step < total and step % steps_per_epoch and epoch_end.best.latest_step() != step:
            epoch_end(state, step, step / steps_per_epoch, bar)  # out of time mid-epoch: keep its result
    except KeyboardInterrupt:
        epoch_end.interrupted(state)
        raise
    finally:
        bar.close()
    return state, step, samples, time.time() - t0, stop_after_steps is not None and step < total


def fit(data, run_dir, cfg: RunConfig, *, features, validate, progress: bool = True, resume: bool = True,
        stop_after_steps: int | None = None, devices=None) -> dict:
    """Trains (or resumes) a run on a loaded dataset; returns the final record (steps, epochs, best
    validation metrics). The model takes objects, not paths (``prefail_jax.evaluation.fit_validated``
    loads them from a directory and wires the usual validation in).

    Args:
      data: the ``labeling.Dataset`` (its ``train`` split is trained on).
      run_dir: where the run lives (see the module docstring); an existing run is resumed.
      features: its features with their manifest (``perception.features.load_features``).
      validate: ``validate(variables) -> metrics`` scores a state at every epoch end (its ``accuracy``
        and ``eta`` pick the best checkpoint); ``prefail_jax.evaluation.split_validator`` is the causal
        evaluation of the validation split.
      stop_after_steps: ends the run early at that step, as an interruption would (tests).

    Data-parallel over ``devices`` (default: all): every batch is split along its batch axis over a
    ``data`` mesh and the state replicated, so XLA all-reduces the gradients; for the same global
    batch the loss curve is that of one device (up to float reduction order)."""
    cfg = cfg.validate()
    t = cfg.train
    run_dir = Path(run_dir).resolve()  # Orbax wants absolute paths
    mesh = data_mesh(devices)
    if t.batch_size % mesh.size:
        raise ConfigError(f"train.batch_size={t.batch_size} must divide over the {mesh.size} devices")
    feat_manifest = getattr(features, "manifest", None)
    if feat_manifest is None:
        raise TypeError("fit: features must come with their manifest (perception.features.load_features)")
    image_size = int(feat_manifest["image_size"])
    train_src = WindowSource.build(data, features, cfg.model, "train", curve=t.label_curve,
                                   anticipation=t.anticipation)
    sampler = BalancedSampler(train_src, t.batch_size, t.high_risk_fraction, t.past_risk_noise, t.seed,
                              t.past_risk_dropout)
    steps_per_epoch, total = _schedule(t, train_src)
    run_dir.mkdir(parents=True, exist_ok=True)
    dataset_id = _dataset_id(data)
    settings = {k_: feat_manifest[k_] for k_ in FEATURE_SETTINGS if k_ in feat_manifest}
    record = {"config": checkpoint.recorded_config(cfg), "dataset": dataset_id, "image_size": image_size,
              "features": settings}
    checkpoint.write_run_record(run_dir, record, resume)
    tx = make_optimizer(cfg, total)
    latest, best = checkpoint.managers(run_dir)
    state, history = _initial_state(cfg, tx, train_src, image_size, latest)
    meta_base = {"config": cfg.to_dict(), "image_size": image_size, "icp": feat_manifest.get("icp", {}),
                 "features": settings, "dataset": dataset_id, "input_order": checkpoint.input_order(cfg.model)}
    state = replicate(state, mesh)
    log = _Log(run_dir)
    run_chunk, close_chunks = _chunk_runner(cfg, tx, sampler, train_src, mesh, int(state.step), total)
    epoch_end = _EpochEnd(validate, meta_base, history, log, best, latest)
    try:
        state, step, samples, seconds, early = _run_steps(state, t, run_chunk, epoch_end, log, steps_per_epoch,
                                                          total, stop_after_steps, progress)
    finally:
        log.close()
        close_chunks()
    if early:
        epoch_end.interrupted(state)
    latest.close()
    best.close()
    return {"steps": step, "total_steps": total, "epochs": t.epochs, "steps_per_epoch": steps_per_epoch,
            "history": history, "samples_per_s": samples / max(seconds, 1e-9)}
