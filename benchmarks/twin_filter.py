"""Can the hidden constants be read off the motion seen so far? A particle-filter twin (issue 12, log row 82).

``twin_ceiling.py`` found that a twin restarted from the true state foresees nearly every fall with the true
constants (0.987 precision) and only 0.742 under their prior; mass and centre of mass matter most, then
friction to 10-20%. Here the twin learns them as a robot could, from what it sees: every trajectory carries
``--particles`` hypotheses of the hidden constants drawn from the task's own prior (contact friction, mass,
inertia, centre of mass: ``sim.scenario``'s ranges), each restarted from the state at every ``--stride``-th
frame for ``--look`` frames of plan. Where the object is ``stride`` frames later (in the carrier's frame;
with ``--sigma-deg`` its orientation too) is compared with where it is seen then; each hypothesis is
weighted by the likelihood of all it has predicted so far (Gaussian, ``--sigma-mm`` per axis; resampled
with Liu-West jitter when the weights concentrate, so the cloud moves towards the constants the motion
tells), and the risk at a frame is the
weighted share of hypotheses whose object falls within the horizon: a Bayesian forecast that uses only
motion seen before that frame (causal). ``--place-noise`` moves every restart's object and every seen place
by a seen place's error (the same draw for both, shared by the hypotheses); ``--tilt-noise`` tilts every
restart's object by an orientation estimate's error.

The filter itself is the library's (``prefail_jax.twin``: ``run_filter``, its ``TwinConfig``); this script samples
the trajectories, makes the world's sights and readings with their errors, and scores, saves and compares runs.

The alarm rule (horizon, threshold) is chosen on the ``--pick`` split's sample and scored on the
``--score`` split's: honest where ``twin_ceiling.py``'s best rules were picked on the trajectories they
score. The restarts are the costly part; ``--save`` keeps them, and ``--load`` rescores them (the rules)
without simulating.

    python benchmarks/twin_filter.py --dataset data/paper --n 96 --particles 16 --save runs/filter.npz
    python benchmarks/twin_filter.py --load runs/filter.npz                   # rescore, no simulation

By default restarts start from the true state of the frame (object tilt and spin included): what is measured
is the identification of the constants, with perfect state estimation. ``--velocity carried`` replaces the
object's velocity by what the arm's joint states give (the carrier's rigid motion at the object's place: no
slip, no spin of its own), ``--velocity seen`` adds its motion on the carrier as the cameras see it (the
difference of its place and orientation over ``--slip-frames``, each sight with the noise options' errors);
with ``--place-noise`` and ``--tilt-noise`` that is a restart from what a robot can know, the constants aside.
``--seat`` lifts a seen pose whose tilt error sinks the object into the carrier back to the true depth (a
robot's estimate knows the object rests on a panel whose pose the arm gives). ``--relabel`` labels the samples
again on the machine the twin runs on, where another MuJoCo build does not repeat the exported labels.
``--velocity own`` is a state filter: each hypothesis restarts with the motion on the carrier its own last restart
simulated, its pose moved from its own prediction towards the seen one by ``--pose-gain`` (``--turn-gain`` for the
orientation apart, ``--lift-gain`` for what the panel's contact constrains: the height and the tilt) and its
motion corrected by ``--velocity-gain`` times the seen pose's difference from that prediction per stride
(``--spin-gain`` for the spin apart, ``--tip-gain`` for its tipping share): a fixed-gain alpha-beta filter per
hypothesis.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path
from typing import NamedTuple

import jax
import numpy as np

from prefail_jax.configkit import build_section
from prefail_jax.labeling.config import LabelConfig
from prefail_jax.labeling.dataset import load_dataset
from prefail_jax.labeling.labeler import Labeler
from prefail_jax.sim.config import SimConfig
from prefail_jax.sim.native import default_threads
from prefail_jax.sim.simulator import Simulator
from prefail_jax.sim.types import Scenario
from prefail_jax.twin.constants import GROUPS, read_constants, true_params
from prefail_jax.twin.filter import TwinConfig, TwinForecast, run_members, stride_poses
from prefail_jax.twin.filter import rule_alarms as twin_rule_alarms
from prefail_jax.twin.poses import seen_motion
from prefail_jax.twin.state import VELOCITIES, StateGains

from twin_ceiling import sample_split, score, table  # beside this script


def split_inputs(data, split: str, n: int, seed: int, skip: np.ndarray | None = None,
                 pick: np.ndarray | None = None) -> dict:
    """What the filter needs of a seeded sample of ``n`` trajectories of ``split`` (none of the indices
    ``skip``), or of the trajectories ``pick`` (another export's, ``same_picks``): the task's config (JSON), their
    scenarios (one array per ``Scenario`` field), their indices and labels."""
    pick = sample_split(data, split, n, seed, skip) if pick is None else np.asarray(pick)
    tr = data.trajectories
    return {"sim": np.array(json.dumps(data.manifest["sim"])), "label": np.array(json.dumps(data.manifest["label"])),
            "pick": pick,
            **{f"scenario.{k}": np.asarray(v) for k, v in vars(data.scenario.take(pick)).items()},
            **{k: np.asarray(tr[k])[pick] for k in ("length", "failed", "t_stop")}}


def same_picks(data, other: dict) -> np.ndarray:
    """(N,) the trajectory indices ``pick`` of another export's split ``other`` (``read_splits``), checked to name
    the same scenarios in ``data`` (the same scenarios labelled otherwise, e.g. with other solver settings).

    Raises:
      ValueError: the split missing, an index past the dataset, or a scenario that differs from the export's.
    """
    if "pick" not in other:
        raise ValueError("--same-as: the export holds no such split (an --export writes both --pick and --score)")
    pick = np.asarray(other["pick"])
    if pick.size and (pick.min() < 0 or pick.max() >= len(data)):
        raise ValueError(f"--same-as: indices up to {int(pick.max())}, the dataset has {len(data)}")
    ours = vars(data.scenario.take(pick))
    differ = [k for k, v in ours.items() if not np.array_equal(np.asarray(v), other[f"scenario.{k}"])]
    if differ:
        raise ValueError(f"--same-as: the dataset's scenarios at the export's indices differ in {', '.join(differ)} "
                         "(not the same scenarios)")
    return pick


def write_splits(path: Path, groups: dict[str, dict]) -> None:
    """Arrays grouped by name (a split's inputs or run, ``run`` for the settings) into one .npz, as
    ``group/array``; ``read_splits`` reads them back."""
    np.savez_compressed(path, **{f"{g}/{k}": v for g, arrays in groups.items() for k, v in arrays.items()})


def read_splits(path: Path, groups) -> dict[str, dict]:
    """The ``groups`` a ``write_splits`` file holds (an ``--export``'s samples: runs where the dataset is not;
    a ``--save``'d run); a group it lacks comes back empty."""
    with np.load(path) as z:
        return {g: {k.partition("/")[2]: z[k] for k in z.files if k.startswith(g + "/")} for g in groups}


def simulate_split(inputs: dict, split: str, args, key: jax.Array,
                   filter_keys: list[jax.Array] | None = None) -> dict[str, np.ndarray]:
    """The filter on one split's ``split_inputs``, with what the scoring needs: the grid, each
    trajectory's length and labels. ``key`` draws the world's errors (the readings; the sights' come from
    ``args.seed``), ``filter_keys`` (default ``[key]``) the filter's own randomness, one key a member of one
    ensemble (``--filter-seed``, ``--members``, ``run_filter``): the prior's draw, the resamplings and the
    hypotheses' draws around the readings; the sights and readings are the same for all."""
    cfg = SimConfig.from_dict(json.loads(str(inputs["sim"])))
    scn = Scenario(**{k.partition(".")[2]: v for k, v in inputs.items() if k.startswith("scenario.")})
    length, pick = inputs["length"], inputs["pick"]
    sim = Simulator(cfg, backend="native")
    if vars(args).get("relabel"):
        rollout, inputs = relabelled(sim, scn, inputs, split)
    else:
        rollout = sim.rollout(scn)
    agree = (np.asarray(rollout.fail_frame) >= 0) == inputs["failed"].astype(bool)
    if not agree.all():  # another machine's MuJoCo build may not repeat the labelled rollouts bit for bit
        print(f"warning: {split}: {int(np.sum(~agree))} re-simulated outcomes differ from the labels (scored also "
              "without them)", file=sys.stderr)
    grid = np.arange(0, int(length.max()), args.stride)
    rng = np.random.default_rng(args.seed + 1)
    noise = np.zeros((pick.size, grid.size + 1, 6))
    noise[..., :2] = rng.normal(0.0, args.place_noise * 1e-3, (pick.size, grid.size + 1, 3))[..., :2]  # horizontal
    if args.tilt_noise:  # a tilt error: about the world's horizontal axes
        noise[..., 3:5] = rng.normal(0.0, np.radians(args.tilt_noise), noise.shape[:2] + (2,))
    seen = stride_sights(rollout, grid, args, noise[:, 1:])
    slip = None
    if args.velocity == "seen" or vars(args).get("seen_gain", 0.0) > 0:  # the sight args.slip_frames earlier
        # has its own error, drawn as the others
        before = np.zeros((pick.size, grid.size, 6))
        before[..., :2] = rng.normal(0.0, args.place_noise * 1e-3, before.shape[:2] + (2,))
        if args.tilt_noise:
            before[..., 3:5] = rng.normal(0.0, np.radians(args.tilt_noise), before.shape[:2] + (2,))
        slip = seen_motion(rollout, grid, args.slip_frames, noise[:, :-1], before, 1.0 / cfg.physics.frame_rate_hz)
    owns = filter_keys or [key]
    # the world's readings (key's fold 1: one robot's, every member's), then each member's draws around them
    readings = read_constants(true_params(cfg, scn), args.known_error, jax.random.fold_in(key, 1),
                              args.weight_error, vars(args).get("friction_error", 0.0))
    out = run_members(sim, scn, rollout, grid, length, seen, noise[:, :-1], readings, owns, twin_config(args),
                      desc=split, slip=slip)
    return {**out, "grid": grid, "length": length, "pick": pick, "t_stop": inputs["t_stop"],
            "failed": inputs["failed"].astype(bool), "agree": agree,
            **{k: inputs[k] for k in ("relabelled", "flipped") if k in inputs}}


def stride_sights(rollout, grid: np.ndarray, args, last: np.ndarray) -> np.ndarray:
    """(N, G, S, 9) the poses seen at the ``--sights`` S frames up to a stride after each grid frame (G,): the last
    off by ``last`` (N, G, 6), the restart's noise a stride on (its place's part), the S - 1 earlier each by its own
    horizontal draw of ``--place-noise`` (``--seed``'s second stream: the other draws stay as with S = 1)."""
    seen = stride_poses(rollout, grid, args.stride, vars(args).get("sights", 1))
    seen[:, :, -1, :3] += last[..., :3]
    if seen.shape[2] > 1:
        extra = np.random.default_rng([args.seed, 2]).normal(0.0, args.place_noise * 1e-3, seen.shape[:2] + (
            seen.shape[2] - 1, 2))
        seen[:, :, :-1, :2] += extra
    return seen


def relabelled(sim: Simulator, scn: Scenario, inputs: dict, split: str) -> tuple:
    """The rollouts of a split's ``split_inputs`` simulated and labelled again on this machine (the project's
    labeller, host-driven search, the export's label settings; ``LabelConfig()`` for an export without them),
    and those inputs with its labels: where this machine's MuJoCo build does not repeat the labelled rollouts
    bit for bit, the twin is then scored against the physics it simulates. ``relabelled`` (N,) marks the
    trajectories whose outcome or t_stop changed, ``flipped`` (N,) those whose outcome did (decided by the float
    arithmetic: no predictor can know which way such a one goes)."""
    cfg = build_section("label", LabelConfig, json.loads(str(inputs["label"]))) if "label" in inputs else LabelConfig()
    rollout, labels = Labeler(sim, cfg).label_scenarios(scn)
    failed, t_stop = np.asarray(labels.failed), np.asarray(labels.t_stop)
    flipped = failed != inputs["failed"].astype(bool)
    changed = flipped | (t_stop != inputs["t_stop"])
    print(f"{split}: labelled again here: {int(np.sum(flipped))} outcomes and "
          f"{int(np.sum(changed))} labels in all differ from the export's; {int(np.sum(~labels.valid))} invalid",
          file=sys.stderr)
    return rollout, {**inputs, "failed": failed, "t_stop": t_stop, "length": np.asarray(labels.length),
                     "relabelled": changed, "flipped": flipped}


def best_rule(rows: dict[str, dict]) -> str:
    """The name of the rule of the highest precision, then accuracy, among scored ``rows``."""
    return max(rows, key=lambda name: (rows[name]["precision"], rows[name]["accuracy"]))


def rule_alarms(run: dict[str, np.ndarray], look: int) -> dict[str, np.ndarray]:
    """(N,) first alarm frame (-1: none) of every rule of the library's ``rule_alarms`` (horizons two thirds of
    ``look`` and ``look``, the shares of ``RULE_SHARES``) over a split's run."""
    fc = TwinForecast(grid=run["grid"], fall_in=run["fall_in"], weight=run["weight"], params=None, resampled=None)
    return twin_rule_alarms(fc, run["length"], look)


def rules(run: dict[str, np.ndarray], look: int) -> dict[str, dict]:
    """Paper-rule scores of every rule of ``rule_alarms``."""
    return {name: score(first, run["failed"], run["t_stop"]) for name, first in rule_alarms(run, look).items()}


def pooled(runs: list[dict[str, np.ndarray]], look: int) -> dict[str, dict]:
    """Paper-rule scores of every rule of ``rule_alarms`` on the trajectories of all ``runs`` together (both
    splits): with the mean over the rules, a figure that picks no rule, for comparing two settings on the
    same samples with less draw noise than one split's picked rule."""
    alarms = [rule_alarms(run, look) for run in runs]
    cat = lambda name: np.concatenate([run[name] for run in runs])
    return {name: score(np.concatenate([a[name] for a in alarms]), cat("failed"), cat("t_stop")) for name in alarms[0]}


def pooled_figures(runs: list[dict[str, np.ndarray]], look: int) -> dict:
    """``pooled``'s summary: the mean precision and accuracy over the rules, the best rule (precision, then
    accuracy) and its scores."""
    rows = pooled(runs, look)
    top = best_rule(rows)
    return {"rules": len(rows), "precision": float(np.mean([r["precision"] for r in rows.values()])),
            "accuracy": float(np.mean([r["accuracy"] for r in rows.values()])), "best": top, "top": rows[top]}


def pooled_line(runs: list[dict[str, np.ndarray]], look: int) -> str:
    """One sentence of ``pooled_figures``."""
    f = pooled_figures(runs, look)
    return (f"both splits pooled ({sum(run['pick'].size for run in runs)} trajectories): mean over the "
            f"{f['rules']} rules precision {f['precision']:.3f}, accuracy {f['accuracy']:.3f}; best rule "
            f"({f['best']}) {f['top']['precision']:.3f} / {f['top']['accuracy']:.3f}")


def agreeing(run: dict[str, np.ndarray], keep: np.ndarray | None = None) -> dict[str, np.ndarray]:
    """A split's run restricted to the trajectories ``keep`` (N,) marks (default: those whose re-simulated
    outcome is the label's, ``agree``)."""
    keep = run["agree"] if keep is None else keep
    return {name: a if name == "grid" else a[keep] for name, a in run.items()}


def report(runs: dict[str, dict], args) -> str:
    """Every rule on the score split, and the rule of the best precision (then accuracy) on the pick split
    scored on the score split."""
    on_pick, on_score = rules(runs[args.pick], args.look), rules(runs[args.score], args.look)
    chosen = best_rule(on_pick)
    sc = runs[args.score]
    head = (members_text(args) + f"{args.particles} hypotheses per trajectory from the prior, restarted every "
            f"{args.stride} frames for {args.look} frames, weighed by the sights of the last "
            f"{vars(args).get('sights', 1)} frames of each stride, likelihood sigma {args.sigma_mm:g} mm and "
            f"{args.sigma_deg:g} deg, resampled below an effective share of {args.resample_below:g} (jitter h = "
            f"{args.shrink:g}); place noise {args.place_noise} mm, tilt noise "
            f"{vars(args).get('tilt_noise', 0.0)} deg" + (", seated" if vars(args).get("seat") else "")
            + f", velocity {vars(args).get('velocity', 'true')}"
            + (f" (slip over {args.slip_frames} frames)" if vars(args).get("velocity") == "seen" else "")
            + (f" ({gains_text(args)})" if vars(args).get("velocity") == "own" else "") + "; "
            + (f"measured: {', '.join(args.known)} (error {args.known_error:g}, weight "
               f"{vars(args).get('weight_error', 0.0):g} N"
               + (f", friction {vars(args).get('friction_error', 0.0):g}" if "friction" in args.known else "")
               + (", each hypothesis its own draw around the reading" if vars(args).get("spread_known") else "")
               + "); " if args.known else "") + "rule picked "
            f"on {args.pick} ({runs[args.pick]['pick'].size}), scored on {args.score} ({sc['pick'].size}, "
            f"{int(sc['failed'].sum())} failures"
            + (f"; labelled again where the twin ran: {int(sc['relabelled'].sum())} of its labels differ from the "
               "export's" if "relabelled" in sc else "")
            + f"); resampled a median {np.median(sc['resampled']):.0f} times a trajectory\n\n")
    picked = {f"picked on {args.pick}: {chosen}": on_score[chosen]}
    agree = sc.get("agree", np.ones(sc["pick"].size, bool))
    if not agree.all():  # the twin simulates another physics than the labels' there: score it without them too
        kept = rules(agreeing(sc), args.look)[chosen]
        picked[f"the same on the {int(agree.sum())} whose re-simulated outcome is the label's"] = kept
    if sc.get("flipped", np.zeros(0, bool)).any():  # outcomes the two machines' builds decide otherwise
        robust = ~sc["flipped"]
        picked[f"the same on the {int(robust.sum())} whose outcome both builds share"] = rules(
            agreeing(sc, robust), args.look)[chosen]
    return (head + table(picked) + "\n\n" + pooled_line([runs[args.pick], sc], args.look)
            + f"\n\n### Every rule, {args.pick}\n\n" + table(on_pick)
            + f"\n\n### Every rule, {args.score}\n\n" + table(on_score))


def cost_line(runs: list[dict[str, np.ndarray]], cfg: SimConfig, particles: int, look: int, seconds: float,
              threads: int, cpu_seconds: float) -> str:
    """What the filter cost against the motion it followed: every restart (a grid frame within its trajectory)
    replays ``particles`` hypotheses for ``look`` frames of ``cfg.physics.substeps`` steps; ``seconds`` of wall
    time on ``threads`` threads and ``cpu_seconds`` of the process's CPU time (all its threads) for the runs'
    frames at ``cfg.physics.frame_rate_hz``: CPU-seconds per second of motion, what one trajectory's filter
    needs to keep up with the robot (this implementation; wall x threads counts idle and shared cores too)."""
    restarts = sum(int(np.sum(run["grid"][None] < run["length"][:, None])) for run in runs)
    steps = restarts * particles * look * cfg.physics.substeps
    motion = sum(int(run["length"].sum()) for run in runs) / cfg.physics.frame_rate_hz
    return (f"cost: {steps / 1e6:.1f} M physics steps ({restarts} restarts of {particles} hypotheses x {look} frames) "
            f"for {motion:.0f} s of motion, {seconds:.0f} s on {threads} threads, {cpu_seconds:.0f} s of CPU time: "
            f"{cpu_seconds / motion:.2f} CPU-seconds per second of motion ({steps / cpu_seconds / 1e3:.0f} k steps "
            f"per CPU-second; wall x threads {threads * seconds / motion:.2f} per second of motion)")


def members_text(args) -> str:
    """How ``report`` names an ensemble run (``--members`` above 1; else nothing)."""
    members, first = vars(args).get("members", 1), vars(args).get("filter_seed")
    if members == 1:
        return ""
    return f"{members} filters (one ensemble, filter seeds {args.seed if first is None else first} on) of "


def ensemble(runs: list[dict[str, np.ndarray]]) -> dict[str, np.ndarray]:
    """One split's runs of the same trajectories as one run whose risk is their mean: the hypotheses side by side
    (``fall_in``, ``weight``: (N, K P, G) from K runs of (N, P, G)), each run's weights scaled by 1 / K.

    Raises:
      ValueError: the runs do not hold the same trajectories, labels and grid.
    """
    first = runs[0]
    for run in runs[1:]:
        if not all(np.array_equal(run[k], first[k]) for k in ("pick", "grid", "failed", "t_stop")):
            raise ValueError("an ensemble needs runs of the same trajectories (pick) with the same labels (a run "
                             "--relabel'led on another machine has its own) on the same restart grid")
    merged = dict(first)
    merged["fall_in"] = np.concatenate([run["fall_in"] for run in runs], axis=1)
    merged["weight"] = np.concatenate([run["weight"] for run in runs], axis=1) / len(runs)
    if "agree" in first:
        merged["agree"] = np.logical_and.reduce([run["agree"] for run in runs])
    return merged


def joined(runs: list[dict[str, np.ndarray]], look: int) -> dict[str, np.ndarray]:
    """One split's runs of disjoint samples (another ``--export --skip``'s) as one run of all their trajectories:
    every per-trajectory array concatenated, the restarts on the longest grid (a shorter run's frames past its
    grid padded as no restart: ``fall_in`` ``look`` + 1, weight 0; a trajectory's frames past its own length are
    never scored).

    Raises:
      ValueError: two runs share a trajectory, or their grids are not one stride's prefixes of each other.
    """
    picks = np.concatenate([run["pick"] for run in runs])
    if np.unique(picks).size != picks.size:
        raise ValueError("runs joined with + must be of disjoint samples (an --export with --skip of the others): "
                         "some trajectories are in two of them")
    grid = max((run["grid"] for run in runs), key=len)
    if any(not np.array_equal(run["grid"], grid[:run["grid"].size]) for run in runs):
        raise ValueError("runs joined with + must restart on the same stride (their grids differ)")

    def padded(run, name, fill):
        a = run[name]
        return np.pad(a, [(0, 0)] * (a.ndim - 1) + [(0, grid.size - a.shape[-1])], constant_values=fill)

    out = {"grid": grid, "fall_in": np.concatenate([padded(r, "fall_in", look + 1) for r in runs]),
           "weight": np.concatenate([padded(r, "weight", 0.0) for r in runs])}
    for name in set(runs[0]) - set(out):
        if all(name in run for run in runs):
            out[name] = np.concatenate([run[name] for run in runs])
    return out


def read_runs(group: list[Path], splits, look: int) -> tuple[dict[str, dict], set]:
    """The ``splits`` of one ``--compare`` argument: one ``--save``d run, or several of disjoint samples
    joined (``joined``); and the ``--seed``s they drew their sights and readings with (None: saved without
    their settings)."""
    saved = [read_splits(path, tuple(splits) + ("run",)) for path in group]
    seeds = {json.loads(str(runs["run"]["args"])).get("seed") if "args" in runs["run"] else None for runs in saved}
    return {s: saved[0][s] if len(saved) == 1 else joined([runs[s] for runs in saved], look) for s in splits}, seeds


def compare_row(name: str, runs: dict[str, dict], pick: str, score_on: str, look: int) -> str:
    """``compare``'s row of one run (``runs``: split -> run)."""
    on_pick = rules(runs[pick], look)
    chosen = best_rule(on_pick)
    f = pooled_figures([runs[pick], runs[score_on]], look)
    scored = rules(runs[score_on], look)[chosen]
    figures = " / ".join(f"{scored[k]:.3f}" for k in ("precision", "accuracy", "recall"))
    return (f"| {name} | {chosen} | {on_pick[chosen]['precision']:.3f} | {figures} | {f['precision']:.3f} / "
            f"{f['accuracy']:.3f} | {f['top']['precision']:.3f} / {f['top']['accuracy']:.3f} |")


def with_labels(runs: dict[str, dict], data) -> dict[str, dict]:
    """Each split's run scored against another labelling of the same scenarios (``data``, a dataset of the same
    trajectories: ``--strategy sweep``'s latest safe frame for t_stop): its ``t_stop`` for the run's ``pick``.

    Raises:
      ValueError: the dataset's outcomes are not the run's labels' (other scenarios or rollouts).
    """
    out = {}
    for split, run in runs.items():
        failed = np.asarray(data.trajectories["failed"])[run["pick"]].astype(bool)
        if not np.array_equal(failed, run["failed"]):
            raise ValueError(f"--labels: {int(np.sum(failed != run['failed']))} of the {split} run's outcomes differ "
                             "from that dataset's (not the same scenarios and rollouts)")
        out[split] = {**run, "t_stop": np.asarray(data.trajectories["t_stop"])[run["pick"]]}
    return out


def compare(paths: list[list[Path]], pick: str, score_on: str, look: int, mean: bool = False, labels=None) -> str:
    """A markdown table of ``--save``d runs of the same samples, a row each: the rule picked on ``pick``, its
    precision there and on ``score_on``, and ``pooled``'s rule-free mean over both splits; ``mean``: a last row
    of their ``ensemble`` (the mean risk of the runs). Each row's runs: one, or several of disjoint samples
    joined (``read_runs``); ``labels``: a dataset whose t_stop they are scored against (``with_labels``)."""
    lines = ["| run | rule picked on " + pick + " | " + pick + " | " + score_on + " (precision / accuracy / recall) | "
             "pooled: mean over the rules "
             "(precision / accuracy) | pooled: best rule |", "|---|---|---:|---:|---:|---:|"]
    saved, seeds = zip(*(read_runs(group, (pick, score_on), look) for group in paths))
    if labels is not None:
        saved = [with_labels(runs, labels) for runs in saved]
    lines += [compare_row(" + ".join(map(str, group)), runs, pick, score_on, look)
              for group, runs in zip(paths, saved)]
    if mean:
        merged = {s: ensemble([runs[s] for runs in saved]) for s in (pick, score_on)}
        lines.append(compare_row(f"the mean risk of the {len(paths)}", merged, pick, score_on, look))
        worlds = set().union(*seeds)
        if len(worlds) > 1:
            lines.append(f"\nnote: the members saw different sights and readings (--seed {sorted(worlds, key=str)}): "
                         "an ensemble no robot has; one robot's: one --seed, several --filter-seed")
    return "\n".join(lines)


SIMULATION_ARGS = ("particles", "stride", "sights", "look", "sigma_mm", "sigma_deg", "resample_below", "shrink",
                   "place_noise", "tilt_noise", "velocity", "slip_frames", "seen_gain", "pose_gain", "turn_gain",
                   "lift_gain", "velocity_gain", "spin_gain", "tip_gain", "known", "known_error", "weight_error",
                   "spread_known", "friction_error", "seat", "relabel", "seed", "filter_seed", "members")
"""The settings a ``--save``d run keeps (``--load`` reports them)."""


class Gain(NamedTuple):
    """A gain of the state filter (``--velocity own``): its option, what it does, and its checks."""

    name: str
    """The option's name, ``--name-with-dashes`` on the command line."""
    metavar: str
    closed: bool
    """Whether 0 is allowed (the range is [0, 1], else (0, 1])."""
    what: str
    """What it is, for the refusal's reason."""
    help: str
    label: str
    """How the report names it."""
    always: bool = False
    """Whether the report names it at its default too."""

    @property
    def unused(self) -> float | None:
        """The default, ``StateGains``'s: the value that leaves it unused (None: the gain it falls back to)."""
        return StateGains._field_defaults[self.name]


GAINS = (
    Gain("seen_gain", "G", True, "a blend of its motion and the seen",
         "each hypothesis's motion on the carrier moved this share of the way to the seen one at every restart "
         "(0: its own physics only)", "seen gain", always=True),
    Gain("pose_gain", "A", False, "a blend of its pose and the seen",
         "each restart's place and orientation on the carrier moved this share of the way from the hypothesis's "
         "own (simulated from its last restart) to the seen one (1: the seen one)", "pose gain", always=True),
    Gain("turn_gain", "A", False, "a blend of its orientation and the seen",
         "the same share for the orientation alone (default: --pose-gain's): the seen places and orientations "
         "have errors of their own", "orientation gain"),
    Gain("lift_gain", "A", True, "a blend of its contact and the seen",
         "the same share for what the panel's contact constrains, the height along its normal and the tilt "
         "(default: --pose-gain's and --turn-gain's; 0: the hypothesis's own simulated contact, the sights moving "
         "only the place on the panel and the heading): a seen pose's error sinks or lifts an edge", "lift gain"),
    Gain("velocity_gain", "B", True, "a correction of its own motion",
         "each hypothesis's motion on the carrier corrected by this share of the seen pose's difference from its "
         "prediction, per stride (0: none; an alpha-beta filter's beta)", "velocity gain"),
    Gain("spin_gain", "B", True, "a correction of its own spin",
         "the same share for the spin alone, from the orientation's difference (default: --velocity-gain's)",
         "spin gain"),
    Gain("tip_gain", "B", True, "a correction of its own tipping spin",
         "the same share for the spin about the carrier's horizontal axes alone (tipping; default: "
         "--spin-gain's): a seen tilt's error is larger than its heading's", "tipping spin gain"))
"""The state filter's gains: ``parser``'s options, ``main``'s checks and ``report``'s words."""


def state_gains(args) -> StateGains:
    """The state filter's gains of the CLI's ``args`` (a ``--load``ed run saved before a gain existed: its default)."""
    return StateGains(**{name: vars(args).get(name, default) for name, default in StateGains._field_defaults.items()})


def twin_config(args) -> TwinConfig:
    """The library's ``TwinConfig`` of the CLI's ``args`` (its defaults are the robot's; the CLI's the research
    ones, every option set here)."""
    get = lambda name, default: vars(args).get(name, default)
    return TwinConfig(particles=args.particles, members=get("members", 1), stride=args.stride,
                      sights=get("sights", 1), look=args.look,
                      sigma_mm=args.sigma_mm, sigma_deg=args.sigma_deg, resample_below=args.resample_below,
                      shrink=args.shrink, velocity=get("velocity", "true"), seat=get("seat", False),
                      gains=state_gains(args), known=tuple(args.known), known_error=args.known_error,
                      friction_error=get("friction_error", 0.0), weight_error=get("weight_error", 0.0),
                      spread_known=get("spread_known", False))


def gains_text(args) -> str:
    """The state filter's gains as ``report`` names them: those marked ``always``, the others where set (a
    ``--load``ed run saved before a gain existed has it at its default)."""
    values = state_gains(args)._asdict()
    return ", ".join(f"{gain.label} {values[gain.name]:g}" for gain in GAINS
                     if gain.always or values[gain.name] not in (None, gain.unused))


def add_sample_args(g) -> None:
    """Which trajectories are sampled, which split picks the rule and which scores it, whose labels."""
    g.add_argument("--dataset", default="data/paper")
    g.add_argument("--n", type=int, default=96, help="trajectories of each split (a seeded sample)")
    g.add_argument("--seed", type=int, default=0,
                   help="the sample's (without --inputs) and the world's draws: the sights' errors and the readings")
    g.add_argument("--filter-seed", type=int, default=None, metavar="S",
                   help="the filter's own draws (prior, resamplings, hypotheses around the readings; default "
                   "--seed's): runs of one --seed and several filter seeds are one robot's ensemble (one set of "
                   "sights and readings), of several --seeds are not")
    g.add_argument("--pick", default="val", choices=("train", "val", "test"), help="split the rule is chosen on")
    g.add_argument("--score", default="test", choices=("train", "val", "test"), help="split it is scored on")
    g.add_argument("--relabel", action="store_true",
                   help="label the samples again on this machine and score against those labels (where its "
                   "MuJoCo build does not repeat the labelled rollouts)")


def add_filter_args(g) -> None:
    """The particle filter: hypotheses, restarts, likelihood, resampling."""
    g.add_argument("--particles", type=int, default=16, help="hypotheses of the hidden constants per trajectory")
    g.add_argument("--members", type=int, default=1, metavar="M",
                   help="M filters of --particles each on the same sights and readings, filter seeds --filter-seed "
                   "(default --seed) + 0 .. M - 1, their risks averaged: one robot's ensemble in one run (the mean "
                   "of M runs of those filter seeds, bit for bit)")
    g.add_argument("--stride", type=int, default=3)
    g.add_argument("--sights", type=int, default=1, metavar="S",
                   help="the sights each restart is weighed by: those of the last S frames of its stride (1: the one "
                   "a stride later; --stride: every frame's); the S - 1 earlier ones drawn apart, the others' draws "
                   "unchanged")
    g.add_argument("--look", type=int, default=45)
    g.add_argument("--sigma-mm", type=float, default=2.0,
                   help="the likelihood's standard deviation per axis (mm); inf: no update (the prior's ensemble)")
    g.add_argument("--sigma-deg", type=float, default=float("inf"),
                   help="the same for the object's orientation seen in the carrier's frame (deg); inf: unused")
    g.add_argument("--resample-below", type=float, default=0.5,
                   help="resample a trajectory's hypotheses when their effective share falls below this (0: never)")
    g.add_argument("--shrink", type=float, default=0.2, help="Liu-West jitter h of a resampling")


def add_sight_args(g) -> None:
    """The sights' errors and how each restart's pose and motion are made from them (``--velocity``, gains)."""
    g.add_argument("--place-noise", type=float, default=0.0, metavar="MM")
    g.add_argument("--tilt-noise", type=float, default=0.0, metavar="DEG",
                   help="each restart's object tilted by a Gaussian of this standard deviation about both horizontal "
                   "axes (an orientation estimate's error)")
    g.add_argument("--seat", action="store_true",
                   help="lift each seen pose whose error sinks the object into the carrier until its lowest point "
                   "lies no deeper than the object's (a resting object seen turned by --tilt-noise)")
    g.add_argument("--velocity", default="true", choices=VELOCITIES,
                   help="each restart's object velocity: the simulator's (true), the carrier's rigid motion at the "
                   "restart's place from the arm's joints (carried), or that plus its motion on the carrier seen "
                   "(seen: place and orientation --slip-frames apart, each with the noise options' errors), or the "
                   "carrier's plus each hypothesis's own motion on it, simulated from its last restart (own: a "
                   "state filter, see --seen-gain)")
    g.add_argument("--slip-frames", type=int, default=1, metavar="D",
                   help="--velocity seen: the motion on the carrier from the sights D frames apart")
    for gain in GAINS:
        g.add_argument(f"--{gain.name.replace('_', '-')}", type=float, default=gain.unused, metavar=gain.metavar,
                       help=f"--velocity own: {gain.help}")


def add_payload_args(g) -> None:
    """The constants measured, not identified, and the measurement's error."""
    g.add_argument("--known", nargs="*", default=[], choices=tuple(GROUPS),
                   help="constants measured, not identified (mass and com: a wrist force-torque sensor's payload)")
    g.add_argument("--known-error", type=float, default=0.0,
                   help="their measurement error: relative on the mass, a fraction of the half-extent on the com")
    g.add_argument("--weight-error", type=float, default=0.0, metavar="N",
                   help="and an absolute error on the measured weight (newtons, standard deviation)")
    g.add_argument("--friction-error", type=float, default=0.0, metavar="E",
                   help="with --known friction: the measured friction's relative error (a tilt test before the "
                   "motion: the slope at which the object starts to slide; standard deviation)")
    g.add_argument("--spread-known", action="store_true",
                   help="each hypothesis draws its own measured constants around the reading with the measurement's "
                   "error (--known-error, --weight-error): a prior the motion weighs, not one value for all")


def add_file_args(g) -> None:
    """The files read and written: exports, saved runs, reports."""
    g.add_argument("--save", type=Path, default=None, help="keep the restarts (.npz) to rescore with --load")
    g.add_argument("--load", type=Path, default=None, help="rescore a --save'd run instead of simulating")
    g.add_argument("--compare", type=lambda text: [Path(part) for part in text.split("+")], nargs="+",
                   default=None, metavar="RUN[+RUN]",
                   help="instead: one table of --save'd runs of the same samples (picked rule, pooled figures); "
                   "runs of disjoint samples joined with + count as one (a.npz+b.npz: both samples' trajectories)")
    g.add_argument("--mean", action="store_true",
                   help="with --compare: a last row of the runs' mean risk (an ensemble of their hypotheses)")
    g.add_argument("--labels", type=Path, default=None, metavar="DATASET",
                   help="with --compare: score against this dataset's t_stop (the same scenarios labelled otherwise, "
                   "e.g. --strategy sweep)")
    g.add_argument("--out", type=Path, default=None, help="write the report there too (markdown)")
    g.add_argument("--export", type=Path, default=None,
                   help="instead: write both splits' samples (scenarios and labels, a small .npz) for --inputs")
    g.add_argument("--skip", type=Path, default=None, help="sample none of the trajectories of this --export'ed file")
    g.add_argument("--same-as", type=Path, default=None, metavar="EXPORT",
                   help="with --export: the trajectories of this --export'ed file (the same indices, their scenarios "
                   "checked), labelled by --dataset (e.g. another solver setting's labelling of the same scenarios)")
    g.add_argument("--inputs", type=Path, default=None, help="read the samples --export wrote, not the dataset")
    g.add_argument("--only", default=None, choices=("train", "val", "test"),
                   help="simulate and --save only this one of --pick and --score (the same draws as the run of both: "
                   "one process a split, the files joined with --merge)")
    g.add_argument("--merge", type=Path, nargs="+", default=None, metavar="F",
                   help="instead: write the splits of the --only runs F ... (one run's settings) into the first "
                   "path, one --save'd run of them all")


def parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    for add, title in ((add_sample_args, "the samples and their labels"), (add_filter_args, "the filter"),
                       (add_sight_args, "what is seen and how the restarts use it"),
                       (add_payload_args, "the constants measured"), (add_file_args, "files")):
        add(p.add_argument_group(title))
    return p


def simulate_splits(inputs: dict[str, dict], splits, args) -> dict[str, dict]:
    """``simulate_split`` of each of ``splits``: the world's key from ``--seed``, the filter's from
    ``--filter-seed`` (default ``--seed``), member m's from that seed + m (``--members``)."""
    keys = jax.random.split(jax.random.key(args.seed))
    first = args.seed if args.filter_seed is None else args.filter_seed
    own = [jax.random.split(jax.random.key(first + m)) for m in range(args.members)]
    only = vars(args).get("only")  # one split: its keys as in the run of both
    return {s: simulate_split(inputs[s], s, args, keys[i], [o[i] for o in own]) for i, s in enumerate(splits)
            if only in (None, s)}


def read_saved(path: Path) -> dict[str, dict]:
    """Every group of a ``write_splits`` file (its splits and ``run``, the settings)."""
    with np.load(path) as z:
        names = {k.partition("/")[0] for k in z.files}
    return read_splits(path, sorted(names))


def merged_runs(paths: list[Path]) -> dict[str, dict]:
    """The ``--only`` runs at ``paths`` as one ``--save``d run: the union of their splits.

    Raises:
      ValueError: two of them hold the same split, or they were run with other settings.
    """
    saved = [read_saved(path) for path in paths]
    splits = [s for run in saved for s in run if s != "run"]
    if len(set(splits)) != len(splits):
        raise ValueError(f"--merge joins runs of different splits (--only); these hold {', '.join(splits)}")
    settings = {str(run["run"].get("args", "")) for run in saved}
    if len(settings) != 1:
        raise ValueError("--merge joins the --only runs of one run's settings; these differ")
    return {s: a for run in saved for s, a in run.items()}


def check_args(p: argparse.ArgumentParser, args) -> None:
    """Refuse (``p.error``: exit 2 with the reason) settings out of range, options without the ones they go
    with and files that are not there, before anything is simulated."""
    if args.pick == args.score:
        p.error("--pick and --score must differ (the rule is chosen on one, scored on the other)")
    if not 0 < args.stride < args.look:
        p.error("--stride must be positive and below --look (a restart is checked a stride later)")
    if not 1 <= args.sights <= args.stride:
        p.error("--sights must lie in [1, --stride] (the last frames of a stride whose sights weigh its restart)")
    if args.members < 1 or args.particles < 1:
        p.error("--members and --particles must be at least 1 (filters, and hypotheses a filter)")
    if args.slip_frames < 1:
        p.error("--slip-frames must be at least 1 (the sights it differences lie that many frames apart)")
    if args.friction_error and "friction" not in args.known or not 0 <= args.friction_error < 1:
        p.error("--friction-error must lie in [0, 1) and goes with --known friction (the measured friction's error)")
    for gain in GAINS:
        value = getattr(args, gain.name)
        if value is None:
            continue
        in_range = (0 <= value if gain.closed else 0 < value) and value <= 1
        if not in_range or (value != gain.unused and args.velocity != "own"):
            p.error(f"--{gain.name.replace('_', '-')} must lie in {'[' if gain.closed else '('}0, 1] and goes with "
                    f"--velocity own ({gain.what})")
    compared = [f for group in args.compare or [] for f in group] + (args.merge or [])[1:]
    if args.same_as and (not args.export or args.skip or args.inputs):
        p.error("--same-as goes with --export from --dataset (the export's trajectories), not with --skip or --inputs")
    missing = [str(f) for f in [args.inputs, args.load, args.skip, args.same_as, *compared] if f and not f.is_file()]
    if missing:
        p.error(f"no such file: {', '.join(missing)} (--inputs and --skip read an --export, --load and --compare a "
                "--save)")
    if (args.mean or args.labels) and not args.compare:
        p.error("--mean and --labels go with --compare (the mean risk of the runs it compares; their labels)")
    if args.only and (args.only not in (args.pick, args.score) or not args.save or args.load or args.export):
        p.error("--only names --pick or --score and goes with --save (one split simulated and kept, for --merge)")
    if args.merge and len(args.merge) < 3:
        p.error("--merge OUT F F ...: the file to write, then at least two --only runs")


def main(argv=None) -> int:
    p = parser()
    args = p.parse_args(argv)
    check_args(p, args)
    if args.merge:
        try:
            write_splits(args.merge[0], merged_runs(args.merge[1:]))
        except ValueError as e:
            p.error(str(e))
        return 0
    if args.compare:
        try:
            labels = load_dataset(args.labels, check_finite=False) if args.labels else None
            print(compare(args.compare, args.pick, args.score, args.look, args.mean, labels))
        except ValueError as e:
            p.error(str(e))
        return 0
    t0, cpu0 = time.perf_counter(), time.process_time()
    splits = (args.pick, args.score)
    if args.load:
        runs = read_splits(args.load, splits + ("run",))
        settings = runs.pop("run")
        if "args" in settings:  # the header tells the saved run's settings
            vars(args).update(json.loads(str(settings["args"])))
    else:
        if args.inputs:
            inputs = read_splits(args.inputs, splits)
        else:
            data = load_dataset(args.dataset)
            skip = read_splits(args.skip, splits) if args.skip else {}
            same = {}
            if args.same_as:
                try:
                    same = {s: same_picks(data, g) for s, g in read_splits(args.same_as, splits).items()}
                except ValueError as e:
                    p.error(str(e))
            inputs = {s: split_inputs(data, s, args.n, args.seed, skip.get(s, {}).get("pick"), same.get(s))
                      for s in splits}
        if args.export:
            write_splits(args.export, inputs)
            return 0
        runs = simulate_splits(inputs, splits, args)
        # the simulation's cost, the labelling included where --relabel
        cost = cost_line(list(runs.values()), SimConfig.from_dict(json.loads(str(inputs[args.score]["sim"]))),
                         args.particles * args.members, args.look, time.perf_counter() - t0, default_threads(),
                         time.process_time() - cpu0)
        if args.save:
            settings = {"args": np.array(json.dumps({k: getattr(args, k) for k in SIMULATION_ARGS}))}
            write_splits(args.save, {**runs, "run": settings})
        if args.only:  # half a run: nothing to score until --merge joins the other split
            print(cost)
            return 0
    text = report(runs, args) + f"\n\n{time.perf_counter() - t0:.0f} s in all\n"
    if not args.load:
        text += "\n" + cost + "\n"
    print(text)
    if args.out:
        command = " ".join(argv or sys.argv[1:])
        args.out.write_text(f"# Particle-filter twin\n\n`python benchmarks/twin_filter.py {command}`\n\n" + text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
