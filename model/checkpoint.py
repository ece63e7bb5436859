"""The run directory's checkpoints and run record: the one module that writes and reads them.

A run directory ``runs/<name>/`` holds ``config.json`` (the run record: the ``RunConfig``, the dataset
it trains on, the image size, the features' contour and motion settings; a resume must match it) and Orbax checkpoints under
``checkpoints/latest/<step>/`` (every epoch, and when interrupted) and ``checkpoints/best/<step>/``
(the best epoch by validation score). Each checkpoint holds ``state`` (step, parameters, optimizer
state, input normalisation and, with ``train.ema``, the parameters' moving average: what a resume
needs), ``variables`` (parameters, the averaged ones with ``train.ema``, and normalisation: what the
predictor needs) and ``meta`` (config, image size, ICP and contour settings, the order of each
branch's inputs, epoch, validation history).
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import orbax.checkpoint as ocp

from prefail_jax.configkit import ConfigError
from prefail_jax.model.config import ModelConfig, RunConfig

CONFIG_FILE = "config.json"
RECORDED_SINCE = ("features",)
"""Run-record keys that records written before them lack: a resume of such a run checks them only where
recorded (``features``: the contour points, motion mode and reference the features were extracted with)."""
UNRECORDED = (("train", "time_limit_s"),)
"""Config fields the run record leaves out: how long a session may train changes no result."""


def managers(run_dir: Path) -> tuple[ocp.CheckpointManager, ocp.CheckpointManager]:
    """The ``latest`` and ``best`` checkpoint managers of a run (one checkpoint each)."""
    opts = dict(enable_async_checkpointing=False, create=True)
    latest = ocp.CheckpointManager(run_dir / "checkpoints" / "latest",
                                   options=ocp.CheckpointManagerOptions(max_to_keep=1, **opts))
    best = ocp.CheckpointManager(run_dir / "checkpoints" / "best", options=ocp.CheckpointManagerOptions(
        max_to_keep=1, best_fn=lambda m: m["score"], best_mode="max", **opts))
    return latest, best


def state_dict(state) -> dict:
    """What a checkpoint's ``state`` holds of a training state: step, params, opt_state, norm, and ema
    where the run keeps a moving average of its parameters (``train.ema``)."""
    out = {"step": state.step, "params": state.params, "opt_state": state.opt_state, "norm": state.norm}
    return out if state.ema is None else {**out, "ema": state.ema}


def save(mngr: ocp.CheckpointManager, state, meta: dict, metrics: dict | None = None) -> None:
    """Saves a training state (``model.training.TrainState``) with its ``meta`` at its step, synchronously
    (a step already saved is left as it is); its ``variables`` are ``state.variables()``, the averaged
    parameters where kept."""
    step = int(state.step)
    if step in mngr.all_steps():
        return
    host = jax.device_get(state)
    mngr.save(step, args=ocp.args.Composite(
        state=ocp.args.StandardSave(state_dict(host)), variables=ocp.args.StandardSave(host.variables()),
        meta=ocp.args.JsonSave(meta)), metrics=metrics)
    mngr.wait_until_finished()


def restore_state(mngr: ocp.CheckpointManager, abstract: dict) -> tuple[dict, dict] | None:
    """(state, meta) of the manager's latest checkpoint, shaped like ``abstract``; None if it has none."""
    step = mngr.latest_step()
    if step is None:
        return None
    restored = mngr.restore(step, args=ocp.args.Composite(
        state=ocp.args.StandardRestore(jax.tree.map(ocp.utils.to_shape_dtype_struct, abstract)),
        meta=ocp.args.JsonRestore()))
    return restored["state"], dict(restored["meta"])


def write_run_record(run_dir: Path, record: dict, resume: bool = True) -> None:
    """Writes ``config.json``, or checks that the one there matches ``record`` (a resume)."""
    record = json.loads(json.dumps(record))  # as it reads back (tuples as lists)
    path = Path(run_dir) / CONFIG_FILE
    if not path.exists():
        path.write_text(json.dumps(record, indent=2))
        return
    if not resume:
        raise FileExistsError(f"{run_dir} already holds a run; choose another run directory")
    old = read_run_record(run_dir)
    if isinstance(old.get("config"), dict):
        old["config"] = config_with_defaults(old["config"])
    diff = [key for key in record
            if record[key] != old.get(key) and not (key in RECORDED_SINCE and key not in old)]
    if diff:
        raise ConfigError(f"{run_dir}: the checkpointed run differs from this one in {diff}; resume it "
                          f"with its own config ({path}) or pick a new run directory")


def recorded_config(cfg: RunConfig) -> dict:
    """A config as the run record holds it: JSON types, without the fields in ``UNRECORDED``."""
    out = json.loads(json.dumps(cfg.to_dict()))
    for section, field in UNRECORDED:
        out[section].pop(field, None)
    return out


def config_with_defaults(old: dict) -> dict:
    """An older run record's config with the fields added to ``RunConfig`` since (absent there) at their
    defaults: a run trained before a field existed resumes as one with it at its default."""
    defaults = recorded_config(RunConfig())
    return {section: {**defaults[section], **fields} if section in defaults and isinstance(fields, dict) else fields
            for section, fields in old.items()}


def read_run_record(run_dir: str | Path) -> dict[str, Any]:
    """The run record (``config.json``) of a run directory."""
    path = Path(run_dir) / CONFIG_FILE
    if not path.is_file():
        raise FileNotFoundError(f"{run_dir}: no {CONFIG_FILE} (not a train.py run directory)")
    return json.loads(path.read_text())


def input_order(cfg: ModelConfig) -> dict[str, list[str]]:
    """The order in which each MLP branch concatenates its inputs (the schema's row order), saved with
    every checkpoint: a schema whose rows moved would otherwise feed an old network scrambled inputs."""
    return {"observation": list(cfg.observation_inputs), "state": list(cfg.state_inputs)}


def check_input_order(saved: dict | None, cfg: ModelConfig, where) -> None:
    """Raises ``ConfigError`` if this version's schema orders a checkpoint's inputs otherwise than the
    version that trained it (``saved``: its ``input_order``; None for checkpoints older than the record)."""
    now = input_order(cfg)
    if saved is not None and {k: list(v) for k, v in saved.items()} != now:
        raise ConfigError(f"{where}: the network was trained on its inputs in the order {saved}, but this "
                          f"version's input schema (prefail_jax.model.inputs.SCHEMA) orders them {now}; the "
                          "schema's rows moved since. Load it with the version that trained it, or retrain.")


@dataclasses.dataclass(frozen=True)
class Checkpoint:
    variables: dict
    config: RunConfig
    image_size: int
    icp: dict
    step: int
    path: Path
    n_points: int = 64  # contour points per body of the features it was trained on
    features: dict = dataclasses.field(default_factory=dict)  # their settings: n_points, mode, reference

    @property
    def model(self) -> ModelConfig:
        return self.config.model


def load_checkpoint(path: str | Path, which: str = "best") -> Checkpoint:
    """Loads a run directory (``runs/<name>``) or its ``checkpoints/<which>`` directory; ``which`` is
    ``best`` (by validation metric) or ``latest``."""
    path = Path(path).resolve()
    root = path / "checkpoints" / which if (path / "checkpoints").is_dir() else path
    if not root.is_dir():
        raise FileNotFoundError(f"{path}: no checkpoint directory (expected {root})")
    # Both directories keep one checkpoint (training saves the best one alone under best/).
    with ocp.CheckpointManager(root, options=ocp.CheckpointManagerOptions(create=False)) as mngr:
        step_ = mngr.latest_step()
        if step_ is None:
            raise FileNotFoundError(f"{root}: no checkpoint saved yet")
        restored = mngr.restore(step_, args=ocp.args.Composite(variables=ocp.args.StandardRestore(),
                                                                 meta=ocp.args.JsonRestore()))
    meta = restored["meta"]
    cfg = RunConfig.from_dict(meta["config"])
    check_input_order(meta.get("input_order"), cfg.model, root)
    variables = jax.tree.map(jnp.asarray, dict(restored["variables"]))
    return Checkpoint(variables=variables, config=cfg, image_size=int(meta["image_size"]),
                      icp=dict(meta.get("icp", {})), step=int(step_), path=root,
                      n_points=int(meta.get("features", {}).get("n_points", 64)),
                      features=dict(meta.get("features", {})))
