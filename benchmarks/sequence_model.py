"""Issue 12: does a causal sequence model over the whole history beat the paper's fixed window?
(README experiment log row 44.)

Both models see the same per-frame numeric inputs (standardised with the training split's statistics),
train on whole trajectories (every frame of ``--batch`` trajectories a step, the loss of the project's
``fit``: 0.5 BCE of the class + 0.5 MSE of the risk curve, the target leading t_stop by
``--anticipation`` frames, high-risk frames weighted to ``--high`` of the loss as the balanced batches
do), keep the parameters of the best validation score (accuracy + 1e-3 eta, as ``fit``) and are scored
on the test split with the project's metrics and the paper's rule (first risk >= 0.5; the first
``window - 1`` frames are the warm-up and raise no alarm):

- ``window``: an MLP over the causal 5-frame window of the inputs (the paper's m = 5);
- ``gru``: a GRU over the per-frame embedding from frame 0 on (its state carries the whole history).

``--traj-weight W`` adds a trajectory-level term that trains for the paper's rule itself (README experiment
log row 76): a soft maximum of the logits (``--traj-temp`` times the log-sum-exp of logit / temp) over the
frames where an alarm is a true positive (from the warm-up's end to t_stop) for a failure and over every
frame for a success, with the binary cross-entropy of that against the outcome; failures without a safe
frame are left out of it. It is multiple-instance learning: one alarm anywhere in a success is FP-1.

    python benchmarks/sequence_model.py --dataset data/large --mode window gru --seed 0
    python benchmarks/sequence_model.py --dataset data/paper --mode window --window 10 --traj-weight 0 0.5

The dataset needs every input named in ``--inputs`` in its features (default: the observable set of
rows 40-43 with the slip bound and the size, ``benchmarks/hidden_constants.py``'s "observable + slip
bound + size"). One JSON line per model on stdout, progress on stderr.
"""

from __future__ import annotations

import argparse
import json
import sys
import time

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
import optax

from prefail_jax.evaluation.metrics import evaluate_risks
from prefail_jax.labeling.dataset import load_dataset
from prefail_jax.model.data import input_array
from prefail_jax.perception.features import load_features

OBSERVABLE = ["motion", "rel_pose", "plan", "carrier_plan", "carrier_stop", "ee_pos", "joint_pos", "joint_vel",
              "slip_bound", "rel_size"]
WIDTH = 256


class SequenceRisk(nn.Module):
    """Per-frame inputs (B, T, D) -> risk logits (B, T), causal in T."""

    mode: str  # "window" or "gru"
    window: int = 5
    hidden: int = 128

    @nn.compact
    def __call__(self, x):
        if self.mode == "window":
            pad = jnp.concatenate([jnp.repeat(x[:, :1], self.window - 1, 1), x], 1)
            z = jnp.concatenate([pad[:, k:k + x.shape[1]] for k in range(self.window)], -1)
            z = nn.Dense(WIDTH)(nn.gelu(nn.LayerNorm()(nn.Dense(WIDTH)(z))))
        else:
            h = nn.Dense(self.hidden)(nn.gelu(nn.LayerNorm()(nn.Dense(self.hidden)(x))))
            z = jnp.concatenate([nn.RNN(nn.GRUCell(self.hidden))(nn.gelu(h)), h], -1)
        z = nn.Dense(WIDTH)(z)
        for _ in range(2):
            y = nn.Dense(WIDTH)(nn.gelu(nn.LayerNorm()(z)))
            z = z + nn.Dense(WIDTH, kernel_init=nn.initializers.zeros)(nn.gelu(nn.LayerNorm()(y)))
        return nn.Dense(1)(nn.gelu(nn.LayerNorm()(z)))[..., 0]


class Trajectories:
    """The standardised inputs and the (anticipated) targets of a dataset, as padded trajectory batches."""

    def __init__(self, data, features, names: list[str], anticipation: int, window: int):
        missing = [n for n in names if n not in features and n not in data.frames]
        if missing:
            raise SystemExit(f"{data.path}: no {missing} in the features; extract or write them first")
        self.data, self.lengths, self.window = data, data.trajectories["length"].astype(np.int64), window
        self.t_max = int(self.lengths.max())
        x = np.concatenate([np.asarray(input_array(data, features, n), np.float32).reshape(data.num_frames, -1)
                            for n in names], 1)
        train = np.concatenate([np.arange(data.offsets[i], data.offsets[i + 1]) for i in data.split("train")])
        self.x = (x - x[train].mean(0)) / np.maximum(x[train].std(0), 1e-3)
        self.risk, self.label = data.relabel("dataset", anticipation)
        self.high_share = float(np.mean(self.risk[train] >= 0.5))

    def batch(self, traj: np.ndarray):
        """(x (B, T, D), risk (B, T), class (B, T), valid (B, T), in_time (B, T), failed (B,)) of trajectories
        ``traj``; ``in_time``: the frames where the paper's rule counts an alarm as a true positive (a
        failure's from the warm-up's end to t_stop; none where it has no safe frame) or, for a success, as
        FP-1 (every frame from the warm-up's end)."""
        f = self.data.padded_frames(traj, self.t_max)
        t = np.arange(self.t_max)[None]
        valid = t < self.lengths[traj][:, None]
        tr = self.data.trajectories
        failed = tr["failed"][traj].astype(bool)
        last = np.where(failed, tr["t_stop"][traj], self.lengths[traj] - 1)[:, None]
        in_time = valid & (t >= self.window - 1) & (t <= last)
        return (self.x[f], self.risk[f].astype(np.float32), self.label[f].astype(np.float32), valid, in_time,
                failed.astype(np.float32))

    def score(self, predict, traj: np.ndarray, chunk: int = 256) -> dict:
        """The paper rule's metrics of ``predict(x) -> risk (B, T)`` on trajectories ``traj``."""
        risks = []
        for lo in range(0, traj.size, chunk):
            idx = traj[np.arange(lo, lo + chunk).clip(max=traj.size - 1)]  # fixed shape: one compilation
            risks.append(np.asarray(predict(self.batch(idx)[0]))[:min(chunk, traj.size - lo)])
        risk = np.concatenate(risks)
        risk[:, :self.window - 1] = 0.0  # the window model's warm-up, for both
        risk[np.arange(self.t_max)[None] >= self.lengths[traj][:, None]] = 0.0
        tr = self.data.trajectories
        return evaluate_risks(risk, self.lengths[traj], tr["failed"][traj].astype(bool), tr["t_stop"][traj])[0]


def trajectory_loss(logit, in_time, failed, temp: float):
    """The paper rule's outcome as one soft decision a trajectory: BCE of the soft maximum of ``logit``
    (B, T) over the ``in_time`` frames (B, T) against ``failed`` (B,), averaged over the trajectories that
    have such frames. Returns a scalar."""
    top = temp * jax.nn.logsumexp(jnp.where(in_time, logit / temp, -1e9), axis=1)
    has = jnp.any(in_time, axis=1)
    per = optax.sigmoid_binary_cross_entropy(jnp.where(has, top, 0.0), failed)
    return jnp.sum(jnp.where(has, per, 0.0)) / jnp.maximum(jnp.sum(has), 1)


def train(src: Trajectories, mode: str, args, traj_weight: float = 0.0) -> dict:
    """Trains one model (``traj_weight``: the trajectory-level term's weight), returns its test metrics at
    the best validation score."""
    net = SequenceRisk(mode, args.window)
    params = net.init(jax.random.key(args.seed), jnp.zeros((1, src.t_max, src.x.shape[1])))
    schedule = optax.warmup_cosine_decay_schedule(0.0, args.lr, min(200, args.steps // 4), args.steps,
                                                  end_value=0.05 * args.lr)
    tx = optax.chain(optax.clip_by_global_norm(1.0), optax.adamw(schedule, weight_decay=1e-4))
    w_high, w_low = args.high / src.high_share, (1 - args.high) / (1 - src.high_share)

    def loss_fn(p, x, risk, label, valid, in_time, failed):
        logit = net.apply(p, x)
        w = jnp.where(risk >= 0.5, w_high, w_low) * valid
        per = 0.5 * optax.sigmoid_binary_cross_entropy(logit, label) + 0.5 * (jax.nn.sigmoid(logit) - risk) ** 2
        frames = jnp.sum(w * per) / jnp.sum(w)
        return frames + traj_weight * trajectory_loss(logit, in_time, failed, args.traj_temp)

    @jax.jit
    def step(p, opt, *batch):
        loss, grads = jax.value_and_grad(loss_fn)(p, *batch)
        updates, opt = tx.update(grads, opt, p)
        return optax.apply_updates(p, updates), opt, loss

    predict = jax.jit(lambda p, x: jax.nn.sigmoid(net.apply(p, x)))
    rng, opt, best, t0 = np.random.default_rng(args.seed), tx.init(params), (-1.0, params), time.time()
    train_traj, val_traj = src.data.split("train"), src.data.split("val")
    for s in range(1, args.steps + 1):
        params, opt, loss = step(params, opt, *src.batch(rng.choice(train_traj, args.batch)))
        if s % max(1, args.steps // args.evals) == 0:
            v = src.score(lambda x: predict(params, x), val_traj)
            best = max(best, (v["accuracy"] + 1e-3 * v["eta"], params), key=lambda b: b[0])
            print(f"{mode} step {s}: loss {float(loss):.4f}, validation precision {v['precision']:.3f} "
                  f"accuracy {v['accuracy']:.3f} ({time.time() - t0:.0f} s)", file=sys.stderr, flush=True)
    return src.score(lambda x: predict(best[1], x), src.data.split("test"))


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--dataset", required=True)
    p.add_argument("--mode", nargs="+", default=["window", "gru"], choices=["window", "gru"])
    p.add_argument("--inputs", nargs="+", default=OBSERVABLE)
    p.add_argument("--steps", type=int, default=3000)
    p.add_argument("--batch", type=int, default=32, help="trajectories per step")
    p.add_argument("--lr", type=float, default=1e-3)
    p.add_argument("--anticipation", type=int, default=10)
    p.add_argument("--high", type=float, default=0.15, help="share of the loss weight on frames with risk >= 0.5")
    p.add_argument("--evals", type=int, default=10, help="validations per run")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--window", type=int, default=5, help="frames of the window model (the paper's m = 5)")
    p.add_argument("--traj-weight", type=float, nargs="+", default=[0.0],
                   help="weights of the trajectory-level term, one run each (0: the frame loss alone)")
    p.add_argument("--traj-temp", type=float, default=1.0, help="temperature of its soft maximum (logits)")
    args = p.parse_args(argv)
    data = load_dataset(args.dataset, check_finite=False)
    src = Trajectories(data, load_features(data), args.inputs, args.anticipation, args.window)
    for mode in args.mode:
        for weight in args.traj_weight:
            r = train(src, mode, args, weight)
            print(json.dumps({"mode": mode, "window": args.window, "traj_weight": weight, "seed": args.seed,
                              "steps": args.steps, **{k: r[k] for k in ("precision", "accuracy", "recall", "eta",
                                                                         "FP-1", "FP-2")}}), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
