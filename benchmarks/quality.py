"""The quality yardstick: what the dataset's physics allow, and how far each set of inputs gets.

One table per section, printed as Markdown and written to ``OUT/quality.md`` and ``OUT/quality.json``:

1. **Dataset physics** (from the saved poses and labels): failure rate, unpreventable failures
   (t_stop = -1), slip of the object on the carrier (largest in-plane displacement in the carrier
   frame from frame 0; successes over the whole run, failures up to t_stop), the lead time
   t_fail - t_stop, and t_stop itself.
2. **Monotonicity** (``--sweep-sample N`` > 0): N failures re-simulated on C MuJoCo and searched with
   the exhaustive sweep: the share whose outcome is not monotone in the stop frame and the share where
   the dataset's t_stop (bisection by default) differs from the sweep's latest safe frame.
3. **Ceilings**: each input set trained with the project's own ``fit`` and evaluated causally on the
   test split with the paper's rule (alarm at the first risk >= 0.5), and with the threshold chosen on
   the validation split; the constant predictor (never an alarm) is the floor. ``object_state`` is
   privileged simulator state (not observable on a robot): its rows bound what perception could give.

    python benchmarks/quality.py --dataset data/medium --out runs/quality --epochs 4
    python benchmarks/quality.py --dataset data/paper --out runs/quality_paper --sweep-sample 256 \\
        --set train.batch_size=256 train.steps_per_epoch=400 --anticipation 0 3

Each ceiling is its own run directory under ``OUT`` (an interrupted yardstick resumes).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

from prefail_jax.configkit import split_override
from prefail_jax.evaluation import evaluate_split, fit_validated, format_metric
from prefail_jax.perception.features import load_features, physics_params
from prefail_jax.labeling.dataset import load_dataset
from prefail_jax.evaluation.metrics import evaluate_risks
from prefail_jax.model.config import RunConfig
from prefail_jax.predictor import load_checkpoint, to_json
from prefail_jax.sim.world import in_frame

ROBOT = ["ee_pos", "joint_pos", "joint_vel", "past_risk"]
CEILINGS = {
    "robot state only": ROBOT,
    "ICP motion + robot (paper, no images)": ["motion"] + ROBOT,
    "ICP motion + relative pose + robot": ["motion", "rel_pose"] + ROBOT,
    "ICP motion + relative pose + robot + plan": ["motion", "rel_pose", "plan"] + ROBOT,
    "privileged object state + robot": ["object_state"] + ROBOT,
    "privileged object state + robot + plan": ["object_state", "plan"] + ROBOT,
    "privileged object state + physics parameters + robot + plan": ["object_state", "physics_params", "plan"] + ROBOT,
    "paper inputs (images)": ["images", "motion"] + ROBOT,
    "observable inputs (images + motion + relative pose + robot + plan)":
        ["images", "motion", "rel_pose", "plan"] + ROBOT,
}
THRESHOLDS = np.round(np.arange(0.05, 0.96, 0.05), 2)
CONSECUTIVE = (1, 2, 3)  # debounced alarm rules tried on validation (frames over the threshold in a row)


def _percentiles(x: np.ndarray) -> str:
    if x.size == 0:
        return "n/a"
    p10, p50, p90 = np.percentile(x, [10, 50, 90])
    return f"{p50:.3g} ({p10:.3g} - {p90:.3g})"


def slip(data) -> np.ndarray:
    """(N,) largest in-plane displacement (m) of the object in the carrier frame from frame 0:
    successes over the whole run, failures up to t_stop (or t_fail without a safe frame)."""
    local = np.asarray(in_frame(np.asarray(data.frames["carrier_quat"]), np.asarray(data.frames["carrier_pos"]),
                                np.asarray(data.frames["object_pos"])))
    out = np.zeros(len(data))
    t_stop = data.trajectories["t_stop"]
    for i in range(len(data)):
        lo, hi = int(data.offsets[i]), int(data.offsets[i + 1])
        end = hi if not data.trajectories["failed"][i] or t_stop[i] < 0 else lo + int(t_stop[i]) + 1
        xy = local[lo:end, :2] - local[lo, :2]
        out[i] = np.sqrt((xy**2).sum(-1)).max(initial=0.0)
    return out


def physics_table(data) -> tuple[str, dict]:
    failed = data.trajectories["failed"].astype(bool)
    t_stop, t_fail = data.trajectories["t_stop"], data.trajectories["t_fail"]
    ok = failed & (t_stop >= 0)
    s = slip(data) * 1000.0
    rows = {"trajectories": str(len(data)), "failure rate": f"{failed.mean():.3f}",
            "unpreventable failures (t_stop = -1)": str(int((failed & (t_stop < 0)).sum())),
            "slip of successes, mm: median (p10 - p90)": _percentiles(s[~failed]),
            "slip of failures up to t_stop, mm": _percentiles(s[failed]),
            "lead time t_fail - t_stop, frames": _percentiles((t_fail - t_stop)[ok].astype(float)),
            "t_stop, frames": _percentiles(t_stop[ok].astype(float)),
            "t_fail, frames": _percentiles(t_fail[failed].astype(float))}
    lines = ["## Dataset physics", "", "| quantity | value |", "|---|---|"]
    lines += [f"| {k} | {v} |" for k, v in rows.items()]
    return "\n".join(lines), rows


def monotonicity_table(data, sample: int, seed: int = 0) -> tuple[str, dict]:
    """Sweep-searched t_stop of ``sample`` failures, re-simulated from their saved scenarios."""
    import jax

    from prefail_jax.labeling import LabelConfig, Labeler
    from prefail_jax.sim.config import SimConfig
    from prefail_jax.sim.simulator import Simulator

    failed = np.flatnonzero(data.trajectories["failed"].astype(bool))
    pick = np.sort(np.random.default_rng(seed).choice(failed, min(sample, failed.size), replace=False))
    scn = jax.tree.map(lambda x: np.asarray(x)[pick], data.scenario)
    sim = Simulator(SimConfig.from_dict(data.manifest["sim"]), backend="native")
    rollout, labels = Labeler(sim, LabelConfig(strategy="sweep")).label_scenarios(scn)
    same_fail = np.asarray(labels.t_fail) == data.trajectories["t_fail"][pick]
    sweep_stop, stored = np.asarray(labels.t_stop), data.trajectories["t_stop"][pick]
    rows = {"failures re-simulated": int(pick.size), "same t_fail on re-simulation": float(same_fail.mean()),
            "not monotone in the stop frame": float((~np.asarray(labels.monotone))[same_fail].mean()),
            "dataset t_stop != sweep t_stop": float((sweep_stop != stored)[same_fail].mean()),
            "median (sweep - dataset) t_stop where they differ, frames":
                float(np.median((sweep_stop - stored)[same_fail & (sweep_stop != stored)]))
                if np.any(same_fail & (sweep_stop != stored)) else 0.0}
    lines = ["## Monotonicity of the e-stop outcome (sweep)", "", "| quantity | value |", "|---|---|"]
    lines += [f"| {k} | {v:.3f} |" if isinstance(v, float) else f"| {k} | {v} |" for k, v in rows.items()]
    return "\n".join(lines), rows


def variant_physics(variants: list[str], n: int, seed: int = 0) -> tuple[str, dict]:
    """Fail rate, monotonicity and lead time of ``n`` fresh scenarios per task variant (simulator
    overrides ``section.field=value``, "" for the default), labelled by the sweep on C MuJoCo."""
    import jax

    from prefail_jax.labeling import LabelConfig, Labeler
    from prefail_jax.sim.config import SimConfig
    from prefail_jax.sim.scenario import sample_scenarios
    from prefail_jax.sim.simulator import Simulator

    rows = {}
    for variant in variants:
        overrides = dict(split_override(o) for o in variant.split())
        cfg = SimConfig().with_overrides(overrides)
        scn = sample_scenarios(jax.random.key(seed), cfg, n)
        _, lab = Labeler(Simulator(cfg, backend="native"), LabelConfig(strategy="sweep")).label_scenarios(scn)
        failed, t_stop = np.asarray(lab.failed), np.asarray(lab.t_stop)
        ok = failed & (t_stop >= 0)
        rows[variant or "default"] = {
            "fail rate": float(failed.mean()), "unpreventable": int((failed & (t_stop < 0)).sum()),
            "not monotone (of failures)": float((~np.asarray(lab.monotone))[failed].mean()) if failed.any() else 0.0,
            "lead time t_fail - t_stop, frames": _percentiles((np.asarray(lab.t_fail) - t_stop)[ok].astype(float))}
    keys = list(next(iter(rows.values())))
    lines = [f"## Task variants ({n} scenarios each, sweep-labelled)", "", "| variant | " + " | ".join(keys) + " |",
             "|---|" + "---:|" * len(keys)]
    for name, r in rows.items():
        vals = [f"{r[k]:.3f}" if isinstance(r[k], float) else str(r[k]) for k in keys]
        lines.append(f"| {name} | " + " | ".join(vals) + " |")
    return "\n".join(lines), rows


SENSITIVITY_STEPS = {"object moved": (1e-3, 1e-7), "friction": (1e-2, 1e-7)}
"""The changes ``sensitivity_table`` makes, each at a size a sensor could resolve and at one far below any
(0.1 um, a relative 1e-7: a float32 rounding's order): the object's place on the panel (m, a random
direction a scenario) and both surfaces' friction (relative)."""


def changed_scenarios(scn, seed: int) -> dict:
    """Every change of ``SENSITIVITY_STEPS`` applied to the scenarios ``scn``, by a readable name: (the changed
    scenarios, whether the change is the rounding-sized one)."""
    angle = np.random.default_rng(seed + 1).uniform(0, 2 * np.pi, np.asarray(scn.object_xy).shape[0])
    way = np.stack([np.cos(angle), np.sin(angle)], -1)
    out = {}
    for i, step in enumerate(SENSITIVITY_STEPS["object moved"]):
        out[f"object moved {step * 1e3:g} mm"] = (scn.replace(object_xy=scn.object_xy + step * way), i == 1)
    for i, step in enumerate(SENSITIVITY_STEPS["friction"]):
        out[f"friction +{step:g} (relative)"] = (scn.replace(object_friction=scn.object_friction * (1 + step),
                                                             panel_friction=scn.panel_friction * (1 + step)), i == 1)
    return out


def sensitivity_table(data, n: int, seed: int = 0) -> tuple[str, dict]:
    """How often a tiny change of a scenario flips its outcome: ``n`` test-split scenarios re-simulated
    on C MuJoCo as saved and with each change of ``SENSITIVITY_STEPS``. Outcomes that flip under changes
    no sensor resolves bound what any predictor can foresee; those that flip at a rounding's size are
    decided by the float arithmetic itself (another CPU's MuJoCo build labels them otherwise)."""
    import jax

    from prefail_jax.sim.config import SimConfig
    from prefail_jax.sim.simulator import Simulator

    test = data.split("test")
    pick = np.sort(np.random.default_rng(seed).choice(test, min(n, test.size), replace=False))
    scn = jax.tree.map(lambda x: np.asarray(x)[pick], data.scenario)
    sim = Simulator(SimConfig.from_dict(data.manifest["sim"]), backend="native")
    base = sim.rollout(scn)
    failed = np.asarray(base.failed)
    rows = {"scenarios": int(pick.size), "fail rate": float(failed.mean())}
    tiny = np.zeros(pick.size, bool)
    for name, (changed, rounding) in changed_scenarios(scn, seed).items():
        other = sim.rollout(changed)
        flip = failed != np.asarray(other.failed)
        rows[f"outcome flips, {name}"] = float(flip.mean())
        tiny |= flip & rounding
        both = failed & np.asarray(other.failed)
        rows[f"median abs t_fail change where both fail, {name}, frames"] = float(
            np.median(np.abs(np.asarray(base.fail_frame) - np.asarray(other.fail_frame))[both])) if both.any() else 0.0
    rows["outcome flips under either sub-micron change"] = float(tiny.mean())
    lines = ["## Sensitivity of the outcome to changes no camera resolves", "", "| quantity | value |", "|---|---|"]
    lines += [f"| {k} | {v:.3f} |" if isinstance(v, float) else f"| {k} | {v} |" for k, v in rows.items()]
    return "\n".join(lines), rows


def estop_hazard_table(data, n: int, every: int = 3, seed: int = 0) -> tuple[str, dict]:
    """Successes whose e-stop would throw the object: ``n`` successful test scenarios re-simulated on
    C MuJoCo, an e-stop replayed at every ``every``-th frame. Their states look like "too late to stop"
    while their label says 0: a predictor of "the object will fall" cannot be a predictor of "an e-stop
    now fails" on them."""
    import jax

    from prefail_jax.labeling import LabelConfig, Labeler
    from prefail_jax.sim.config import SimConfig
    from prefail_jax.sim.simulator import Simulator

    ok = np.flatnonzero(~data.trajectories["failed"].astype(bool) & (data.trajectories["split"] == 2))
    pick = np.sort(np.random.default_rng(seed).choice(ok, min(n, ok.size), replace=False))
    scn = jax.tree.map(lambda x: np.asarray(x)[pick], data.scenario)
    labeler = Labeler(Simulator(SimConfig.from_dict(data.manifest["sim"]), backend="native"), LabelConfig())
    rollout = labeler.sim.rollout(scn)
    frames = np.arange(0, np.asarray(rollout.time).shape[1] - 1, every)
    rows_, cols = np.repeat(np.arange(pick.size), frames.size), np.tile(frames, pick.size)
    fails = labeler.oracle(scn, rollout)(rows_, cols).reshape(pick.size, frames.size)
    still = ~np.asarray(rollout.failed)
    rows = {"successes replayed": int(still.sum()),
            "with at least one frame whose e-stop loses the object": float(fails[still].any(1).mean()),
            "share of their frames whose e-stop loses the object": float(fails[still].mean())}
    lines = ["## Successes that an e-stop would spoil", "", "| quantity | value |", "|---|---|"]
    lines += [f"| {k} | {v:.3f} |" if isinstance(v, float) else f"| {k} | {v} |" for k, v in rows.items()]
    return "\n".join(lines), rows


def best_rule(val: dict) -> tuple[float, int]:
    """(threshold, consecutive frames) with the best validation accuracy (ties: the higher precision,
    then the threshold nearer 0.5, then fewer frames)."""
    scores = []
    for th in THRESHOLDS:
        for k in CONSECUTIVE:
            s = evaluate_risks(val["risks"], val["lengths"], val["failed"], val["t_stop"], float(th), k)[0]
            prec = s["precision"] if np.isfinite(s["precision"]) else 0.0
            scores.append((s["accuracy"], prec, -abs(th - 0.5), -k, float(th), k))
    return max(scores)[-2:]


def train_ceiling(name: str, inputs: list[str], args, data, features) -> dict | None:
    missing = [n for n in inputs if n != "past_risk" and n not in features and n not in data.frames]
    if missing:
        print(f"[quality] {name}: skipped, the dataset lacks {missing}", file=sys.stderr)
        return None
    rows = {}
    for lead in args.anticipation:
        overrides = [f"model.inputs={json.dumps(inputs)}", f"train.epochs={args.epochs}",
                     f"train.anticipation={lead}"] + args.set
        run_dir = args.out / "".join(c if c.isalnum() else "_" for c in f"{name}_a{lead}").lower()
        t0 = time.time()
        fit_validated(data, run_dir, RunConfig().with_overrides(overrides), features=features,
                      progress=not args.no_progress)
        ckpt = load_checkpoint(run_dir, "best")
        val = evaluate_split(ckpt.variables, ckpt.model, data, features, "val", sweep=False)
        test = evaluate_split(ckpt.variables, ckpt.model, data, features, "test", sweep=False)
        th, k = best_rule(val)
        tuned = evaluate_risks(test["risks"], test["lengths"], test["failed"], test["t_stop"], th, k)[0]
        rows[f"{name}, anticipation {lead}"] = {"inputs": inputs, "anticipation": lead, "paper_rule": test["overall"],
                                                "val_threshold": th, "val_consecutive": k, "tuned": tuned,
                                                "train_s": round(time.time() - t0, 1)}
        print(ceiling_table(rows).splitlines()[-1], file=sys.stderr, flush=True)
    return rows


def constant_row(data) -> dict:
    traj = data.split("test")
    failed = data.trajectories["failed"][traj].astype(bool)
    lengths = data.trajectories["length"][traj]
    zero = np.zeros((traj.size, int(lengths.max())))
    s = evaluate_risks(zero, lengths, failed, data.trajectories["t_stop"][traj])[0]
    return {"constant 0 (never an alarm)": {"inputs": [], "anticipation": 0, "paper_rule": s, "val_threshold": 0.5,
                                            "val_consecutive": 1, "tuned": s, "train_s": 0.0}}


def ceiling_table(rows: dict) -> str:
    f = format_metric
    lines = ["## Ceilings (test split; paper rule: threshold 0.5; tuned: threshold th and k frames in a row "
             "chosen on validation)", "",
             "| inputs | precision | accuracy | recall | eta | TP/TN/FN/FP-1/FP-2 | tuned th, k "
             "| tuned P / A / R / eta |",
             "|---|---:|---:|---:|---:|---|---:|---|"]
    for name, r in rows.items():
        p, t = r["paper_rule"], r["tuned"]
        counts = "/".join(str(p[c]) for c in ("TP", "TN", "FN", "FP-1", "FP-2"))
        lines.append(f"| {name} | {f(p['precision'])} | {f(p['accuracy'])} | {f(p['recall'])} | {f(p['eta'])} | "
                     f"{counts} | {r['val_threshold']:.2f}, {r.get('val_consecutive', 1)} | "
                     f"{f(t['precision'])} / {f(t['accuracy'])} / "
                     f"{f(t['recall'])} / {f(t['eta'])} |")
    return "\n".join(lines)


def measurements(args, data) -> list[tuple[str, object]]:
    """The physics sections the command line asked for, as (record key, table maker)."""
    wanted = [("physics", True, lambda: physics_table(data)),
              ("monotonicity", args.sweep_sample, lambda: monotonicity_table(data, args.sweep_sample)),
              ("sensitivity", args.sensitivity, lambda: sensitivity_table(data, args.sensitivity)),
              ("estop_hazard", args.estop_hazard, lambda: estop_hazard_table(data, args.estop_hazard)),
              ("variants", args.variants, lambda: variant_physics(args.variants, args.variant_n))]
    return [(key, make) for key, on, make in wanted if on]


def write_report(tables: Path, record: dict, sections: list[str]) -> None:
    """``quality.json`` (``record``) and ``quality.md`` (the physics ``sections`` and the ceilings so far) in
    ``tables``."""
    (tables / "quality.json").write_text(to_json(record))
    (tables / "quality.md").write_text("\n\n".join(sections + [ceiling_table(record["ceilings"])]) + "\n")


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--dataset", required=True, type=Path)
    p.add_argument("--out", default=Path("runs/quality"), type=Path, help="run directories of the ceilings")
    p.add_argument("--tables", default=None, type=Path, help="where quality.md/.json go (default: --out)")
    p.add_argument("--epochs", type=int, default=4)
    p.add_argument("--ceilings", nargs="*", default=list(CEILINGS), help=f"subset of {list(CEILINGS)}")
    p.add_argument("--anticipation", nargs="*", type=int, default=[0, 3], help="target lead(s), frames")
    p.add_argument("--sweep-sample", type=int, default=0, help="failures to re-simulate with the sweep")
    p.add_argument("--set", nargs="*", default=[], help="train/model overrides shared by every ceiling")
    p.add_argument("--variants", nargs="*", default=[], metavar="'SECTION.FIELD=VALUE ...'",
                   help="task variants to compare by physics ('' for the default), e.g. 'estop.ramp_s=0.5'")
    p.add_argument("--variant-n", type=int, default=256, help="scenarios per task variant")
    p.add_argument("--sensitivity", type=int, default=0, help="test scenarios to re-simulate slightly changed")
    p.add_argument("--estop-hazard", type=int, default=0, help="successful test scenarios to e-stop at every 3rd frame")
    p.add_argument("--no-progress", action="store_true")
    args = p.parse_args(argv)
    unknown = [c for c in args.ceilings if c not in CEILINGS]
    if unknown:
        p.error(f"unknown ceilings {unknown}; choose from {list(CEILINGS)}")
    data = load_dataset(args.dataset, check_finite=False)
    features = load_features(data) if args.ceilings else {}  # the physics sections need none
    if args.ceilings and "physics_params" not in features:  # extracted before that input existed: cheap
        features["physics_params"] = physics_params(data)
    args.out.mkdir(parents=True, exist_ok=True)
    tables = args.tables or args.out
    tables.mkdir(parents=True, exist_ok=True)
    sections, record = [], {"dataset": str(args.dataset)}
    for key, make in measurements(args, data):
        text, record[key] = make()
        sections.append(text)
        print(text, flush=True)
    rows = record["ceilings"] = constant_row(data)
    write_report(tables, record, sections)  # the physics sections kept before the first ceiling trains
    for name in args.ceilings:
        rows.update(train_ceiling(name, CEILINGS[name], args, data, features) or {})
        write_report(tables, record, sections)
    print(ceiling_table(rows))
    return 0


if __name__ == "__main__":
    sys.exit(main())
