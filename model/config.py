"""Configuration of the risk network and its training: one typed place, validated, JSON round-trip.

``ModelConfig`` is what a checkpoint needs to rebuild the network (the predictor reads it back);
``TrainConfig`` is how it was trained. ``RunConfig`` bundles both with the dataset's input scaling.
Overrides use ``section.field=value`` strings, as the simulator's config does.
"""

from __future__ import annotations

import dataclasses
from typing import Any

from prefail_jax.configkit import ConfigError, apply_overrides, check_choice, check_scalar, nested_from_dict
from prefail_jax.model.inputs import PAPER_INPUTS, SCHEMA, in_branch

BACKBONES = ("small", "resnet18", "resnet50")
LABEL_CURVES = ("dataset", "hermite", "bezier", "linear", "step")


def _check(name: str, ok: bool, value: Any, what: str) -> None:
    if not ok:
        raise ConfigError(f"{name}: expected {what}, got {value!r}")


@dataclasses.dataclass(frozen=True)
class ModelConfig:
    """The two-branch network (paper Fig. 2): E1 CNN over the image window of both cameras, E2 MLP over
    the relative motion, E3 MLP over the robot state and past risks, E4 residual fusion and a sigmoid.

    ``inputs`` names what the network reads (rows of ``prefail_jax.model.inputs.SCHEMA``; the paper's
    six by default): an input left out is never read (the paper's ablations drop one each).
    """

    window: int = 5  # m, frames per window (the paper's m = 5)
    backbone: str = "small"  # E1: "small" CNN, or "resnet18" / "resnet50" (trained from scratch)
    cnn_width: int = 32  # channels of the small CNN's first stage (doubling per stage)
    image_features: int = 128  # P1 size
    motion_features: int = 64  # P2 size
    state_features: int = 128  # P3 size
    fusion_width: int = 256  # E4 width
    fusion_blocks: int = 2  # residual blocks in E4
    inputs: tuple[str, ...] = PAPER_INPUTS

    def __post_init__(self):
        self.validate()

    def validate(self) -> None:
        check_scalar("model.window", self.window, 2, 32, integer=True)
        check_choice("model.backbone", self.backbone, BACKBONES)
        for name in ("cnn_width", "image_features", "motion_features", "state_features", "fusion_width"):
            check_scalar(f"model.{name}", getattr(self, name), 4, 4096, integer=True)
        check_scalar("model.fusion_blocks", self.fusion_blocks, 0, 16, integer=True)
        _check("model.inputs", isinstance(self.inputs, tuple) and all(isinstance(n, str) for n in self.inputs),
               self.inputs, "a list of input names")
        unknown = [n for n in self.inputs if n not in SCHEMA]
        _check("model.inputs", not unknown, self.inputs, f"names from {sorted(SCHEMA)} (unknown: {unknown})")
        _check("model.inputs", len(set(self.inputs)) == len(self.inputs), self.inputs, "no repeated names")
        if not self.inputs:
            raise ConfigError("model.inputs: empty; name at least one input")

    def uses(self, name: str) -> bool:
        return name in self.inputs

    def without(self, name: str) -> "ModelConfig":
        """The same model without input ``name`` (an ablation)."""
        return dataclasses.replace(self, inputs=tuple(n for n in self.inputs if n != name))

    @property
    def use_images(self) -> bool:
        return self.uses("images")

    @property
    def use_past_risk(self) -> bool:
        return self.uses("past_risk")

    @property
    def observation_inputs(self) -> tuple[str, ...]:
        """The inputs E2 reads (camera-derived numbers), in schema order."""
        return in_branch(self.inputs, "observation")

    @property
    def state_inputs(self) -> tuple[str, ...]:
        """The per-frame inputs E3 reads (robot state, plan, privileged state), in schema order."""
        return in_branch(self.inputs, "state")


@dataclasses.dataclass(frozen=True)
class TrainConfig:
    """Training: loss alpha * BCE(class) + (1 - alpha) * MSE(risk), balanced batches, noisy past risks,
    AdamW with warm-up and cosine decay, checkpoints every epoch."""

    seed: int = 0
    epochs: int = 4
    batch_size: int = 64
    steps_per_chunk: int = 16  # train steps per host-to-device transfer
    learning_rate: float = 1e-3
    warmup_steps: int = 100
    weight_decay: float = 1e-4
    grad_clip: float = 1.0
    alpha: float = 0.5  # 1: classification only; 0: regression only
    high_risk_fraction: float = 0.5  # share of each batch with risk >= 0.5
    past_risk_noise: float = 0.2  # noise on ground-truth past risks (training only): per-window std ~ U(0, this)
    past_risk_dropout: float = 0.3  # share of training windows whose past risks are replaced by zeros
    steps_per_epoch: int = 0  # 0: (training frames) / batch_size
    val_trajectories: int = 0  # 0: all of the validation split for the per-epoch validation metric
    label_curve: str = "dataset"  # risk labels: the dataset's, or re-interpolated (paper Table III)
    time_limit_s: float = 0.0  # > 0: stop (checkpointed, resumable) once training has run this long
    device_data: str = "auto"
    """Training batches gathered on the device ("on"), on host threads ("off"), or "auto": on the device
    with one accelerator whose memory holds the inputs (``prefail_jax.model.device_data``)."""
    ema: float = 0.0
    """Polyak averaging of the parameters (``optax.incremental_update``): the decay per step of an exponential
    moving average that validation, the checkpoints' ``variables`` and so the predictor use; 0 keeps the
    raw parameters (off). The decay ramps as ``min(ema, (1 + step) / (10 + step))``, so that the average
    forgets its initial value early: for the first ``(10 ema - 1) / (1 - ema)`` steps (8,990 at 0.999,
    89,990 at 0.9999) the ramp is the decay, and the average after S steps weighs step k about as
    ``(k / S) ** 8`` (its mean age S / 10); after, about the last ``1 / (1 - ema)`` steps."""
    anticipation: int = 0
    """Frames by which the training target leads t_stop: class 1 from t_stop - anticipation + 1 on and the
    risk curve through 0.5 at t_stop - anticipation, so that an alarm at 0.5 comes in time (metrics
    always use the true t_stop)."""

    def __post_init__(self):
        self.validate()

    def validate(self) -> None:
        for name, low, high in (("epochs", 1, 100000), ("batch_size", 2, 65536), ("steps_per_chunk", 1, 4096),
                                ("warmup_steps", 0, 10**7), ("steps_per_epoch", 0, 10**8),
                                ("val_trajectories", 0, 10**8), ("seed", 0, 2**31 - 1), ("anticipation", 0, 60)):
            check_scalar(f"train.{name}", getattr(self, name), low, high, integer=True)
        for name, low, high in (("learning_rate", 1e-7, 1.0), ("weight_decay", 0.0, 1.0), ("grad_clip", 0.0, 1e6),
                                ("alpha", 0.0, 1.0), ("high_risk_fraction", 0.0, 1.0), ("ema", 0.0, 0.99999),
                                ("past_risk_noise", 0.0, 1.0), ("past_risk_dropout", 0.0, 1.0),
                                ("time_limit_s", 0.0, 1e7)):
            check_scalar(f"train.{name}", getattr(self, name), low, high)
        check_choice("train.device_data", self.device_data, ("auto", "on", "off"))
        check_choice("train.label_curve", self.label_curve, LABEL_CURVES)


@dataclasses.dataclass(frozen=True)
class RunConfig:
    model: ModelConfig = ModelConfig()
    train: TrainConfig = TrainConfig()

    def validate(self) -> "RunConfig":
        self.model.validate()
        self.train.validate()
        return self

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, data: dict) -> "RunConfig":
        """From ``{"model": {...}, "train": {...}}`` (a run's ``config.json``), validated."""
        return nested_from_dict(cls, data)

    def with_overrides(self, overrides: list[str] | tuple[str, ...]) -> "RunConfig":
        """Applies ``section.field=value`` strings (values parsed as JSON, else kept as text)."""
        return RunConfig.from_dict(apply_overrides(self.to_dict(), overrides))
