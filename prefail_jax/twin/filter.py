"""The particle-filter twin: hypotheses of the hidden constants, each restarted along the plan from the state a
robot knows, weighted by where it puts the object against where it is seen, resampled; the risk at a frame
is the weighted share of hypotheses whose object falls within a horizon (causal: weights from the sights before
that frame).
"""

from __future__ import annotations

import dataclasses
import math
from typing import NamedTuple

import jax
import numpy as np
from tqdm import tqdm

from prefail_jax.configkit import (ConfigError, apply_overrides, build_section, check_bool, check_choice,
                                   check_scalar)
from prefail_jax.sim.config import SimConfig
from prefail_jax.sim.simulator import Simulator, outputs
from prefail_jax.sim.types import Rollout, Scenario, SimState
from prefail_jax.sim.world import compile_scene
from prefail_jax.twin.constants import GROUPS, param_bounds, particle_scenarios, prior_params, reading_params, resample
from prefail_jax.twin.poses import pose_loglik, seen_motion, seen_poses, turned
from prefail_jax.twin.state import VELOCITIES, StateGains, known_velocity, own_restart, own_state, seated

RULE_SHARES = (0.2, 0.35, 0.5, 0.65, 0.8)
"""The posterior shares an alarm rule may require (``rule_alarms``)."""

PAPER_SHARE = 0.5
"""The paper's alarm threshold: the twin's risk over its whole look-ahead at 0.5 (``paper_rule``)."""

ROBOT_GAINS = StateGains(pose_gain=0.1, lift_gain=0.0, velocity_gain=0.3)
"""The state filter's gains of the best robot-knowable filter measured (README experiment log rows 87-92): the
place a tenth of the way to each sight, the contact the hypothesis's own, its motion corrected by 0.3 of the
seen pose's difference from its prediction."""


@dataclasses.dataclass(frozen=True)
class TwinConfig:
    """How the twin filter restarts, weighs and resamples its hypotheses, and what the robot's readings are worth.

    The defaults are one member of the best robot-knowable filter of the README's experiment log (row 92; its
    ensemble is ``members=3``): 16 hypotheses, a restart every 3rd frame for 45 frames of plan, the state filter
    (``velocity`` ``own``, ``ROBOT_GAINS``), mass, centre of mass and friction read before the motion 5% off, each
    hypothesis its own draw around them.
    """

    particles: int = 16
    """hypotheses of the hidden constants per trajectory and member."""
    members: int = 1
    """independent filters on the same sights and readings, their risks averaged (an ensemble)."""
    stride: int = 3
    """frames between restarts (a restart is weighed by the sights of the frames up to a stride later)."""
    sights: int = 1
    """the sights a restart is weighed by, in [1, ``stride``]: those of the last ``sights`` frames of its stride
    (1: the one a stride later, where the next restart starts; ``stride``: every frame's)."""
    look: int = 45
    """frames of plan each restart simulates (the longest horizon a risk can ask about)."""
    sigma_mm: float = 2.0
    """the likelihood's standard deviation per axis of the seen place (mm); inf: no weighing."""
    sigma_deg: float = math.inf
    """the same for the seen orientation (deg); inf: the orientation unused."""
    resample_below: float = 0.5
    """resample a trajectory's hypotheses when their effective share falls below this (0: never)."""
    shrink: float = 0.2
    """Liu-West jitter h of a resampling, in [0, 1) (0: exact copies)."""
    velocity: str = "own"
    """a restart's object velocity (``VELOCITIES``): ``own`` the state filter; ``true`` the rollout's (privileged),
    ``carried`` the carrier's rigid motion, ``seen`` that plus the motion seen over the last frame."""
    seat: bool = False
    """lift a seen pose that sinks the object into the carrier back to the depth of the rollout's (privileged)."""
    gains: StateGains = ROBOT_GAINS
    """the state filter's gains (``velocity`` ``own``)."""
    known: tuple[str, ...] = ("mass", "com", "friction")
    """the constants read before the motion (``GROUPS``), not identified."""
    known_error: float = 0.05
    """their readings' error: relative on the mass, a fraction of the half-extent on the centre of mass."""
    friction_error: float = 0.05
    """the friction reading's relative error (with ``friction`` in ``known``)."""
    weight_error: float = 0.0
    """an absolute error on the weighed weight (N)."""
    spread_known: bool = True
    """each hypothesis draws its own constants around the readings with their errors (else the readings as they are)."""

    def __post_init__(self):
        check_scalar("twin.particles", self.particles, 1, integer=True)
        check_scalar("twin.members", self.members, 1, integer=True)
        check_scalar("twin.look", self.look, 2, integer=True)
        check_scalar("twin.stride", self.stride, 1, self.look - 1, integer=True)
        check_scalar("twin.sights", self.sights, 1, self.stride, integer=True)
        for name in ("sigma_mm", "sigma_deg"):
            value = getattr(self, name)
            if not (isinstance(value, (int, float)) and value > 0) or math.isnan(value):
                raise ConfigError(f"twin.{name}: expected a positive number or inf, got {value!r}")
        check_scalar("twin.resample_below", self.resample_below, 0.0, 1.0)
        check_scalar("twin.shrink", self.shrink, 0.0, 1.0 - 1e-9)
        check_choice("twin.velocity", self.velocity, VELOCITIES)
        check_bool("twin.seat", self.seat)
        check_bool("twin.spread_known", self.spread_known)
        if not isinstance(self.gains, StateGains):
            raise ConfigError(f"twin.gains: expected a StateGains, got {type(self.gains).__name__}")
        for name, value in self.gains._asdict().items():
            if value is not None:
                check_scalar(f"twin.gains.{name}", value, 0.0, 1.0)
        if self.gains.pose_gain == 0 or self.gains.turn_gain == 0:
            raise ConfigError("twin.gains: pose_gain and turn_gain must lie in (0, 1] (0 would never look)")
        for c in self.known:
            check_choice("twin.known", c, tuple(GROUPS))
        check_scalar("twin.known_error", self.known_error, 0.0, 1.0)
        check_scalar("twin.friction_error", self.friction_error, 0.0, 1.0 - 1e-9)
        check_scalar("twin.weight_error", self.weight_error, 0.0)

    def with_overrides(self, overrides) -> TwinConfig:
        """This config with ``twin.field=value`` overrides applied (strings, as ``--set`` takes them, or a mapping
        of ``twin.field`` to values) and validated; ``gains`` is kept (set it with ``dataclasses.replace``).

        Raises:
          ConfigError: an unknown section or field, or a value out of its range.
        """
        plain = {f.name: getattr(self, f.name) for f in dataclasses.fields(self) if f.name != "gains"}
        changed = build_section("twin", TwinConfig, apply_overrides({"twin": plain}, overrides)["twin"])
        return dataclasses.replace(changed, gains=self.gains)


def seen_start(cfg: SimConfig, scn: Scenario, rollout, rows: np.ndarray, frame: int, noise: np.ndarray, seat: bool,
               velocity: str, slip: np.ndarray | None) -> tuple[np.ndarray, np.ndarray]:
    """The restart's state of the trajectories ``rows`` (M,) at ``frame`` as seen, before any hypothesis's own.

    Returns:
      qpos: (M, nq) the saved positions with the object's pose off by ``noise`` (``restart_step``'s) and
        ``seated`` if ``seat``.
      qvel: (M, nv) the saved velocities, the object's replaced by ``known_velocity`` for ``carried`` and ``seen``.
    """
    info = compile_scene(cfg, cfg.object.families[0])
    adr, dof = info.object_qpos_adr, info.object_dof_adr
    start, qvel = np.asarray(rollout.qpos)[rows, frame].copy(), np.asarray(rollout.qvel)[rows, frame].copy()
    start[:, adr:adr + 3] += noise[:, :3]
    if np.any(noise[:, 3:]):  # else the saved orientation as it is (a renormalised one may differ in the last bit)
        start[:, adr + 3:adr + 7] = turned(start[:, adr + 3:adr + 7], noise[:, 3:])
    if seat:
        start[:, adr:adr + 7] = seated(cfg, scn, rollout, rows, frame, start[:, adr:adr + 7])
    if velocity in ("carried", "seen"):
        qvel[:, dof:dof + 6] = known_velocity(cfg, rollout, rows, frame, start[:, adr:adr + 7],
                                              slip if velocity == "seen" else None)
    return start, qvel


def restart_step(sim: Simulator, scn: Scenario, params: np.ndarray, rollout, rows: np.ndarray, frame: int,
                 look: int, stride: int, noise: np.ndarray, velocity: str = "true", slip: np.ndarray | None = None,
                 own_pose: np.ndarray | None = None, gains: StateGains | None = None, seat: bool = False,
                 sights: int = 1, chunk: int = 2048) -> tuple[np.ndarray, np.ndarray, dict[str, np.ndarray] | None]:
    """Every hypothesis of the trajectories ``rows`` (M,) restarted from their state at ``frame``.

    Args:
      params: (M, K, 8) their hypotheses.
      noise: (M, 6) the seen state's error, the same for every hypothesis: m added to the object's position,
        then a rotation vector (rad) that turns its orientation (``turned``).
      velocity: the object's velocity at the restart: ``true`` the simulator's, ``carried`` the carrier's rigid
        motion at the restart's place (the arm's joint states: what a robot knows), ``seen`` that plus
        ``slip`` (M, 6), its motion on the carrier seen from the last frames (``seen_motion``), ``own`` that
        plus each hypothesis's own ``slip`` (M, K, 6) (``own_slip`` of its last restart: a state filter).
      own_pose: (M, K, 7) for ``own``: each hypothesis's own place and orientation on the carrier (``on_carrier``
        of its last restart; NaN: none yet), the restart's moved from it towards the seen one by ``gains``'s
        shares (``StateGains.nudge_shares``; by default the seen one, as for the other velocities; ``nudged``) and
        its motion on the carrier corrected by their share of the seen pose's difference from it over the stride
        (``StateGains.innovation_shares``, ``pose_innovation``: an alpha-beta filter's second gain).
      seat: the seen pose lifted where its error sinks the object into the carrier (``seated``).
      sights: S, the frames whose poses come back: the last S of the stride (``sight_offsets``).
    Returns:
      fall_in: (M, K) frames until the hypothesis's object falls on the plan (``look`` + 1: not within
        ``look``; an invalid continuation: 0).
      pose: (M, K, S, 9) where it puts the object at those frames (``seen_poses``; the last: ``stride`` later).
      own: for ``own`` only (else None): ``slip`` (M, K, 6) its motion on the carrier then (``own_slip``; 0
        where the continuation is invalid) and ``pose`` (M, K, 7) its place and orientation there (NaN where
        invalid).
    """
    m, k = params.shape[:2]
    r = np.repeat(rows, k)
    flat = params.reshape(m * k, -1)
    info = compile_scene(sim.cfg, sim.cfg.object.families[0])
    adr, dof = info.object_qpos_adr, info.object_dof_adr
    start, qvel = seen_start(sim.cfg, scn, rollout, rows, frame, noise, seat, velocity, slip)
    start, qvel = np.repeat(start, k, axis=0), np.repeat(qvel, k, axis=0)
    if velocity == "own":  # each hypothesis carries its own motion on the carrier, and its own pose if nudged
        start[:, adr:adr + 7], qvel[:, dof:dof + 6] = own_restart(
            sim.cfg, rollout, r, frame, stride, start[:, adr:adr + 7], slip.reshape(-1, 6),
            None if own_pose is None else own_pose.reshape(-1, 7), gains or StateGains())
    offsets = sight_offsets(stride, sights)
    fall_in, pose = np.empty(m * k, np.int64), np.empty((m * k, offsets.size, 9))
    own = {"slip": np.zeros((m * k, 6)), "pose": np.full((m * k, 7), np.nan)} if velocity == "own" else None
    for lo in range(0, m * k, chunk):
        sl = slice(lo, lo + chunk)
        out = sim.replay(particle_scenarios(sim.cfg, scn, flat[sl], r[sl]), SimState(start[sl], qvel[sl]), frame,
                         look)
        fail_at, valid = np.asarray(out.fail_frame), np.asarray(out.valid)
        fall_in[sl] = np.where(valid, np.where(fail_at >= 0, fail_at - frame, look + 1), 0)
        pose[sl] = seen_poses(out, np.broadcast_to(offsets, (fall_in[sl].size, offsets.size)))
        if own is not None:
            own["slip"][sl], own["pose"][sl] = own_state(sim.cfg, out, stride)
    if own is not None:
        own = {name: a.reshape(m, k, -1) for name, a in own.items()}
    return fall_in.reshape(m, k), pose.reshape(m, k, offsets.size, 9), own


def sight_offsets(stride: int, sights: int) -> np.ndarray:
    """(S,) the frames after a restart whose sights weigh it: the last ``sights`` of its ``stride``."""
    return np.arange(stride - sights + 1, stride + 1)


def stride_poses(rollout, grid: np.ndarray, stride: int, sights: int) -> np.ndarray:
    """(N, G, S, 9) the poses of N rollouts (``seen_poses``) at the ``sights`` S frames that weigh each restart at
    ``grid`` (G,) (``sight_offsets``; a frame past the recordings: their last)."""
    n, frames = np.asarray(rollout.qpos).shape[:2]
    at = np.minimum(grid[:, None] + sight_offsets(stride, sights)[None], frames - 1)  # (G, S)
    return seen_poses(rollout, np.broadcast_to(at.reshape(-1), (n, at.size))).reshape(n, *at.shape, 9)


def sight_loglik(pose: np.ndarray, seen: np.ndarray, frame: int, offsets: np.ndarray, length: np.ndarray,
                 cfg: TwinConfig) -> np.ndarray:
    """(M, K) the log-likelihood of M trajectories' K hypotheses restarted at ``frame``: the sum over the sights
    at ``frame`` + ``offsets`` (S,) within each trajectory's ``length`` (M,) of ``pose_loglik`` of their poses
    ``pose`` (M, K, S, 9) against the ``seen`` ones (M, S, 9)."""
    within = frame + offsets[None] < np.asarray(length)[:, None]  # (M, S): a sight past the recording is none
    ll = pose_loglik(pose, seen[:, None], cfg.sigma_mm * 1e-3, np.radians(cfg.sigma_deg))
    return np.sum(np.where(within[:, None], ll, 0.0), axis=-1)


def run_filter(sim: Simulator, scn: Scenario, rollout, grid, length, seen: np.ndarray, noise: np.ndarray,
               params: np.ndarray, key: jax.Array | list[jax.Array], cfg: TwinConfig, desc: str | None = None,
               slip: np.ndarray | None = None) -> dict[str, np.ndarray]:
    """The particle filter over every trajectory, one grid frame at a time (all trajectories in one batch).

    Args:
      seen: (N, G, 9) the pose seen a stride after each grid frame (``seen_poses``), or (N, G, S, 9) those of the
        ``cfg.sights`` = S frames up to it (``sight_offsets``).
      noise: (N, G, 6) the seen state's error at each grid frame (``restart_step``), the place's also in ``seen``.
      params: (N, M K, 8) the initial hypotheses (``prior_params``) of M members of K each, side by side.
      key: the resamplings' ``jax.random`` key, or one per member (M of them): M independent filters of the same
        sights, weighed and resampled each among its own K, their risks averaged (an ensemble; one key: M = 1).
      cfg: the restarts, the likelihood, the resampling and the state filter's settings (``TwinConfig``; its
        ``particles``, ``members`` and readings' fields are ``params``'s and ``key``'s here).
      slip: (N, G, 6) the object's motion on the carrier seen at each grid frame (``seen_motion``; for the
        ``seen`` velocity, and blended into each hypothesis's own by ``seen_gain`` for ``own``).
    Returns:
      ``fall_in`` (N, M K, G) each hypothesis's frames to a fall, ``weight`` (N, M K, G) the weights it had
      when it was restarted (from the places seen before; each member's sum to 1 / M), ``params`` (N, M K, 8)
      the final hypotheses, ``resampled`` (N,) how often (M = 1; else (N, M), per member).
    """
    keys = list(key) if isinstance(key, (list, tuple)) else [key]
    (n, mk), g_all = params.shape[:2], grid.size
    members, k = len(keys), mk // len(keys)
    params = params.copy()
    bounds = param_bounds(sim.cfg)
    logw = np.zeros((n, mk))
    fall_in, weight = np.full((n, mk, g_all), cfg.look + 1), np.zeros((n, mk, g_all))
    resampled = np.zeros((n, members), np.int64)
    gains = cfg.gains
    seen = seen[:, :, None] if seen.ndim == 3 else seen
    offsets = sight_offsets(cfg.stride, cfg.sights)
    if seen.shape[2] != offsets.size:
        raise ValueError(f"run_filter: seen has {seen.shape[2]} sights a restart, the config's sights {cfg.sights}")
    own = {"slip": np.zeros((n, mk, 6)), "pose": np.full((n, mk, 7), np.nan)}  # each hypothesis's state on the
    # carrier (--velocity own): at rest at frame 0, where it is seen
    for g in tqdm(range(g_all), desc=f"{desc}: frames", unit="frame", disable=desc is None):
        rows = np.nonzero(grid[g] < length)[0]
        weight[rows, :, g] = member_weights(logw[rows], members)
        start_slip = restart_slip(cfg.velocity, gains.seen_gain, slip, own["slip"], rows, g)
        fall_in[rows, :, g], pose, moved = restart_step(sim, scn, params[rows], rollout, rows, int(grid[g]),
                                                         cfg.look, cfg.stride, noise[rows, g], cfg.velocity,
                                                         start_slip, own["pose"][rows], gains, cfg.seat,
                                                         cfg.sights)
        for name, a in (moved or {}).items():
            own[name][rows] = a
        logw[rows] += sight_loglik(pose, seen[rows, g], int(grid[g]), offsets, length[rows], cfg)
        for m in range(members if cfg.resample_below > 0 else 0):  # each member among its own, with its own key
            keys[m], low = resample_member(keys[m], np.arange(m * k, (m + 1) * k), rows, logw, params, own, bounds,
                                           cfg.resample_below, cfg.shrink)
            resampled[low, m] += 1
    return {"fall_in": fall_in, "weight": weight, "params": params,
            "resampled": resampled[:, 0] if members == 1 else resampled}


def resample_member(key: jax.Array, cols: np.ndarray, rows: np.ndarray, logw: np.ndarray, params: np.ndarray,
                    own: dict[str, np.ndarray], bounds: np.ndarray, below: float, shrink: float
                    ) -> tuple[jax.Array, np.ndarray]:
    """One member's resampling, in place: of the trajectories ``rows`` (M,), those whose member hypotheses
    ``cols`` (K,) have an effective share below ``below`` get them ``resample``d (``params``, ``logw`` and each
    array of ``own`` (N, M K, ...), the state each hypothesis carries, along).

    Returns:
      The member's next key (split only where it resampled, as a run of its own does) and the rows resampled.
    """
    at = np.ix_(rows, cols)
    w = np.exp(logw[at] - logw[at].max(1, keepdims=True))
    low = rows[(w.sum(1) ** 2 / np.sum(w ** 2, 1)) < below * cols.size]
    if not low.size:
        return key, low
    key, sub = jax.random.split(key)
    at = np.ix_(low, cols)
    params[at], logw[at], idx = resample(sub, logw[at], params[at], bounds, shrink)
    for a in own.values():
        a[at] = np.take_along_axis(a[at], idx[..., None], axis=1)
    return key, low


def member_weights(logw: np.ndarray, members: int) -> np.ndarray:
    """(M', M K) the normalised weights of log-weights ``logw`` (M', M K) of ``members`` side by side: each
    member's K sum to 1 / M (one member: to 1, as ``ensemble`` of M runs scales theirs)."""
    parts = []
    for part in np.split(logw, members, axis=1):
        w = np.exp(part - part.max(1, keepdims=True))
        parts.append(w / w.sum(1, keepdims=True))
    return parts[0] if members == 1 else np.concatenate(parts, axis=1) / members


def restart_slip(velocity: str, gain: float, slip: np.ndarray | None, own: np.ndarray, rows: np.ndarray, g: int
                 ) -> np.ndarray | None:
    """The motion on the carrier the restarts of ``rows`` at grid frame ``g`` start with: the seen one (M, 6)
    for ``--velocity seen``, each hypothesis's own (M, K, 6) for ``own``, moved towards the seen one by the
    seen gain ``gain`` (0: its own physics only; 1: the sights only); None for the others."""
    if velocity == "seen":
        return slip[rows, g]
    if velocity != "own":
        return None
    return own[rows] if gain == 0 else (1 - gain) * own[rows] + gain * slip[rows, g][:, None]


def posterior_risk(fall_in: np.ndarray, weight: np.ndarray, horizon: int) -> np.ndarray:
    """(N, G) the weighted share of hypotheses that foresee a fall within ``horizon`` frames at each grid
    frame (weights from the places seen before it: causal)."""
    return np.sum(weight * (fall_in <= horizon), axis=1)


class TwinForecast(NamedTuple):
    """What ``forecast`` returns: every hypothesis's forecast at every restart of N trajectories."""

    grid: np.ndarray
    """(G,) int the restart frames (every ``stride``-th from 0)."""
    fall_in: np.ndarray
    """(N, M K, G) int frames from each restart until the hypothesis's object falls on the plan (``look`` + 1: not
    within the look-ahead; 0: an invalid continuation); M members of K hypotheses side by side."""
    weight: np.ndarray
    """(N, M K, G) the weight each had at that restart, from the sights before it (a member's sum to 1 / M)."""
    params: np.ndarray
    """(N, M K, 8) the hypotheses after the last restart (``constants.PARAMS``'s columns)."""
    resampled: np.ndarray
    """(N, M) int how often each member resampled a trajectory's hypotheses."""

    def risk(self, horizon: int) -> np.ndarray:
        """(N, G) the weighted share of hypotheses that foresee a fall within ``horizon`` frames (causal)."""
        return posterior_risk(self.fall_in, self.weight, horizon)

    def first_alarm(self, length: np.ndarray, horizon: int, share: float) -> np.ndarray:
        """(N,) the first restart frame within each trajectory's ``length`` (N,) frames at which the ``risk`` over
        ``horizon`` reaches ``share``: the alarm of that rule, -1 where it never fires."""
        return grid_alarms(self.risk(horizon) >= share, self.grid, length)


def grid_alarms(flag: np.ndarray, grid: np.ndarray, length: np.ndarray) -> np.ndarray:
    """(N,) the first restart frame of ``grid`` (G,) within each trajectory's ``length`` (N,) frames whose ``flag``
    (N, G) is set: the alarm of a rule read at the restarts, -1 where it never fires."""
    flag = np.asarray(flag, bool) & (grid[None] < np.asarray(length)[:, None])
    return np.where(flag.any(1), grid[np.argmax(flag, axis=1)], -1)


def seen_rollout(cfg: SimConfig, scn: Scenario, joint_pos: np.ndarray, joint_vel: np.ndarray,
                 object_pose: np.ndarray) -> Rollout:
    """What a robot knows of N recordings of T frames, as the rollout the filter restarts from.

    Args:
      joint_pos, joint_vel: (N, T, 6) the arm's joint angles (rad) and speeds (rad/s) at every frame (the
        controller's; the carrier's pose follows by the arm's kinematics).
      object_pose: (N, T, 7) the object's world pose as the cameras see it: position (m), orientation (wxyz).
    Returns:
      A ``Rollout`` whose states hold the arm's and the seen pose, with the object's velocity 0 (unknown: the
      state filter makes its own); its ``fail_frame`` and ``valid`` are those of the seen poses.

    Raises:
      ValueError: the shapes do not agree.
    """
    joint_pos, joint_vel, object_pose = (np.asarray(a, np.float64) for a in (joint_pos, joint_vel, object_pose))
    n, t = joint_pos.shape[:2]
    if joint_pos.shape != (n, t, 6) or joint_vel.shape != (n, t, 6) or object_pose.shape != (n, t, 7):
        raise ValueError(f"seen_rollout: expected joint_pos and joint_vel (N, T, 6) and object_pose (N, T, 7), got "
                         f"{joint_pos.shape}, {joint_vel.shape}, {object_pose.shape}")
    if scn.batch_size != n:
        raise ValueError(f"seen_rollout: {n} recordings but {scn.batch_size} scenarios")
    info = compile_scene(cfg, cfg.object.families[0])
    qpos, qvel = np.zeros((n, t, info.model.nq)), np.zeros((n, t, info.model.nv))
    qpos[..., info.arm_qpos_adr], qvel[..., info.arm_dof_adr] = joint_pos, joint_vel
    qpos[..., info.object_qpos_adr:info.object_qpos_adr + 7] = object_pose
    return outputs(cfg, scn, qpos, qvel)


def member_draws(key: jax.Array, sim_cfg: SimConfig, readings: np.ndarray, cfg: TwinConfig
                 ) -> tuple[np.ndarray, jax.Array]:
    """One member's starting hypotheses (N, K, 8) of N trajectories (the prior's draw with the ``known`` constants
    set to, or drawn around, the ``readings`` (N, 8)) and its resamplings' key, both from the member's ``key``."""
    resampling, first = jax.random.split(key)
    prior = prior_params(first, sim_cfg, readings.shape[0], cfg.particles)
    params = reading_params(prior, readings, cfg.known, cfg.known_error, cfg.weight_error, cfg.friction_error,
                            cfg.spread_known, jax.random.fold_in(key, 1))
    return params, resampling


def run_members(sim: Simulator, scn: Scenario, rollout, grid, length, seen: np.ndarray, noise: np.ndarray,
                readings: np.ndarray, keys: list[jax.Array], cfg: TwinConfig, desc: str | None = None,
                slip: np.ndarray | None = None) -> dict[str, np.ndarray]:
    """``run_filter`` of one ensemble: member m's hypotheses and resamplings drawn from ``keys[m]``
    (``member_draws``) around the same ``readings`` (N, 8); the other arguments and the result are ``run_filter``'s."""
    draws = [member_draws(key, sim.cfg, readings, cfg) for key in keys]
    return run_filter(sim, scn, rollout, grid, length, seen, noise, np.concatenate([p for p, _ in draws], axis=1),
                      [k for _, k in draws], cfg, desc, slip)


def forecast(sim: Simulator, scn: Scenario, rollout, length: np.ndarray, readings: np.ndarray, cfg: TwinConfig,
             key: jax.Array, desc: str | None = None) -> TwinForecast:
    """The twin filter over N trajectories as a robot runs it: from what it knows (``seen_rollout``: the arm's
    states and the seen poses) and its readings of the constants, with ``cfg``'s members and hypotheses.

    Args:
      sim: the simulator the hypotheses run in (``Simulator(cfg, "native")``: C MuJoCo).
      scn: (N,) the scenarios: what is known of each (the object's shape and size, the plan); their hidden
        constants are not read.
      rollout: the seen rollout (``seen_rollout``; the simulator's own gives a filter of perfect sights).
      length: (N,) frames of each recording to forecast (a restart at or past it is not made).
      readings: (N, 8) the constants read before the motion (``constants.PARAMS``'s columns; only ``cfg.known``'s
        are read; ``constants.read_constants`` simulates a robot's).
      key: the filter's own randomness (member m's from ``fold_in(key, m)``).
      desc: a progress bar of the restarts with that label (None: none).
    """
    length = np.asarray(length)
    frames = np.asarray(rollout.qpos).shape[1]
    if length.shape != (scn.batch_size,) or length.min() < 1 or length.max() > frames:
        raise ValueError(f"forecast: length must be (N,) = ({scn.batch_size},) frame counts within the recordings' "
                         f"{frames}, got shape {length.shape}")
    if np.shape(readings) != (scn.batch_size, 8):
        raise ValueError(f"forecast: readings must be (N, 8), got {np.shape(readings)}")
    grid = np.arange(0, int(length.max()), cfg.stride)
    n = length.size
    seen = stride_poses(rollout, grid, cfg.stride, cfg.sights)
    still = np.zeros((n, grid.size, 6))  # the sights' errors are the recording's own
    slip = None
    if cfg.velocity == "seen" or cfg.gains.seen_gain > 0:
        slip = seen_motion(rollout, grid, 1, still, still, 1.0 / sim.cfg.physics.frame_rate_hz)
    keys = [jax.random.fold_in(key, m) for m in range(cfg.members)]
    out = run_members(sim, scn, rollout, grid, length, seen, still, np.asarray(readings, np.float64), keys, cfg,
                      desc, slip)
    resampled = out["resampled"].reshape(n, -1)
    return TwinForecast(grid=grid, fall_in=out["fall_in"], weight=out["weight"], params=out["params"],
                        resampled=resampled)


def paper_rule(look: int) -> str:
    """The name (a key of ``rule_alarms``) of the paper's rule for the twin: an alarm at the first restart whose
    risk over the whole look-ahead, the weighted share of hypotheses that fall within ``look`` frames, reaches
    ``PAPER_SHARE``. It needs no split to be picked on."""
    return f"within {look}, share >= {PAPER_SHARE:g}"


def rule_alarms(fc: TwinForecast, length: np.ndarray, look: int) -> dict[str, np.ndarray]:
    """(N,) first alarm frame (-1: none) of every rule "the posterior share that falls within H frames reaches the
    share", for H of two thirds of ``look`` and ``look``, every share of ``RULE_SHARES``; named as
    ``within H, share >= S``. The rule is picked on one split and scored on another (causal throughout)."""
    return {f"within {h}, share >= {s:g}": fc.first_alarm(length, h, s)
            for h in (2 * look // 3, look) for s in RULE_SHARES}
