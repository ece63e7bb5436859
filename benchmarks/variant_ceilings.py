"""What makes a fall foreseeable before t_stop? (issue 12). The privileged ceiling (the best recipe of the
README's experiment log, row 25) trained and evaluated on variants of the task: each variant is a fresh
dataset of the same scenarios' distribution with simulator overrides (``section.field=value``) or a
t_stop search strategy (``strategy=sweep``), labelled on C MuJoCo, with state features only.

    python benchmarks/variant_ceilings.py --n 4096 --out runs/variants --data-root data/variants \
        --variants '' 'estop.ramp_s=0.5' 'estop.settle_s=0.5' 'trajectory.accel=[3,8]' 'strategy=sweep'

One row per variant (fail rate, when failures must be stopped, lead time, and the ceiling's test figures
with the paper's rule), printed and written to ``OUT/variants.md`` / ``.json`` as each row is measured;
datasets, features and runs already there are reused, so an interrupted run resumes.
"""

from __future__ import annotations

import argparse
import json
import re
import sys
import time
from pathlib import Path

import numpy as np

from prefail_jax.configkit import split_override
from prefail_jax.evaluation import fit_and_score, format_metric
from prefail_jax.labeling import LabelConfig, generate_dataset
from prefail_jax.labeling.config import DatasetConfig
from prefail_jax.labeling.dataset import load_dataset
from prefail_jax.model.config import RunConfig
from prefail_jax.perception.features import extract_features

RECIPE = ['model.inputs=["object_state", "physics_params", "plan", "carrier_plan", "carrier_stop", "ee_pos", '
          '"joint_pos", "joint_vel"]', "train.anticipation=10", "train.high_risk_fraction=0.15",
          "train.device_data=on", "train.batch_size=256", "train.steps_per_epoch=400"]
"""Row 25 of the experiment log: privileged state, hidden constants, plan and carrier forces, no fed-back
risk, fewer oversampled risky frames, a target 10 frames ahead of t_stop."""


def parse_variant(text: str) -> tuple[dict, LabelConfig]:
    """('section.field=value ...') -> simulator overrides and the label config (``strategy=NAME``)."""
    overrides, lcfg = {}, LabelConfig()
    for item in text.split():
        key, value = split_override(item)
        if key == "strategy":
            lcfg = LabelConfig(strategy=value)
        else:
            overrides[key] = value
    return overrides, lcfg


def build(directory: Path, n: int, seed: int, variant: str):
    """The variant's dataset with state features, built once (resumed where interrupted)."""
    overrides, lcfg = parse_variant(variant)
    if not (directory / "manifest.json").exists():
        generate_dataset(directory, DatasetConfig(num_trajectories=n, seed=seed, sim=overrides), lcfg,
                         backend="native")
    data = load_dataset(directory, check_finite=False)
    if not (data.path / "features" / "manifest.json").exists():
        extract_features(data, images=False, motion=False, overwrite=True)
    return data


def physics_row(data) -> dict:
    """Fail rate, unpreventable failures, t_stop and lead time of the dataset's failures (frames)."""
    tr = data.trajectories
    failed = tr["failed"].astype(bool)
    ok = failed & (tr["t_stop"] >= 0)
    return {"fail rate": float(failed.mean()), "unpreventable": int((failed & (tr["t_stop"] < 0)).sum()),
            "t_stop <= 18 (of failures)": float((tr["t_stop"][ok] <= 18).mean()) if ok.any() else 0.0,
            "median lead t_fail - t_stop": float(np.median(tr["t_fail"][ok] - tr["t_stop"][ok])) if ok.any() else 0.0}


def ceiling(data, run_dir: Path, overrides: list[str]) -> dict:
    """The recipe trained on the dataset and evaluated on its test split with the paper's rule."""
    t0 = time.time()
    test = fit_and_score(data, run_dir, RunConfig().with_overrides(RECIPE + overrides))
    return {**test, "test trajectories": int(data.split("test").size), "train_s": round(time.time() - t0)}


def table(rows: dict) -> str:
    f = format_metric
    lines = ["| variant | fail rate | unpreventable | t_stop <= 18 | lead (frames) | precision | accuracy | recall "
             "| eta | FP-1 | FP-2 |", "|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|"]
    for name, r in rows.items():
        lines.append(f"| {name} | {r['fail rate']:.3f} | {r['unpreventable']} | {r['t_stop <= 18 (of failures)']:.3f} "
                     f"| {r['median lead t_fail - t_stop']:.0f} | {f(r['precision'])} | {f(r['accuracy'])} "
                     f"| {f(r['recall'])} | {f(r['eta'])} | {r['FP-1']} | {r['FP-2']} |")
    return "\n".join(lines)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--variants", nargs="+", default=["", "estop.ramp_s=0.5"], metavar="'KEY=VALUE ...'",
                   help="'' for the default task; simulator overrides and/or strategy=bisection|sweep|kary")
    p.add_argument("--n", type=int, default=4096, help="scenarios per variant")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--epochs", type=int, default=6)
    p.add_argument("--out", type=Path, default=Path("runs/variants"))
    p.add_argument("--data-root", type=Path, default=Path("data/variants"))
    p.add_argument("--set", nargs="*", default=[], help="train/model overrides after the recipe")
    args = p.parse_args(argv)
    for v in args.variants:
        parse_variant(v)  # a malformed variant fails before any simulation
    args.out.mkdir(parents=True, exist_ok=True)
    record = args.out / "variants.json"
    rows = json.loads(record.read_text()) if record.exists() else {}
    for variant in args.variants:
        name = variant or "default"
        slug = re.sub(r"[^a-z0-9]+", "_", name.lower()).strip("_")
        print(f"[variants] {name}", file=sys.stderr, flush=True)
        data = build(args.data_root / f"{slug}_{args.n}", args.n, args.seed, variant)
        rows[name] = {**physics_row(data), **ceiling(data, args.out / slug, [f"train.epochs={args.epochs}"] + args.set)}
        record.write_text(json.dumps(rows, indent=1, default=float))
        (args.out / "variants.md").write_text(table(rows) + "\n")
        print(table(rows), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
