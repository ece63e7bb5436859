"""Closed loop in simulation: the predictor watches every frame, a policy acts on its risk (issue 15).

Two policies:

- ``estop``: the e-stop (the labeller's model: ``EStopConfig``) is pressed at the first frame whose
  risk reaches ``LoopConfig.threshold``. Up to that frame the world moves as in the nominal rollout and a
  causal predictor gives the open-loop risks, so the closed loop is exact as "the nominal rollout, then a
  replay from the alarm frame with the e-stop pressed" (``estop_loop``; either backend). The object is
  saved only if that replay ends with it on the carrier, which is what the paper's rule (alarm at or
  before t_stop) assumes but does not check where the e-stop outcome is not monotone in the stop frame.
- ``speed``: a speed override set every frame from the risk (paper Sec. VI): full speed at risk 0, the
  minimum speed at ``risk_at_min`` and above, linear in between. The override is a time scaling of the
  planned path, like the pendant's speed slider (``sim.motion.reference``'s ``rate``), so the path stays
  the same and only its timing changes. The states then differ from the nominal ones, so the predictor
  runs in the loop on them (``speed_loop``: native backend, frame by frame).

A *watcher* gives the risks: ``init(batch) -> state`` and ``step(state, obs) -> (state, risk (B,))``,
where ``obs`` is a ``FrameObs``. ``PredictorWatcher`` runs a trained checkpoint (contours of both
cameras, images, robot state and the plan computed from the simulated state, then
``predictor.step``); ``CurveWatcher`` replays given risk curves by frame (oracles, tests).
"""

from __future__ import annotations

import dataclasses
import functools
import math

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct
from tqdm import tqdm

from prefail_jax.configkit import check_scalar
from prefail_jax.evaluation.metrics import alarm_frames, conformal_threshold
from prefail_jax.perception.features import (CARRIER_HORIZONS_S, PLAN_HORIZONS_S, carrier_path, frame_images,
                                             motion_reference, scenario_contours, state_features)
from prefail_jax.perception.place import SEEN_FRICTIONS, scenario_cells
from prefail_jax.predictor import SEEN_INPUTS, Checkpoint, init_stream, step
from prefail_jax.sim import Simulator, world
from prefail_jax.sim.simulator import outputs
from prefail_jax.sim.motion import NEVER, motion_end_time, nominal_reference
from prefail_jax.sim.native import step_controls
from prefail_jax.sim.types import Rollout, Scenario, SimState

POLICIES = ("estop", "speed")


@dataclasses.dataclass(frozen=True)
class LoopConfig:
    threshold: float = 0.5
    """e-stop policy: press at the first frame with risk >= threshold (the paper's 0.5)."""
    min_speed: float = 0.25
    """speed policy: the speed factor at ``risk_at_min`` and above (1 = full speed)."""
    risk_at_min: float = 0.5
    """speed policy: the risk at which the speed reaches ``min_speed`` (the paper's 0.5)."""
    rate_slew: float = 2.0
    """speed policy: the most the override changes per second. A jump from 1 to 0.25 within one frame
    would itself jerk the carrier (about 70 rad/s^2 at 3 rad/s); 2 per second takes 0.375 s for it."""

    def __post_init__(self):
        for name in ("threshold", "min_speed", "risk_at_min"):  # each in (0, 1]
            check_scalar(f"loop.{name}", getattr(self, name), 1e-6, 1.0)
        check_scalar("loop.rate_slew", self.rate_slew, 1e-6)  # per second


def speed_factor(risk, cfg: LoopConfig):
    """Speed override (path seconds per second) for a risk: 1 at 0, ``min_speed`` from ``risk_at_min``
    (NumPy or JAX arrays; float64 on the host)."""
    xp = jnp if isinstance(risk, jax.Array) else np
    risk = risk if xp is jnp else np.asarray(risk, np.float64)
    share = xp.clip(risk / cfg.risk_at_min, 0.0, 1.0)
    return 1.0 - (1.0 - cfg.min_speed) * share


def policy_rate(cfg: LoopConfig, frame_rate_hz: float, risk, applied):
    """The speed policy's override for the next frame: ``speed_factor`` of the risk, changed by at most
    ``rate_slew / frame_rate_hz`` from the override ``applied`` (B,) so far."""
    step = cfg.rate_slew / frame_rate_hz
    xp = jnp if isinstance(applied, jax.Array) else np
    return xp.clip(speed_factor(risk, cfg), applied - step, applied + step)


# --- e-stop policy ------------------------------------------------------------------------------------

@struct.dataclass
class EStopOutcome:
    fell: np.ndarray  # (B,) bool: the object fell (within the labeller's replay window after a stop)
    pressed: np.ndarray  # (B,) bool: the e-stop was pressed before the object fell
    stop_frame: np.ndarray  # (B,) int: alarm frame, -1 without an alarm


def estop_loop(sim: Simulator, scn: Scenario, alarm: np.ndarray, nominal: Rollout | None = None) -> EStopOutcome:
    """Outcomes with the e-stop pressed at each world's ``alarm`` frame (B,) ints, -1 for never.

    ``nominal``: the rollout of ``scn`` on ``sim`` if already simulated. An alarm at or after the nominal
    fall changes nothing; a replay that goes invalid counts as a fall (as in the labeller)."""
    alarm = np.asarray(alarm, np.int64)
    if alarm.shape != (scn.batch_size,):
        raise ValueError(f"alarm: expected ({scn.batch_size},) frames, got shape {alarm.shape}")
    nominal = sim.rollout(scn) if nominal is None else nominal
    t_fail = np.asarray(nominal.fail_frame)
    fell = (t_fail >= 0) | ~np.asarray(nominal.valid, bool)
    if np.any(alarm >= nominal.qpos.shape[1]):
        raise ValueError(f"alarm: frames must lie before the rollout's end ({nominal.qpos.shape[1]})")
    pressed = (alarm >= 0) & ((t_fail < 0) | (alarm < t_fail))
    idx = np.flatnonzero(pressed)
    if idx.size:
        frames = alarm[idx]
        state = SimState(np.asarray(nominal.qpos)[idx, frames], np.asarray(nominal.qvel)[idx, frames])
        rep = sim.replay(jax.tree.map(lambda x: np.asarray(x)[idx], scn), state, frames, sim.cfg.replay_frames,
                         stop_time=frames / sim.cfg.physics.frame_rate_hz)
        fell[idx] = (np.asarray(rep.fail_frame) >= 0) | ~np.asarray(rep.valid, bool)
    return EStopOutcome(fell=fell, pressed=pressed, stop_frame=np.where(pressed, alarm, -1))


# --- speed policy -------------------------------------------------------------------------------------

@struct.dataclass
class FrameObs:
    """What a watcher sees of B worlds at one frame of a closed loop."""

    frame: int  # frame index (a traced scalar inside the MJX loop's scan)
    scenario: Scenario  # (B,) the worlds' scenarios
    rollout: Rollout  # outputs of this frame (T = 1)
    phase: np.ndarray  # (B,) path time (s) reached
    rate: np.ndarray  # (B,) speed override of the frame that led here


@struct.dataclass
class SpeedOutcome:
    fell: np.ndarray  # (B,) bool: fell before the path (and its settle) was done
    fail_frame: np.ndarray  # (B,) int, -1 if none
    cycle_time: np.ndarray  # (B,) s: when the motion was done (NaN if it fell first or never got there)
    risk: np.ndarray  # (B, T) risks per frame
    rate: np.ndarray  # (B, T) speed override applied after each frame
    frames: np.ndarray  # (B,) frames simulated until the path (and settle) was done
    qpos: np.ndarray  # (B, T, nq) simulator positions at every frame (float64)


def speed_loop(sim: Simulator, scn: Scenario, cfg: LoopConfig, watcher=None, rate=None,
               progress=None) -> SpeedOutcome:
    """Closed loop under the speed policy (``watcher`` gives the risks) or, with ``rate`` (a float, or
    (B,) floats: one per world), a uniform speed override and no watcher. Runs until every world's
    path time reaches the nominal horizon (motion + settle), at most horizon / ``min_speed`` (or / the
    slowest ``rate``)."""
    if (watcher is None) == (rate is None):
        raise ValueError("speed_loop: pass a watcher (the speed policy) or a uniform rate, not both")
    if sim.backend == "mjx":
        from prefail_jax.evaluation.closed_loop_mjx import speed_loop_mjx

        return speed_loop_mjx(sim, scn, cfg, watcher, rate)
    scn = jax.tree.map(np.asarray, scn)  # host arrays: per-frame outputs index them
    b, ph = scn.batch_size, sim.cfg.physics
    stepper = sim.frame_stepper(scn)
    nq = world.compile_scene(sim.cfg, sim.cfg.object.families[0]).nq
    full = stepper.full_state(world.reset_states(sim.cfg, scn), 0)
    nominal_steps = (sim.num_frames - 1) * ph.substeps
    slowest = float(np.min(rate)) if rate is not None else cfg.min_speed
    max_frames = math.ceil((sim.num_frames - 1) / slowest) + 1
    phase = np.zeros(b)  # path time in physics steps (integers at rate 1: the open loop bit for bit)
    applied = np.ones(b)
    end = np.asarray(jax.vmap(motion_end_time)(scn), np.float64)
    state = None if watcher is None else watcher.init(b)
    risks, rates, qpos, cycle, fail_frame = [], [], [], np.full(b, np.nan), np.full(b, -1)
    done_frame = np.full(b, -1)
    for f in range(max_frames):
        out = sim_frame(sim, scn, full, f, nq)
        qpos.append(out.qpos[:, 0])
        fail_frame, done_frame = frame_flags(np, f, out, fail_frame, done_frame, phase >= nominal_steps)
        if np.all((done_frame >= 0) | (fail_frame >= 0)):
            break
        if watcher is None:
            risk, r = np.zeros(b), np.broadcast_to(np.asarray(rate, np.float64), (b,)).copy()
        else:
            state, risk = watcher.step(state, FrameObs(f, scn, out, phase * ph.timestep, applied))
            r = np.asarray(policy_rate(cfg, ph.frame_rate_hz, risk, applied), np.float64)
        risks.append(np.asarray(risk, np.float32))
        rates.append(r)
        full = _advance(sim, stepper, scn, full, phase, r)
        cycle = cycle_time(np, ph, f, phase, r, end, cycle, fail_frame)
        phase, applied = phase + r * ph.substeps, r
        if progress is not None:
            progress(1)
    frames = np.where(done_frame >= 0, done_frame, f)
    return SpeedOutcome(fell=fail_frame >= 0, fail_frame=fail_frame, cycle_time=np.where(fail_frame >= 0, np.nan, cycle),
                        risk=_stack(risks, b), rate=_stack(rates, b), frames=frames, qpos=np.stack(qpos, 1))


def frame_flags(xp, f, out: Rollout, fail_frame, done_frame, path_done):
    """(fail_frame, done_frame) after frame ``f`` (B,) ints, -1 until set: the object down (or the state
    invalid) before the path was done, and the path (with its settle) done (``path_done`` (B,) bool).
    ``xp``: ``np`` (native loop) or ``jnp`` (MJX loop)."""
    fallen = (xp.asarray(out.fail_frame) >= 0) | ~xp.asarray(out.valid, bool)
    fail_frame = xp.where((fail_frame < 0) & fallen & (done_frame < 0), f, fail_frame)
    return fail_frame, xp.where((done_frame < 0) & path_done, f, done_frame)


def cycle_time(xp, ph, f, phase, rate, end, cycle, fail_frame):
    """The cycle time (B,) s, set in the frame ``f`` where the path time (``phase`` physics steps, then
    ``rate`` per second) crosses the motion's ``end`` (B,) s; NaN until then and after a fall."""
    t0, t1 = phase * ph.timestep, (phase + rate * ph.substeps) * ph.timestep
    crossing = xp.isnan(cycle) & (t0 < end) & (t1 >= end) & (fail_frame < 0)
    return xp.where(crossing, f / ph.frame_rate_hz + (end - t0) / rate, cycle)


def _advance(sim: Simulator, stepper, scn: Scenario, full: np.ndarray, phase: np.ndarray, rate: np.ndarray):
    """Full states one frame on, the path at ``phase`` (B,) physics steps traversed at ``rate`` (B,)."""
    ph = sim.cfg.physics
    path_t = (phase[:, None] + rate[:, None] * np.arange(ph.substeps)) * ph.timestep  # (B, substeps)
    ctrl = step_controls(scn, jnp.asarray(path_t.astype(np.float32)), jnp.full(scn.batch_size, NEVER, jnp.float32),
                         jnp.asarray(np.broadcast_to(rate[:, None], path_t.shape).astype(np.float32)), sim.cfg.estop,
                         sim.cfg.servo)
    return stepper.step(full, np.asarray(ctrl, np.float64))


def _stack(rows, b):
    return np.stack(rows, 1) if rows else np.zeros((b, 0))


def sim_frame(sim: Simulator, scn: Scenario, full: np.ndarray, frame: int, nq: int) -> Rollout:
    """Outputs (T = 1) of full physics states (B, 1 + nq + nv) at ``frame``; ``fail_frame`` is ``frame``
    where the object is down at this frame, -1 otherwise."""
    return outputs(sim.cfg, scn, full[:, None, 1:1 + nq], full[:, None, 1 + nq:], frame)


def uniform_speed_for(sim: Simulator, scn: Scenario, cfg: LoopConfig, fail_rate: float, rounds: int = 2,
                      points: int = 8, progress=None) -> tuple[float, SpeedOutcome, list[tuple[float, float]]]:
    """The fastest uniform speed factor whose failure rate on ``scn`` is at most ``fail_rate``, on a
    grid refined ``rounds`` times: each round is one batched loop of every scenario at ``points``
    factors spread evenly over the bracket (first [min_speed, 1]); the next bracket runs from the
    fastest factor that passed to the grid's next one. Two rounds of 8 resolve the factor to 0.75 / 49
    = 0.015 in 2 loops, where a bisection needs 8 loops for 0.75 / 64 (its ends and 6 rounds): on MJX,
    where a loop's time is the latency of its frames more than its worlds, that is 4 times faster; and
    no round assumes fewer failures when slower.
    Returns the factor, its outcome and the (factor, failure rate) pairs tried."""
    if rounds < 1 or points < 2:
        raise ValueError(f"uniform_speed_for: rounds >= 1 and points >= 2, got {rounds} and {points}")
    b, lo, hi = scn.batch_size, cfg.min_speed, 1.0
    tiled = scn.take(np.tile(np.arange(b), points))
    tried, best = [], None
    for _ in range(rounds):
        grid = np.linspace(lo, hi, points)
        out = speed_loop(sim, tiled, cfg, rate=np.repeat(grid, b))
        fail_rates = out.fell.reshape(points, b).mean(1)
        tried += [(float(k), float(r)) for k, r in zip(grid, fail_rates)]
        if progress is not None:
            progress(1)
        passed = np.flatnonzero(fail_rates <= fail_rate)
        j = int(passed.max()) if passed.size else 0  # none passes: the slowest factor of the grid
        if best is None or passed.size:
            best = (float(grid[j]), _rows(out, slice(j * b, (j + 1) * b)))
        if not passed.size or j == points - 1:
            break
        lo, hi = grid[j], grid[j + 1]
    return best[0], best[1], tried


def _rows(out: SpeedOutcome, rows) -> SpeedOutcome:
    return SpeedOutcome(**{f.name: getattr(out, f.name)[rows] for f in dataclasses.fields(out)})


# --- watchers -----------------------------------------------------------------------------------------

class CurveWatcher:
    """Risks read from given curves (B, T) by frame (an oracle; frames past the end repeat the last).

    Like every watcher that the MJX loop can trace, it has ``params_for(rows)`` (its parameters for a
    subset of the worlds) and a pure ``pure_step(params, state, obs)``; ``step`` is the host call."""

    def __init__(self, risk: np.ndarray):
        self.risk = np.asarray(risk, np.float32)
        if self.risk.ndim != 2 or self.risk.shape[1] < 1:
            raise ValueError(f"CurveWatcher: expected risk curves (B, T >= 1), got shape {self.risk.shape}")

    def init(self, batch: int):
        return None

    def params_for(self, rows: np.ndarray):
        return jnp.asarray(self.risk[rows])

    def pure_step(self, params, state, obs: FrameObs):
        _check_worlds(params, obs)
        return state, params[:, jnp.minimum(obs.frame, params.shape[1] - 1)]

    def step(self, state, obs: FrameObs):
        _check_worlds(self.risk, obs)
        return state, self.risk[:, min(int(obs.frame), self.risk.shape[1] - 1)]


def _check_worlds(curves, obs: FrameObs) -> None:
    if curves.shape[0] != obs.rollout.qpos.shape[0]:
        raise ValueError(f"CurveWatcher: {curves.shape[0]} curves for {obs.rollout.qpos.shape[0]} worlds")


class PredictorWatcher:
    """A trained checkpoint in the loop: every frame, the contours of object and carrier in both
    cameras, the images (if the model reads them), the robot state, the plan at the current speed
    override and the privileged inputs (if read) are computed from the simulated state and fed to the
    streaming ``predictor.step`` (vmapped over worlds; one jitted call per frame on the host, or traced
    into the MJX loop's scan through ``pure_step``)."""

    def __init__(self, ckpt: Checkpoint, sim: Simulator, n_points: int | None = None):
        self.ckpt, self.sim_cfg, self.n_points = ckpt, sim.cfg, n_points or ckpt.n_points
        self.cfg = ckpt.model
        missing = [n for n in ("physics_params", "carrier_stop", "slide") if n in self.cfg.inputs]
        if missing:
            raise ValueError(f"PredictorWatcher: {missing} are not computed in the loop; train without them "
                             "for closed loops")
        iters, trim = int(ckpt.icp.get("iterations", 20)), float(ckpt.icp.get("trim", 1.0))
        self._predict = jax.vmap(lambda v, s, f, c: step(v, s, f, self.cfg, iters, trim, c), in_axes=(None, 0, 0, 0))
        self._seen = any(n in self.cfg.inputs for n in SEEN_INPUTS)
        self._host_step = jax.jit(self.pure_step)

    def init(self, batch: int):
        one = init_stream(self.cfg, self.ckpt.image_size, self.n_points, motion_reference(self.ckpt.features))
        poses = (jnp.zeros((batch, 3)), jnp.zeros((batch, 4)), jnp.zeros((batch, 3)), jnp.zeros((batch, 4)))
        return {"stream": jax.tree.map(lambda x: jnp.broadcast_to(x, (batch,) + x.shape), one), "prev": poses}

    def params_for(self, rows: np.ndarray):
        return self.ckpt.variables

    def pure_step(self, params, state, obs: FrameObs):
        frame, poses = self._frame(obs, state["prev"])
        cell = scenario_cells(self.sim_cfg, obs.scenario, self.ckpt.image_size) if self._seen else None
        stream, risk = self._predict(params, state["stream"], frame, cell)
        return {"stream": stream, "prev": poses}, risk

    def step(self, state, obs: FrameObs):
        obs = jax.tree.map(jnp.asarray, obs)
        state, risk = self._host_step(self.ckpt.variables, state, obs)
        return state, np.asarray(risk)

    def _frame(self, obs: FrameObs, prev):
        r, scn = obs.rollout, obs.scenario
        poses = tuple(jnp.asarray(getattr(r, k)[:, 0], jnp.float32)
                      for k in ("object_pos", "object_quat", "carrier_pos", "carrier_quat"))  # (B, ...)
        names = tuple(n for n in ("plan", "object_state", "carrier_plan") if n in self.cfg.inputs)
        if "slip_bound" in self.cfg.inputs and "carrier_plan" not in names:
            names += ("carrier_plan",)  # the slip bounds weigh the slip seen against the plan's force now
        if any(n in self.cfg.inputs for n in SEEN_FRICTIONS):
            names += ("carrier_path",)  # the forces the seen forecasts run along
        frame = _observe(self.sim_cfg, self.n_points, self.ckpt.image_size, names, scn, poses, prev,
                         jnp.asarray(obs.frame) == 0, jnp.asarray(obs.phase, jnp.float32),
                         jnp.asarray(obs.rate, jnp.float32))
        if self._seen:  # the carrier's pose: on a robot, the arm's kinematics of its joint angles
            frame.update(carrier_pos=poses[2], carrier_quat=poses[3])
        frame.update(ee_pos=jnp.asarray(r.ee_pos[:, 0], jnp.float32),
                     joint_pos=jnp.asarray(r.joint_pos[:, 0], jnp.float32),
                     joint_vel=jnp.asarray(r.joint_vel[:, 0], jnp.float32))
        if "images" in self.cfg.inputs:
            frame["images"] = frame_images(self.sim_cfg, scn, tuple(p[:, None] for p in poses), self.ckpt.image_size)
        return frame, poses


@functools.partial(jax.jit, static_argnums=(0, 1, 2, 3))
def _observe(sim_cfg, n_points: int, image_size: int, names: tuple, scn: Scenario, poses, prev, first,
             phase, rate) -> dict:
    """Contours of both bodies in both cameras (B, 2, N, 2), and the ``plan``, ``object_state``,
    ``carrier_plan`` and ``carrier_path`` inputs where ``names`` asks for them, of one frame of poses
    (B, ...); ``prev``: the previous frame's (ignored where ``first``, a bool scalar: frame 0 has no
    velocity)."""
    obj, car = scenario_contours(sim_cfg, scn, *(p[:, None] for p in poses), n_points, image_size)
    frame = {"object_contour": obj[:, :, 0], "carrier_contour": car[:, :, 0]}
    if "plan" in names:
        frame["plan"] = plan_at(scn, phase, rate)
    if "carrier_plan" in names:
        frame["carrier_plan"] = carrier_plan_at(sim_cfg, scn, phase, rate)
    if "carrier_path" in names:  # the e-stop branch as if its braking ran at the override too (exact at rate 1)
        one = lambda sc, ph, r: carrier_path(sim_cfg, sc, ph[None], r)[0]  # noqa: E731
        frame["carrier_path"] = jax.vmap(one)(scn, phase, rate)
    if "object_state" in names:
        prev = tuple(jnp.where(first, p, q) for q, p in zip(prev, poses))
        both = tuple(jnp.stack([q, p], 1) for q, p in zip(prev, poses))  # (B, 2, ...)
        flag = jnp.broadcast_to(jnp.stack([jnp.bool_(True), first]), both[0].shape[:2])
        _, state = state_features(scn, jnp.zeros(both[0].shape[:2]), *both, flag,
                                  float(sim_cfg.physics.frame_rate_hz))
        frame["object_state"] = state[:, -1]
    return frame


def plan_at(scn: Scenario, phase: jax.Array, rate: jax.Array) -> jax.Array:
    """(B, 36) the ``plan`` input under a speed override: the reference joint velocities the robot will
    have after each look-ahead h at the current rate (path time phase + rate h, velocity times rate)."""
    horizons = jnp.asarray(PLAN_HORIZONS_S, jnp.float32)
    _, qd = jax.vmap(nominal_reference)(scn, phase[:, None] + rate[:, None] * horizons)  # (B, H, 6)
    return (qd * rate[:, None, None]).reshape(qd.shape[0], -1)


def carrier_plan_at(sim_cfg, scn: Scenario, phase: jax.Array, rate: jax.Array) -> jax.Array:
    """(B, 66) the ``carrier_plan`` input under a speed override: the carrier's specific force and angular
    velocity after each look-ahead h (``CARRIER_HORIZONS_S``) of the path run on at the current rate (path
    time phase + rate h; the acceleration scaled by rate**2 and the spin by rate: the override held)."""
    horizons = jnp.asarray(CARRIER_HORIZONS_S, jnp.float32)

    def one(sc, ph, r):
        force, omega = world.carrier_kinematics(sim_cfg, sc, ph + r * horizons, rate=r)
        return jnp.concatenate([force, omega], -1).reshape(-1)

    return jax.vmap(one)(scn, phase, rate)


# --- evaluation over a dataset split ------------------------------------------------------------------

def _estop_row(failed, t_stop, alarm, out: EStopOutcome) -> dict:
    in_time = failed & (alarm >= 0) & (alarm <= t_stop)
    return {"policy": "estop", "n": int(failed.size), "unattended_failures": int(failed.sum()),
            "prevented": int((failed & ~out.fell).sum()), "false_interventions": int((~failed & out.pressed).sum()),
            "caused_failures": int((~failed & out.fell).sum()),
            "in_time_not_prevented": int((in_time & out.fell).sum()), "fail_rate": float(out.fell.mean()),
            "mean_cycle_time_s": float("nan")}


def _uniform_row(k: float, fell: np.ndarray, cycle: np.ndarray) -> dict:
    return {"policy": f"uniform {k:.3f}", "n": int(fell.size), "fail_rate": float(fell.mean()),
            "mean_cycle_time_s": float(np.nanmean(cycle)) if np.isfinite(cycle).any() else float("nan")}


def _speed_row(failed, t_stop, out: SpeedOutcome, cfg: LoopConfig) -> dict:
    slowed = np.any(out.risk >= cfg.risk_at_min, axis=1)  # reached the minimum speed at least once
    first = np.where(slowed, np.argmax(out.risk >= cfg.risk_at_min, axis=1), -1)
    in_time = failed & (first >= 0) & (first <= t_stop)
    return {"policy": "speed", "n": int(failed.size), "unattended_failures": int(failed.sum()),
            "prevented": int((failed & ~out.fell).sum()), "false_interventions": int((~failed & slowed).sum()),
            "caused_failures": int((~failed & out.fell).sum()),
            "in_time_not_prevented": int((in_time & out.fell).sum()), "fail_rate": float(out.fell.mean()),
            "mean_cycle_time_s": float(np.nanmean(out.cycle_time)) if np.isfinite(out.cycle_time).any() else float("nan")}


def evaluate_closed_loop(ckpt: Checkpoint, data, features, split: str = "test", cfg: LoopConfig = LoopConfig(),
                         limit: int = 0, alpha: float = 0.05, uniform_rounds: int = 2, uniform_points: int = 8,
                         progress: bool = False, backend: str = "native", on_row=None) -> dict:
    """The closed-loop table of a trained run on a split's scenarios, re-simulated (native) from their
    saved parameters: per policy (e-stop, speed) the failures prevented, false interventions on
    scenarios that succeed unattended, failures the paper's rule calls in time that still fell,
    failure rate and mean cycle time; the baselines full speed and the fastest uniform speed with the
    speed policy's failure rate; and a split-conformal threshold (validation successes, ``alpha``)
    with its realised false-stop rate on this split, open and closed loop (e-stop). ``backend``: the
    simulator of the re-simulation (``"mjx"``: the speed loops as one jitted loop per shape bucket; its
    float32 physics may part from the dataset's native outcomes, counted in
    ``resimulated_fail_frame_mismatch``). ``on_row(name, row)``, when given, receives each row of the
    table as soon as it is measured (a long run keeps what it has measured when it stops)."""
    from prefail_jax.evaluation.split import predict_dataset
    from prefail_jax.sim import SimConfig

    scenario = data.require_scenario("the closed loop")  # a recording has none: said first
    traj, val_ok = _loop_trajectories(data, split, limit)
    sim = Simulator(SimConfig.from_dict(data.manifest["sim"]), backend)
    scn = jax.tree.map(lambda x: np.asarray(x)[traj], scenario)
    failed = data.trajectories["failed"][traj].astype(bool)
    t_stop = data.trajectories["t_stop"][traj]
    risks, lengths = predict_dataset(ckpt.variables, ckpt.model, data, features, traj)
    nominal = sim.rollout(scn)
    resim = np.asarray(nominal.fail_frame)
    rows = {}

    def add(name: str, row: dict) -> None:
        rows[name] = row
        if on_row is not None:
            on_row(name, row)

    add("estop", _estop_row(failed, t_stop, alarm := alarm_frames(risks, lengths, cfg.threshold),
                            estop_loop(sim, scn, alarm, nominal)))
    with tqdm(desc="closed loop, speed policy", unit="frame", disable=not progress) as bar:
        speed = speed_loop(sim, scn, cfg, PredictorWatcher(ckpt, sim, ckpt.n_points), progress=bar.update)
    add("speed", _speed_row(failed, t_stop, speed, cfg))
    end = np.asarray(jax.vmap(motion_end_time)(jax.tree.map(jnp.asarray, scn)), np.float64)
    unattended = resim >= 0
    add("full speed, no monitor", _uniform_row(1.0, unattended, np.where(unattended, np.nan, end)))
    with tqdm(desc="uniform speed, grid", unit="round", disable=not progress) as bar:
        k, uni, tried = uniform_speed_for(sim, scn, cfg, rows["speed"]["fail_rate"], uniform_rounds, uniform_points,
                                          progress=bar.update)
    add(f"uniform speed {k:.3f}", _uniform_row(k, uni.fell, uni.cycle_time))
    val_risk, val_len = predict_dataset(ckpt.variables, ckpt.model, data, features, val_ok)
    conf = _conformal(sim, scn, nominal, failed, t_stop, (risks, lengths), (val_risk, val_len), alpha)
    if on_row is not None:  # its row lives under "conformal" in the result, not among the policies
        on_row(f"e-stop at the conformal threshold {conf['threshold']:.3f}", conf["closed_loop"])
    return {"split": split, "backend": backend, "n": int(traj.size), "config": dataclasses.asdict(cfg), "rows": rows,
            "uniform_tried": tried, "conformal": conf, "resimulated_fail_frame_mismatch":
            int((resim != data.trajectories["t_fail"][traj]).sum()), "speed": speed, "cycle_nominal_s": end}


def _loop_trajectories(data, split: str, limit: int) -> tuple[np.ndarray, np.ndarray]:
    """The split's trajectories (the first ``limit`` when > 0) and the validation successes that
    calibrate the conformal threshold (a clear error when there are none)."""
    val = data.split("val")
    val_ok = val[~data.trajectories["failed"][val].astype(bool)]
    if val_ok.size == 0:
        raise ValueError(f"closed loop: the validation split has no successful trajectory to calibrate the "
                         f"conformal threshold on ({val.size} trajectories, all failures); use a larger dataset")
    return data.split(split)[:limit or None], val_ok


def _conformal(sim: Simulator, scn: Scenario, nominal: Rollout, failed, t_stop, test, val, alpha: float) -> dict:
    """The split-conformal threshold from the validation successes' maximum risks ``val`` = (risks,
    lengths) and its realised false-alarm rates on ``test`` = (risks, lengths), open loop and closed
    loop (the e-stop pressed at its alarms)."""
    conf = conformal_threshold(_max_risk(*val), alpha)
    test_alarm = alarm_frames(*test, min(conf["threshold"], 2.0))
    loop = estop_loop(sim, scn, test_alarm, nominal)
    conf.update(open_loop_false_alarm_rate=float((test_alarm[~failed] >= 0).mean()),
                closed_loop_false_stop_rate=float(loop.pressed[~failed].mean()),
                closed_loop=_estop_row(failed, t_stop, test_alarm, loop))
    return conf


def _max_risk(risks: np.ndarray, lengths: np.ndarray) -> np.ndarray:
    mask = np.arange(risks.shape[1])[None] < lengths[:, None]
    return np.where(mask, risks, -np.inf).max(1)


def closed_loop_markdown(result: dict) -> str:
    """The closed-loop table (policies and baselines) and the conformal threshold of ``evaluate_closed_loop``."""
    fmt = lambda v, d=3: "" if v is None else ("n/a" if isinstance(v, float) and not np.isfinite(v) else
                                                (f"{v:.{d}f}" if isinstance(v, float) else str(v)))
    cfg = result["config"]
    lines = [f"Closed loop on the {result['split']} split ({result['n']} scenarios re-simulated on "
             f"{result.get('backend', 'native')}; "
             f"{result['resimulated_fail_frame_mismatch']} differ from the dataset's outcome). e-stop at risk >= "
             f"{cfg['threshold']}; speed policy: full speed at risk 0, {cfg['min_speed']} from risk {cfg['risk_at_min']}.", "",
             "| policy | failures unattended | prevented | false interventions | failures caused | "
             "in time (paper rule) but fell | failure rate | mean cycle time (s) |",
             "|---|---:|---:|---:|---:|---:|---:|---:|"]
    for name, r in result["rows"].items():
        lines.append(f"| {name} | {fmt(r.get('unattended_failures'))} | {fmt(r.get('prevented'))} | "
                     f"{fmt(r.get('false_interventions'))} | {fmt(r.get('caused_failures'))} | "
                     f"{fmt(r.get('in_time_not_prevented'))} | {fmt(r['fail_rate'])} | {fmt(r['mean_cycle_time_s'], 2)} |")
    c = result["conformal"]
    lines += ["", f"Conformal threshold (validation successes, n = {c['n']}, alpha = {c['alpha']}): "
              f"{fmt(c['threshold'], 4)}, guaranteed false-stop rate <= {fmt(c['bound'])}; realised on this split: "
              f"{fmt(c['open_loop_false_alarm_rate'])} open loop, {fmt(c['closed_loop_false_stop_rate'])} closed "
              f"loop (e-stop); with it the e-stop prevents {c['closed_loop']['prevented']} of "
              f"{c['closed_loop']['unattended_failures']} failures."]
    return "\n".join(lines)


def plot_closed_loop(result: dict, path) -> None:
    """Cycle time against failure rate: full speed, the speed policy, and the uniform speeds tried."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    end = float(np.mean(result["cycle_nominal_s"]))
    fig, ax = plt.subplots(figsize=(4.5, 3.2))
    tried = sorted(result["uniform_tried"])
    ax.plot([end / k for k, _ in tried], [fr for _, fr in tried], "o-", color="0.5", label="uniform speed (nominal cycle / factor)")
    sp = result["rows"]["speed"]
    ax.plot([sp["mean_cycle_time_s"]], [sp["fail_rate"]], "*", ms=12, color="tab:blue", label="risk-aware speed")
    es = result["rows"]["estop"]
    ax.axhline(es["fail_rate"], color="tab:red", ls="--", lw=1, label="e-stop policy (failure rate)")
    ax.set_xlabel("mean cycle time (s)")
    ax.set_ylabel("failure rate")
    ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
