"""The labeller as one jitted function on MJX: nominal rollouts, t_fail and the t_stop search on device.

A fixed pool of L *lanes* (simulated worlds) advances one frame per iteration of one
``lax.while_loop``. Each lane runs a job: the nominal rollout of one scenario (all T frames, its states
kept on the device) or one e-stop replay (R frames from a kept state, ended early once the object is
down). With ``LabelConfig.rollout_exit`` a rollout also ends early: at its first fallen or invalid frame,
or at rest after its reference motion has ended; the frames after its end hold its last state. A lane
whose job ends takes the next one, pending replays first, then the next scenario's
rollout. So rollouts and every search round share one compiled MJX step per shape bucket, frame counts,
start frames and stop times are data, and no lane waits for a round to end elsewhere. Each scenario
carries its own search interval; its rounds follow ``search.candidates`` and ``search.narrow``, the
host search's own rules, so bisection and K-ary give the host-driven search's t_stop for the same
replay outcomes. A replay counts as a fall when the object falls or the state goes invalid, as on the
host.

    labeler = DeviceLabeler(sim_cfg, LabelConfig(), worlds=4096, lanes=4096)
    out = labeler.label_bucket("box", scenarios_of_that_bucket)   # BucketLabels, NumPy
"""

from __future__ import annotations

import contextlib
import functools
import io
import math
import time
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

with contextlib.redirect_stdout(io.StringIO()):  # MJX prints a notice when the optional Warp is absent
    from mujoco import mjx

from prefail_jax.distributed import concurrently
from prefail_jax.labeling.config import LabelConfig
from prefail_jax.labeling.search import Round
from prefail_jax.sim import world
from prefail_jax.sim.config import SimConfig
from prefail_jax.sim.mjx_backend import blank_data, compiler_options, frame_stepper, put_model
from prefail_jax.sim.motion import NEVER, motion_end_time
from prefail_jax.sim.scene import MIXED, compile_scene
from prefail_jax.sim.types import Scenario

DEVICE_STRATEGIES = ("bisection", "kary")
# World phases and replay-slot states.
WAITING, ROLLING, SEARCHING, DONE = 0, 1, 2, 3
UNUSED, SAFE, FAILS, PENDING, RUNNING = 0, 1, 2, 3, 4
IDLE, NOMINAL, REPLAY = 0, 1, 2


@struct.dataclass
class _Worlds:
    """Per-scenario state of one call: W scenarios, T frames, K replay slots."""

    qpos: jax.Array  # (W, T, nq) nominal states
    qvel: jax.Array  # (W, T, nv)
    t_fall: jax.Array  # (W,) int32 first fallen frame of the nominal rollout, -1 none
    sane: jax.Array  # (W,) bool: every nominal frame finite and below the speed limit
    phase: jax.Array  # (W,) int32 WAITING .. DONE
    lo: jax.Array  # (W,) int32 latest frame shown safe (-1: before the start)
    hi: jax.Array  # (W,) int32 earliest frame shown failing (t_fail at first)
    cand: jax.Array  # (W, K) int32 this round's candidate stop frames
    outcome: jax.Array  # (W, K) int32 UNUSED .. RUNNING
    rounds: jax.Array  # (W,) int32 search rounds done
    last: jax.Array  # (W,) int32 last frame the nominal rollout simulated (T - 1 unless it ended early)
    motion_end: jax.Array  # (W,) int32 first frame at or after the end of the reference motion


@struct.dataclass
class _Lanes:
    """The L simulated worlds and their jobs."""

    world: jax.Array  # (L,) int32 scenario index (W: none)
    slot: jax.Array  # (L,) int32 replay slot
    kind: jax.Array  # (L,) int32 IDLE, NOMINAL, REPLAY
    frame: jax.Array  # (L,) int32 frame of the lane's current state
    end: jax.Array  # (L,) int32 last frame of the job
    stop: jax.Array  # (L,) float32 e-stop time (s); NEVER for rollouts
    fell: jax.Array  # (L,) bool object down or state invalid so far
    rest: jax.Array  # (L,) int32 frames in a row at rest since the arm stopped (``rest_count``; rollouts:
    # since their motion ended)
    data: mjx.Data  # (L, ...)


class _Ctx(NamedTuple):
    """What every step of one labelling call shares (static or loop-invariant)."""

    cfg: SimConfig
    info: Any  # the bucket's SceneInfo
    model: mjx.Model
    fresh: mjx.Data  # (L, ...) a lane's data before its job's state is set
    per_lane: Any  # bools like ``fresh``: the leaf has the lanes' axis (MuJoCo Warp's shared buffers do not)
    reset: Any  # SimState (W,) of every scenario's reset
    replay_frames: int
    count: jax.Array  # () int32 real scenarios of the call
    rest: RestExit | None  # the rest exit of replays, None: off
    rule: Round  # the search's rounds
    unroll: int  # substeps a scan iteration (LabelConfig.unroll)
    rollout_exit: bool  # rollouts end at their fall or at rest after the motion (LabelConfig.rollout_exit)


@struct.dataclass
class BucketLabels:
    """What ``DeviceLabeler.label_bucket`` returns for N scenarios (NumPy)."""

    qpos: np.ndarray  # (N, T, nq) float32 nominal states
    qvel: np.ndarray  # (N, T, nv)
    t_fail: np.ndarray  # (N,) int32 -1 for successes and invalid rollouts
    t_stop: np.ndarray  # (N,) int32 -1 for successes, invalid rollouts and failures with no safe frame
    valid: np.ndarray  # (N,) bool
    stats: dict
    """rounds (the most any scenario needed), replays, rest_exits (replays ended at rest, before their last
    frame), replay_frames (frames the replays stepped), rollout_frames (frames the nominal rollouts
    stepped), rollout_rest_exits (rollouts ended at rest), ticks (loop iterations), lane_use (share of
    lane-frames that ran a job), seconds (run time, compilation excluded)."""


class RestExit(NamedTuple):
    """The rest exit of replays (``LabelConfig.rest_speed``, ``rest_spin``, ``rest_frames``)."""

    speed: float  # m/s
    spin: float  # rad/s
    frames: int  # in a row


def object_motion(info, qvel):
    """(speed m/s, angular speed rad/s) of the object from states' velocities qvel (..., nv): what the
    rest exit compares with its thresholds (NumPy or JAX in, JAX out)."""
    o = info.object_dof_adr
    return jnp.linalg.norm(qvel[..., o:o + 3], axis=-1), jnp.linalg.norm(qvel[..., o + 3:o + 6], axis=-1)


def arm_stop_frames(cfg: SimConfig) -> int:
    """Frames after an e-stop's frame by which the arm has stopped (latency and ramp; the ``max`` ramp is
    never longer)."""
    return math.ceil((cfg.estop.latency_s + cfg.estop.ramp_s) * cfg.physics.frame_rate_hz - 1e-9)


def rest_count(count, still, since_stop, arm_stop: int):
    """One frame of the rest test of replays: ``count`` (P,) frames the object has been ``still`` (P,)
    bool in a row since the arm stopped (``since_stop`` (P,) frames after the stop frame). A replay
    whose count reaches ``LabelConfig.rest_frames`` is safe: a carrier that holds still keeps an
    object at rest on it (checked against full-length replays: ``benchmarks/rest_exit.py``)."""
    return jnp.where(still & (since_stop >= arm_stop), count + 1, 0)


def rest_exit_frames(cfg: SimConfig, still_lin: np.ndarray, still_ang: np.ndarray, hold: int,
                     start: np.ndarray | None = None) -> np.ndarray:
    """Frame of full-length replays (P, R) at which the rest test ends them (-1: never): ``still_lin``
    and ``still_ang`` (P, R) bool, the object's speed and angular speed under the thresholds; ``start``
    (P,) the first frame the count may include (None: ``arm_stop_frames``, a replay's; a nominal
    rollout's is ``motion_end_frames``)."""
    still = np.asarray(still_lin) & np.asarray(still_ang)
    count = np.zeros(still.shape[0], np.int32)
    out = np.full(still.shape[0], -1, np.int32)
    start = np.broadcast_to(arm_stop_frames(cfg) if start is None else np.asarray(start), count.shape)
    for i in range(still.shape[1]):
        count = np.asarray(rest_count(count, still[:, i], i - start, 0))
        out = np.where((out < 0) & (count >= hold), i, out)
    return out


def motion_end_frames(cfg: SimConfig, scn: Scenario) -> jax.Array:
    """(B,) int32 first frame at or after the end of each scenario's reference motion, from which a
    nominal rollout's rest test counts."""
    end = jax.vmap(motion_end_time)(scn) * cfg.physics.frame_rate_hz
    return jnp.ceil(end - 1e-6).astype(jnp.int32)


def _gather(tree, idx):
    return jax.tree.map(lambda x: x[idx], tree)


def _where(mask, new, old, per_lane):
    """Per-lane choice between two batched pytrees (mask (L,)). ``per_lane``: a pytree of bools like
    them, False for a leaf without the lanes' axis (MuJoCo Warp's contact and constraint buffers, which
    every world of a call shares and each step rebuilds), taken from ``new``."""
    def pick(a, b, lane):
        return jnp.where(mask.reshape((-1,) + (1,) * (b.ndim - 1)), a, b) if lane else a

    return jax.tree.map(pick, new, old, per_lane)


class DeviceLabeler:
    """Labels scenarios of one shape bucket at a time on MJX, ``worlds`` per call on ``lanes`` lanes.

    Args:
      cfg: the simulator config (the scenarios' own).
      label_cfg: ``strategy`` must be ``bisection`` or ``kary`` (``k`` slots per round).
      worlds: scenarios per call W; more are labelled in calls of W, fewer padded (one compilation per
        bucket for the whole run).
      lanes: simulated worlds L stepped together (at most ``worlds`` times one more than a round's replays
        of a scenario: every rollout and every replay of a round at once).
      bucket_lanes: family -> lanes of that bucket's labeller (at most ``lanes``; the others get
        ``lanes``): a bucket that holds fewer scenarios than the largest steps no lanes it cannot fill.

    The family ``sim.scene.MIXED`` labels scenarios of every bucket in one loop (``LabelConfig.mixed``).
    """

    def __init__(self, cfg: SimConfig, label_cfg: LabelConfig | None = None, *, worlds: int = 4096,
                 lanes: int | None = None, bucket_lanes: dict[str, int] | None = None):
        self.cfg, self.label_cfg = cfg, label_cfg or LabelConfig()
        if self.label_cfg.strategy not in DEVICE_STRATEGIES:
            raise ValueError(f"label.strategy: the device labeller runs {DEVICE_STRATEGIES}, not "
                             f"{self.label_cfg.strategy!r} (use the host search for it)")
        lc = self.label_cfg
        self.rule = Round(lc.strategy, lc.k, lc.search_depth(on_device=True))
        lanes = worlds if lanes is None else lanes
        if not (isinstance(worlds, int) and isinstance(lanes, int) and 1 <= lanes <= worlds * (1 + self.rule.slots)):
            raise ValueError(f"worlds, lanes: expected ints with 1 <= lanes <= worlds x {1 + self.rule.slots} (a "
                             f"rollout and a round's replays each), got {worlds}, {lanes}")
        self.worlds, self.lanes = worlds, lanes
        self.bucket_lanes = dict(bucket_lanes or {})
        bad = {f: n for f, n in self.bucket_lanes.items()
               if f not in cfg.object.families + (MIXED,) or not isinstance(n, int) or not 1 <= n <= lanes}
        if bad:
            raise ValueError(f"bucket_lanes: expected families of the config with 1 <= lanes <= {lanes}, got {bad}")
        self.replay_frames = cfg.replay_frames
        self.rest = RestExit(lc.rest_speed, lc.rest_spin, lc.rest_frames) if lc.rest_speed > 0 else None
        self._fns = {}
        self.compile_s: dict[str, float] = {}  # seconds each bucket's labeller took to compile

    def lanes_of(self, family: str) -> int:
        """The lanes of bucket ``family``'s labeller."""
        return self.bucket_lanes.get(family, self.lanes)

    def _padded(self, scn: Scenario, lo: int = 0) -> tuple[Scenario, int]:
        """Scenarios lo .. lo + W of ``scn`` as one call's input (the last repeated), and the real count."""
        count = min(self.worlds, scn.batch_size - lo)
        rows = np.minimum(np.arange(lo, lo + self.worlds), lo + count - 1)
        return jax.tree.map(lambda x: jnp.asarray(np.asarray(x)[rows]), scn), count

    def compile(self, families, example: Scenario) -> dict[str, float]:
        """Compiles the labellers of ``families`` ahead of time, in parallel threads (XLA compiles
        outside the GIL); returns the seconds each took. ``example``: any scenarios of this config."""
        todo = [f for f in families if f not in self._fns]
        padded, _ = self._padded(example)

        def build(family):
            t0 = time.perf_counter()
            model = put_model(self.cfg, family)
            fn = jax.jit(functools.partial(_label, self.cfg, family, model, self.lanes_of(family), self.rule,
                                           self.replay_frames, self.rest, self.label_cfg.unroll,
                                           self.label_cfg.rollout_exit))
            own = padded if family == MIXED else padded.replace(  # the example as this bucket's scenarios
                bucket=jnp.full_like(padded.bucket, self.cfg.object.families.index(family)))
            args = (own, jnp.int32(1))
            options = compiler_options(self.cfg.physics.graph_schedule) | (
                {} if self.label_cfg.autotune else {"xla_gpu_autotune_level": 0})
            return fn.lower(*args).compile(compiler_options=options), time.perf_counter() - t0

        for family, (fn, seconds) in zip(todo, concurrently(build, todo)):
            self._fns[family] = fn
            self.compile_s[family] = seconds
        return {f: self.compile_s[f] for f in families}

    def label_bucket(self, family: str, scn: Scenario) -> BucketLabels:
        """Nominal rollouts and labels of scenarios ``scn`` (N,), all of bucket ``family`` (``MIXED``: of
        any)."""
        k = -1 if family == MIXED else self.cfg.object.families.index(family)
        bucket = np.asarray(scn.bucket)
        if k >= 0 and np.any(bucket != k):
            raise ValueError(f"scn: every scenario must be of bucket {family!r} ({k}); got buckets "
                             f"{sorted(set(bucket.tolist()))}")
        self.compile([family], scn)
        parts = []
        stats = dict.fromkeys(("rounds", "replays", "rest_exits", "replay_frames", "rollout_frames",
                               "rollout_rest_exits", "ticks", "lane_frames", "busy"), 0) | {"seconds": 0.0}
        for lo in range(0, scn.batch_size, self.worlds):
            padded, count = self._padded(scn, lo)
            t0 = time.perf_counter()
            arrays, run = jax.device_get(self._fns[family](padded, jnp.int32(count)))
            stats["seconds"] += time.perf_counter() - t0
            if not run.pop("done"):
                raise RuntimeError(f"device labeller: {family!r} did not finish within its tick bound "
                                   f"({int(run['ticks'])} ticks); this is a bug, please report it")
            parts.append(jax.tree.map(lambda x: x[:count], arrays))
            stats["rounds"] = max(stats["rounds"], int(run.pop("rounds")))
            for key, value in run.items():
                stats[key] += int(value)
            stats["lane_frames"] += int(run["ticks"]) * self.lanes_of(family)
        stats["replay_frames"] = stats["busy"] - stats["rollout_frames"]
        qpos, qvel, t_fail, t_stop, valid = (np.concatenate(x) for x in zip(*parts))
        stats["lane_use"] = stats.pop("busy") / max(stats.pop("lane_frames"), 1)
        return BucketLabels(qpos=qpos, qvel=qvel, t_fail=t_fail, t_stop=t_stop, valid=valid, stats=stats)


def _label(cfg: SimConfig, family: str, model: mjx.Model, lanes: int, rule: Round, replay_frames: int,
           rest: RestExit | None, unroll: int, rollout_exit: bool, scn: Scenario, count: jax.Array):
    """The whole labelling of W scenarios of one bucket (``MIXED``: of any; the first ``count`` real) on
    ``lanes`` lanes; ``rest``: the rest exit of replays (and of rollouts), None for none; ``unroll``:
    physics substeps a scan iteration; ``rollout_exit``: rollouts end at their fall or at rest.

    Returns ((qpos, qvel, t_fail, t_stop, valid) per scenario, the run's counts: rounds, replays, ticks,
    busy lane-frames, rollout_frames, rest_exits, rollout_rest_exits, and done, False where the tick
    bound stopped the loop)."""
    info = compile_scene(cfg, family)
    w, t, k = scn.batch_size, cfg.physics.num_frames, rule.slots
    reset = world.reset_state(cfg, scn)
    d0 = blank_data(cfg, family, lanes)
    # vmap, not a broadcast of every leaf: MJX's Warp data keeps its shared buffers without the lanes' axis
    fresh = jax.vmap(lambda _: d0)(jnp.arange(lanes))
    per_lane = jax.tree.map(lambda f, b: f.ndim > b.ndim, fresh, d0)
    idle = _Lanes(world=jnp.full(lanes, w, jnp.int32), slot=jnp.zeros(lanes, jnp.int32),
                  kind=jnp.zeros(lanes, jnp.int32), frame=jnp.zeros(lanes, jnp.int32),
                  end=jnp.zeros(lanes, jnp.int32), stop=jnp.full(lanes, NEVER, jnp.float32),
                  fell=jnp.zeros(lanes, bool), rest=jnp.zeros(lanes, jnp.int32), data=fresh)
    ctx = _Ctx(cfg, info, model, fresh, per_lane, reset, replay_frames, count, rest, rule, unroll, rollout_exit)
    worlds, lanes_, next_world, replays = _assign(ctx, _fresh_worlds(cfg, info, scn, count, k), idle,
                                                  jnp.ones(lanes, bool), jnp.int32(0), jnp.int32(0))
    zero = jnp.int32(0)
    run = {"ticks": zero, "busy": zero, "rollout_frames": zero, "rest_exits": zero, "rollout_rest_exits": zero}

    def body(c):
        worlds, lanes_, next_world, replays, run = c
        run = run | {"busy": run["busy"] + jnp.sum(lanes_.kind != IDLE),
                     "rollout_frames": run["rollout_frames"] + jnp.sum(lanes_.kind == NOMINAL)}
        s = _gather(scn, jnp.minimum(lanes_.world, w - 1))  # each lane's scenario, once per tick
        lanes_ = _advance(ctx, s, lanes_)
        worlds, lanes_ = _observe(ctx, s, worlds, lanes_)
        over = lanes_.fell if rest is None else lanes_.fell | (lanes_.rest >= rest.frames)
        early = over & ((lanes_.kind == REPLAY) | ((lanes_.kind == NOMINAL) & rollout_exit))
        ended = (lanes_.kind != IDLE) & ((lanes_.frame >= lanes_.end) | early)
        rested = ended & ~lanes_.fell & (lanes_.frame < lanes_.end)
        run = run | {"ticks": run["ticks"] + 1,
                     "rest_exits": run["rest_exits"] + jnp.sum(rested & (lanes_.kind == REPLAY)),
                     "rollout_rest_exits": run["rollout_rest_exits"] + jnp.sum(rested & (lanes_.kind == NOMINAL))}
        worlds, lanes_, next_world, replays = jax.lax.cond(
            jnp.any(ended), lambda a: _turnover(ctx, *a), lambda a: a[:4],
            (worlds, lanes_, next_world, replays, ended))
        return worlds, lanes_, next_world, replays, run

    # A bound no correct run reaches: every job run one after another on one lane.
    rounds_max = int(np.ceil(np.log2(t + 1))) + 1
    max_ticks = w * (t + k * rounds_max * replay_frames) + t
    worlds, _, _, replays, run = jax.lax.while_loop(
        lambda c: jnp.any(c[0].phase != DONE) & (c[4]["ticks"] < max_ticks), body,
        (worlds, lanes_, next_world, replays, run))
    valid = worlds.sane
    t_fail = jnp.where(valid, worlds.t_fall, -1)
    t_stop = jnp.where(t_fail >= 0, worlds.lo, -1)
    qpos, qvel = _held_after_end(worlds)
    run = run | {"rounds": jnp.max(worlds.rounds), "replays": replays, "done": jnp.all(worlds.phase == DONE)}
    return (qpos, qvel, t_fail, t_stop, valid), run


def _fresh_worlds(cfg: SimConfig, info, scn: Scenario, count, k: int) -> _Worlds:
    """The per-scenario state before any job: the first ``count`` of W scenarios waiting, the rest done."""
    w, t = scn.batch_size, cfg.physics.num_frames
    return _Worlds(
        qpos=jnp.zeros((w, t, info.nq), jnp.float32), qvel=jnp.zeros((w, t, info.nv), jnp.float32),
        t_fall=jnp.full(w, -1, jnp.int32), sane=jnp.ones(w, bool),
        phase=jnp.where(jnp.arange(w) < count, WAITING, DONE).astype(jnp.int32),
        lo=jnp.full(w, -1, jnp.int32), hi=jnp.full(w, -1, jnp.int32), cand=jnp.zeros((w, k), jnp.int32),
        outcome=jnp.zeros((w, k), jnp.int32), rounds=jnp.zeros(w, jnp.int32),
        last=jnp.full(w, t - 1, jnp.int32), motion_end=motion_end_frames(cfg, scn))


def _held_after_end(worlds: _Worlds) -> tuple[jax.Array, jax.Array]:
    """The nominal states (W, T, ...) with each rollout's frames after its last simulated one holding
    that frame's state (a rollout that ended at its fall or at rest)."""
    w, t = worlds.qpos.shape[:2]
    after = (jnp.arange(t)[None, :] > worlds.last[:, None])[..., None]
    rows = jnp.arange(w)
    return (jnp.where(after, worlds.qpos[rows, worlds.last][:, None], worlds.qpos),
            jnp.where(after, worlds.qvel[rows, worlds.last][:, None], worlds.qvel))


def _advance(ctx, s: Scenario, lanes: _Lanes) -> _Lanes:
    """Every lane one frame on: the substeps of its scenario's (``s``, one per lane) controls, e-stop
    at its stop time."""
    cfg, info, model = ctx.cfg, ctx.info, ctx.model
    data = frame_stepper(cfg, info.family, model, s, ctx.unroll)(lanes.data, lanes.frame, lanes.stop)
    return lanes.replace(data=data, frame=lanes.frame + 1)


def _observe(ctx, s: Scenario, worlds: _Worlds, lanes: _Lanes) -> tuple[_Worlds, _Lanes]:
    """Records the new frame: rollout lanes save their state and first fall, every lane notes a fall (or
    an invalid state) and counts its frames at rest. ``s``: each lane's scenario."""
    cfg = ctx.cfg
    w = worlds.t_fall.shape[0]
    fallen, sane = world.frame_flags(cfg, s, lanes.data.qpos, lanes.data.qvel)
    nominal = lanes.kind == NOMINAL
    rows = jnp.where(nominal, lanes.world, w)  # out of range: dropped
    first = nominal & fallen & (worlds.t_fall[jnp.minimum(lanes.world, w - 1)] < 0)
    worlds = worlds.replace(
        qpos=worlds.qpos.at[rows, lanes.frame].set(lanes.data.qpos, mode="drop"),
        qvel=worlds.qvel.at[rows, lanes.frame].set(lanes.data.qvel, mode="drop"),
        t_fall=worlds.t_fall.at[jnp.where(first, lanes.world, w)].set(lanes.frame, mode="drop"),
        sane=worlds.sane.at[jnp.where(nominal & ~sane, lanes.world, w)].set(False, mode="drop"))
    replay = lanes.kind == REPLAY
    lanes = lanes.replace(fell=lanes.fell | ((lanes.kind != IDLE) & (fallen | ~sane)))
    rest = ctx.rest
    if rest is None:
        return worlds, lanes
    speed, spin = object_motion(ctx.info, lanes.data.qvel)
    # A replay's arm stops latency + ramp after its stop frame (its end is the stop frame + R - 1), a
    # rollout's when its reference motion ends.
    motion_end = worlds.motion_end[jnp.minimum(lanes.world, w - 1)]
    since_stop = jnp.where(replay, lanes.frame - (lanes.end - ctx.replay_frames + 1), lanes.frame - motion_end)
    count = rest_count(lanes.rest, (speed < rest.speed) & (spin < rest.spin), since_stop,
                       jnp.where(replay, arm_stop_frames(cfg), 0))
    return worlds, lanes.replace(rest=jnp.where(lanes.kind != IDLE, count, 0))


def _turnover(ctx, worlds: _Worlds, lanes: _Lanes, next_world, replays, ended):
    """Ended jobs report, finished rounds narrow their intervals, and free lanes take new jobs."""
    w, k = worlds.cand.shape
    rolled_rows = jnp.where(ended & (lanes.kind == NOMINAL), lanes.world, w)
    rolled = jnp.zeros(w, bool).at[rolled_rows].set(True, mode="drop")
    failed = worlds.sane & (worlds.t_fall >= 0)
    rep = ended & (lanes.kind == REPLAY)
    outcome = worlds.outcome.at[jnp.where(rep, lanes.world, w), lanes.slot].set(
        jnp.where(lanes.fell, FAILS, SAFE), mode="drop")
    phase = jnp.where(rolled, jnp.where(failed, SEARCHING, DONE), worlds.phase)
    lo = jnp.where(rolled, -1, worlds.lo)
    hi = jnp.where(rolled, worlds.t_fall, worlds.hi)
    idle_search = (phase == SEARCHING) & ~jnp.any(outcome >= PENDING, axis=1)
    settle = idle_search & jnp.any((outcome == SAFE) | (outcome == FAILS), axis=1)
    new_lo, new_hi = ctx.rule.narrow(lo, hi, worlds.cand, outcome)
    lo, hi = jnp.where(settle, new_lo, lo), jnp.where(settle, new_hi, hi)
    again = idle_search & (hi - lo > 1)
    cand, ok = ctx.rule.candidates(lo, hi)
    worlds = worlds.replace(
        phase=jnp.where(idle_search & ~again, DONE, phase), lo=lo, hi=hi,
        cand=jnp.where(again[:, None], cand, worlds.cand),
        outcome=jnp.where(again[:, None], jnp.where(ok, PENDING, UNUSED), jnp.where(idle_search[:, None], UNUSED, outcome)),
        rounds=worlds.rounds + settle, last=worlds.last.at[rolled_rows].set(lanes.frame, mode="drop"))
    return _assign(ctx, worlds, lanes, ended | (lanes.kind == IDLE), next_world, replays)


def _assign(ctx, worlds: _Worlds, lanes: _Lanes, free, next_world, replays):
    """Free lanes take pending replays (in scenario order), then the next scenarios' rollouts."""
    cfg, fresh, reset, replay_frames, count = ctx.cfg, ctx.fresh, ctx.reset, ctx.replay_frames, ctx.count
    w, k = worlds.cand.shape
    n_lanes = lanes.kind.shape[0]
    rank = jnp.cumsum(free) - 1
    pending = (worlds.outcome == PENDING).reshape(-1)
    n_pending = jnp.sum(pending)
    pair = jnp.nonzero(pending, size=n_lanes, fill_value=0)[0][jnp.clip(rank, 0, n_lanes - 1)]
    take_rep = free & (rank < n_pending)
    new_world = next_world + rank - n_pending
    take_nom = free & ~take_rep & (new_world < count)
    rw, rs = pair // k, pair % k
    start = worlds.cand[rw, rs]
    job_world = jnp.where(take_rep, rw, jnp.where(take_nom, new_world, w))
    nom_rows = jnp.where(take_nom, new_world, w)
    reset_q, reset_v = reset.qpos[jnp.minimum(new_world, w - 1)], reset.qvel[jnp.minimum(new_world, w - 1)]
    q0 = jnp.where(take_rep[:, None], worlds.qpos[rw, start], reset_q)
    v0 = jnp.where(take_rep[:, None], worlds.qvel[rw, start], reset_v)
    assigned = take_rep | take_nom
    lanes = _Lanes(
        world=jnp.where(free, job_world, lanes.world), slot=jnp.where(take_rep, rs, lanes.slot),
        kind=jnp.where(free, jnp.where(take_rep, REPLAY, jnp.where(take_nom, NOMINAL, IDLE)), lanes.kind),
        frame=jnp.where(assigned, jnp.where(take_rep, start, 0), lanes.frame),
        end=jnp.where(assigned, jnp.where(take_rep, start + replay_frames - 1, cfg.physics.num_frames - 1),
                      lanes.end),
        stop=jnp.where(assigned, jnp.where(take_rep, start / cfg.physics.frame_rate_hz, NEVER), lanes.stop),
        fell=jnp.where(assigned, False, lanes.fell), rest=jnp.where(assigned, 0, lanes.rest),
        data=_where(assigned, fresh.replace(qpos=q0, qvel=v0), lanes.data, ctx.per_lane))
    worlds = worlds.replace(
        outcome=worlds.outcome.at[jnp.where(take_rep, rw, w), rs].set(RUNNING, mode="drop"),
        phase=worlds.phase.at[nom_rows].set(ROLLING, mode="drop"),
        qpos=worlds.qpos.at[nom_rows, 0].set(reset_q, mode="drop"),
        qvel=worlds.qvel.at[nom_rows, 0].set(reset_v, mode="drop"))
    return worlds, lanes, next_world + jnp.sum(take_nom), replays + jnp.sum(take_rep)
