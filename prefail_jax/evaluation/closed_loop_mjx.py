"""The speed-policy closed loop on MJX: one jitted ``lax.scan`` over frames for a batch of worlds.

Every frame, inside the scan: the frame's outputs from the MJX state (``world.frame_outputs``), the
watcher's risk (``pure_step``: contours, images, plan, the streaming predictor), the speed override
(``closed_loop.policy_rate``), the set-points of the next frame's substeps along the time-scaled path
(``motion.controls`` with ``rate``) and the physics (``mjx_backend.physics_stepper``). Nothing goes back
to the host until the loop is over, so thousands of worlds run at accelerator speed. The same frame
order as the native ``closed_loop.speed_loop``, which it returns in the same ``SpeedOutcome`` (float32
physics, so numbers agree with native to the precision of ``tests/test_mjx.py``, not bit for bit).

A watcher usable here has ``init(batch)``, ``params_for(rows)`` and a pure
``pure_step(params, state, obs) -> (state, risk (B,))`` (``CurveWatcher`` and ``PredictorWatcher`` do).
"""

from __future__ import annotations

import functools
import math

import jax
import jax.numpy as jnp
import numpy as np

from prefail_jax.evaluation.closed_loop import FrameObs, LoopConfig, SpeedOutcome, cycle_time, frame_flags, policy_rate
from prefail_jax.distributed import concurrently, round_up, shard
from prefail_jax.sim import Simulator, motion, world
from prefail_jax.sim.config import SimConfig
from prefail_jax.sim.mjx_backend import compiler_options, physics_stepper, put_model, start_data
from prefail_jax.sim.motion import NEVER
from prefail_jax.sim.scenario import bucket_rows, validate_scenarios
from prefail_jax.sim.types import Scenario
from prefail_jax.sim.world import padded_size


def speed_loop_mjx(sim: Simulator, scn: Scenario, cfg: LoopConfig, watcher=None, rate=None) -> SpeedOutcome:
    """``closed_loop.speed_loop`` on MJX (``sim.backend == "mjx"``): per shape bucket, one jitted loop
    over frames that stops where every world is done (as the native loop), at most
    ``horizon / min_speed`` frames (``/ rate`` for a slower uniform rate). Uniform rates, a float or
    (B,) floats (one per world), share one compilation per batch size (the rates are traced). Called
    by ``speed_loop``, which checks that exactly one of ``watcher`` and ``rate`` is given."""
    if watcher is not None and not hasattr(watcher, "pure_step"):
        raise TypeError(f"speed_loop on MJX: the watcher {type(watcher).__name__} has no pure_step(params, "
                        "state, obs), so it cannot run inside the jitted loop; use the native backend")
    scn = jax.tree.map(np.asarray, scn)
    validate_scenarios(scn, sim.cfg)
    slowest = min(cfg.min_speed, 1.0 if rate is None else float(np.min(rate)))
    rates = np.broadcast_to(np.asarray(1.0 if rate is None else rate, np.float32), (scn.batch_size,))
    max_frames = math.ceil((sim.num_frames - 1) / slowest) + 1
    reset = world.reset_states(sim.cfg, scn)

    def run(job):
        family, idx = job
        # Padded (repeating the bucket's first world) to a few fixed batch sizes that split over devices.
        rows = idx[np.minimum(np.arange(round_up(padded_size(idx.size))), idx.size - 1)]
        params = None if watcher is None else watcher.params_for(rows)
        args = shard((jax.tree.map(jnp.asarray, scn.take(rows)), jnp.asarray(reset.qpos[rows], jnp.float32),
                      jnp.asarray(reset.qvel[rows], jnp.float32)))
        loop = _jitted_loop(sim.cfg.physics.graph_schedule)
        out = loop(put_model(sim.cfg, family), params, *args, shard(jnp.asarray(rates[rows])),
                   sim_cfg=sim.cfg, family=family, cfg=cfg, watcher=watcher, max_frames=max_frames)
        out = jax.tree.map(np.asarray, out)
        return idx, {k: (v if k == "frames" else v[:idx.size]) for k, v in out.items()}

    # One thread per bucket: their compilations (tens of seconds each on a GPU) overlap.
    return _merge(concurrently(run, bucket_rows(sim.cfg, scn)), scn.batch_size)


@functools.cache
def _jitted_loop(graph_schedule: str):
    """``_bucket_loop`` jitted, with MJX's compiler options for ``physics.graph_schedule`` (chosen once
    the backend is known)."""
    return jax.jit(_bucket_loop, static_argnames=("sim_cfg", "family", "cfg", "watcher", "max_frames"),
                   compiler_options=compiler_options(graph_schedule))


def _bucket_loop(model, params, scn: Scenario, qpos0, qvel0, rate, *, sim_cfg: SimConfig, family: str,
                 cfg: LoopConfig, watcher, max_frames: int) -> dict:
    """B worlds of one bucket from their reset states (B, nq) / (B, nv), frame by frame (a
    ``lax.while_loop``) until every world is done or ``max_frames``. Returns per-frame ``qpos``
    (B, T, nq), ``risk`` and ``rate`` (B, T) (T = max_frames, filled up to ``frames``), ``frames`` ()
    (the frame where the loop stopped), per world ``fail_frame``, ``done_frame`` (B,) ints, ``cycle`` (B,) s."""
    b, nq = qpos0.shape
    step = _frame_fn(model, params, scn, rate, sim_cfg, family, cfg, watcher)
    minus = jnp.full(b, -1, jnp.int32)
    carry = dict(f=jnp.int32(0), over=jnp.bool_(False), data=start_data(sim_cfg, family, qpos0, qvel0),
                 phase=jnp.zeros(b), applied=jnp.ones(b), fail=minus, done=minus, cycle=jnp.full(b, jnp.nan),
                 watch=None if watcher is None else watcher.init(b), qpos=jnp.zeros((b, max_frames, nq)),
                 risk=jnp.zeros((b, max_frames)), rate=jnp.zeros((b, max_frames)))
    last = jax.lax.while_loop(lambda c: ~c["over"] & (c["f"] < max_frames), step, carry)
    return dict(qpos=last["qpos"], risk=last["risk"], rate=last["rate"], frames=jnp.minimum(last["f"], max_frames) - 1,
                fail_frame=last["fail"], done_frame=last["done"], cycle=last["cycle"])


def _frame_fn(model, params, scn: Scenario, rate, sim_cfg: SimConfig, family: str, cfg: LoopConfig, watcher):
    """The loop body: one frame of outputs, risk, override, set-points and physics, in the native order."""
    ph = sim_cfg.physics
    advance = physics_stepper(sim_cfg, family, model, scn)
    controls = jax.vmap(lambda s, t, r: motion.controls(s, t, NEVER, sim_cfg.estop, r, sim_cfg.servo))
    end = jax.vmap(motion.motion_end_time)(scn)
    nominal_steps = (ph.num_frames - 1) * ph.substeps

    def frame(c):
        f = c["f"]
        out = world.frame_outputs(sim_cfg, scn, c["data"].qpos[:, None], c["data"].qvel[:, None], f)
        fail, done = frame_flags(jnp, f, out, c["fail"], c["done"], c["phase"] >= nominal_steps)
        if watcher is None:
            watch, risk, r = None, jnp.zeros(fail.shape), rate
        else:
            obs = FrameObs(f, scn, out, c["phase"] * ph.timestep, c["applied"])
            watch, risk = watcher.pure_step(params, c["watch"], obs)
            r = policy_rate(cfg, ph.frame_rate_hz, risk.astype(jnp.float32), c["applied"])
        path_t = (c["phase"][:, None] + r[:, None] * jnp.arange(ph.substeps)) * ph.timestep  # (B, substeps)
        data = advance(c["data"], controls(scn, path_t, jnp.broadcast_to(r[:, None], path_t.shape)))
        return dict(f=f + 1, over=jnp.all((done >= 0) | (fail >= 0)), data=data, phase=c["phase"] + r * ph.substeps,
                    applied=r, fail=fail, done=done, watch=watch,
                    cycle=cycle_time(jnp, ph, f, c["phase"], r, end, c["cycle"], fail),
                    qpos=c["qpos"].at[:, f].set(c["data"].qpos), risk=c["risk"].at[:, f].set(risk),
                    rate=c["rate"].at[:, f].set(r))

    return frame


def _merge(parts: list, b: int) -> SpeedOutcome:
    """Buckets' outputs into one ``SpeedOutcome``, cut at the frame where every world is done (the
    last bucket's to finish), as the native loop stops there: risks and rates up to it, states with it."""
    stop = max(int(p["frames"]) for _, p in parts)
    over = all(bool(np.all((p["done_frame"] >= 0) | (p["fail_frame"] >= 0))) for _, p in parts)
    cut = stop if over else stop + 1
    nq = parts[0][1]["qpos"].shape[-1]
    qpos, risk, rate = np.zeros((b, stop + 1, nq)), np.zeros((b, cut), np.float32), np.zeros((b, cut))
    fail, done, cycle = np.full(b, -1), np.full(b, -1), np.full(b, np.nan)
    for idx, p in parts:
        n = min(int(p["frames"]) + 1, stop + 1)
        qpos[idx, :n], risk[idx, :min(n, cut)], rate[idx, :min(n, cut)] = (
            p["qpos"][:, :n], p["risk"][:, :min(n, cut)], p["rate"][:, :min(n, cut)])
        fail[idx], done[idx], cycle[idx] = p["fail_frame"], p["done_frame"], p["cycle"]
    frames = np.where(done >= 0, done, stop)
    return SpeedOutcome(fell=fail >= 0, fail_frame=fail, cycle_time=np.where(fail >= 0, np.nan, cycle),
                        risk=risk, rate=rate, frames=frames, qpos=qpos)
