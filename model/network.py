"""The two-branch risk network (paper section IV-B, Fig. 2, Eq. 5-7) in Flax.

Inputs are one window of m frames, as a dict of arrays with a leading batch axis B: every input of
``ModelConfig.inputs``, each (B, m, *shape) with the per-frame shape of its row in
``prefail_jax.model.inputs.SCHEMA`` (the paper's: ``images`` (B, m, 2, H, W, 3) uint8, ``motion``
(B, m, 6), ``ee_pos`` (B, m, 3), ``joint_pos`` and ``joint_vel`` (B, m, 6)), and ``past_risk``
(B, m - 1), the risks of the previous m - 1 frames.

E1 (CNN) sees the window's frames and both cameras stacked as channels; E2 is an MLP over the
``observation`` inputs, E3 one over the ``state`` inputs and past risks; E4 is a stack of pre-norm
residual blocks over [P1, P2, P3] ending in one logit (risk = sigmoid(logit)).
Normalization is LayerNorm / GroupNorm, never BatchNorm: the network is a pure function of
(variables, window), with no batch statistics to carry. Numeric inputs are standardized with the
training set's mean and standard deviation, kept in the ``norm`` variable collection (not trained).
"""

from __future__ import annotations

from typing import Sequence

import flax.linen as nn
import jax
import jax.numpy as jnp

from prefail_jax.model.config import ModelConfig
from prefail_jax.model.inputs import SCHEMA, numeric


class SmallCNN(nn.Module):
    width: int = 32
    features: int = 128

    @nn.compact
    def __call__(self, x):
        for k, mult in enumerate((1, 2, 4)):
            x = nn.Conv(self.width * mult, (3, 3), strides=(2, 2), name=f"conv{k}")(x)
            x = nn.GroupNorm(num_groups=8, name=f"norm{k}")(x)
            x = nn.gelu(x)
        x = jnp.mean(x, axis=(-3, -2))
        return nn.Dense(self.features, name="out")(x)


class _BasicBlock(nn.Module):
    width: int
    stride: int

    @nn.compact
    def __call__(self, x):
        y = nn.Conv(self.width, (3, 3), strides=(self.stride,) * 2, use_bias=False)(x)
        y = nn.relu(nn.GroupNorm(num_groups=32)(y))
        y = nn.Conv(self.width, (3, 3), use_bias=False)(y)
        y = nn.GroupNorm(num_groups=32, scale_init=nn.initializers.zeros)(y)
        if x.shape[-1] != self.width or self.stride != 1:
            x = nn.GroupNorm(num_groups=32)(nn.Conv(self.width, (1, 1), strides=(self.stride,) * 2,
                                                    use_bias=False)(x))
        return nn.relu(x + y)


class _Bottleneck(nn.Module):
    width: int
    stride: int

    @nn.compact
    def __call__(self, x):
        out = 4 * self.width
        y = nn.relu(nn.GroupNorm(num_groups=32)(nn.Conv(self.width, (1, 1), use_bias=False)(x)))
        y = nn.Conv(self.width, (3, 3), strides=(self.stride,) * 2, use_bias=False)(y)
        y = nn.relu(nn.GroupNorm(num_groups=32)(y))
        y = nn.GroupNorm(num_groups=32, scale_init=nn.initializers.zeros)(nn.Conv(out, (1, 1), use_bias=False)(y))
        if x.shape[-1] != out or self.stride != 1:
            x = nn.GroupNorm(num_groups=32)(nn.Conv(out, (1, 1), strides=(self.stride,) * 2, use_bias=False)(x))
        return nn.relu(x + y)


class ResNet(nn.Module):
    """ResNet-18 / ResNet-50 layouts (He et al. 2016) with GroupNorm, trained from scratch."""

    stages: Sequence[int]
    bottleneck: bool
    features: int = 128

    @nn.compact
    def __call__(self, x):
        x = nn.Conv(64, (7, 7), strides=(2, 2), use_bias=False, name="stem")(x)
        x = nn.relu(nn.GroupNorm(num_groups=32)(x))
        x = nn.max_pool(x, (3, 3), strides=(2, 2), padding="SAME")
        block = _Bottleneck if self.bottleneck else _BasicBlock
        for i, count in enumerate(self.stages):
            for j in range(count):
                x = block(64 * 2**i, stride=2 if (i > 0 and j == 0) else 1)(x)
        x = jnp.mean(x, axis=(-3, -2))
        return nn.Dense(self.features, name="out")(x)


def image_encoder(cfg: ModelConfig) -> nn.Module:
    if cfg.backbone == "small":
        return SmallCNN(cfg.cnn_width, cfg.image_features)
    if cfg.backbone == "resnet18":
        return ResNet((2, 2, 2, 2), False, cfg.image_features)
    return ResNet((3, 4, 6, 3), True, cfg.image_features)


class MLP(nn.Module):
    widths: Sequence[int]

    @nn.compact
    def __call__(self, x):
        for k, w in enumerate(self.widths):
            x = nn.Dense(w)(x)
            if k < len(self.widths) - 1:
                x = nn.gelu(nn.LayerNorm()(x))
        return x


class ResidualBlock(nn.Module):
    width: int

    @nn.compact
    def __call__(self, x):
        y = nn.Dense(self.width)(nn.gelu(nn.LayerNorm()(x)))
        y = nn.Dense(self.width, kernel_init=nn.initializers.zeros)(nn.gelu(nn.LayerNorm()(y)))
        return x + y


class RiskNet(nn.Module):
    """Window -> risk logit (B,). ``apply(variables, window)``; risk = ``jax.nn.sigmoid(logit)``.

    ``encode`` (E1, E2) reads only the observation window, never past risks, so a causal evaluation
    can run it for every frame at once and scan only ``head`` (E3, E4) over the frames:
    ``head(encode(window), window) == __call__(window)``.
    """

    cfg: ModelConfig

    def setup(self):
        cfg = self.cfg
        self.norm = {name: (self.variable("norm", f"{name}_mean", jnp.zeros, (SCHEMA[name].size,)),
                            self.variable("norm", f"{name}_std", jnp.ones, (SCHEMA[name].size,)))
                     for name in numeric() if cfg.uses(name)}
        if cfg.use_images:
            self.E1 = image_encoder(cfg)
        if cfg.observation_inputs:
            self.E2 = MLP((cfg.motion_features, cfg.motion_features))
        if cfg.state_inputs or cfg.use_past_risk:
            self.E3 = MLP((cfg.state_features, cfg.state_features))
        self.E4_in = nn.Dense(cfg.fusion_width)
        self.E4_blocks = [ResidualBlock(cfg.fusion_width) for _ in range(cfg.fusion_blocks)]
        self.E4_norm = nn.LayerNorm()
        self.E4_out = nn.Dense(1)

    def _standardize(self, name: str, x):
        mean, std = self.norm[name]
        return (x - mean.value) / std.value

    def encode(self, window: dict[str, jax.Array]) -> jax.Array:
        """[P1, P2] (B, D) from the images and the observation inputs; (B, 0) when there are none."""
        cfg = self.cfg
        parts = []
        if cfg.use_images:
            img = jnp.asarray(window["images"], jnp.float32) / 255.0 - 0.5  # (B, m, 2, H, W, 3)
            b, m, c, h, w, ch = img.shape
            img = jnp.moveaxis(img, (1, 2), (3, 4)).reshape(b, h, w, m * c * ch)
            parts.append(self.E1(img))
        if cfg.observation_inputs:
            obs = [self._standardize(n, window[n]).reshape(window[n].shape[0], -1) for n in cfg.observation_inputs]
            parts.append(self.E2(jnp.concatenate(obs, -1)))
        if not parts:
            batch = jax.tree.leaves(window)[0].shape[0]
            return jnp.zeros((batch, 0), jnp.float32)
        return jnp.concatenate(parts, -1)

    def head(self, encoded: jax.Array, window: dict[str, jax.Array]) -> jax.Array:
        """Logit (B,) from the encoded observation, the robot state window and the past risks."""
        cfg = self.cfg
        parts = [encoded]
        state = [self._standardize(n, window[n]).reshape(window[n].shape[0], -1) for n in cfg.state_inputs]
        if cfg.use_past_risk:
            state.append(2.0 * window["past_risk"] - 1.0)
        if state:
            parts.append(self.E3(jnp.concatenate(state, -1)))
        x = self.E4_in(jnp.concatenate(parts, -1))
        for block in self.E4_blocks:
            x = block(x)
        return self.E4_out(nn.gelu(self.E4_norm(x)))[..., 0]

    def __call__(self, window: dict[str, jax.Array]) -> jax.Array:
        return self.head(self.encode(window), window)


def input_shapes(cfg: ModelConfig, image_size: int) -> dict[str, tuple[tuple[int, ...], jnp.dtype]]:
    """Per-sample shape and dtype of every input the network reads (switched-off inputs left out)."""
    m = cfg.window
    shapes = {name: ((m,) + SCHEMA[name].frame_shape(image_size), jnp.dtype(SCHEMA[name].dtype))
              for name in SCHEMA if cfg.uses(name) and name != "past_risk"}
    if cfg.use_past_risk:
        shapes["past_risk"] = ((m - 1,), jnp.float32)
    return shapes


def dummy_window(cfg: ModelConfig, image_size: int, batch: int = 1) -> dict[str, jax.Array]:
    return {k: jnp.zeros((batch,) + s, d) for k, (s, d) in input_shapes(cfg, image_size).items()}


def init_variables(cfg: ModelConfig, image_size: int, key: jax.Array) -> dict:
    """Parameters and (identity) input normalization of a fresh network."""
    return RiskNet(cfg).init(key, dummy_window(cfg, image_size))
