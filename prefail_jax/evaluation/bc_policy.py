"""The behaviour-cloning policy whose embedding and action chunks the Fail-Detect baseline scores.

As in the paper's baseline (Table I): an image encoder over both cameras (ResNet-18 by default, the
project's small CNN for CPU runs) and an MLP over the robot state give the observation embedding
O_t; a head predicts the action chunk A_t, the next ``chunk`` joint-velocity commands (the reference
joint velocities of the following frames, from the scenario's closed-form motion). Two heads, the
paper's two variants: ``fm`` (flow matching from noise to the chunk, Euler sampling) and ``dp`` (a
diffusion-style noise-prediction denoiser, DDPM sampling). Trained on successful trajectories only.

    policy = train_policy(frames, PolicyConfig(head="fm"), key)      # frames: policy_frames(...)
    emb = embed(policy, frames)                                      # (F, D) O_t
    chunks = sample_chunks(policy, emb, key, samples=8)              # (F, 8, chunk, 6) A_t
"""

from __future__ import annotations

import dataclasses

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
import optax
from tqdm import tqdm

from prefail_jax.configkit import check_choice, check_scalar
from prefail_jax.model.config import ModelConfig
from prefail_jax.model.network import MLP, image_encoder
from prefail_jax.sim.motion import nominal_reference

HEADS = ("fm", "dp")


@dataclasses.dataclass(frozen=True)
class PolicyConfig:
    head: str = "fm"
    """``fm`` (flow matching) or ``dp`` (diffusion-style denoiser): the paper's two policy variants."""
    backbone: str = "resnet18"
    """image encoder of both cameras: ``resnet18`` (the paper's baseline) or ``small`` (CPU runs)."""
    image_features: int = 128
    """width of the image embedding (both cameras together)."""
    state_features: int = 64
    """width of the robot state embedding."""
    chunk: int = 16
    """actions per chunk: the next 16 joint-velocity commands (frames)."""
    width: int = 256
    """hidden width of the action head."""
    steps: int = 2000
    """training steps (AdamW at ``lr``, batches of ``batch`` frames)."""
    batch: int = 128
    lr: float = 3e-4
    denoise_steps: int = 16
    """FM: Euler steps of sampling; DP: diffusion steps (linear beta schedule 1e-4 .. 0.2)."""

    def __post_init__(self):
        check_choice("policy.head", self.head, HEADS)
        check_choice("policy.backbone", self.backbone, ("resnet18", "small"))
        for name in ("image_features", "state_features", "chunk", "width", "steps", "batch", "denoise_steps"):
            check_scalar(f"policy.{name}", getattr(self, name), 1, integer=True)
        check_scalar("policy.lr", self.lr, 1e-9)


class Encoder(nn.Module):
    """O_t: both cameras' images (B, 2, S, S, 3) uint8 and the robot state (B, 12) -> (B, D)."""

    cfg: PolicyConfig

    @nn.compact
    def __call__(self, images, state):
        enc = image_encoder(ModelConfig(backbone=self.cfg.backbone, image_features=self.cfg.image_features))
        x = images.astype(jnp.float32) / 255.0
        b = x.shape[0]
        feats = enc(x.reshape((b * 2,) + x.shape[2:])).reshape(b, -1)  # both cameras, shared weights
        return jnp.concatenate([feats, MLP((self.cfg.state_features, self.cfg.state_features))(state)], -1)


class Head(nn.Module):
    """The chunk model: (noisy chunk (B, chunk * 6), time (B, 1), O_t (B, D)) -> (B, chunk * 6)."""

    cfg: PolicyConfig

    @nn.compact
    def __call__(self, a, t, obs):
        x = jnp.concatenate([a, jnp.sin(t * jnp.arange(1, 9) * jnp.pi), obs], -1)
        for _ in range(3):
            x = nn.gelu(nn.Dense(self.cfg.width)(x))
        return nn.Dense(a.shape[-1])(x)


class Policy(nn.Module):
    cfg: PolicyConfig

    def setup(self):
        self.encoder, self.head = Encoder(self.cfg), Head(self.cfg)

    def __call__(self, images, state, a, t):
        return self.head(a, t, self.encoder(images, state))

    def encode(self, images, state):
        return self.encoder(images, state)

    def denoise(self, a, t, obs):
        return self.head(a, t, obs)


@dataclasses.dataclass(frozen=True)
class TrainedPolicy:
    cfg: PolicyConfig
    params: dict
    action_mean: np.ndarray  # (chunk * 6,) normalisation of the chunks
    action_std: np.ndarray


def policy_frames(data, features, traj: np.ndarray, chunk: int = 16) -> dict[str, np.ndarray]:
    """Per-frame policy inputs and targets of trajectories ``traj``: ``images`` (F, 2, S, S, 3),
    ``state`` (F, 12) joint positions and velocities, ``actions`` (F, chunk, 6) the reference joint
    velocities of the next ``chunk`` frames, ``frame`` (F,) global frame indices, ``traj`` (F,)."""
    if "images" not in features:
        raise ValueError("policy_frames: the features hold no images; run extract_features with images")
    lengths = data.trajectories["length"][traj]
    frame = np.concatenate([np.arange(data.offsets[i], data.offsets[i] + n) for i, n in zip(traj, lengths)])
    owner = np.repeat(np.asarray(traj), lengths)
    fps = float(data.manifest["sim"]["physics"]["frame_rate_hz"])
    times = np.asarray(data.frames["time"])[frame][:, None] + np.arange(1, chunk + 1) / fps  # (F, chunk)
    scn = jax.tree.map(lambda x: jnp.asarray(np.asarray(x)[owner]), data.require_scenario("the policy's actions"))
    _, qd = jax.jit(jax.vmap(nominal_reference))(scn, jnp.asarray(times, jnp.float32))
    state = np.concatenate([data.frames["joint_pos"][frame], data.frames["joint_vel"][frame]], 1).astype(np.float32)
    return {"images": np.asarray(features["images"][frame]), "state": state, "actions": np.asarray(qd, np.float32),
            "frame": frame, "traj": owner}


def _betas(cfg: PolicyConfig):
    betas = jnp.linspace(1e-4, 0.2, cfg.denoise_steps)
    return betas, jnp.cumprod(1.0 - betas)


def _loss(model: Policy, cfg: PolicyConfig, params, batch, key):
    """Flow matching (x_tau = (1 - tau) noise + tau a, target a - noise) or noise prediction."""
    a = batch["actions"]
    k1, k2 = jax.random.split(key)
    noise = jax.random.normal(k1, a.shape)
    if cfg.head == "fm":
        tau = jax.random.uniform(k2, (a.shape[0], 1))
        pred = model.apply(params, batch["images"], batch["state"], (1 - tau) * noise + tau * a, tau)
        return jnp.mean((pred - (a - noise)) ** 2)
    _, abar = _betas(cfg)
    k = jax.random.randint(k2, (a.shape[0],), 0, cfg.denoise_steps)
    ab = abar[k][:, None]
    noisy = jnp.sqrt(ab) * a + jnp.sqrt(1 - ab) * noise
    pred = model.apply(params, batch["images"], batch["state"], noisy, (k[:, None] + 1.0) / cfg.denoise_steps)
    return jnp.mean((pred - noise) ** 2)


def train_policy(frames: dict, cfg: PolicyConfig, key: jax.Array, progress: bool = False) -> TrainedPolicy:
    """Behaviour cloning on ``frames`` (``policy_frames`` of successful trajectories): Adam, random
    minibatches of ``cfg.batch`` frames, ``cfg.steps`` steps."""
    acts = frames["actions"].reshape(len(frames["actions"]), -1)
    mean, std = acts.mean(0), acts.std(0) + 1e-3
    model = Policy(cfg)
    k0, key = jax.random.split(key)
    params = model.init(k0, jnp.asarray(frames["images"][:1]), jnp.asarray(frames["state"][:1]),
                        jnp.zeros((1, acts.shape[1])), jnp.zeros((1, 1)))
    opt = optax.adamw(cfg.lr)
    state = opt.init(params)

    @jax.jit
    def update(params, state, batch, key):
        loss, grads = jax.value_and_grad(lambda p: _loss(model, cfg, p, batch, key))(params)
        updates, state = opt.update(grads, state, params)
        return optax.apply_updates(params, updates), state, loss

    rng = np.random.default_rng(int(jax.random.randint(key, (), 0, 2**31 - 1)))
    for k in tqdm(jax.random.split(key, cfg.steps), desc=f"BC policy ({cfg.head})", disable=not progress):
        idx = rng.integers(0, acts.shape[0], cfg.batch)
        batch = {"images": jnp.asarray(frames["images"][idx]), "state": jnp.asarray(frames["state"][idx]),
                 "actions": jnp.asarray((acts[idx] - mean) / std)}
        params, state, _ = update(params, state, batch, k)
    return TrainedPolicy(cfg, params, mean, std)


def embed(policy: TrainedPolicy, frames: dict, batch: int = 512) -> np.ndarray:
    """(F, D) observation embeddings O_t of ``frames``."""
    fn = jax.jit(lambda p, im, st: Policy(policy.cfg).apply(p, im, st, method=Policy.encode))
    out = []
    for lo in range(0, len(frames["state"]), batch):
        out.append(np.asarray(fn(policy.params, jnp.asarray(frames["images"][lo:lo + batch]),
                                 jnp.asarray(frames["state"][lo:lo + batch]))))
    return np.concatenate(out)


def sample_chunks(policy: TrainedPolicy, emb: np.ndarray, key: jax.Array, samples: int = 8,
                  batch: int = 1024) -> np.ndarray:
    """(F, samples, chunk, 6) action chunks sampled from the head given embeddings ``emb`` (F, D), in
    the actions' units (rad/s)."""
    cfg = policy.cfg
    model = Policy(cfg)
    dim = cfg.chunk * 6

    @jax.jit
    def draw(params, obs, key):
        n = obs.shape[0]
        den = lambda a, t: model.apply(params, a, t, obs, method=Policy.denoise)
        k0, key = jax.random.split(key)
        a = jax.random.normal(k0, (n, dim))
        if cfg.head == "fm":
            for i in range(cfg.denoise_steps):
                a = a + den(a, jnp.full((n, 1), i / cfg.denoise_steps)) / cfg.denoise_steps
            return a
        betas, abar = _betas(cfg)
        for k in reversed(range(cfg.denoise_steps)):
            eps = den(a, jnp.full((n, 1), (k + 1.0) / cfg.denoise_steps))
            a = (a - betas[k] / jnp.sqrt(1 - abar[k]) * eps) / jnp.sqrt(1 - betas[k])
            if k:
                key, kn = jax.random.split(key)
                a = a + jnp.sqrt(betas[k]) * jax.random.normal(kn, a.shape)
        return a

    out = []
    for lo in range(0, emb.shape[0], batch):
        obs = jnp.repeat(jnp.asarray(emb[lo:lo + batch]), samples, axis=0)
        key, k = jax.random.split(key)
        a = np.asarray(draw(policy.params, obs, k)) * policy.action_std + policy.action_mean
        out.append(a.reshape(-1, samples, cfg.chunk, 6))
    return np.concatenate(out)
