"""How far does the simulator itself foresee the falls? A physics-twin ceiling (issue 12, README log row 79).

The learned ceilings (rows 25-37, 72) give a network every privileged input and reach 0.69-0.74 precision.
This asks the simulator instead: at every ``--stride``-th frame of a test trajectory, C MuJoCo is restarted
from the true state of that frame (perfect perception) under a hypothesis of the hidden constants and
runs the plan on for ``--look`` frames (does the object fall?) and, from that continuation, an e-stop
``lead`` frames later (does the stop still save it?). Alarm rules from those flags are scored with the
paper's rule against the dataset's labels. With the true constants the twin is the labeller itself, so
what it misses are the stops the paper's rule cannot grade (non-monotone failures, successes an e-stop
would spoil); under the constants' prior it says what a robot with a perfect state estimate and a
perfect model, but no knowledge of friction, mass and centre of mass, could foresee.

    python benchmarks/twin_ceiling.py --dataset data/paper --n 192 --out runs/twin.md       # true prior friction mass_com
    python benchmarks/twin_ceiling.py --twins "friction*0.9" "friction*1.1" --agree "friction*0.9" "friction*1.1"
    python benchmarks/twin_ceiling.py --twins prior --write-feature twin_prior    # every trajectory: an input
    python benchmarks/twin_ceiling.py --score-feature twin_prior                  # that input as the predictor

Needs a simulated dataset (its scenarios); the rollouts are re-simulated natively (C MuJoCo is
deterministic, so the states are the labelled ones).
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import jax
import numpy as np
from tqdm import tqdm

from prefail_jax.evaluation.metrics import alarm_frames, classify, summarize
from prefail_jax.labeling.dataset import gather_frames, load_dataset
from prefail_jax.perception.place import PRIOR_FRICTION  # the seen forecasts' friction, the twin's too
from prefail_jax.sim import world
from prefail_jax.sim.config import SimConfig
from prefail_jax.sim.simulator import Simulator
from prefail_jax.sim.types import Scenario, SimState
from prefail_jax.twin.filter import grid_alarms


def hypothesis(scn: Scenario, name: str, mass_prior: float) -> Scenario:
    """The scenarios as a twin that knows only some hidden constants would simulate them.

    ``name`` is ``true`` (as sampled) or ``+``-joined changes to the true constants: ``friction`` (the
    contact friction at its prior, ``place.PRIOR_FRICTION``), ``friction=0.45`` (at that value), ``friction*0.9`` (the true
    one scaled), ``mass_com`` (mass at ``mass_prior`` with the inertia scaled to it, the centre of mass
    at the shape's centre); ``prior`` is ``friction+mass_com``."""
    if name == "true":
        return scn
    ones = np.ones_like(np.asarray(scn.object_friction))
    out = scn
    for part in name.replace("prior", "friction+mass_com").split("+"):
        if part == "mass_com":
            ratio = mass_prior / np.asarray(scn.object_mass)
            out = out.replace(object_mass=mass_prior * ones, object_com=np.zeros_like(np.asarray(scn.object_com)),
                              object_inertia=np.asarray(scn.object_inertia) * ratio[:, None])
        elif part == "friction" or part.startswith("friction="):
            mu = float(part.partition("=")[2] or PRIOR_FRICTION)  # both surfaces: the contact's geometric mean
            out = out.replace(object_friction=mu * ones, panel_friction=mu * ones)
        elif part.startswith("friction*"):
            f = float(part.partition("*")[2])
            out = out.replace(object_friction=scn.object_friction * f, panel_friction=scn.panel_friction * f)
        else:
            raise ValueError(f"twin {name!r}: unknown part {part!r} (friction, friction=MU, friction*F, mass_com, "
                             "prior)")
    return out


def twin_flags(sim: Simulator, scn: Scenario, states: SimState, frames: np.ndarray, leads: list[int], look: int
               ) -> tuple[np.ndarray, np.ndarray]:
    """Flags of restarts from ``states`` (one per row of ``scn``, saved at ``frames``).

    Returns:
      fall_in: (B,) frames from now until the twin's object falls on the plan; ``look`` + 1 if it does
        not within ``look`` (an invalid continuation counts as a fall now).
      stop_fails: (B, len(leads)) bool, an e-stop ``lead`` frames on (from the twin's own continuation)
        still loses the object (or the continuation fell before it).
    """
    fps = sim.cfg.physics.frame_rate_hz
    nominal = sim.replay(scn, states, frames, look)
    fail_at = np.asarray(nominal.fail_frame)
    fall_in = np.where(fail_at >= 0, fail_at - frames, look + 1)
    fall_in = np.where(np.asarray(nominal.valid), fall_in, 0)
    stop_fails = np.empty((frames.size, len(leads)), bool)
    for k, lead in enumerate(leads):
        state = SimState(np.asarray(nominal.qpos)[:, lead], np.asarray(nominal.qvel)[:, lead])
        rep = sim.replay(scn, state, frames + lead, sim.cfg.replay_frames, stop_time=(frames + lead) / fps)
        fell_before = (fail_at >= 0) & (fail_at <= frames + lead)
        stop_fails[:, k] = (np.asarray(rep.fail_frame) >= 0) | ~np.asarray(rep.valid) | fell_before
    return fall_in, stop_fails


def sample_split(data, split: str, n: int, seed: int, skip: np.ndarray | None = None) -> np.ndarray:
    """(n,) sorted indices of a seeded sample of ``split`` (all of it if smaller), none of them in ``skip``."""
    pool = np.setdiff1d(data.split(split), [] if skip is None else skip)
    return np.sort(np.random.default_rng(seed).choice(pool, min(n, pool.size), replace=False))


def score(t_pred: np.ndarray, failed: np.ndarray, t_stop: np.ndarray) -> dict:
    return summarize(classify(t_pred, failed, t_stop), t_pred, t_stop)


def run_hypothesis(sim, scn, rollout, grid, length, leads, look, chunk: int = 2048, desc: str | None = None,
                   place_noise: float = 0.0, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """(N, G) fall_in and (N, G, L) stop_fails of every trajectory at every grid frame inside it; ``desc``:
    a progress bar of the restarts with that label. ``place_noise`` (m): each restart's object moved
    horizontally by a Gaussian of that standard deviation per axis (a seen place's error; ``seed``)."""
    n = length.size
    fall_in = np.full((n, grid.size), look + 1)
    stop_fails = np.zeros((n, grid.size, len(leads)), bool)
    rows, cols = np.nonzero(grid[None] < length[:, None])
    qpos, qvel = np.asarray(rollout.qpos), np.asarray(rollout.qvel)
    adr = world.compile_scene(sim.cfg, sim.cfg.object.families[0]).object_qpos_adr  # the same in every bucket
    rng = np.random.default_rng(seed)
    bar = tqdm(total=rows.size, desc=f"{desc}: restarts", unit="restart", disable=desc is None)
    for lo in range(0, rows.size, chunk):
        r, c = rows[lo:lo + chunk], cols[lo:lo + chunk]
        f = grid[c]
        start = qpos[r, f].copy()
        start[:, adr:adr + 2] += rng.normal(0.0, place_noise, (r.size, 2)) if place_noise else 0.0
        a, b = twin_flags(sim, scn.take(r), SimState(start, qvel[r, f]), f, leads, look)
        fall_in[r, c], stop_fails[r, c] = a, b
        bar.update(r.size)
    bar.close()
    return fall_in, stop_fails


def rule_rows(name, fall_in, stop_fails, grid, length, failed, t_stop, leads, look) -> dict[str, dict]:
    rows = {}
    for horizon in sorted({look // 3, 2 * look // 3, look}):
        rows[f"{name}: falls within {horizon} frames"] = score(
            grid_alarms(fall_in <= horizon, grid, length), failed, t_stop)
    falls = fall_in <= look
    for k, lead in enumerate(leads):
        rows[f"{name}: a stop {lead} frames on fails"] = score(
            grid_alarms(stop_fails[..., k], grid, length), failed, t_stop)
        rows[f"{name}: both, lead {lead}"] = score(
            grid_alarms(stop_fails[..., k] & falls, grid, length), failed, t_stop)
    return rows


def agree_rows(fall_in: dict[str, np.ndarray], grid, length, failed, t_stop, look: int) -> dict[str, dict]:
    """Rows of the rule "every twin named foresees a fall within the horizon" (a constant known to an
    interval: its ends agree)."""
    names = " & ".join(fall_in)
    rows = {}
    for horizon in sorted({2 * look // 3, look}):
        flag = np.logical_and.reduce([f <= horizon for f in fall_in.values()])
        rows[f"{names}: all fall within {horizon} frames"] = score(grid_alarms(flag, grid, length), failed, t_stop)
    return rows


def pooled_rows(paths: list[Path], twin: str, look: int) -> dict[str, dict]:
    """Rows of the rule "at least k of the K ``--save``d runs' twin ``twin`` foresee a fall within the horizon",
    for every k: runs of the same sample whose restarts differ only by their ``--seed``'s place noise (an
    ensemble of twins, each restarted from the state that far off)."""
    runs = []
    for path in paths:
        with np.load(path) as z:
            if f"fall_in/{twin}" not in z.files:
                raise SystemExit(f"{path} holds no twin {twin!r} (--twins of that run)")
            runs.append({k: z[k] for k in ("grid", "length", "failed", "t_stop", "pick", f"fall_in/{twin}")})
    first = runs[0]
    if any(not np.array_equal(r["pick"], first["pick"]) or not np.array_equal(r["grid"], first["grid"]) for r in runs):
        raise SystemExit("--pool: the runs hold different samples or grids (the same --split, --n, --stride)")
    fall_in = np.stack([r[f"fall_in/{twin}"] for r in runs])  # (K, N, G)
    rows, size = {}, len(runs)
    for horizon in (2 * look // 3, look):
        share = np.mean(fall_in <= horizon, axis=0)
        for k in range(1, size + 1):
            rows[f"{twin}, {k} of {size} fall within {horizon} frames"] = score(
                grid_alarms(share >= k / size - 1e-9, first["grid"], first["length"]), first["failed"].astype(bool),
                first["t_stop"])
    return rows


def table(rows: dict[str, dict]) -> str:
    keys = ("precision", "accuracy", "recall", "TP", "TN", "FN", "FP-1", "FP-2")
    lines = ["| twin / rule | " + " | ".join(keys) + " |", "|---|" + "---:|" * len(keys)]
    for name, r in rows.items():
        lines.append(f"| {name} | " + " | ".join(f"{r[k]:.3f}" if isinstance(r[k], float) else str(r[k])
                                                  for k in keys) + " |")
    return "\n".join(lines)


def twin_feature(fall_in: np.ndarray, grid: np.ndarray, stride: int, look: int, offsets: np.ndarray) -> np.ndarray:
    """(F, 2) float32 per frame of the dataset, from the twin's latest restart at or before it: the frames
    until its object falls, counted down since that restart, over ``look`` + 1 (1: no fall within the
    restart's look-ahead), and 1 where it falls within the look-ahead. Causal: frame t reads only restarts
    <= t."""
    out = np.empty((int(offsets[-1]), 2), np.float32)
    for i in range(offsets.size - 1):
        t = np.arange(offsets[i + 1] - offsets[i])
        g = np.minimum(t // stride, grid.size - 1)
        left = np.where(fall_in[i, g] > look, look + 1, np.clip(fall_in[i, g] - (t - grid[g]), 0, look))
        out[offsets[i]:offsets[i + 1]] = np.stack([left / (look + 1), left <= look], 1)
    return out


def write_feature(data, name: str, twin: str, stride: int, look: int) -> None:
    """Adds ``name`` (``twin_feature`` of the twin ``twin``) for every trajectory of ``data`` to its features."""
    from prefail_jax.perception.features import add_features

    cfg = SimConfig.from_dict(data.manifest["sim"])
    sim = Simulator(cfg, backend="native")
    scn = jax.tree.map(np.asarray, data.scenario)
    length = np.asarray(data.trajectories["length"])
    grid = np.arange(0, int(length.max()), stride)
    t0 = time.perf_counter()
    rollout = sim.rollout(scn)
    fall_in, _ = run_hypothesis(sim, hypothesis(scn, twin, float(np.mean(cfg.object.mass))), rollout, grid, length,
                                [], look, desc=twin)
    np.savez_compressed(data.path / "features" / f"{name}_grid.npz", fall_in=fall_in, grid=grid, look=look)
    add_features(data, {name: twin_feature(fall_in, grid, stride, look, np.asarray(data.offsets))}, overwrite=True)
    print(f"{name}: twin {twin!r} for {length.size} trajectories in {time.perf_counter() - t0:.0f} s", flush=True)


def score_feature(data, name: str, look: int) -> dict[str, dict]:
    """The paper-rule scores of a written ``twin_feature`` as a predictor, on the validation and test splits:
    alarm where it foresees a fall within ``look`` and within two thirds of it."""
    from prefail_jax.perception.features import load_features

    feature, tr = np.asarray(load_features(data)[name]), data.trajectories
    rows = {}
    for split in ("val", "test"):
        idx = data.split(split)
        length = np.asarray(tr["length"])[idx]
        frames_left = gather_frames(feature[:, 0], data.padded_frames(idx, int(length.max()))) * (look + 1)
        for horizon in (2 * look // 3, look):
            t_pred = alarm_frames(frames_left <= horizon + 1e-3, length, 0.5)
            rows[f"{name}, {split} split ({idx.size}): falls within {horizon} frames"] = score(
                t_pred, np.asarray(tr["failed"])[idx].astype(bool), np.asarray(tr["t_stop"])[idx])
    return rows


def parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--dataset", default="data/paper")
    p.add_argument("--split", default="test", choices=("train", "val", "test"))
    p.add_argument("--n", type=int, default=192, help="trajectories of the split (a seeded sample)")
    p.add_argument("--stride", type=int, default=3, help="restart every stride-th frame")
    p.add_argument("--look", type=int, default=45, help="frames the twin runs the plan on")
    p.add_argument("--leads", type=int, nargs="+", default=[3, 6], help="frames from now to the twin's e-stop")
    p.add_argument("--twins", nargs="+", default=["true", "prior", "friction", "mass_com"])
    p.add_argument("--agree", nargs="+", default=[], metavar="TWIN",
                   help="also the rule: all these twins (of --twins) foresee the fall")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--place-noise", type=float, default=0.0, metavar="MM",
                   help="each restart's object moved horizontally by a Gaussian of this standard deviation (mm)")
    p.add_argument("--out", type=Path, default=None, help="write the table there too (markdown)")
    p.add_argument("--write-feature", metavar="NAME", default=None,
                   help="instead: add twin_feature of the first --twins for every trajectory as features/NAME.npy")
    p.add_argument("--score-feature", metavar="NAME", default=None,
                   help="instead: score a feature --write-feature wrote as the predictor, validation and test")
    p.add_argument("--save", type=Path, default=None, help="every twin's flags, the grid and the labels (.npz)")
    p.add_argument("--pool", type=Path, nargs="+", default=None, metavar="RUN",
                   help="instead: score --save'd runs of the same sample (each its own --seed's --place-noise) as "
                   "one ensemble of the first --twins: at least k of them foresee the fall")
    return p


def ceiling(data, args) -> str:
    """Every twin of ``args.twins`` on a sample of ``args.split``: its rule rows (printed as they come),
    then the whole table with a heading, returned."""
    cfg = SimConfig.from_dict(data.manifest["sim"])
    pick = sample_split(data, args.split, args.n, args.seed)
    scn = data.scenario.take(pick)
    length, failed, t_stop = (np.asarray(data.trajectories[k])[pick] for k in ("length", "failed", "t_stop"))
    failed = failed.astype(bool)
    mass_prior = float(np.mean(cfg.object.mass))
    twins = {name: hypothesis(scn, name, mass_prior) for name in args.twins}  # a bad name fails before any work
    sim = Simulator(cfg, backend="native")
    t0 = time.perf_counter()
    rollout = sim.rollout(scn)
    if not np.array_equal(np.asarray(rollout.fail_frame) >= 0, failed):
        print("warning: the re-simulated outcomes differ from the dataset's", file=sys.stderr)
    grid = np.arange(0, int(length.max()), args.stride)
    rows, saved = {}, {"grid": grid, "length": length, "failed": failed, "t_stop": t_stop, "pick": pick}
    for name, twin in twins.items():
        fall_in, stop_fails = run_hypothesis(sim, twin, rollout, grid, length, args.leads, args.look, desc=name,
                                             place_noise=args.place_noise * 1e-3, seed=args.seed)
        saved[f"fall_in/{name}"], saved[f"stop_fails/{name}"] = fall_in, stop_fails
        rows.update(rule_rows(name, fall_in, stop_fails, grid, length, failed, t_stop, args.leads, args.look))
        print(table({k: v for k, v in rows.items() if k.startswith(name + ":")}), flush=True)
    if args.agree:
        rows.update(agree_rows({n: saved[f"fall_in/{n}"] for n in args.agree}, grid, length, failed, t_stop, args.look))
    if args.save:
        np.savez_compressed(args.save, **saved)
    state = f"the true state (object moved {args.place_noise} mm rms per axis)" if args.place_noise else "the true state"
    return (f"Physics twin restarted from {state} every {args.stride} frames, {args.look} frames of plan, "
            f"e-stop leads {args.leads}; {pick.size} {args.split} trajectories of {args.dataset} "
            f"({int(failed.sum())} failures), paper rule; {time.perf_counter() - t0:.0f} s in all\n\n" + table(rows))


def main(argv=None) -> int:
    p = parser()
    args = p.parse_args(argv)
    if set(args.agree) - set(args.twins):
        p.error("--agree names twins that --twins does not run")
    if args.look <= max(args.leads):
        p.error("--look must exceed every lead (the stop is taken from the twin's continuation)")
    if args.pool:
        missing = [str(f) for f in args.pool if not f.is_file()]
        if missing:
            p.error(f"no such file: {', '.join(missing)} (--pool reads --save'd runs)")
        text = table(pooled_rows(args.pool, args.twins[0], args.look))
        print(text)
        write_out(args.out, "Physics-twin ensemble", argv, text)
        return 0
    data = load_dataset(args.dataset)
    if args.score_feature:
        print(table(score_feature(data, args.score_feature, args.look)))
        return 0
    if args.write_feature:
        write_feature(data, args.write_feature, args.twins[0], args.stride, args.look)
        return 0
    text = ceiling(data, args)
    print("\n" + text)
    write_out(args.out, "Physics-twin ceiling", argv, text)
    return 0


def write_out(path: Path | None, title: str, argv, text: str) -> None:
    """``text`` as a markdown report at ``path`` (None: none), under ``title`` and the command that made it."""
    if path:
        command = " ".join(argv or sys.argv[1:])
        path.write_text(f"# {title}\n\n`python benchmarks/twin_ceiling.py {command}`\n\n{text}\n")


if __name__ == "__main__":
    sys.exit(main())
