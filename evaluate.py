"""Causal evaluation of a trained PREFAIL run with the paper's metrics, plots and ablations.

  python evaluate.py --run runs/small_small                 # test split of the run's dataset
  python evaluate.py --run runs/small_small --split val --out runs/small_small/eval_val
  python evaluate.py --ablation --dataset data/small --epochs 3 --out runs/ablation

The streaming predictor runs over every trajectory of the split with its own past predicted risks
(never the ground truth); the alarm is the first frame with risk >= 0.5; every trajectory is a TP,
TN, FN, FP-1 or FP-2 (``prefail_jax.evaluation.metrics``). Writes ``metrics.json``, ``report.md``,
``risk_curves.png`` and ``threshold_sweep.png``.

``--closed-loop`` re-simulates the split's scenarios with the predictor in the loop (``prefail_jax.evaluation.closed_loop``):
the e-stop policy (press at the first alarm), the risk-aware speed policy (the paper's Sec. VI), the
full-speed and the matching uniform-speed baselines, and a split-conformal threshold; writes
``closed_loop.md``, ``closed_loop.json`` and ``closed_loop.png``, and ``closed_loop_rows.jsonl`` row by row as each
is measured (what a stopped run keeps).

``--baselines`` trains the Fail-Detect baseline's behaviour-cloning policy (flow-matching and diffusion
heads) on the training successes, scores its embeddings (logpZO, RND, PCA-kmeans), calibrates the
time-varying conformal band on the validation successes, adds FIPER's rule, and evaluates all of them
with PREFAIL's metrics (``prefail_jax.evaluation.baselines``); writes ``baselines.md``, ``baselines.json`` and
``baselines.png``.

``--twin`` (with ``--dataset``) scores the particle-filter twin (``prefail_jax.twin``: C MuJoCo restarted under
hypotheses of the hidden constants from what a simulated robot sees and reads) with the same metrics: its alarm
rule picked on the validation split (``--rule paper``: the paper's, its risk over the look-ahead at 0.5, and only
``--split`` simulated), scored on ``--split``; writes ``twin.md`` and ``twin.json``.

``--folds K`` (with ``--dataset``) is the paper's cross-validation of its real-robot set (appendix): K
runs, fold k the test split and fold k + 1 the validation split, the rest training, folds stratified by
outcome; writes ``folds.md`` (per-fold table, mean and standard deviation) and ``folds.json``; each
fold is its own run directory under ``--out``, so an interrupted cross-validation resumes.

``--ablation`` trains and evaluates the paper's Table II variants (classification only, regression
only, without images, relative motion, past risk, end-effector position, joint angles, joint speeds)
and Table III's label interpolations (Hermite, Bezier, linear, step) with the same seed and budget,
and writes ``ablation.md`` and ``ablation.json``. Each variant is its own run directory under
``--out``, so an interrupted ablation resumes where it stopped.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from prefail_jax.evaluation import (check_features_match, evaluate_split, fit_and_score, format_metric, metrics_table,
                                    result_table)
from prefail_jax.perception.features import load_features
from prefail_jax.labeling.dataset import DatasetError, load_dataset
from prefail_jax.configkit import ConfigError
from prefail_jax.model.config import RunConfig
from prefail_jax.model.inputs import PAPER_INPUTS
from prefail_jax.model.checkpoint import load_checkpoint, read_run_record
from prefail_jax.predictor import to_json
from prefail_jax.evaluation.report import PAPER_ABLATION, PAPER_CURVES, write_report

def without(name: str) -> list[str]:
    """The override that drops one of the paper's inputs."""
    return ["model.inputs=" + json.dumps([n for n in PAPER_INPUTS if n != name])]


TABLE_II = {
    "PREFAIL (full)": [],
    "classification only (alpha = 1)": ["train.alpha=1.0"],
    "regression only (alpha = 0)": ["train.alpha=0.0"],
    "without images": without("images"),
    "without relative motion": without("motion"),
    "without past risk": without("past_risk"),
    "without end-effector position": without("ee_pos"),
    "without joint angles": without("joint_pos"),
    "without joint speeds": without("joint_vel"),
}
TABLE_III = {f"{c} labels": [f"train.label_curve={c}"] for c in ("hermite", "bezier", "linear", "step")}


def _slug(name: str) -> str:
    return "".join(ch if ch.isalnum() else "_" for ch in name.lower()).strip("_")


def write_tables(out: Path, name: str, rows: dict, title: str, text: str) -> int:
    """``out/<name>.json`` and ``out/<name>.md`` (under ``title``); prints the Markdown."""
    out.mkdir(parents=True, exist_ok=True)
    (out / f"{name}.json").write_text(to_json(rows))
    (out / f"{name}.md").write_text(f"# {title}\n\n{text}")
    print(text)
    return 0


def run_ablation(dataset: Path, out: Path, base: list[str], epochs: int, progress: bool) -> dict:
    data = load_dataset(dataset, check_finite=False)
    features = load_features(data)
    rows = {}
    for table, variants in (("II", TABLE_II), ("III", TABLE_III)):
        for name, overrides in variants.items():
            cfg = RunConfig().with_overrides(base + [f"train.epochs={epochs}"] + overrides)
            run_dir = out / _slug(name)
            print(f"[ablation] {name}: {run_dir}", file=sys.stderr)
            rows[name] = {"table": table, "overrides": overrides,
                          **fit_and_score(data, run_dir, cfg, features, progress)}
    return rows


def ablation(args) -> int:
    out = Path(args.out or "runs/ablation")
    rows = run_ablation(Path(args.dataset), out, args.set, args.epochs, not args.no_progress)
    return write_tables(out, "ablation", rows, f"Ablations on {args.dataset} ({args.epochs} epochs each)",
                        ablation_markdown(rows))


def ablation_markdown(rows: dict) -> str:
    fmt = format_metric
    out = []
    for table, title, paper in (("II", "Table II: loss and inputs", PAPER_ABLATION),
                                ("III", "Table III: label interpolation", PAPER_CURVES)):
        out += [f"## {title}", "", "| variant | precision | accuracy | recall | eta | paper (their data) |",
                "|---|---:|---:|---:|---:|---|"]
        for name, r in rows.items():
            if r["table"] != table:
                continue
            key = name.replace(" labels", "")
            out.append(f"| {name} | {fmt(r['precision'])} | {fmt(r['accuracy'])} | {fmt(r['recall'])} | "
                       f"{fmt(r['eta'])} | {paper.get(key, '')} |")
        out.append("")
    return "\n".join(out)


def closed_loop(ckpt, data, features, args) -> int:
    from prefail_jax.evaluation.closed_loop import LoopConfig, closed_loop_markdown, evaluate_closed_loop, plot_closed_loop

    out = Path(args.out or args.run)
    out.mkdir(parents=True, exist_ok=True)
    partial = out / "closed_loop_rows.jsonl"  # each row as soon as it is measured: a stopped run keeps them
    partial.write_text("")

    def keep(name: str, row: dict) -> None:
        with partial.open("a") as f:
            f.write(to_json({"row": name, **row}, indent=None) + "\n")

    result = evaluate_closed_loop(ckpt, data, features, args.split, LoopConfig(min_speed=args.min_speed),
                                  limit=args.limit, alpha=args.alpha, progress=not args.no_progress,
                                  backend=args.loop_backend, on_row=keep)
    text = closed_loop_markdown(result)
    (out / "closed_loop.md").write_text(f"# Closed loop: {args.run}\n\n{text}\n")
    (out / "closed_loop.json").write_text(to_json({k: v for k, v in result.items() if k not in ("speed", "cycle_nominal_s")}))
    plot_closed_loop(result, out / "closed_loop.png")
    report = out / "report.md"
    if report.exists():  # the run's report gains (or renews) its closed-loop section
        head = report.read_text().split("\n## Closed loop\n")[0].rstrip("\n")
        report.write_text(f"{head}\n\n## Closed loop\n\n{text}\n\n![closed loop](closed_loop.png)\n")
    print(text)
    return 0


def baselines(data, features, args, ckpt=None) -> int:
    """Fail-Detect and FIPER (``prefail_jax.evaluation.baselines``) on the split, PREFAIL's row beside them."""
    import jax

    from prefail_jax.evaluation.baselines import BaselineConfig, plot_bands, run_baselines
    from prefail_jax.evaluation.bc_policy import PolicyConfig

    cfg = BaselineConfig(policy=PolicyConfig(backbone=args.policy_backbone, steps=args.policy_steps),
                         alpha=args.alpha, score_steps=args.score_steps)
    result = run_baselines(data, features, cfg, jax.random.key(args.seed), args.split, progress=not args.no_progress)
    rows = dict(result["rows"])
    if ckpt is not None:
        rows = {f"PREFAIL ({args.run})": evaluate_split(ckpt.variables, ckpt.model, data, features, args.split,
                                                        sweep=False)["overall"], **rows}
    out = Path(args.out or args.run or "runs/baselines")
    out.mkdir(parents=True, exist_ok=True)
    text = (f"Baselines on the {args.split} split of {data.path} (policy {cfg.policy.backbone}, "
            f"{cfg.policy.steps} steps; band alpha {cfg.alpha}; rolling p95 is the non-causal rule)\n\n"
            + metrics_table(rows) + f"\n\nPaper (their data): {PAPER_FAILDETECT}\n")
    (out / "baselines.md").write_text(f"# Baselines\n\n{text}\n![bands](baselines.png)\n")
    (out / "baselines.json").write_text(to_json({"rows": rows, "config": result["config"]}))
    plot_bands(result, data, out / "baselines.png")
    print(text)
    return 0


def twin(data, args) -> int:
    """The particle-filter twin (``prefail_jax.evaluation.twin``): its rule picked on val (``--rule paper``: the
    paper's, fixed), scored on ``--split``."""
    import jax

    from prefail_jax.evaluation.twin import evaluate_twin, write_twin
    from prefail_jax.twin import TwinConfig

    cfg = TwinConfig(particles=args.particles, members=args.members).with_overrides(args.set)
    pick = None if args.rule == "paper" else "val" if args.split != "val" else "test"
    result = evaluate_twin(data, cfg, jax.random.key(args.seed), pick, args.split, args.limit,
                           progress=not args.no_progress)
    print(write_twin(Path(args.out or "runs/twin"), result, cfg, data, args.split, args.limit))
    return 0


def cross_validate(args) -> int:
    """``--folds K``: K trainings on one dataset, each evaluated on its own held-out fold."""
    import numpy as np

    from prefail_jax.labeling.dataset import stratified_folds

    data = load_dataset(Path(args.dataset), check_finite=False)
    features = load_features(data)
    k, out = args.folds, Path(args.out or "runs/folds")
    if k < 3:
        raise ValueError(f"--folds {k}: need at least 3 (a test fold, a validation fold, the rest to train on)")
    folds = stratified_folds(data.trajectories["failed"], data.trajectories["family"], k, args.seed)
    cfg = RunConfig().with_overrides(args.set + [f"train.epochs={args.epochs}"])
    rows = {}
    for f in range(k):
        fold = data.with_splits(np.where(folds == f, 2, np.where(folds == (f + 1) % k, 1, 0)))
        run_dir = out / f"fold_{f}"
        print(f"[folds] {f + 1}/{k}: {run_dir}", file=sys.stderr)
        rows[f"fold {f}"] = fit_and_score(fold, run_dir, cfg, features, not args.no_progress)
    return write_tables(out, "folds", rows, f"{k}-fold cross-validation on {args.dataset} ({args.epochs} epochs "
                        f"each)", folds_markdown(rows))


def folds_markdown(rows: dict) -> str:
    """Per-fold metrics, then their mean and standard deviation (metrics a fold leaves undefined skipped)."""
    import numpy as np

    keys = ("precision", "accuracy", "recall", "eta")
    lines = ["| fold | precision | accuracy | recall | eta |", "|---|---:|---:|---:|---:|"]
    lines += [f"| {name} | " + " | ".join(format_metric(r[k]) for k in keys) + " |" for name, r in rows.items()]
    stats = []
    for k in keys:
        v = np.array([r[k] for r in rows.values() if r[k] is not None and np.isfinite(r[k])], float)
        stats.append(f"{v.mean():.3f} +- {v.std():.3f}" if v.size else "n/a")
    return "\n".join(lines + ["| mean +- std | " + " | ".join(stats) + " |", ""])


PAPER_FAILDETECT = ("Fail-Detect precision 0.369-0.389, recall 1.000, eta 0.082-0.267; "
                    "PREFAIL precision 0.991-0.995, eta 0.923-0.964")


def parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--run", default=None, help="run directory written by train.py")
    p.add_argument("--which", choices=("best", "latest"), default="best", help="checkpoint to evaluate")
    p.add_argument("--dataset", default=None, help="dataset directory (default: the run's own)")
    p.add_argument("--split", choices=("train", "val", "test"), default="test")
    p.add_argument("--out", default=None, help="output directory (default: the run directory, or runs/ablation)")
    p.add_argument("--ablation", action="store_true", help="train and evaluate the Table II and III variants")
    p.add_argument("--epochs", type=int, default=3, help="epochs per ablation variant or fold")
    p.add_argument("--folds", type=int, default=0, help="K-fold cross-validation on --dataset (the paper's 10)")
    p.add_argument("--set", nargs="*", default=[], metavar="SECTION.FIELD=VALUE",
                   help="config overrides shared by every ablation variant; with --twin: twin.FIELD=VALUE "
                   "(TwinConfig's fields, e.g. twin.sights=3 twin.sigma_mm=3.5)")
    p.add_argument("--closed-loop", action="store_true", help="policies acting on the risk, re-simulated")
    p.add_argument("--min-speed", type=float, default=0.25, help="closed loop: speed factor at risk 0.5")
    p.add_argument("--alpha", type=float, default=0.05, help="closed loop: target false-stop rate (conformal)")
    p.add_argument("--limit", type=int, default=0,
                   help="closed loop and twin: the first N scenarios of the split only (0: all)")
    p.add_argument("--loop-backend", choices=("native", "mjx"), default="native",
                   help="closed loop: simulator (mjx: the speed loops run as one jitted loop per bucket)")
    p.add_argument("--baselines", action="store_true",
                   help="Fail-Detect and FIPER on the split (with --dataset, or a run's dataset and its PREFAIL row)")
    p.add_argument("--policy-backbone", choices=("resnet18", "small"), default="resnet18",
                   help="baselines: the BC policy's image encoder")
    p.add_argument("--policy-steps", type=int, default=2000, help="baselines: BC training steps per head")
    p.add_argument("--score-steps", type=int, default=2000, help="baselines: logpZO / RND training steps")
    p.add_argument("--seed", type=int, default=0,
                   help="baselines: PRNG seed; folds: the deal of the folds; twin: the robot's and the filter's draws")
    p.add_argument("--twin", action="store_true",
                   help="score the particle-filter twin (prefail_jax.twin, C MuJoCo) on --dataset instead of a run: "
                   "rule picked on val, scored on --split; --limit N: the first N trajectories of each")
    p.add_argument("--members", type=int, default=1, help="twin: filters averaged (one robot's ensemble)")
    p.add_argument("--particles", type=int, default=16, help="twin: hypotheses per trajectory and member")
    p.add_argument("--rule", choices=("picked", "paper"), default="picked",
                   help="twin: the alarm rule picked on val (or on test with --split val), or the paper's (risk "
                   "over the look-ahead >= 0.5: only --split is simulated)")
    p.add_argument("--no-progress", action="store_true")
    return p


def main(argv: list[str] | None = None) -> int:
    p = parser()
    args = p.parse_args(argv)
    try:
        if args.ablation:
            if not args.dataset:
                p.error("--ablation needs --dataset")
            return ablation(args)
        if args.folds:
            if not args.dataset:
                p.error("--folds needs --dataset")
            return cross_validate(args)
        if args.twin:
            if not args.dataset:
                p.error("--twin needs --dataset")
            return twin(load_dataset(Path(args.dataset), check_finite=False), args)
        if args.baselines and not args.run:
            if not args.dataset:
                p.error("--baselines needs --dataset or --run")
            data = load_dataset(Path(args.dataset), check_finite=False)
            return baselines(data, load_features(data), args)
        if not args.run:
            p.error("give --run (a train.py run directory), --ablation or --baselines")
        ckpt = load_checkpoint(args.run, args.which)
        dataset = Path(args.dataset or read_run_record(args.run)["dataset"]["path"])
        data = load_dataset(dataset, check_finite=False)
        features = load_features(data)
        check_features_match(ckpt, features)
        if args.closed_loop:
            return closed_loop(ckpt, data, features, args)
        if args.baselines:
            return baselines(data, features, args, ckpt)
        result = evaluate_split(ckpt.variables, ckpt.model, data, features, args.split,
                                progress=not args.no_progress)
    except (ConfigError, DatasetError, FileNotFoundError, ValueError) as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    out = Path(args.out or args.run)
    paths = write_report(out, result, data, {"run": str(args.run), "checkpoint": args.which,
                                             "step": ckpt.step, "dataset": str(dataset)})
    print(result_table(result, args.split))
    print(json.dumps({k: str(v) for k, v in paths.items()}, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
