"""Causal evaluation of a trained predictor over a dataset split (paper section IV-C, Fig. 5).

Every trajectory runs through the causal predictor frame by frame (``predictor.causal_risks``, equal
to the streaming ``predictor.run_stream``), fed its own past predicted risks, never the ground truth; the alarm is the first frame with risk >= 0.5.
Trajectories are batched (``jax.vmap``) in chunks padded to the longest, so memory stays bounded.
"""

from __future__ import annotations

import numpy as np
from tqdm import tqdm

from prefail_jax.errors import DatasetError
from prefail_jax.labeling.dataset import Dataset, gather_frames, load_dataset
from prefail_jax.evaluation.metrics import CASES, evaluate_risks, preventable, threshold_sweep
from prefail_jax.model.checkpoint import load_checkpoint
from prefail_jax.model.config import ModelConfig, RunConfig
from prefail_jax.model.data import input_array
from prefail_jax.model.inputs import per_frame
from prefail_jax.model.training import fit
from prefail_jax.perception.features import load_features, motion_reference
from prefail_jax.predictor import causal_risks


def check_features_match(ckpt, features) -> None:
    """Raises ``DatasetError`` where a checkpoint's model reads the relative motion (``motion`` or
    ``slip_bound``) and ``features`` took its translation at another reference than the training
    features did (``perception.features.motion_reference``): the same numbers would mean other things."""
    reads = [n for n in ("motion", "slip_bound") if n in ckpt.model.inputs]
    trained, given = motion_reference(ckpt.features), motion_reference(features.manifest)
    if reads and trained != given:
        raise DatasetError(f"the model reads {reads} of motion taken at reference {trained!r}, but these features "
                           f"took it at {given!r}; extract them with extract_features(..., reference={trained!r}) "
                           f"(or ingest with ingest.reference={trained})")


def trajectory_frames(data, features, cfg: ModelConfig, traj: np.ndarray, t_max: int) -> dict[str, np.ndarray]:
    """Per-frame inputs (B, t_max, ...) of trajectories ``traj``, the last frame repeated as padding."""
    frames = data.padded_frames(traj, t_max)
    return {name: gather_frames(input_array(data, features, name), frames) for name in per_frame(cfg.inputs)}


def predict_dataset(variables: dict, cfg: ModelConfig, data, features, traj: np.ndarray, chunk: int = 64,
                    progress: bool = False) -> tuple[np.ndarray, np.ndarray]:
    """Causally predicted risks (B, T_max) of trajectories ``traj`` and their lengths (B,)."""
    traj = np.asarray(traj)
    lengths = data.trajectories["length"][traj].astype(np.int64)
    t_max = int(lengths.max()) if traj.size else 0
    risks = np.zeros((traj.size, t_max), np.float32)
    for lo in tqdm(range(0, traj.size, chunk), desc="causal prediction", unit="chunk", disable=not progress):
        idx = np.arange(lo, lo + chunk).clip(max=traj.size - 1)  # fixed shape: one compilation
        frames = trajectory_frames(data, features, cfg, traj[idx], t_max)
        out = causal_risks(variables, frames, cfg)
        n = min(chunk, traj.size - lo)
        risks[lo:lo + n] = out[:n]
    for i, n in enumerate(lengths):
        risks[i, n:] = 0.0  # past the end: no frames, no alarms
    return risks, lengths


def evaluate_split(variables: dict, cfg: ModelConfig, data, features, split: str = "test",
                   limit: int = 0, chunk: int = 64, progress: bool = False, sweep: bool = True) -> dict:
    """Metrics of the causal predictor on a split: overall, per object family, threshold sweep, plus
    the per-trajectory arrays (``risks``, ``t_pred``, ``cases``) for plots. ``limit`` > 0 evaluates the
    first ``limit`` trajectories of the split only (validation during training)."""
    traj = data.split(split)
    if limit:
        traj = traj[:limit]
    excluded = {}
    short = data.trajectories["length"][traj] < 1
    if short.any():
        excluded["empty trajectories"] = int(short.sum())
        traj = traj[~short]
    risks, lengths = predict_dataset(variables, cfg, data, features, traj, chunk, progress)
    failed = data.trajectories["failed"][traj].astype(bool)
    t_stop = data.trajectories["t_stop"][traj]
    summary, t_pred, cases = evaluate_risks(risks, lengths, failed, t_stop)
    keep = preventable(failed, t_stop)
    summary["unpreventable"] = int((~keep).sum())
    families = data.manifest.get("families", [])
    fam = data.trajectories["family"][traj]
    box = fam == families.index("box") if "box" in families else np.zeros_like(failed)
    groups = {"boxes": box, "diverse shapes": ~box} if data.simulated else {}  # recordings: one family
    per_group = {name: evaluate_risks(risks[m], lengths[m], failed[m], t_stop[m])[0]
                 for name, m in groups.items() if m.any()}
    if not keep.all():
        per_group["preventable only"] = evaluate_risks(risks[keep], lengths[keep], failed[keep], t_stop[keep])[0]
    result = {"split": split, "evaluated": int(traj.size), "excluded": excluded, "overall": summary,
              "per_family": per_group, "trajectories": traj, "risks": risks, "lengths": lengths,
              "t_pred": t_pred, "cases": cases, "failed": failed, "t_stop": t_stop,
              "t_fail": data.trajectories["t_fail"][traj]}
    if sweep:
        result["threshold_sweep"] = threshold_sweep(risks, lengths, failed, t_stop)
    return result


def format_metric(value) -> str:
    """A ratio to 3 decimals; "n/a" where it is undefined (NaN, or None as read back from JSON)."""
    return "n/a" if value is None or (isinstance(value, float) and not np.isfinite(value)) else f"{value:.3f}"


def metrics_table(rows: dict[str, dict]) -> str:
    """A Markdown table of named metric summaries (precision, accuracy, recall, eta, the five counts)."""
    fmt = format_metric
    lines = ["| | n | precision | accuracy | recall | eta | " + " | ".join(CASES) + " |",
             "|---|---:|---:|---:|---:|---:|" + "---:|" * len(CASES)]
    for name, s in rows.items():
        lines.append(f"| {name} | {s['n']} | {fmt(s['precision'])} | {fmt(s['accuracy'])} | {fmt(s['recall'])} | "
                     f"{fmt(s['eta'])} | " + " | ".join(str(s[c]) for c in CASES) + " |")
    return "\n".join(lines)


def result_table(result: dict, label: str | None = None) -> str:
    """``metrics_table`` of an ``evaluate_split`` result: all trajectories, then each object family;
    rows named "all", "boxes", ... or, with ``label``, "<label> (all)", "<label> (boxes)", ..."""
    name = (lambda part: part) if label is None else (lambda part: f"{label} ({part})")
    return metrics_table({name("all"): result["overall"],
                          **{name(k): v for k, v in result["per_family"].items()}})


def split_validator(cfg: RunConfig, data, features):
    """``validate(variables) -> metrics`` for ``model.training.fit``: the causal metrics of the
    validation split (its first ``train.val_trajectories``; 0: all of it)."""

    def validate(variables: dict) -> dict:
        return evaluate_split(variables, cfg.model, data, features, "val", limit=cfg.train.val_trajectories,
                              sweep=False)["overall"]

    return validate


def fit_validated(dataset, run_dir, cfg: RunConfig, features=None, **kwargs) -> dict:
    """``model.training.fit`` on a dataset (its directory, or the ``Dataset`` loaded from it) with its
    features (loaded once here if not given) and the causal validation of ``split_validator``;
    ``kwargs`` go to ``fit`` (``progress``, ``resume``, ``stop_after_steps``, ``devices``)."""
    data = dataset if isinstance(dataset, Dataset) else load_dataset(dataset, check_finite=False)
    features = load_features(data) if features is None else features
    return fit(data, run_dir, cfg, features=features, validate=split_validator(cfg, data, features), **kwargs)


def fit_and_score(dataset, run_dir, cfg: RunConfig, features=None, progress: bool = False) -> dict:
    """Trains (or resumes) one run with ``fit_validated`` and returns its best checkpoint's test-split
    metrics with the paper's rule (``evaluate_split(...)["overall"]``: counts, precision, accuracy, ...)."""
    data = dataset if isinstance(dataset, Dataset) else load_dataset(dataset, check_finite=False)
    features = load_features(data) if features is None else features
    fit_validated(data, run_dir, cfg, features=features, progress=progress)
    ckpt = load_checkpoint(run_dir, "best")
    return evaluate_split(ckpt.variables, ckpt.model, data, features, "test", sweep=False)["overall"]
