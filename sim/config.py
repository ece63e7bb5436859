"""Typed, validated configuration of the PREFAIL simulator.

Everything the simulator can vary lives here, in frozen dataclasses with documented ranges. A range is a
``(low, high)`` pair sampled uniformly unless its docstring says otherwise. ``SimConfig.from_dict`` and
``SimConfig.with_overrides`` reject unknown keys and out-of-range values with an error naming the field,
so a typo never silently falls back to a default.
"""

from __future__ import annotations

import dataclasses
import json
import math
from typing import Any, Mapping, Sequence

from prefail_jax.configkit import (ConfigError, apply_overrides, check_choice, check_range, check_scalar,
                                  nested_from_dict)

JOINT_SPEED_LIMIT = math.pi  # UR5: 180 deg/s on all six joints (UR5 CB3 user manual, technical specifications).
MIN_FRICTION = 0.05  # MJX float32 box-box contacts misbehave below this (MJX float32 box-box contacts, MuJoCo issue tracker).


Range = tuple[float, float]


MJX_IMPLS = ("jax", "warp")
"""MJX's implementations the ``mjx`` backend can run (``physics.mjx_impl``)."""
WARP_GRAPHS = ("auto", "warp", "warp_staged", "warp_staged_ex", "none")
"""CUDA graph modes of MuJoCo Warp's calls (``physics.warp_graph``; warp-lang's ``JaxCallableGraphMode``)."""
GRAPH_SCHEDULES = ("lhs", "concurrent")
"""How XLA schedules the kernels of a CUDA graph in MJX programs on a GPU (``physics.graph_schedule``; XLA's
``xla_gpu_command_buffer_scheduling_mode`` LHS and CONCURRENT)."""


@dataclasses.dataclass(frozen=True)
class PhysicsConfig:
    """Integration and solver settings, chosen for MJX speed and stability (see README, "Scene").

    The physics step is ``1 / (frame_rate_hz * substeps)``: 30 Hz frames of 17 steps give 1.96 ms.
    """

    frame_rate_hz: float = 30.0
    """Frames per second of every trajectory (the cameras' rate, the paper's 30 Hz)."""
    substeps: int = 17
    """Physics steps per frame."""
    horizon_s: float = 5.0
    """Length of every rollout; trajectories that end earlier hold their last pose."""
    solver_iterations: int = 4
    """MuJoCo's ``opt.iterations`` (Newton solver)."""
    ls_iterations: int = 6
    """MuJoCo's ``opt.ls_iterations`` (line search per solver iteration)."""
    impratio: float = 10.0
    """MuJoCo's ``opt.impratio`` (frictional-to-normal impedance, documented for elliptic cones); the scene
    uses the pyramidal cone (README, "Solver settings"), where 1 against 10 hardly matters."""
    contact_timeconst: float = 0.01
    """solref[0] of the object's contacts; must be at least twice the step."""
    max_speed: float = 10.0
    """A rollout whose object moves faster than this (m/s), or goes NaN, is invalid, never failed."""
    mjx_impl: str = "jax"
    """The ``mjx`` backend's implementation of the physics: ``jax`` (MJX's JAX code) or ``warp`` (MuJoCo
    Warp through MJX, ``mjx.put_model(..., impl="warp")``; needs warp-lang, ``pip install -e ".[warp]"``).
    The same model and solver settings; float32 both, rounded differently (README, "MJX's Warp
    implementation")."""
    warp_graph: str = "auto"
    """With ``mjx_impl="warp"``: how Warp graphs its step (``mjx.put_model``'s ``graph_mode``). ``auto``:
    MJX's choice (``warp`` on a GPU: a graph captured per set of buffer addresses, reused when they recur);
    ``warp_staged`` / ``warp_staged_ex``: one graph over staging buffers, the inputs and outputs copied
    each call (inside / outside the graph); ``none``: no graph. The staged and ``warp`` modes need CUDA.
    On one H100 the ``auto`` labeller's tick cost 6.5x MJX-JAX's (README, "MJX's Warp implementation")."""

    graph_schedule: str = "concurrent"
    """On a GPU, how XLA runs the kernels of each CUDA graph of an MJX program (the MJX runner, the device
    labeller, the MJX closed loop): ``concurrent``, independent kernels side by side
    (``xla_gpu_command_buffer_scheduling_mode=CONCURRENT``); ``lhs``, XLA's own default, one after another.
    On one H100 ``concurrent`` made a substep 0.80x as long and the device labeller 1.2x as fast at 16,384
    scenarios; its labels differ from ``lhs``'s no more than two cold compiles of ``lhs`` differ from each
    other (README, "Labelling on the accelerator"). No effect on a CPU."""

    @property
    def timestep(self) -> float:
        return 1.0 / (self.frame_rate_hz * self.substeps)

    @property
    def num_frames(self) -> int:
        return int(round(self.horizon_s * self.frame_rate_hz))

    def validate(self) -> None:
        check_scalar("physics.frame_rate_hz", self.frame_rate_hz, 1.0, 240.0)
        check_scalar("physics.substeps", self.substeps, 1, 200, integer=True)
        check_scalar("physics.horizon_s", self.horizon_s, 0.2, 60.0)
        check_scalar("physics.solver_iterations", self.solver_iterations, 1, 100, integer=True)
        check_scalar("physics.ls_iterations", self.ls_iterations, 1, 100, integer=True)
        check_scalar("physics.impratio", self.impratio, 1.0, 100.0)
        check_scalar("physics.max_speed", self.max_speed, 0.1, 1000.0)
        check_choice("physics.mjx_impl", self.mjx_impl, MJX_IMPLS)
        check_choice("physics.warp_graph", self.warp_graph, WARP_GRAPHS)
        check_choice("physics.graph_schedule", self.graph_schedule, GRAPH_SCHEDULES)
        if not 0.001 - 1e-9 <= self.timestep <= 0.002 + 1e-9:
            raise ConfigError(
                f"physics.substeps: step {self.timestep * 1e3:.3f} ms must lie within [1, 2] ms")
        check_scalar("physics.contact_timeconst", self.contact_timeconst, 2 * self.timestep, 1.0)


@dataclasses.dataclass(frozen=True)
class PanelConfig:
    """The flat carrier fixed to the flange, and its tilt motion (paper appendix "Simulation")."""

    half_size_x: Range = (0.10, 0.16)
    half_size_y: Range = (0.10, 0.16)
    thickness: float = 0.012
    mass: float = 0.6
    friction: Range = (0.45, 1.0)
    tilt_deg: Range = (0.0, 22.0)
    """Target tilt of the panel (degrees), reached by wrist_1 during the motion."""
    tilt_speed_dps: Range = (30.0, 150.0)
    """Mean rotation speed of the tilt (deg/s), at most the joint limit."""
    tilt_reverse_prob: float = 0.5
    """Probability that the panel tilts back after reaching the target instead of holding it."""

    def validate(self) -> None:
        check_range("panel.half_size_x", self.half_size_x, 0.04, 0.4)
        check_range("panel.half_size_y", self.half_size_y, 0.04, 0.4)
        check_scalar("panel.thickness", self.thickness, 0.002, 0.05)
        check_scalar("panel.mass", self.mass, 0.01, 10.0)
        check_range("panel.friction", self.friction, MIN_FRICTION, 3.0)
        check_range("panel.tilt_deg", self.tilt_deg, 0.0, 60.0)
        check_range("panel.tilt_speed_dps", self.tilt_speed_dps, 1.0, math.degrees(JOINT_SPEED_LIMIT))
        check_scalar("panel.tilt_reverse_prob", self.tilt_reverse_prob, 0.0, 1.0)


SHAPE_FAMILIES = ("box", "cylinder", "hex_prism", "wedge", "ellipsoid", "random_hull")


@dataclasses.dataclass(frozen=True)
class ObjectConfig:
    """The free object on the carrier.

    ``box`` objects vary their size per world; the other families are convex meshes of at most 32 hull
    vertices with a fixed geometry per shape bucket (mesh data are static in MJX), varied per world in
    mass, inertia, centre of mass, friction, colour and initial pose.
    """

    families: tuple[str, ...] = SHAPE_FAMILIES
    box_fraction: float = 0.1
    """Share of box scenarios (the paper's sim set: 539 boxes of 5,775); the rest spread over meshes."""
    box_half_size: Range = (0.02, 0.055)
    mass: Range = (0.1, 1.2)
    inertia_scale: Range = (0.8, 1.25)
    """Per-axis factor on the solid-body inertia of the shape at the sampled mass."""
    com_offset_frac: Range = (-0.25, 0.25)
    """Centre-of-mass offset per axis, as a fraction of the shape's half-extent."""
    friction: Range = (0.45, 1.0)
    position_frac: Range = (-0.6, 0.6)
    """Initial position on the carrier, per axis, as a fraction of the room left at the panel's edge."""
    yaw_deg: Range = (-180.0, 180.0)
    hull_seed: int = 7
    """Seed of the random convex hull bucket's geometry (static model data)."""

    def validate(self) -> None:
        if not self.families:
            raise ConfigError("object.families: at least one family is needed")
        unknown = [f for f in self.families if f not in SHAPE_FAMILIES]
        if unknown:
            raise ConfigError(f"object.families: unknown {unknown}; choose from {list(SHAPE_FAMILIES)}")
        if len(set(self.families)) != len(self.families):
            raise ConfigError("object.families: duplicates")
        check_scalar("object.box_fraction", self.box_fraction, 0.0, 1.0)
        if "box" not in self.families and self.box_fraction > 0:
            raise ConfigError("object.box_fraction: must be 0 when 'box' is not in object.families")
        if self.families == ("box",) and self.box_fraction != 1.0:
            raise ConfigError("object.box_fraction: must be 1 when 'box' is the only family")
        check_range("object.box_half_size", self.box_half_size, 0.005, 0.2)
        check_range("object.mass", self.mass, 1e-3, 20.0)
        if self.mass[0] <= 0:
            raise ConfigError("object.mass: must be positive")
        check_range("object.inertia_scale", self.inertia_scale, 0.1, 10.0)
        check_range("object.com_offset_frac", self.com_offset_frac, -0.9, 0.9)
        check_range("object.friction", self.friction, MIN_FRICTION, 3.0)
        check_range("object.position_frac", self.position_frac, -1.0, 1.0)
        check_range("object.yaw_deg", self.yaw_deg, -180.0, 180.0)
        check_scalar("object.hull_seed", self.hull_seed, 0, 2**31 - 1, integer=True)


@dataclasses.dataclass(frozen=True)
class TrajectoryConfig:
    """The lift-and-place motion through a shuffled order of workspace waypoints.

    Waypoints are (shoulder_pan, shoulder_lift, elbow, wrist_3) in radians; wrist_1 keeps the carrier
    level (wrist_1 = -pi/2 - lift - elbow) and wrist_2 = pi/2 points the flange up. Each scenario visits
    ``num_waypoints`` of the pool in a random order, each perturbed per joint, moving with a synchronized
    trapezoidal profile at ``speed_frac`` of the joint limit and ``accel`` (rad/s^2), with a pause
    before every move.
    """

    waypoint_pool: tuple[tuple[float, float, float, float], ...] = (
        (-1.2, -1.55, 1.55, 0.0),
        (-0.6, -1.20, 1.25, 0.4),
        (0.0, -1.70, 1.90, -0.3),
        (0.6, -1.25, 1.40, 0.2),
        (1.2, -1.60, 1.70, -0.4),
        (0.3, -0.95, 0.95, 0.6),
        (-0.3, -1.85, 2.10, -0.6),
        (0.9, -1.05, 1.15, 0.0),
    )
    num_waypoints: int = 4
    joint_perturbation: Range = (-0.12, 0.12)
    """Per-joint perturbation of every waypoint (rad), wrist_3 included."""
    level_perturbation: Range = (-0.03, 0.03)
    """Perturbation of wrist_1 and wrist_2 around the level pose (rad)."""
    speed_frac: Range = (0.55, 1.0)
    """Peak joint speed as a fraction of the 180 deg/s joint limit."""
    accel: Range = (3.0, 14.0)
    """Joint acceleration of the trapezoidal profile (rad/s^2); the UR5 publishes no limit."""
    pause_s: Range = (0.05, 0.4)
    initial_hold_s: float = 0.3
    """The first pause is at least this long, so the object settles before the arm moves."""

    def validate(self) -> None:
        if len(self.waypoint_pool) < 2:
            raise ConfigError("trajectory.waypoint_pool: needs at least two waypoints")
        for i, wp in enumerate(self.waypoint_pool):
            if len(wp) != 4 or not all(isinstance(v, (int, float)) and math.isfinite(v) for v in wp):
                raise ConfigError(f"trajectory.waypoint_pool[{i}]: expected 4 finite angles, got {wp!r}")
        check_scalar("trajectory.num_waypoints", self.num_waypoints, 2, len(self.waypoint_pool),
                      integer=True)
        check_range("trajectory.joint_perturbation", self.joint_perturbation, -0.5, 0.5)
        check_range("trajectory.level_perturbation", self.level_perturbation, -0.2, 0.2)
        check_range("trajectory.speed_frac", self.speed_frac, 0.01, 1.0)
        if self.speed_frac[0] <= 0:
            raise ConfigError("trajectory.speed_frac: must be positive")
        check_range("trajectory.accel", self.accel, 0.1, 100.0)
        check_range("trajectory.pause_s", self.pause_s, 0.0, 5.0)
        check_scalar("trajectory.initial_hold_s", self.initial_hold_s, 0.0, 5.0)


@dataclasses.dataclass(frozen=True)
class EStopConfig:
    """The emergency-stop model (UR CB3 manual: braking within 24 ms, speed under a ramp to zero): after ``latency_s`` every joint's velocity ramps
    linearly to zero over ``ramp_s`` (all joints together, so the arm stops on its path), then holds.
    ``settle_s`` is how long a replay keeps simulating after the arm has stopped.

    ``ramp_from``: ``"current"`` ramps from the speed at the brake instant over ``ramp_s`` whatever it is;
    ``"max"`` is the UR's monitored limit (a ramp from the maximum joint speed, pi rad/s, to zero over
    ``ramp_s``; the CB3 manual's 0.5 s): a fixed deceleration, so a slower arm stops sooner, all joints
    together over ``ramp_s * max_j |qd_j| / pi``."""

    latency_s: float = 0.024
    ramp_s: float = 0.3
    settle_s: float = 1.0
    ramp_from: str = "current"

    def validate(self) -> None:
        check_scalar("estop.latency_s", self.latency_s, 0.0, 0.5)
        check_scalar("estop.ramp_s", self.ramp_s, 0.15, 0.5)
        check_scalar("estop.settle_s", self.settle_s, 0.0, 10.0)
        check_choice("estop.ramp_from", self.ramp_from, ("current", "max"))


@dataclasses.dataclass(frozen=True)
class ServoConfig:
    """The arm's joint servos, per joint from the base (shoulder pan) to wrist 3: affine PD position
    actuators, ``tau = kp (u - q) - kd qdot`` clipped at ``torque_limit`` (N m), on joints whose rotor
    inertia reflected through the gears is ``armature`` (kg m^2). kp as in MuJoCo Menagerie's UR5e; MuJoCo's
    Euler integrator treats actuator damping explicitly, stable only while kd * dt / I stays well below 2
    (I: joint inertia with armature): Menagerie's kd 400 / 100 on armature 0.1 sits at that limit at a 2 ms
    step and makes the carrier chatter under a light object, so kd 200 / 40 on armature 0.5 / 0.2 keeps
    kd * dt / I below 0.8. The set-point ``u = q_ref + (kd / kp) qdot_ref`` (``sim.motion.controls``)
    turns the damping into velocity tracking."""

    kp: tuple[float, ...] = (2000.0, 2000.0, 2000.0, 500.0, 500.0, 500.0)
    kd: tuple[float, ...] = (200.0, 200.0, 200.0, 40.0, 40.0, 40.0)
    armature: tuple[float, ...] = (0.5, 0.5, 0.5, 0.2, 0.2, 0.2)
    torque_limit: tuple[float, ...] = (150.0, 150.0, 150.0, 28.0, 28.0, 28.0)

    @property
    def feed_forward(self) -> tuple[float, ...]:
        """kd / kp per joint: the set-point's velocity term, ``u = q_ref + (kd / kp) qdot_ref``."""
        return tuple(d / p for d, p in zip(self.kd, self.kp))

    def validate(self) -> None:
        for name, high in (("kp", 1e6), ("kd", 1e5), ("armature", 100.0), ("torque_limit", 1e4)):
            v = getattr(self, name)
            if len(v) != 6:
                raise ConfigError(f"servo.{name}: expected six values (one per joint), got {v!r}")
            for i, x in enumerate(v):
                check_scalar(f"servo.{name}[{i}]", x, 1e-9, high)


@dataclasses.dataclass(frozen=True)
class SceneVisualConfig:
    """Background and cameras: floor texture pool, texture scale, reflectance, colour noise, and
    independent perturbations of the two cameras' positions (metres, per axis)."""

    num_floor_textures: int = 4
    floor_texrepeat: Range = (1.0, 8.0)
    floor_reflectance: Range = (0.0, 0.3)
    floor_rgb_noise: Range = (-0.05, 0.05)
    camera_perturbation: Range = (-0.03, 0.03)
    top_camera_pos: tuple[float, float, float] = (0.0, 0.0, 2.2)
    side_camera_pos: tuple[float, float, float] = (2.0, 0.0, 0.6)
    camera_fovy_deg: float = 58.0
    image_size: int = 64

    def validate(self) -> None:
        check_scalar("visual.num_floor_textures", self.num_floor_textures, 1, 16, integer=True)
        check_range("visual.floor_texrepeat", self.floor_texrepeat, 0.1, 100.0)
        check_range("visual.floor_reflectance", self.floor_reflectance, 0.0, 1.0)
        check_range("visual.floor_rgb_noise", self.floor_rgb_noise, -0.5, 0.5)
        check_range("visual.camera_perturbation", self.camera_perturbation, -0.5, 0.5)
        for name in ("top_camera_pos", "side_camera_pos"):
            v = getattr(self, name)
            if len(v) != 3 or not all(isinstance(x, (int, float)) and math.isfinite(x) for x in v):
                raise ConfigError(f"visual.{name}: expected three finite numbers, got {v!r}")
        check_scalar("visual.camera_fovy_deg", self.camera_fovy_deg, 5.0, 150.0)
        check_scalar("visual.image_size", self.image_size, 8, 1024, integer=True)


@dataclasses.dataclass(frozen=True)
class SimConfig:
    """The whole simulator configuration. ``SimConfig()`` is the validated default."""

    physics: PhysicsConfig = PhysicsConfig()
    panel: PanelConfig = PanelConfig()
    object: ObjectConfig = ObjectConfig()
    trajectory: TrajectoryConfig = TrajectoryConfig()
    estop: EStopConfig = EStopConfig()
    visual: SceneVisualConfig = SceneVisualConfig()
    servo: ServoConfig = ServoConfig()

    def __post_init__(self):
        for f in dataclasses.fields(self):
            getattr(self, f.name).validate()

    @property
    def replay_frames(self) -> int:
        """Frames of one e-stop replay: the stop frame itself, then latency + ramp + settle."""
        e = self.estop
        return 1 + math.ceil((e.latency_s + e.ramp_s + e.settle_s) * self.physics.frame_rate_hz - 1e-9)

    # --- (de)serialisation -------------------------------------------------------------------------
    def to_dict(self) -> dict[str, Any]:
        return json.loads(json.dumps(dataclasses.asdict(self)))

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> "SimConfig":
        return nested_from_dict(cls, data)

    def with_families(self, families: Sequence[str]) -> "SimConfig":
        """Returns a copy that samples only ``families``, with a box share that fits them: all boxes
        for ``["box"]``, none without ``"box"``, else the current ``object.box_fraction``."""
        families = list(families)
        fraction = (1.0 if families == ["box"] else
                    self.object.box_fraction if "box" in families else 0.0)
        return self.with_overrides({"object.families": families, "object.box_fraction": fraction})

    def with_overrides(self, overrides: Sequence[str] | Mapping[str, Any]) -> "SimConfig":
        """Returns a copy with ``section.field=value`` overrides applied (values parsed as JSON)."""
        return SimConfig.from_dict(apply_overrides(self.to_dict(), overrides))
