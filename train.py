"""PREFAIL-JAX main job: dataset -> features -> training -> causal evaluation -> report.

With no arguments, ``python train.py``:
  1. builds the labelled dataset ``data/<preset>`` if absent (``small`` preset on a CPU, ``paper_converged``
     when an accelerator is present, both with C MuJoCo; resumable after an interruption);
  2. adds its features if absent (relative motion by 2D ICP, images of both cameras);
  3. trains the two-branch network (or resumes the run in ``runs/<name>``);
  4. evaluates the best checkpoint causally on the test split and prints the metrics table;
  5. with an accelerator (or ``--twin``): scores the particle-filter twin (``prefail_jax.twin``, C MuJoCo on the
     host's cores; three filters, the paper's rule) on the test split beside the network;
  6. writes ``runs/<name>/``: ``checkpoints/``, ``metrics.jsonl``, ``metrics.json``, ``report.md``,
     the plots, and ``twin.md`` / ``twin.json``.

Examples:
  python train.py --epochs 2 --run runs/quick
  python train.py --set model.backbone=resnet18 train.alpha=1.0 --run runs/cls_only
  python train.py --dataset data/mine --backend native
  python train.py --twin --set twin.members=1   # the twin on a CPU too, one filter
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import jax

from prefail_jax.configkit import ConfigError, split_override
from prefail_jax.distributed import initialize_from_env
from prefail_jax.evaluation import evaluate_split, result_table, split_validator
from prefail_jax.perception.features import extract_features, load_features
from prefail_jax.labeling import PRESETS, LabelConfig, generate_dataset, load_dataset, preset
from prefail_jax.labeling.dataset import DatasetError
from prefail_jax.model.config import RunConfig
from prefail_jax.model.inputs import SCHEMA
from prefail_jax.model.training import fit
from prefail_jax.predictor import SEEN_INPUTS, load_checkpoint
from prefail_jax.evaluation.report import write_report
from prefail_jax.evaluation.twin import evaluate_twin, read_twin, twin_record, write_twin
from prefail_jax.twin import TwinConfig

# The default run per machine kind: the CPU run fits the 15-minute budget of a 2-core machine (the
# paper's inputs and target); with an accelerator, the best observable recipe of the experiment log
# (README, issue 12): the images, the relative motion, pose and size, the robot's plan, the slip bound
# and the robot state over a 10-frame window, no fed-back risk, a target that leads t_stop by 10 frames
# and 15% high-risk samples per batch (row 45: +0.07 precision and +0.11 accuracy over the previous
# default's recipe on the large CPU set without images, three seeds; row 50: the 10-frame window another
# +0.011 / +0.015; rows 52-53: the features' motion at the object's centroid, another +0.010 precision;
# rows 55-57: where both calibrated cameras place the object and the sliding forecast from there, another
# +0.023 precision / +0.022 accuracy; row 59: the forecast also at the ends of the friction range, another
# +0.021 / +0.011 on five seeds, precision higher on every seed; row 62: validation and the predictor on
# a moving average of the parameters, another +0.016 / +0.009 on five seeds, higher on every seed; 0.9999
# keeps the paper run's 30 epochs, as the CPU runs, within the decay's ramp). Every input is computed by the
# streaming predictor and the closed loops; a recording (no calibration) trains on the same list without
# the seen place (``CELL_INPUTS``).
# The accelerator's default also scores the twin (README "The twin as a predictor"; log rows 92-95: one robot's
# three filters, the best predictor of the project): on the paper preset's scenarios labelled with a converged
# contact solver (``paper_converged``; at the default caps the solver decides 6% of the outcomes), built with C
# MuJoCo (``backend`` native), whose physics the twin re-simulates (MJX's outcomes agree with it on 93%).
# On a CPU the twin is ``--twin`` (the 15-minute budget); either way it is ``TWIN``'s ensemble unless ``--set twin.*``.
DEFAULTS = {"cpu": {"preset": "small", "backend": None, "epochs": 3, "twin": False, "set": []},
            "accelerator": {"preset": "paper_converged", "backend": "native", "epochs": 30, "twin": True, "set": [
                'model.inputs=["images", "motion", "rel_pose", "rel_size", "plan", "slip_bound", "seen_place", '
                '"seen_slide", "seen_slide_range", "ee_pos", "joint_pos", "joint_vel"]', "model.window=10",
                "train.anticipation=10", "train.high_risk_fraction=0.15", "train.batch_size=256", "train.ema=0.9999"]}}
TWIN = ["twin.members=3"]
"""The twin train.py scores (``TwinConfig`` overrides): one robot's three filters of log row 92."""
CELL_INPUTS = SEEN_INPUTS
"""Default inputs that need the cameras' calibration, which recordings lack: the default leaves them out there."""


def _wait_for_dataset(path: Path) -> None:
    """Other hosts wait until process 0 has joined the shards (a shared filesystem)."""
    while not (path / "manifest.json").exists():
        time.sleep(5.0)


def ensure_dataset(path: Path, preset_name: str, backend: str | None, sim_overrides: list[str],
                   inputs: tuple[str, ...], optional: tuple[str, ...] = ()):
    """Builds the dataset at ``path`` if absent and its features if absent or lacking one of the model's
    ``inputs`` that live in ``features/``; returns both, loaded once (``Dataset``, ``Features``). A recording
    may lack the ``optional`` inputs (the caller leaves them out)."""
    needs = tuple(n for n in inputs if SCHEMA[n].source == "features")
    images = "images" in needs
    if path.exists() and not (path / "manifest.json").exists() and jax.process_index() == 0:
        raise DatasetError(f"{path} is not a dataset (no manifest.json: a broken or half-copied one?). Point "
                           f"--dataset at a finished dataset, or move {path} away to build a new one there")
    data = None
    if not (path / "manifest.json").exists():
        dcfg = preset(preset_name, sim=dict(split_override(o) for o in sim_overrides))
        print(f"building dataset {path} ({preset_name} preset, {dcfg.num_trajectories} scenarios)", file=sys.stderr)
        data, _ = generate_dataset(path, dcfg, LabelConfig(), backend=backend)  # None on the other hosts
    if jax.process_count() > 1:
        _wait_for_dataset(path)
    if data is None:
        data = load_dataset(path)  # once per process, with the full finiteness scan
    features = load_features(data) if (data.path / "features" / "manifest.json").exists() else None
    lacking = [n for n in needs if features is not None and n not in features]
    skipped = [n for n in lacking if n in optional] if data.scenario is None else []
    lacking = [n for n in lacking if n not in skipped]
    if lacking and data.scenario is None:  # a recording: nothing to re-extract them from
        rest = json.dumps([n for n in inputs if n not in lacking + skipped])
        raise DatasetError(f"{path}: the recording's features lack {lacking} (the ingest writes motion, rel_pose, "
                           f"rel_size, slip_bound, images, and plan where every episode logs it); leave them out of "
                           f"model.inputs, e.g. --set 'model.inputs={rest}'")
    if lacking:
        print(f"{path}: features lack {lacking}; extracting them again", file=sys.stderr)
        extract_features(data, images=images, overwrite=True)
    elif features is None:
        print(f"extracting features of {path} (relative motion{', images' if images else ''})", file=sys.stderr)
        extract_features(data, images=images)
    if lacking or features is None:
        features = load_features(data)
    return data, features


def without_cell_inputs(cfg: RunConfig, data, features) -> RunConfig:
    """The default's inputs without ``CELL_INPUTS`` where the dataset is a recording that lacks them."""
    drop = [n for n in CELL_INPUTS if n in cfg.model.inputs and data.scenario is None and n not in features]
    if not drop:
        return cfg
    print(f"{data.path}: a recording has no camera calibration; the default inputs without {drop}", file=sys.stderr)
    return cfg.with_overrides(["model.inputs=" + json.dumps([n for n in cfg.model.inputs if n not in drop])])


def score_twin(data, run_dir: Path, twin: TwinConfig, progress: bool = True) -> tuple[dict, str]:
    """``twin`` scored with the paper's rule on the test split, written as ``run_dir/twin.md`` and ``twin.json``;
    a run that has them for the same config and dataset reuses them (``read_twin``; ``evaluate.py --twin --rule
    paper --members 3 --out RUN`` writes the same).

    Returns:
      ``evaluate_twin``'s result (with its ``twin_record``) and the Markdown text of ``twin.md`` (without its title).
    """
    done = read_twin(run_dir, twin, data)
    if done is not None:
        return done
    print(f"scoring the twin on {data.path}'s test split ({twin.members} member(s), C MuJoCo)", file=sys.stderr)
    result = evaluate_twin(data, twin, jax.random.key(0), None, "test", progress=progress)
    text = write_twin(run_dir, result, twin, data, "test")
    return result | twin_record(twin, data), text


def split_twin(overrides: list[str]) -> tuple[list[str], list[str]]:
    """``--set`` overrides parted into the run's and the twin's (``twin.FIELD=VALUE``)."""
    twin = [o for o in overrides if o.strip().startswith("twin.")]
    return [o for o in overrides if o not in twin], twin


def parser(defaults: dict) -> argparse.ArgumentParser:
    """train.py's command line, its defaults this machine's (``DEFAULTS``)."""
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--preset", choices=sorted(PRESETS), default=defaults["preset"],
                   help=f"dataset preset when building one (default here: {defaults['preset']})")
    p.add_argument("--dataset", default=None, help="dataset directory (default data/<preset>)")
    p.add_argument("--backend", choices=("mjx", "native"), default=defaults["backend"],
                   help="simulator backend for a new dataset (default: native; mjx is the faster labeller on an "
                   "accelerator, whose outcomes the twin's C MuJoCo repeats on 93%%)")
    p.add_argument("--sim", nargs="*", default=[], metavar="SECTION.FIELD=VALUE",
                   help="simulator config overrides for a new dataset, e.g. physics.horizon_s=4")
    p.add_argument("--set", nargs="*", default=[], metavar="SECTION.FIELD=VALUE",
                   help="model/train config overrides, e.g. model.backbone=resnet18 train.batch_size=128; "
                   "twin.FIELD=VALUE: the twin's (TwinConfig), e.g. twin.members=1")
    p.add_argument("--twin", action=argparse.BooleanOptionalAction, default=defaults["twin"],
                   help=f"score the particle-filter twin on the test split too (default here: "
                   f"{'on' if defaults['twin'] else 'off'})")
    p.add_argument("--epochs", type=int, default=None, help=f"training epochs (default here: {defaults['epochs']})")
    p.add_argument("--run", default=None, help="run directory (default runs/<preset>_<backbone>)")
    p.add_argument("--fresh", action="store_true", help="refuse to resume: fail if the run directory exists")
    p.add_argument("--no-progress", action="store_true", help="no progress bars")
    return p


def main(argv: list[str] | None = None) -> int:
    initialize_from_env()  # a multi-host launch (JAX_COORDINATOR_ADDRESS, ...): join it first
    defaults = DEFAULTS["accelerator" if jax.default_backend() != "cpu" else "cpu"]
    args = parser(defaults).parse_args(argv)
    t0 = time.time()
    try:
        run_set, twin_set = split_twin(args.set)
        twin_cfg = TwinConfig().with_overrides(TWIN + twin_set)  # a bad twin override fails before any work
        cfg = RunConfig().with_overrides([f"train.epochs={args.epochs or defaults['epochs']}"] + defaults["set"]
                                         + run_set)
        path = Path(args.dataset or f"data/{args.preset}")
        run_dir = Path(args.run or f"runs/{args.preset if args.dataset is None else path.name}_{cfg.model.backbone}")
        default_inputs = not any(o.strip().startswith("model.inputs=") for o in run_set)
        data, features = ensure_dataset(path, args.preset, args.backend, args.sim, cfg.model.inputs,
                                        CELL_INPUTS if default_inputs else ())
        cfg = without_cell_inputs(cfg, data, features) if default_inputs else cfg
        print(f"training {run_dir} on {path} ({jax.default_backend()}, {cfg.train.epochs} epochs)", file=sys.stderr)
        done = fit(data, run_dir, cfg, features=features, validate=split_validator(cfg, data, features),
                   progress=not args.no_progress, resume=not args.fresh)
        ckpt = load_checkpoint(run_dir, "best")
        result = evaluate_split(ckpt.variables, ckpt.model, data, features, "test", progress=not args.no_progress)
        info = {"run": str(run_dir), "dataset": str(path), "device": jax.default_backend(),
                "best_step": ckpt.step, "epochs": cfg.train.epochs, "steps": done["steps"],
                "train_samples_per_s": round(done["samples_per_s"], 1), "wall_s": round(time.time() - t0, 1),
                "validation_history": done["history"], "config": cfg.to_dict()}
        paths = write_report(run_dir, result, data, info)  # the network's, before the twin's longer work
        print(result_table(result, "test"))
        if args.twin and data.scenario is None:
            print(f"{path}: a recording has no scenarios to re-simulate; no twin", file=sys.stderr)
        elif args.twin:
            twin, text = score_twin(data, run_dir, twin_cfg, progress=not args.no_progress)
            info["twin"] = {"rule": twin["rule"], "test": twin["overall"], "config": twin["config"]}
            info["wall_s"] = round(time.time() - t0, 1)
            paths = write_report(run_dir, result, data, info) | {"twin": run_dir / "twin.md"}
            print(f"\n{text}")
    except (ConfigError, DatasetError, FileExistsError) as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    print(json.dumps({k: str(v) for k, v in paths.items()}, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
