"""Does a learned correction of the twin's forecast, or another rule, beat its alarm rule? (issue 12, row 94)

The twin's rule (``twin_filter.py``: "the posterior share that falls within H frames reaches S", H and S picked on
val) reads one number of the forecast. Here a classifier reads more of it at every restart (``FEATURES``: the members'
mean risk over six horizons, their spread, the effective share of the hypotheses, the risk's running maximum and last
value, the frame, the mean frames to a fall) and its probability is alarmed on at a threshold. It is trained on the
``--pick`` split's restarts (positives: a failure's restarts from ``--windows`` frames before t_stop up to it;
negatives: every restart of a success; a failure's others left out), the threshold picked on out-of-fold
probabilities of that split (``--folds``, the highest precision, then accuracy), and scored on ``--score``: the
same honesty as the rule's. Beside it, other rule families picked on ``--pick`` the same way (``family_flags``:
shares up to 0.99, two restarts in a row, k of the members' own risks). Inputs are ``twin_filter.py --save``d runs
of one robot's members (``+`` joins the disjoint samples of one member, as ``--compare`` does):

    python benchmarks/twin_correction.py runs/cpu_fric288.npz+runs/cpu_fric288b_s0.npz \\
        runs/cpu_fric288_f1.npz+runs/cpu_fric288b_f1.npz runs/cpu_fric288_f2.npz+runs/cpu_fric288b_f2.npz \\
        --labels data/paper_sweep
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np
from sklearn.ensemble import HistGradientBoostingClassifier
from sklearn.linear_model import LogisticRegression
from sklearn.model_selection import KFold

from prefail_jax.labeling.dataset import load_dataset
from prefail_jax.twin.filter import grid_alarms, posterior_risk

sys.path.insert(0, str(Path(__file__).resolve().parent))
from twin_filter import best_rule, ensemble, read_runs, rules, with_labels  # noqa: E402  (beside this script)
from twin_ceiling import score  # noqa: E402

HORIZONS = (6, 10, 15, 20, 30, 45)
FEATURES = tuple(f"risk {h}" for h in HORIZONS) + ("spread 45", "lowest 45", "highest 45", "effective share",
                                                   "running max 45", "last 45", "frame", "frames to a fall")
"""What the classifier reads at each restart: the members' mean risk within each of ``HORIZONS`` frames, the
members' standard deviation, minimum and maximum of the risk within 45, their mean effective share of
hypotheses, the running maximum and the previous restart's mean risk within 45, the frame (/ 150) and the
weighted mean frames to a fall (capped at 46, / 46)."""
THRESHOLDS = np.round(np.arange(0.2, 0.96, 0.025), 3)


def normalised(member: dict[str, np.ndarray]) -> np.ndarray:
    """(N, K, G) a member's weights summing to 1 at each restart (0 where it made none)."""
    return member["weight"] / np.maximum(member["weight"].sum(1, keepdims=True), 1e-12)


def restart_features(members: list[dict[str, np.ndarray]]) -> np.ndarray:
    """(N, G, F) ``FEATURES`` of one split's runs of the same trajectories by M members (``fall_in``, ``weight``
    (N, K, G) each); causal: each restart's from its own forecast and the earlier ones."""
    weights = [normalised(m) for m in members]
    risk = {h: np.stack([posterior_risk(m["fall_in"], w, h) for m, w in zip(members, weights)]) for h in HORIZONS}
    r45 = risk[45].mean(0)
    ess = np.mean([np.where(w.sum(1) > 0, 1 / np.maximum(np.sum(w ** 2, 1), 1e-12), 0) / w.shape[1]
                   for w in weights], axis=0)
    fall = np.mean([np.sum(w * np.minimum(m["fall_in"], 46), 1) for m, w in zip(members, weights)], axis=0) / 46
    cols = [risk[h].mean(0) for h in HORIZONS] + [risk[45].std(0), risk[45].min(0), risk[45].max(0), ess,
                                                  np.maximum.accumulate(r45, 1), np.pad(r45, ((0, 0), (1, 0)))[:, :-1],
                                                  np.broadcast_to(members[0]["grid"][None] / 150, r45.shape), fall]
    return np.stack(cols, -1)


def training_rows(x: np.ndarray, run: dict[str, np.ndarray], keep: np.ndarray, window: int
                  ) -> tuple[np.ndarray, np.ndarray]:
    """The labelled restarts of the trajectories ``keep`` (indices): ``x``'s rows (R, F) and their targets (R,)."""
    g = run["grid"][None]
    ts, failed = run["t_stop"][:, None], run["failed"][:, None]
    pos = failed & (g <= ts) & (g >= ts - window)
    use = (g < run["length"][:, None]) & (pos | ~failed)
    use[np.setdiff1d(np.arange(use.shape[0]), keep)] = False
    return x[use], pos[use].astype(int)


def first_alarm(prob: np.ndarray, threshold: float, run: dict[str, np.ndarray]) -> np.ndarray:
    """(N,) the first restart frame within each trajectory at which ``prob`` (N, G) reaches ``threshold`` (-1)."""
    return grid_alarms(prob >= threshold, run["grid"], run["length"])


def classifier(kind: str):
    if kind == "logistic":
        return LogisticRegression(C=1.0, max_iter=2000)
    return HistGradientBoostingClassifier(max_iter=200, learning_rate=0.05, max_leaf_nodes=15, l2_regularization=1.0,
                                          random_state=0)


def fitted(kind: str, x: np.ndarray, run: dict[str, np.ndarray], keep: np.ndarray, window: int):
    return classifier(kind).fit(*training_rows(x, run, keep, window))


def probabilities(model, x: np.ndarray) -> np.ndarray:
    return model.predict_proba(x.reshape(-1, x.shape[-1]))[:, 1].reshape(x.shape[:2])


def correction(pick: list[dict], scored: list[dict], kind: str, window: int, folds: int) -> dict:
    """The correction trained and its threshold picked on the ``pick`` split's member runs, scored on ``scored``'s:
    ``threshold``, ``picked`` (out-of-fold metrics there), ``overall`` (on the scored split), ``at_half`` (there at
    the paper's 0.5)."""
    x_pick, run = restart_features(pick), pick[0]
    oof = np.zeros(x_pick.shape[:2])
    for train, held in KFold(folds, shuffle=True, random_state=0).split(x_pick):
        oof[held] = probabilities(fitted(kind, x_pick, run, train, window), x_pick[held])
    on_pick = {t: score(first_alarm(oof, t, run), run["failed"], run["t_stop"]) for t in THRESHOLDS}
    threshold = max(THRESHOLDS, key=lambda t: (on_pick[t]["precision"], on_pick[t]["accuracy"]))
    prob = probabilities(fitted(kind, x_pick, run, np.arange(x_pick.shape[0]), window), restart_features(scored))
    out = scored[0]
    return {"threshold": float(threshold), "picked": on_pick[threshold],
            "overall": score(first_alarm(prob, threshold, out), out["failed"], out["t_stop"]),
            "at_half": score(first_alarm(prob, 0.5, out), out["failed"], out["t_stop"])}


FAMILY_SHARES = (0.35, 0.5, 0.65, 0.8, 0.9, 0.95, 0.99)


def family_flags(members: list[dict[str, np.ndarray]], horizon: int, share: float) -> dict[str, np.ndarray]:
    """(N, G) alarm flags of other rules on the members' risks within ``horizon``: the mean risk reaching
    ``share`` (``mean``), that at two restarts in a row (``twice``), and k of the M members' own risks reaching it
    (``k of M``, k >= 2)."""
    risk = np.stack([posterior_risk(m["fall_in"], normalised(m), horizon) for m in members])
    mean = risk.mean(0) >= share
    flags = {"mean": mean, "twice": mean & np.pad(mean, ((0, 0), (1, 0)))[:, :-1]}
    votes = (risk >= share).sum(0)
    return {**flags, **{f"{k} of {len(members)}": votes >= k for k in range(2, len(members) + 1)}}


def rule_families(pick: list[dict], scored: list[dict]) -> dict[str, tuple[str, dict, dict]]:
    """Each family of ``family_flags`` (horizons 30 and 45, shares ``FAMILY_SHARES``): the rule of the highest
    precision (then accuracy) on ``pick``, its metrics there and on ``scored``."""
    def scores(members):
        run, out = members[0], {}
        for h in (30, 45):
            for s in FAMILY_SHARES:
                for family, flag in family_flags(members, h, s).items():
                    out.setdefault(family, {})[f"within {h}, share >= {s:g}"] = score(
                        grid_alarms(flag, run["grid"], run["length"]), run["failed"], run["t_stop"])
        return out
    on_pick, on_scored = scores(pick), scores(scored)
    best = {f: max(rows, key=lambda r: (rows[r]["precision"], rows[r]["accuracy"])) for f, rows in on_pick.items()}
    return {f: (r, on_pick[f][r], on_scored[f][r]) for f, r in best.items()}


def figures(r: dict) -> str:
    return f"{r['precision']:.3f} / {r['accuracy']:.3f} / {r['recall']:.3f} | {r['FN']} / {r['FP-1']} / {r['FP-2']}"


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("runs", nargs="+", help="one member's --save'd run(s), disjoint samples joined with +")
    p.add_argument("--labels", type=Path, help="score against this dataset's t_stop (twin_filter.py --labels)")
    p.add_argument("--pick", default="val")
    p.add_argument("--score", default="test")
    p.add_argument("--windows", type=int, nargs="+", default=[15, 30], help="frames before t_stop that are positives")
    p.add_argument("--kinds", nargs="+", default=["logistic", "boosting"], choices=("logistic", "boosting"))
    p.add_argument("--folds", type=int, default=5)
    args = p.parse_args(argv)
    missing = [f for group in args.runs for f in group.split("+") if not Path(f).is_file()]
    if missing or args.pick == args.score or args.folds < 2:
        p.error(f"no such run: {', '.join(missing)}" if missing else "--pick and --score must differ; --folds >= 2")
    saved = [read_runs([Path(f) for f in group.split("+")], (args.pick, args.score), 45)[0] for group in args.runs]
    if args.labels:
        data = load_dataset(args.labels, check_finite=False)
        saved = [with_labels(runs, data) for runs in saved]
    split = lambda s: [runs[s] for runs in saved]  # noqa: E731
    mean = {s: ensemble(split(s)) for s in (args.pick, args.score)}
    pick_rules = rules(mean[args.pick], 45)
    chosen = best_rule(pick_rules)
    print(f"| forecast read by | picked on {args.pick} | {args.pick} | {args.score} precision / accuracy / recall "
          f"| FN / FP-1 / FP-2 | {args.score} at 0.5 |\n|---|---|---:|---:|---|---:|")
    rule = rules(mean[args.score], 45)[chosen]
    on_pick = pick_rules[chosen]["precision"]
    print(f"| the rule ({len(saved)} members' mean risk) | {chosen} | {on_pick:.3f} | {figures(rule)} | |")
    for family, (name, picked, scored) in rule_families(split(args.pick), split(args.score)).items():
        print(f"| rule family: {family} | {name} | {picked['precision']:.3f} | {figures(scored)} | |")
    for kind in args.kinds:
        for window in args.windows:
            r = correction(split(args.pick), split(args.score), kind, window, args.folds)
            print(f"| {kind}, positives {window} frames before t_stop | threshold {r['threshold']:g} | "
                  f"{r['picked']['precision']:.3f} | {figures(r['overall'])} | {r['at_half']['precision']:.3f} |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
