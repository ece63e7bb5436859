"""Where an MJX physics step of the labelling scene goes, stage by stage (issue 14: "a cheaper tick").

The device labeller's tick (one frame of every lane: 17 substeps) costs the same busy or idle, so the
rate is bound by what one ``mjx.step`` of a bucket's worlds costs. This times its stages on the same
worlds, each jitted on its own with the model closed over as in the labeller's loop (the best of
``--reps`` calls, one launch each): the smooth position stage (kinematics, COM, composite inertia,
mass-matrix factor), collision, constraint rows, velocity stage (transmission, COM velocities, passive
and bias forces), actuation and smooth acceleration, the constraint solver, the Euler integration; then
the whole ``mjx.step``, and the project's frame (controls + 17 steps, ``mjx_backend.frame_stepper``) per
substep. The worlds are states of a native rollout at ``--frame`` (the motion under way, the object on
its panel), so their contacts are the labeller's. Printed per family and world count: microseconds a
call of each stage, its share of the step's stages, and the step's ratio to the sum (fusion across
stages). Every program is compiled with the project's XLA options (``mjx_backend.compiler_options()``);
``--compare-xla`` adds a row compiled as XLA would by default, with the time ratio. ``--together``
instead times each family's frame alone, all of them in one program, and one scan over the substeps whose
body steps every family's worlds.

    python benchmarks/profile_step.py --worlds 16 --families box --reps 3 --compare-xla   # CPU
    python benchmarks/profile_step.py --worlds 2752 4096 --out profile.md          # GPU host
"""

from __future__ import annotations

import argparse
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np
from mujoco import mjx

from prefail_jax.sim import SimConfig, Simulator, motion, sample_scenarios
from prefail_jax.sim import mjx_backend as mb
from prefail_jax.sim.config import SHAPE_FAMILIES


def _position(m, d):
    for f in (mjx.kinematics, mjx.com_pos, mjx.crb, mjx.factor_m):
        d = f(m, d)
    return d


def _velocity(m, d):
    return mjx.fwd_velocity(m, mjx.transmission(m, d))


def _acceleration(m, d):
    return mjx.fwd_acceleration(m, mjx.fwd_actuation(m, d))


STAGES = (("position (kinematics, com, crb, factor_m)", _position),
          ("collision", mjx.collision),
          ("constraint rows", mjx.make_constraint),
          ("velocity (transmission, com_vel, passive, rne)", _velocity),
          ("actuation + smooth acceleration", _acceleration),
          ("solver", mjx.solve),
          ("euler", mjx.euler))
STEP = "mjx.step (all of it)"
FRAME = "project frame / substep (controls + step)"


def worlds_at(cfg: SimConfig, family: str, n: int, frame: int, seed: int):
    """Scenarios (n,) of ``family`` and their native states (qpos, qvel) at ``frame``."""
    fcfg = cfg.with_families([family])
    scn = sample_scenarios(jax.random.key(seed), fcfg, n)
    roll = Simulator(fcfg.with_overrides({"physics.horizon_s": (frame + 1) / cfg.physics.frame_rate_hz}),
                     "native").rollout(scn)
    state = roll.state_at(frame)
    return fcfg, scn, np.asarray(state.qpos, np.float32), np.asarray(state.qvel, np.float32)


def frame_case(cfg: SimConfig, family: str, n: int, frame: int, seed: int):
    """One bucket's worlds at ``frame``: its config, scenarios (on the device), MJX model, fresh data at the
    native states, and ``step(data)``, the project's frame of those worlds (``mjx_backend.frame_stepper``)."""
    fcfg, scn, qpos, qvel = worlds_at(cfg, family, n, frame, seed)
    scn = jax.tree.map(jnp.asarray, scn)
    model = mb.put_model(fcfg, family)
    step_frame = mb.frame_stepper(fcfg, family, model, scn)
    frames, stops = jnp.full((n,), frame, jnp.int32), jnp.full((n,), motion.NEVER)
    data = mb.start_data(fcfg, family, jnp.asarray(qpos), jnp.asarray(qvel))
    return fcfg, scn, model, data, lambda d: step_frame(d, frames, stops)


def seconds(fn, data, reps: int) -> float:
    """Best of ``reps`` timed calls of the jitted ``fn(data)`` (after one that compiles it). Each call is
    one launch: a loop of calls inside one jit would let XLA hoist a stage whose inputs it does not
    change (collision of unchanged positions) out of the loop."""
    jax.block_until_ready(fn(data))
    best = np.inf
    for _ in range(reps):
        t0 = time.perf_counter()
        jax.block_until_ready(fn(data))
        best = min(best, time.perf_counter() - t0)
    return best


def profile(cfg: SimConfig, family: str, n: int, frame: int, reps: int, seed: int,
            options: dict) -> dict[str, float]:
    """Microseconds a call of each stage (and the step, and the project's substep) on n worlds, every
    program compiled with XLA ``options``."""
    fcfg, scn, model, data, step = frame_case(cfg, family, n, frame, seed)
    batched, in_axes = mb.batched_model(fcfg, family, model, scn)
    t = jnp.full((n,), frame / cfg.physics.frame_rate_hz)
    ctrl = jax.vmap(lambda s, tt: motion.controls(s, tt, motion.NEVER, fcfg.estop, servo=fcfg.servo))(scn, t)
    # the model closed over, as the labeller's loop has it (its constants folded into the program)
    vm = lambda f: jax.jit(lambda d: jax.vmap(f, in_axes=(in_axes, 0))(batched, d), compiler_options=options)
    data = vm(mjx.forward)(data.replace(ctrl=ctrl))  # every field a stage reads, contacts included
    out = {name: seconds(vm(fn), data, reps) * 1e6 for name, fn in STAGES + ((STEP, mjx.step),)}
    out[FRAME] = seconds(jax.jit(step, compiler_options=options), data, reps) * 1e6 / cfg.physics.substeps
    return out


def substep_case(case, frame: int):
    """(ctrl (substeps, n, 6), substep(data, u)) of one bucket's ``frame_case``: the pieces of its frame
    that a loop stepping several buckets' worlds in one body needs (``mjx_backend.frame_controls``,
    ``mjx_backend.substepper``)."""
    fcfg, scn, model, _, _ = case
    n = scn.batch_size
    ctrl = mb.frame_controls(fcfg, scn)(jnp.full((n,), frame, jnp.int32), jnp.full((n,), motion.NEVER))
    return jnp.swapaxes(ctrl, 0, 1), mb.substepper(fcfg, fcfg.object.families[0], model, scn)


def together(cfg: SimConfig, families: list[str], n: int, frame: int, reps: int, seed: int,
             options: dict) -> dict[str, float]:
    """Microseconds a substep of each family's frame (n worlds) alone, their sum, of one program that runs
    every family's frame one after another (each its own scan over the substeps), and of one scan whose
    body steps every family's worlds (the buckets' kernels side by side, as one labeller loop over all
    buckets would run them, each with its own model: no world collides another's geoms)."""
    cases = [frame_case(cfg, family, n, frame, seed) for family in families]
    datas = tuple(case[3] for case in cases)
    per = lambda t: t * 1e6 / cfg.physics.substeps
    out = {family: per(seconds(jax.jit(case[4], compiler_options=options), case[3], reps))
           for family, case in zip(families, cases)}
    out["sum alone"] = sum(out[f] for f in families)
    both = jax.jit(lambda ds: tuple(case[4](d) for case, d in zip(cases, ds)), compiler_options=options)
    out["six scans, one program"] = per(seconds(both, datas, reps))
    ctrls, substeps = zip(*(substep_case(case, frame) for case in cases))

    def one_scan(ds):
        body = lambda c, us: (tuple(f(d, u) for f, d, u in zip(substeps, c, us)), None)
        return jax.lax.scan(body, ds, ctrls)[0]

    out["one scan"] = per(seconds(jax.jit(one_scan, compiler_options=options), datas, reps))
    return out


def table(rows: list[tuple[str, int, str, dict[str, float]]]) -> str:
    """One row a (family, worlds, XLA options): each stage's microseconds and share, the step, the frame,
    and (from the second options row of a family and size on) the step's and frame's time over the first's."""
    names = [s for s, _ in STAGES]
    head = ("| family | worlds | XLA | " + " | ".join(names) +
            f" | sum of stages | {STEP} | step / sum | {FRAME} | step, frame: time / the first XLA row's |")
    lines = [head, "|" + "---|" * (len(names) + 8)]
    first = {}
    for family, n, xla, us in rows:
        base = first.setdefault((family, n), us)
        total = sum(us[s] for s in names)
        cells = [f"{us[s]:,.0f} ({us[s] / total:.0%})" for s in names]
        speed = f"{us[STEP] / base[STEP]:.1f}, {us[FRAME] / base[FRAME]:.1f}" if us is not base else ""
        lines.append(f"| {family} | {n:,} | {xla} | " + " | ".join(cells) +
                     f" | {total:,.0f} | {us[STEP]:,.0f} | {us[STEP] / total:.2f} | {us[FRAME]:,.0f} | {speed} |")
    return "\n".join(lines)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--worlds", type=int, nargs="+", default=[2752])
    p.add_argument("--families", nargs="+", default=list(SHAPE_FAMILIES), choices=SHAPE_FAMILIES)
    p.add_argument("--frame", type=int, default=20, help="the native rollout's frame the worlds start at")
    p.add_argument("--reps", type=int, default=10, help="timed calls of each stage (the best is kept)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--compare-xla", action="store_true",
                   help="also time each case compiled as XLA makes it by default (on a CPU: without "
                        "mjx_backend.compiler_options()), in the same run")
    p.add_argument("--together", action="store_true",
                   help="instead of the stages: each family's frame alone and all --families in one program")
    p.add_argument("--out", help="also write the table (Markdown) here")
    args = p.parse_args(argv)
    if min(args.worlds) < 1 or args.reps < 1 or args.frame < 1:
        p.error("--worlds, --reps and --frame must be at least 1")
    cfg = SimConfig()
    if args.together:
        return main_together(cfg, args)
    variants = [("project", mb.compiler_options())] + ([("default", {})] if args.compare_xla else [])
    rows = []
    for family in args.families:
        for n in args.worlds:
            for xla, options in variants:
                rows.append((family, n, xla, profile(cfg, family, n, args.frame, args.reps, args.seed, options)))
                print(f"{family} {n} {xla}: " + ", ".join(f"{k.split(' (')[0]} {v:,.0f} us"
                                                          for k, v in rows[-1][3].items()), flush=True)
            if args.out:  # written as it comes: a stopped run keeps its rows
                with open(args.out, "w") as f:
                    f.write(f"device: {jax.devices()[0].device_kind}, reps {args.reps}, frame {args.frame}, "
                            f"project XLA options {mb.compiler_options()}\n\n"
                            + table(rows) + "\n")
    print(f"\ndevice: {jax.devices()[0].device_kind}; microseconds a call (all worlds), share of the stages' sum")
    print(table(rows))
    return 0


def main_together(cfg: SimConfig, args) -> int:
    lines = [f"device: {jax.devices()[0].device_kind}; microseconds a substep (a frame / {cfg.physics.substeps})",
             "", "| worlds a family | " + " | ".join(args.families) +
             " | sum alone | six scans, one program | one scan | one scan / sum alone |",
             "|" + "---|" * (len(args.families) + 5)]
    for n in args.worlds:
        us = together(cfg, args.families, n, args.frame, args.reps, args.seed, mb.compiler_options())
        lines.append(f"| {n:,} | " + " | ".join(f"{us[f]:,.0f}" for f in args.families) +
                     f" | {us['sum alone']:,.0f} | {us['six scans, one program']:,.0f} | {us['one scan']:,.0f} | "
                     f"{us['one scan'] / us['sum alone']:.2f} |")
        print(lines[-1], flush=True)
        if args.out:
            with open(args.out, "w") as f:
                f.write("\n".join(lines) + "\n")
    print("\n".join(lines))
    return 0


if __name__ == "__main__":
    sys.exit(main())
